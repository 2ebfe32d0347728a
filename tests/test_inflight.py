"""The in-flight driver: the protocol's pure functions, members independent of their
companions, chunking and overflow invisible, damped MD on the same driver."""

import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.protocol import COMPRESS, DECOMPRESS, CyclicTraining, LoadingProtocol, run_cycles
from jaxgran.protocol.ensemble import prepare_ensemble
from jaxgran.protocol.seam import Observation
from jaxgran.protocol import training

SCRIPT = os.path.join(os.path.dirname(__file__), "scripts", "inflight_alone.py")
LOADING = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=2)


# --- the protocol's pure functions -------------------------------------------------------

def _one(params):
    return type(params)(*[x[0] for x in (getattr(params, f) for f in params.__dataclass_fields__)])


@pytest.fixture(scope="module")
def protocol():
    proto, params = training.CyclicTraining.from_loading(LOADING), None
    params = CyclicTraining.params(LOADING, [20.0])
    return proto, _one(params)


def _obs(p, status=jg.status.CONVERGED):
    return Observation(pressure=jnp.asarray(p), phi=jnp.asarray(0.8),
                       status=jnp.asarray(status, jnp.int32), iterations=jnp.asarray(10))


def _state(proto, params, **changes):
    s = proto.init(params, 1)[0]
    return s.__class__(**{**{f: getattr(s, f) for f in s.__dataclass_fields__}, **changes})


def test_step_zero_is_recorded_and_refused_above_p_max(protocol):
    proto, params = protocol
    move, s = proto.next_move(params, proto.init(params, 0)[0], _obs(1e-6))
    assert bool(move.accept) and bool(move.record) and not bool(move.turn)
    assert float(move.displacement) == pytest.approx(float(params.full))  # no loose growth
    assert int(move.error) == 0 and not bool(s.first)
    move, _ = proto.next_move(params, proto.init(params, 0)[0], _obs(12.0))
    assert int(move.error) == training.STARTS_ABOVE_P_MAX
    err = proto.error(int(move.error), 3, params, s, _obs(12.0))
    assert isinstance(err, ValueError) and "member 3" in str(err) and "[packing].phi" in str(err)


def test_overshoot_is_undone_and_halved(protocol):
    proto, params = protocol
    s = _state(proto, params, leg=jnp.asarray(COMPRESS, jnp.int32))
    move, new = proto.next_move(params, s, _obs(10.5))   # above p_max (1 + 0.02)
    assert not bool(move.accept) and not bool(move.record)
    assert float(new.step_size) == pytest.approx(0.5 * float(params.full))
    assert int(new.refinements) == 1 and int(new.leg) == COMPRESS
    assert float(move.displacement) == pytest.approx(0.5 * float(params.full))


def test_landing_turns_and_unloading_ends_the_cycle(protocol):
    proto, params = protocol
    s = _state(proto, params, step_size=0.25 * params.full, refinements=jnp.asarray(2))
    move, new = proto.next_move(params, s, _obs(10.1))
    assert bool(move.accept) and bool(move.turn) and bool(move.landed)
    assert int(new.leg) == DECOMPRESS and int(new.refinements) == 0
    assert float(move.displacement) == pytest.approx(-float(params.full))
    move, new = proto.next_move(params, new, _obs(1e-3))  # P <= p_zero p_max
    assert bool(move.turn) and not bool(move.landed) and int(move.cycle) == 1
    assert int(new.cycle) == 2 and int(new.leg) == COMPRESS and bool(move.stop)
    assert not bool(proto.active(params, new))


def test_loose_steps_grow_and_a_coarse_landing_is_undone(protocol):
    proto, params = protocol
    s = _state(proto, params)
    sizes = []
    for _ in range(6):
        move, s = proto.next_move(params, s, _obs(0.0))
        sizes.append(float(s.step_size) / float(params.full))
    assert sizes == pytest.approx([2, 4, 8, 16, 16, 16])  # loose_max_factor of [protocol]
    move, s2 = proto.next_move(params, s, _obs(1.0))  # enlarged step landed loaded: undo
    assert not bool(move.accept) and float(s2.step_size) / float(params.full) == 8


