"""The disk–wall list: the force kernel visits the disk–wall entries within reach only, and
the forces are those of every disk against every wall."""

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.neighbors import Capacity
from jaxgran.wall_list import wall_planes, within_wall_reach
from jaxgran.walls import displace_walls, wall_gaps

from conftest import make_scene

N = 120


def _listed(pair_fns, system, state):
    pairs = pair_fns.allocate(state.position, walls=system.walls, previous=state.pairs)
    return dataclasses.replace(state, pairs=pairs)


def _touching(system, position):
    gaps = wall_gaps(system.walls, position) - system.particles.radius[:, None]
    return set(np.flatnonzero(np.asarray(gaps).ravel() < 0).tolist())


def _forces(model, system, state, pairs, slots, velocity, omega, history, dt):
    return jg.compute_forces(model, system.params, system.particles, system.walls,
                             state.position, velocity, omega, pairs.idx, pairs.history,
                             history, dt, fan_in=pairs.fan_in, wall_slots=slots)


@pytest.mark.parametrize("seed", [0, 1])
def test_listed_walls_give_the_forces_of_every_wall(seed):
    """Every field of an evaluation with the list equals the one over all N x 4 entries:
    per disk to an ulp (the wall terms alone to the last bit without FMA contraction;
    the sum with the pair forces fuses differently in the two programs), the sums over
    contacts to round-off."""
    model, pair_fns, system, state = make_scene(N, seed=seed, phi=0.9)
    state = _listed(pair_fns, system, state)
    pairs = state.pairs
    assert 0 < pairs.wall_list.capacity < 4 * N / 3
    assert _touching(system, state.position)  # some disks do touch a wall
    rng = np.random.default_rng(seed)
    v = jnp.asarray(rng.normal(size=(N, 2)) * 0.1)
    w = jnp.asarray(rng.normal(size=N) * 0.1)
    h = jnp.asarray(rng.normal(size=(N, 4)) * 1e-3)
    every = jax.jit(lambda: _forces(model, system, state, pairs, None, v, w, h, 1e-3))()
    listed = jax.jit(lambda: _forces(model, system, state, pairs, pairs.wall_list.slots, v,
                                     w, h, 1e-3))()
    for name in ("num_contacts", "num_wall_contacts", "num_sliding", "max_overlap"):
        assert np.array_equal(getattr(listed, name), getattr(every, name)), name
    # the history of an entry off the list is zero, as the full law makes it for an entry
    # that does not touch
    listed_entries = set(np.asarray(pairs.wall_list.slots).tolist())
    off = np.array([e not in listed_entries for e in range(4 * N)]).reshape(N, 4)
    assert np.all(np.asarray(every.wall_history)[off] == 0.0)
    for name in every.__dataclass_fields__:
        np.testing.assert_allclose(np.asarray(getattr(listed, name)),
                                   np.asarray(getattr(every, name)), rtol=1e-13,
                                   atol=1e-15 * float(jnp.max(jnp.abs(every.force))),
                                   err_msg=name)


def test_the_list_is_rebuilt_when_a_wall_moves_past_half_the_skin():
    """Unlisted entries start at least a skin from touching. The list is rebuilt when a
    disk moved more than skin / 2 or a wall more than skin / 2; short of both, every
    touching entry is on the list."""
    model, pair_fns, system, state = make_scene(N, seed=2, phi=0.88, skin=0.2)
    state = _listed(pair_fns, system, state)
    pairs = state.pairs
    half = 0.5 * pair_fns.skin
    rng = np.random.default_rng(0)
    for trial in range(20):
        step = rng.uniform(0.0, 0.999 * half)
        walls = displace_walls(displace_walls(system.walls, 0, step), 1, rng.uniform(0, half))
        kick = rng.normal(size=(N, 2))
        kick *= 0.999 * half * rng.uniform(0, 1, (N, 1)) / np.linalg.norm(kick, axis=1,
                                                                           keepdims=True)
        x = state.position + jnp.asarray(kick)
        moved = dataclasses.replace(system, walls=walls)
        assert not bool(pair_fns.needs_rebuild(x, pairs, walls)), trial
        assert _touching(moved, x) <= set(np.asarray(pairs.wall_list.slots).tolist()), trial
    far = displace_walls(system.walls, 1, 1.01 * half)
    assert bool(pair_fns.needs_rebuild(state.position, pairs, far))
    rebuilt = jax.jit(pair_fns.rebuild)(state.position, pairs, far)
    np.testing.assert_array_equal(rebuilt.wall_list.planes,
                                  wall_planes(far))
    with pytest.raises(ValueError, match="pass the walls"):
        pair_fns.update(state.position, pairs, None)


