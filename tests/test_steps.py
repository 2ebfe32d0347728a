"""The nested Verlet loops (``jaxgran.steps``): the same steps as a scan of ``verlet_step``,
through rebuilds, for one configuration and for a batch.

The two programs fuse the same operations differently, and XLA:CPU then rounds a sum or
two differently (one ulp of a torque after the first step, also without FMA), so the
trajectories agree to round-off, grown over the steps as any two summation orders do
(``tests/test_neighbors.py``), with the same rebuilds and the same contact counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.pytrees import replace, stack
from jaxgran.steps import verlet_steps, verlet_steps_batch

from conftest import make_scene

N, STEPS = 100, 300
RECORD = ("num_contacts", "slip_energy", "wall_force")


def _moving(state, seed):
    rng = np.random.default_rng(seed)
    return replace(state, velocity=jnp.asarray(rng.normal(size=(N, 2)) * 0.5),
                   angular_velocity=jnp.asarray(rng.normal(size=N) * 0.5))


@pytest.fixture(scope="module")
def scene():
    model, pair_fns, system, state = make_scene(N, phi=0.84, skin=0.1)
    dt = 0.05 * jg.critical_time_step(model, system.params, system.particles, 0.05)
    return model, pair_fns, system, _moving(state, 1), dt


def _same(a, b):
    """Equal integer leaves (indices, counts, rebuilds); float leaves equal to round-off."""
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-11 * max(1.0, np.abs(y).max()))
        else:
            np.testing.assert_array_equal(x, y)


def test_one_configuration_steps_as_the_scan_does(scene):
    model, pair_fns, system, state = scene[:4]
    dt = scene[4]

    @jax.jit
    def scanned(s):
        def body(s, _):
            s, r = jg.verlet_step(model, pair_fns, system, s, dt)
            return s, {name: getattr(r, name) for name in RECORD}
        return jax.lax.scan(body, s, None, length=STEPS)

    nested = jax.jit(lambda s: verlet_steps(model, pair_fns, system, s, STEPS, dt,
                                            record=RECORD))
    ref_state, ref_rec = scanned(state)
    out_state, out_rec = nested(state)
    assert int(ref_state.pairs.rebuilds) >= 3  # the loop went through rebuilds
    _same(out_state, ref_state)
    _same(out_rec, ref_rec)


def test_a_batch_steps_as_the_scan_does_with_one_rebuild_decision(scene):
    model, pair_fns, system, state = scene[:4]
    dt = scene[4]
    systems = stack([system, system, system])
    states = stack([state, _moving(state, 2), _moving(state, 3)])

    @jax.jit
    def scanned(s):
        def body(s, _):
            return jg.verlet_step_batch(model, pair_fns, systems, s, dt)[0], None
        return jax.lax.scan(body, s, None, length=STEPS)[0]

    nested = jax.jit(lambda s: verlet_steps_batch(model, pair_fns, systems, s, STEPS, dt)[0])
    ref = scanned(states)
    out = nested(states)
    assert np.all(np.asarray(ref.pairs.rebuilds) >= 3)
    _same(out, ref)


def test_a_list_that_rebuilds_at_every_step_takes_every_step(scene):
    model, _, system, state = scene[:4]
    dt = scene[4]
    always = jg.pair_list_fns(np.asarray(system.walls.hi), np.asarray(system.particles.radius),
                              skin=0.1, mode="always")
    start = replace(state, pairs=always.allocate(state.position,
                                                 radius=system.particles.radius))
    out, _ = jax.jit(lambda s: verlet_steps(model, always, system, s, 50, dt))(start)
    assert int(out.pairs.rebuilds) == 50


def test_member_by_member_steps_each_member_as_alone(scene):
    model, pair_fns, system, state = scene[:4]
    dt = scene[4]
    systems = stack([system, system])
    states = stack([state, _moving(state, 2)])
    each = jax.jit(lambda s: jg.verlet_steps_each(model, pair_fns, systems, s, 200, dt))(states)
    for k, alone in enumerate([state, _moving(state, 2)]):
        ref, _ = jax.jit(lambda s: verlet_steps(model, pair_fns, system, s, 200, dt))(alone)
        _same(jax.tree_util.tree_map(lambda x: x[k], each), ref)
    assert int(each.pairs.rebuilds[1]) != int(each.pairs.rebuilds[0])  # their own lists