def test_a_leg_that_never_turns_is_an_error(protocol):
    proto, params = protocol
    s = _state(proto, params, leg_steps=params.max_steps_per_leg - 1)
    move, _ = proto.next_move(params, s, _obs(5.0))
    assert int(move.error) == training.STUCK


def test_loading_protocol_is_the_config_section():
    from jaxgran.config import Config

    assert LoadingProtocol is type(Config().protocol)
    assert LoadingProtocol(p_max=1.0, strain_step=1e-3, n_cycles=1).affine is True
    with pytest.raises(ValueError, match=r"\[protocol\].axis"):
        LoadingProtocol(p_max=1.0, strain_step=1e-3, n_cycles=1, axis=2)


# --- the driver ----------------------------------------------------------------------------

def _setup(seeds, n=40, phi=0.76, capacity_multiplier=1.5, method="fire"):
    packings = [jg.random_packing(n, phi=phi, seed=s) for s in seeds]
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.1,
                               mu_wall=0.0)
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    if capacity_multiplier != 1.5:
        import dataclasses

        pair_fns = dataclasses.replace(pair_fns, capacity_multiplier=capacity_multiplier,
                                       pair_headroom=capacity_multiplier)
        pairs = pair_fns.allocate_batch([jnp.asarray(p.position) for p in packings],
                                        radius=[p.radius for p in packings])
        state = dataclasses.replace(state, pairs=pairs)
    bound = jg.critical_time_step(model, params, packings[0].particles(), 0.01)
    tol = jg.Tolerance(force_tolerance=1e-6, kinetic_tolerance=1e-12, absolute_force=1e-5,
                       energy_floor=1e-14)
    if method == "fire":
        config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=tol)
    else:
        # the runner's default criteria, on the scale of P_max = 10
        config = jg.DampedConfig(dt=0.3 * bound, global_damping=20.0, tolerance=jg.Tolerance(
            force_tolerance=1e-4, kinetic_tolerance=1e-6, absolute_force=1e-3,
            energy_floor=5e-8))
    return model, pair_fns, config, system, state


@pytest.fixture(scope="module")
def reference():
    model, pair_fns, config, system, state = _setup([0, 1])
    return run_cycles(model, pair_fns, config, LOADING, system, state)[2]


@pytest.mark.integration  # a chunked reference run, ~35 s
def test_chunk_boundaries_change_nothing(reference):
    model, pair_fns, config, system, state = _setup([0, 1])
    rows = run_cycles(model, pair_fns, config, LOADING, system, state,
                      chunk_iterations=137)[2]
    for m in (0, 1):
        a, b = reference["member"] == m, rows["member"] == m
        for key in ("phi", "pressure", "slip", "iterations", "displacement", "status"):
            np.testing.assert_array_equal(rows[key][b], reference[key][a], err_msg=key)


@pytest.mark.integration  # two one-cycle runs, ~25 s
def test_a_whole_batch_runs_on_when_a_member_finishes(monkeypatch):
    # As one batch (an accelerator's way; on a CPU members run in turn, so here
    # IN_TURN_PLATFORMS is emptied), members of fewer than SHRINK_MIN_DISKS disks keep the
    # batch whole, so a member that
    # finishes does not end the chunk: under shard_map each device ends its own loop, and
    # one whose member finished would idle for the rest of the other's chunk. A chunk
    # ends with some members idle and others running only when a buffer is full (one
    # cycle fills no turning-point buffer). The rows are those of short chunks.
    from jaxgran.protocol import drive
    from jaxgran.protocol.drive import ROW_CAPACITY
    from jaxgran.protocol.member import IDLE

    monkeypatch.setattr(drive, "IN_TURN_PLATFORMS", ())
    loading = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=1)
    model, pair_fns, config, system, state = _setup([0, 1])
    short = run_cycles(model, pair_fns, config, loading, system, state,
                       chunk_iterations=500)[2]
    ends = []
    rows = run_cycles(model, pair_fns, config, loading, system, state,
                      chunk_iterations=10**7, on_chunk=lambda m, r: ends.append(
                          (np.asarray(m.phase) == IDLE, np.asarray(m.row_count),
                           np.asarray(m.idle_evaluations))))[2]
    assert ends[-1][2].max() > 0  # one member finished first and waited for the other
    for idle, row_count, _ in ends:
        if idle.any() and not idle.all():
            assert (row_count == ROW_CAPACITY).any()
    for m in (0, 1):
        a, b = short["member"] == m, rows["member"] == m
        for key in ("phi", "pressure", "slip", "iterations", "displacement", "status"):
            np.testing.assert_array_equal(rows[key][b], short[key][a], err_msg=key)