def test_a_wall_list_too_short_is_flagged_and_regrown():
    """Squeezing the box brings more entries within reach than the list has slots: the
    rebuild sets the overflow flag, and the regrown list holds them all."""
    model, pair_fns, system, state = make_scene(N, seed=3, phi=0.86)
    pair_fns = dataclasses.replace(pair_fns, pair_headroom=1.0)
    state = _listed(pair_fns, system, state)
    pairs = state.pairs
    have = pairs.wall_list.capacity
    # inward by most of a diameter: disks of the second row come within reach
    squeezed = displace_walls(displace_walls(system.walls, 0, 0.6), 1, 0.6)
    x = jnp.clip(state.position, squeezed.lo + 0.3, squeezed.hi - 0.3)
    rebuilt = jax.jit(pair_fns.rebuild)(x, pairs, squeezed)
    assert bool(rebuilt.overflow) and int(rebuilt.wall_list.needed) > have
    room = pair_fns.grown(rebuilt)
    assert room.walls >= int(rebuilt.wall_list.needed)
    grown = pair_fns.allocate(x, walls=squeezed, previous=pairs, room=room)
    keep, count = within_wall_reach(x, pairs.radius, squeezed, pair_fns.skin)
    assert not bool(grown.overflow) and grown.wall_list.capacity >= int(count)
    assert set(np.asarray(grown.wall_list.slots).tolist()) - {4 * N} == set(
        np.flatnonzero(np.asarray(keep)).tolist())


def test_no_walls_means_every_wall():
    """Without walls at allocation (packings, references) there is no list, and a
    batch must give walls for every member or for none."""
    model, pair_fns, system, state = make_scene(40, seed=4)
    assert state.pairs.wall_list.capacity == 0
    assert dataclasses.replace(pair_fns, wall_list=False).allocate(
        state.position, walls=system.walls).wall_list.capacity == 0
    with pytest.raises(ValueError, match="no walls"):
        pair_fns.allocate(state.position, room=Capacity(walls=8))


@pytest.mark.integration  # two relaxations and ten compression steps compiled, ~60 s
def test_compression_steps_with_the_list_follow_those_of_every_wall():
    """A relaxation and five affine compression steps of 2 x 60 disks against friction
    walls (the walls move 0.15 in all, past skin / 2, so the list is rebuilt for them):
    the same iterations but for round-off flipping a convergence test, and positions and
    wall histories within the force tolerance of the run over all N x 4 entries. Not bit for bit: XLA fuses the sum of a disk's pair and wall
    forces differently in the two programs, an ulp apart in some disks' forces."""
    from jaxgran.protocol import quasi_static_step_batch
    from jaxgran.protocol.ensemble import prepare_ensemble
    from jaxgran.relax import relax_batch

    packings = [jg.random_packing(60, phi=0.8, seed=s) for s in (0, 1)]
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0,
                               mu=0.3, mu_wall=0.2)
    listed_fns, system, listed = prepare_ensemble(model, params, packings)
    every_fns = dataclasses.replace(listed_fns, wall_list=False)
    every = dataclasses.replace(listed, pairs=every_fns.allocate_batch(
        listed.position, radius=listed.pairs.radius))
    assert listed.pairs.wall_list.capacity > 0 and every.pairs.wall_list.capacity == 0
    bound = jg.critical_time_step(model, params, packings[0].particles(), 0.01)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=jg.Tolerance(
        force_tolerance=1e-6, kinetic_tolerance=1e-12, absolute_force=1e-5,
        energy_floor=1e-14))
    results = []
    for fns, state in ((listed_fns, listed), (every_fns, every)):
        relaxed = jax.jit(lambda sy, s, f=fns: relax_batch(model, f, config, sy, s))(
            system, state)
        sy, iterations, rebuilds = system, [np.asarray(relaxed.iterations)], []
        state = relaxed.state
        for _ in range(5):
            sy, step = quasi_static_step_batch(model, fns, config, sy, state,
                                               jnp.full(2, 0.03), axis=0, affine=True)
            state = step.state
            iterations.append(np.asarray(step.iterations))
            rebuilds.append(np.asarray(state.pairs.rebuilds))
        results.append((state, np.stack(iterations), sy))
    (a, iters_a, sy_a), (b, iters_b, sy_b) = results
    np.testing.assert_array_equal(sy_a.walls.lo, sy_b.walls.lo)
    # Round-off can move a convergence test by an iteration; the relaxed positions then
    # differ by what the force tolerance leaves free (7e-8 seen), far below the overlaps
    # (1e-3) and the strain step's displacements (1e-2).
    assert np.max(np.abs(iters_a - iters_b)) <= 2, (iters_a, iters_b)
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.wall_history, b.wall_history, rtol=0, atol=1e-8)
    assert np.any(np.asarray(a.wall_history) != 0)  # the walls' friction was exercised
    planes = np.asarray(a.pairs.wall_list.planes)
    assert np.all(np.abs(planes - np.asarray(wall_planes(sy_a.walls)))
                  <= 0.5 * listed_fns.skin)
    assert not np.array_equal(planes, np.asarray(listed.pairs.wall_list.planes))
