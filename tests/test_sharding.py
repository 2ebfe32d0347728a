"""The ensemble axis sharded over devices (``jaxgran.sharding``) changes no result."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.pair_ops import remap_history
from jaxgran.protocol.ensemble import prepare_ensemble
from jaxgran.sharding import ensemble_mesh, shard_ensemble, usable_devices

pytestmark = pytest.mark.integration  # a fresh 2-device interpreter and batch compiles

SCRIPT = os.path.join(os.path.dirname(__file__), "scripts", "sharded_ensemble.py")


def test_two_cpu_devices_give_the_results_of_one():
    # Two CPU devices exist only if XLA is told before jax starts: a fresh interpreter.
    # FMA contraction is switched off (max ISA AVX): with it, LLVM fuses multiply-adds
    # differently for different batch shapes, and members would differ by an ulp
    # between a batch of 4 on one device and 2 + 2 on two.
    env = dict(os.environ,
               XLA_FLAGS="--xla_force_host_platform_device_count=2 --xla_cpu_max_isa=AVX")
    out = subprocess.run([sys.executable, SCRIPT], env=env, capture_output=True, text=True,
                         timeout=1200)
    assert out.returncode == 0, out.stderr[-2000:]
    verdict = json.loads(out.stdout.strip().splitlines()[-1])
    assert verdict["devices"] == 2 and verdict["placed_on"] == 2
    assert min(verdict["rebuilds"]) >= 2  # the batch-wide rebuild decision was exercised
    assert verdict["relax_status"] == [jg.status.CONVERGED] * 4
    # Positions, velocities, spins, forces, torques, histories, pair lists, dissipation,
    # the relaxation's status and iterations and its Love-Weber stress: bit for bit. The
    # wall-contact stress diagnostic, a reduction XLA partitions by batch size, agrees to
    # round-off.
    assert set(verdict["differing"]) <= {"[1].forces.boundary_stress"}
    assert all(r < 1e-12 for r in verdict["relative_difference"])
    # The runner, [run].devices = 0 (both devices) against 1 as one batch, and on both
    # with the members in turn (the CPU's way): the same steps, relaxation iterations and
    # contacts in all three; the loop areas to round-off (P comes from the stress sums).
    assert verdict["runner_devices"] == [1, 2, 2]
    # the batch shrank as members finished: 4, 2, 1 on one device; 4 and 2 (one member a
    # device) on two; in turn, no batch is chosen (every chunk runs every member that is
    # going), and no member idled
    assert verdict["runner_widths"] == [[1, 2, 4], [2, 4], []]
    assert verdict["runner_idle"][2] == 0 and verdict["runner_idle"][0] > 0
    assert verdict["runner_rows_equal"] == [True] * 2
    # every row field bit for bit but the Love-Weber stress (its reductions are split by
    # batch size), which agrees to round-off
    assert all(set(d) <= {"stress"} for d in verdict["runner_differing"])
    assert verdict["runner_stress_difference"] < 1e-12
    one, *others = (np.array(a) for a in verdict["runner_area"])
    assert np.all(one > 0)
    for other in others:
        np.testing.assert_allclose(other, one, rtol=1e-10)
    # lists regrown after an overflow, on two devices against one device's batch: as a
    # batch (shrinking after it) and in turn (a member that overflows ends its own loop;
    # the chunk is replayed): the same rows
    capacity, *grown = verdict["overflow_capacity"]
    assert min(grown) > capacity
    assert verdict["overflow_widths"][1] == [2, 4]
    assert all(set(d) <= {"stress"} for d in verdict["overflow_differing"])
    assert verdict["overflow_stress_difference"] < 1e-12
    # a memory readout (training then the readout leg) on both devices against one
    assert verdict["readout_devices"] == [1, 2]
    assert set(verdict["readout_differing"]) <= {"stress"}


def test_shard_ensemble_places_members_and_refuses_uneven_splits():
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3, mu_wall=0.3)
    packings = [jg.random_packing(30, phi=0.8, seed=s) for s in range(3)]
    _, system, state = prepare_ensemble(model, params, packings)
    mesh = ensemble_mesh(jax.devices()[:1])
    placed = shard_ensemble(state, mesh)
    assert np.array_equal(np.asarray(placed.position), np.asarray(state.position))
    fake = ensemble_mesh([jax.devices()[0]] * 2)  # shape check only
    with pytest.raises(ValueError, match="3 members cannot be split evenly over 2 devices"):
        shard_ensemble(state, fake)
    with pytest.raises(ValueError, match="stacked ensemble"):
        shard_ensemble({"a": jnp.zeros(3), "b": jnp.zeros(4)}, mesh)
    assert len(usable_devices(6, list(range(4)))) == 3
    assert len(usable_devices(5, list(range(4)))) == 1


def test_batched_verlet_step_matches_each_member_alone():
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3, mu_wall=0.3)
    packings = [jg.random_packing(40, phi=0.8, seed=s) for s in range(3)]
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    rng = np.random.default_rng(2)
    state = jg.pytrees.replace(state, velocity=jnp.asarray(rng.normal(size=state.velocity.shape)))
    dt = 0.05 * jg.critical_time_step(model, params, jg.make_particles(packings[0].radius), 0.05)

    def run(step, system, state):
        def body(s, _):
            return step(s)[0], None
        return jax.lax.scan(body, state, None, length=400)[0]

    batched = jax.jit(lambda sy, st: run(
        lambda s: jg.verlet_step_batch(model, pair_fns, sy, s, dt), sy, st))(system, state)
    assert int(np.min(np.asarray(batched.pairs.rebuilds))) >= 1
    for k in range(3):
        one = jax.tree_util.tree_map(lambda x, k=k: x[k], (system, state))
        alone = jax.jit(lambda sy, st: run(
            lambda s: jg.verlet_step(model, pair_fns, sy, s, dt), sy, st))(*one)
        # Members rebuild when any member needs it, yet keep their own trajectory: equal
        # to round-off (FMA contraction differs between the batched and the solo program).
        np.testing.assert_allclose(np.asarray(batched.position[k]), np.asarray(alone.position),
                                   rtol=0, atol=1e-11)
        # The lists hold other non-touching pairs (they were rebuilt at other times), so
        # the histories are compared by pair, not by slot.
        n = alone.position.shape[0]
        mine = remap_history(alone.pairs.idx, alone.pairs.history, batched.pairs.idx[k], n)
        np.testing.assert_allclose(np.asarray(batched.pairs.history[k]), np.asarray(mine),
                                   rtol=0, atol=1e-11)
        assert np.count_nonzero(np.asarray(mine)) == np.count_nonzero(
            np.asarray(alone.pairs.history))  # every contact of the member is in the batch