@pytest.mark.integration  # an overflow replayed, ~60 s
def test_overflow_is_reallocated_and_replayed_exactly():
    # lists allocated with no head-room at a loose start overflow as it is compressed
    loading = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=1)
    m0, f0, c0, sy0, s0 = _setup([0, 1], phi=0.70)
    ample = run_cycles(m0, f0, c0, loading, sy0, s0)[2]
    model, pair_fns, config, system, state = _setup([0, 1], phi=0.70, capacity_multiplier=1.0)
    cap = state.pairs.idx.shape[-1]
    seen = []
    rows = run_cycles(model, pair_fns, config, loading, system, state,
                      on_chunk=lambda m, r: seen.append(m.loop.state.pairs.idx.shape[-1]))[2]
    assert max(seen) > cap  # it did overflow and grow
    for m in (0, 1):
        a, b = ample["member"] == m, rows["member"] == m
        # The same path to round-off. A list of another capacity sums the disk-disk stress
        # (the seed's P, issue 15 defect 13) over another number of slots, which rounds
        # differently: 6e-14 at P = 6.6e-3 (P_max = 10), so P is compared to 1e-12 P_max.
        for key in ("phi", "pressure", "slip", "iterations", "contacts"):
            np.testing.assert_allclose(rows[key][b], ample[key][a], rtol=1e-12,
                                       atol=1e-12 * loading.p_max if key == "pressure"
                                       else 1e-14, err_msg=key)


@pytest.mark.integration  # a chunked reference run, ~35 s
def test_members_idle_only_at_the_end(reference):
    model, pair_fns, config, system, state = _setup([0, 1])
    info = []
    run_cycles(model, pair_fns, config, LOADING, system, state, on_chunk=lambda m, r: info.append(
        (np.asarray(m.evaluations), np.asarray(m.idle_evaluations))))
    evaluations, idle = info[-1]
    # every evaluation of a member before it finished its last cycle did work
    assert np.all(idle < evaluations)
    assert np.min(idle) == 0  # the last member to finish never waited
    forces = np.sum(reference["iterations"])
    assert np.sum(evaluations - idle) >= forces  # FIRE iterations + the step evaluations


@pytest.mark.integration  # long damped-MD relaxations
def test_damped_md_runs_on_the_same_driver():
    model, pair_fns, config, system, state = _setup([0, 1], method="damped")
    loading = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=1)
    rows = run_cycles(model, pair_fns, config, loading, system, state)[2]
    assert np.all(rows["status"] == jg.status.CONVERGED)
    assert rows["global_damping"].max() > 0  # damped MD books its global damping
    for m in (0, 1):
        sel = rows["member"] == m
        assert rows["landed"][sel].sum() == 1
        p = rows["pressure"][sel]
        assert p[rows["landed"][sel]][0] >= 10.0 and p[-1] <= 1e-3 * 10.0


@pytest.mark.integration  # a member alone against the batch, ~90 s
def test_member_equals_itself_alone_bit_for_bit():
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_max_isa=AVX")
    out = subprocess.run([sys.executable, SCRIPT], env=env, capture_output=True, text=True,
                         timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    verdict = json.loads(out.stdout.strip().splitlines()[-1])
    assert verdict["status"] == [jg.status.CONVERGED]
    for k in ("1", "4"):
        v = verdict[k]
        assert v["rows"][0] == v["rows"][1] and v["turns"] == [4, 4]
        assert len(v["equal"]) == 11, v["equal"]  # every field, bit for bit
        assert v["keys_equal"]


def test_the_running_batch_is_the_going_members_padded_to_a_power_of_two():
    from types import SimpleNamespace

    from jaxgran.protocol.drive import running_batch
    from jaxgran.protocol.member import IDLE, MOVE, RELAX

    # members 0..9: five going (one idle but woken by its protocol), five finished
    phase = np.array([IDLE, RELAX, IDLE, MOVE, IDLE, IDLE, RELAX, IDLE, IDLE, RELAX])
    cycle = np.array([3, 1, 3, 1, 1, 3, 2, 3, 3, 0])  # the protocol wakes cycle < 3
    protocol = SimpleNamespace(active=lambda params, c: c < 3)
    system = SimpleNamespace(particles=SimpleNamespace(radius=np.zeros((10, 1024))))
    members = SimpleNamespace(phase=jnp.asarray(phase), pstate=jnp.asarray(cycle),
                              error=jnp.zeros(10, jnp.int32), system=system)
    keep = running_batch(protocol, jnp.zeros(10), members)
    going = [1, 3, 4, 6, 9]
    assert keep.tolist() == sorted(going + [0, 2, 5])  # 8: the first three finished ones
    members.phase = jnp.asarray(np.where(np.isin(np.arange(10), [1, 3]), RELAX, IDLE))
    members.pstate = jnp.full(10, 3)
    assert running_batch(protocol, jnp.zeros(10), members).tolist() == [1, 3]
    members.phase = jnp.asarray(np.where(np.arange(10) < 9, RELAX, IDLE))
    assert running_batch(protocol, jnp.zeros(10), members) is None  # 9 going: all ten
    # members of fewer disks than SHRINK_MIN_DISKS keep the batch whole
    members.phase = jnp.asarray(np.where(np.isin(np.arange(10), [1, 3]), RELAX, IDLE))
    members.system = SimpleNamespace(particles=SimpleNamespace(radius=np.zeros((10, 1023))))
    assert running_batch(protocol, jnp.zeros(10), members) is None


def test_a_sharded_ensemble_shrinks_by_the_same_power_of_two_on_every_device():
    from types import SimpleNamespace

    from jaxgran.protocol.drive import running_batch
    from jaxgran.protocol.member import IDLE, RELAX

    class Spread:  # the members' leaves on two devices (what running_batch looks at)
        device_set = {"cpu:0", "cpu:1"}

    class Phase(np.ndarray):
        sharding = Spread()

    protocol = SimpleNamespace(active=lambda params, c: c < 0)
    going = [0, 1, 2, 6, 7]
    phase = np.where(np.isin(np.arange(10), going), RELAX, IDLE).view(Phase)
    system = SimpleNamespace(particles=SimpleNamespace(radius=np.zeros((10, 1024))))
    members = SimpleNamespace(phase=phase, pstate=jnp.zeros(10), error=jnp.zeros(10, jnp.int32),
                              system=system)
    keep = running_batch(protocol, jnp.zeros(10), members)
    # five going over two devices: four a device (a power of two), the going dealt in turn
    # (0, 2, 7 | 1, 6) and each block topped up with finished members
    assert keep.tolist() == [0, 2, 7, 3, 1, 6, 4, 5]
    members.phase = np.where(np.isin(np.arange(10), [6]), RELAX, IDLE).view(Phase)
    assert running_batch(protocol, jnp.zeros(10), members).tolist() == [6, 0]
    members.phase = np.where(np.arange(10) < 9, RELAX, IDLE).view(Phase)
    assert running_batch(protocol, jnp.zeros(10), members) is None  # 5 a device: all
