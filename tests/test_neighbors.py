"""Neighbour lists: rebuild schedules against the all-pairs reference, overflow handling."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.forces import slot_sum

from conftest import make_scene

N = 100


@pytest.fixture(scope="module")
def packing():
    return jg.random_packing(N, phi=0.84, seed=0).position


def _trajectory(mode, packing, steps, capacity_multiplier=1.5):
    model, pair_fns, system, state = make_scene(N, phi=0.84, mode=mode, packing=packing,
                                                capacity_multiplier=capacity_multiplier)
    rng = np.random.default_rng(1)
    state = jg.State(**{**state.__dict__,
                        "velocity": jnp.asarray(rng.normal(size=(N, 2)) * 0.5),
                        "angular_velocity": jnp.asarray(rng.normal(size=N) * 0.5)})
    dt = 0.05 * jg.critical_time_step(model, system.params, system.particles, 0.05)

    @jax.jit
    def run(s):
        def body(s, _):
            s, r = jg.verlet_step(model, pair_fns, system, s, dt)
            return s, (r.num_contacts + r.num_wall_contacts, r.num_sliding, s.position,
                       s.angular_velocity)
        return jax.lax.scan(body, s, None, length=steps)

    final, (contacts, sliding, position, omega) = run(state)
    return final, np.asarray(contacts), np.asarray(sliding), np.asarray(position), np.asarray(omega)


def test_rebuild_schedules_match_all_pairs_reference(packing):
    steps = 1000
    ref = _trajectory("all_pairs", packing, steps)
    skin = _trajectory("skin", packing, steps)
    always = _trajectory("always", packing, steps)
    contacts, sliding = ref[1], ref[2]
    assert (np.diff(contacts) != 0).sum() > 100  # many contacts open and close
    assert (sliding > 0).sum() > 500  # and many slip
    assert 2 <= int(skin[0].pairs.rebuilds) < steps // 10
    assert int(always[0].pairs.rebuilds) == steps
    # the lists sum the same forces in other orders: round-off of the values' size,
    # grown over 1000 steps of frictional MD
    for other in (skin, always):
        for k in (3, 4):
            assert np.max(np.abs(other[k] - ref[k])) < 1e-12 * max(1.0, np.abs(ref[k]).max())
        np.testing.assert_array_equal(other[1], ref[1])


def test_fan_in_sums_equal_the_segment_sums_bit_for_bit(packing):
    """Every field of a force evaluation (forces, torques, histories, stress, tallies) with
    the fan-in table equals the segment sums' (the same terms in the same order), moving
    disks and advancing histories included."""
    model, pair_fns, system, state = make_scene(N, phi=0.84, packing=packing)
    rng = np.random.default_rng(2)
    velocity = jnp.asarray(rng.normal(size=(N, 2)))
    omega = jnp.asarray(rng.normal(size=N))
    p = state.pairs
    assert int(jnp.max(p.fan_in)) == 2 * p.capacity  # rows end in the zero row
    history = jnp.asarray(rng.normal(size=p.capacity) * 1e-3)

    def evaluate(fan_in):
        return jg.compute_forces(model, system.params, system.particles, system.walls,
                                 state.position, velocity, omega, p.idx, history,
                                 state.wall_history, 1e-3, fan_in=fan_in)

    gathered, scattered = jax.jit(evaluate)(p.fan_in), jax.jit(evaluate)(None)
    assert int(gathered.num_contacts) > N  # a jammed scene: many contacts per disk
    for name, value in vars(scattered).items():
        np.testing.assert_array_equal(np.asarray(getattr(gathered, name)), np.asarray(value),
                                      err_msg=name)


def test_a_disk_past_the_fan_in_width_is_flagged_and_regrown(packing):
    """A table too narrow for the busiest disk would drop its contacts from the sums: the
    rebuild flags the overflow and the regrown list is wide enough again."""
    model, pair_fns, system, state = make_scene(N, phi=0.84, packing=packing)
    pairs = state.pairs
    most = int(jnp.max(jnp.sum(pairs.fan_in < 2 * pairs.capacity, axis=1)))
    narrow = jg.PairList(**{**pairs.__dict__, "fan_in": pairs.fan_in[:, :most - 1]})
    rebuilt = jax.jit(pair_fns.rebuild)(state.position, narrow, system.walls)
    assert bool(rebuilt.overflow)
    assert pair_fns.grown(rebuilt).fan_in >= most
    grown = pair_fns.grow(state.position, rebuilt, previous=narrow)
    assert not bool(grown.overflow) and grown.fan_in.shape[1] >= most
    np.testing.assert_array_equal(np.asarray(grown.idx), np.asarray(pairs.idx))


@pytest.mark.integration  # MD, regrown list vs ample, ~30 s CPU (fast tier: the next test)
def test_overflow_is_detected_and_redone_with_more_room(packing):
    # Capacity exactly the initial occupancy: the first rebuild that meets a new pair
    # overflows. simulate() must grow the list and redo the chunk, matching an ample list.
    model, pair_fns, system, state = make_scene(N, phi=0.84, packing=packing,
                                                capacity_multiplier=1.0)
    walls = jg.displace_walls(system.walls, 0, 0.4)  # squeeze: new pairs come into range
    system = jg.System(system.params, system.particles, walls)
    state = jg.initial_state(model, system, state.position, state.pairs)
    tight = state.pairs.capacity
    dt = 0.05 * jg.critical_time_step(model, system.params, system.particles, 0.05)
    final, _ = jg.simulate(model, pair_fns, system, state, 600, dt=dt, record_every=200,
                           global_damping=1.0, overlap=0.05)
    assert final.pairs.capacity > tight
    assert not bool(final.pairs.overflow)
    _, ample_fns, _, _ = make_scene(N, phi=0.84, packing=packing, capacity_multiplier=3.0)
    ample = jg.State(**{**state.__dict__, "pairs": ample_fns.allocate(state.position)})
    reference, _ = jg.simulate(model, ample_fns, system, ample, 600, dt=dt, record_every=200,
                               global_damping=1.0, overlap=0.05)
    np.testing.assert_array_equal(np.asarray(final.position), np.asarray(reference.position))
    np.testing.assert_array_equal(np.asarray(final.angular_velocity),
                                  np.asarray(reference.angular_velocity))


def test_overflow_inside_relaxation_is_redone(packing):
    model, pair_fns, system, state = make_scene(N, phi=0.84, packing=packing,
                                                capacity_multiplier=1.0)
    # squeeze the walls so the relaxation creates new pairs beyond the tight capacity
    walls = jg.displace_walls(system.walls, 0, 0.4)
    system = jg.System(system.params, system.particles, walls)
    state = jg.initial_state(model, system, state.position, state.pairs)
    bound = jg.critical_time_step(model, system.params, system.particles, 0.05)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound)
    tight = state.pairs.capacity
    result = jg.relax(model, pair_fns, config, system, state, overlap=0.05, throw=True)
    assert result.state.pairs.capacity > tight
    assert int(result.status) == jg.status.CONVERGED


@pytest.mark.integration  # three scenes compiled twice, ~30 s
def test_vmap_over_three_configurations_matches_python_loop():
    scenes = [make_scene(60, phi=0.87, seed=s) for s in range(3)]
    model, pair_fns = scenes[0][0], scenes[0][1]
    pairs = pair_fns.allocate_batch([s[3].position for s in scenes],
                                    previous=[s[3].pairs for s in scenes])
    states = [jg.State(**{**s[3].__dict__, "pairs": jax.tree_util.tree_map(
        lambda x, k=k: x[k], pairs)}) for k, s in enumerate(scenes)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    system = stack([s[2] for s in scenes])
    state = stack(states)
    bound = jg.critical_time_step(model, scenes[0][2].params, scenes[0][2].particles, 0.05)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound)
    batched = jg.relax(model, pair_fns, config, system, state, overlap=0.05)
    for k in range(3):
        single = jg.relax(model, pair_fns, config, scenes[k][2], states[k], overlap=0.05)
        assert int(batched.status[k]) == int(single.status) == jg.status.CONVERGED
        assert int(batched.iterations[k]) == int(single.iterations)
        # vmap may reorder the floating-point sums: a loose disk then ends a few
        # 1e-12 away (4e-12 seen), far below what the force tolerance resolves
        np.testing.assert_allclose(np.asarray(batched.state.position[k]),
                                   np.asarray(single.state.position), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(batched.forces.stress[k]),
                                   np.asarray(single.forces.stress), rtol=1e-10)


def test_slot_sums_do_not_depend_on_empty_slots():
    """A member's list in a batch has the batch's largest capacity: more empty slots (zero
    terms) at the end. The pair sums (stress, energies, dissipation) must keep their bits,
    alone and vmapped, for the in-flight driver's member-against-alone identity; a plain
    vectorised sum does not (it groups the terms by the length)."""
    rng = np.random.default_rng(3)
    own = [rng.normal(size=(size, 4)) * 10.0 ** rng.uniform(-3, 3, size=(size, 1))
           for size in (300, 291, 17)]
    alone = [np.asarray(jax.jit(slot_sum)(jnp.asarray(t))) for t in own]
    for extra in (5, 37, 700):  # within the last block, a few blocks, many
        capacity = 300 + extra
        batch = jnp.asarray(np.stack([np.concatenate([t, np.zeros((capacity - len(t), 4))])
                                      for t in own]))
        batched = np.asarray(jax.jit(jax.vmap(slot_sum))(batch))
        for k, want in enumerate(alone):
            np.testing.assert_array_equal(batched[k], want, err_msg=f"member {k}, +{extra}")
            np.testing.assert_array_equal(np.asarray(jax.jit(slot_sum)(batch[k])), want)


def test_slot_sum_is_close_to_the_exact_sum():
    rng = np.random.default_rng(4)
    for size in (1, 15, 16, 17, 300, 5000):
        terms = rng.normal(size=(size, 3)) * 10.0 ** rng.uniform(-3, 3, size=(size, 1))
        got = np.asarray(slot_sum(jnp.asarray(terms)))
        exact = [math.fsum(terms[:, k]) for k in range(3)]
        np.testing.assert_allclose(got, exact, rtol=0, atol=1e-13 * np.abs(terms).sum(0).max())
    assert float(slot_sum(jnp.zeros((0,)))) == 0.0


def test_allocate_batch_gives_each_member_its_own_allocation_at_the_common_capacity():
    """Members of different densities need different buffers; the batch allocates each
    once at the largest, and member k is what ``allocate`` alone gives at that capacity
    (the same pairs in the same slots, histories carried over by key, fan-in table)."""
    radius = jg.bidisperse_radii(N)
    fns = jg.pair_list_fns(np.array([12.0, 12.0]), radius, skin=0.3)
    rng = np.random.default_rng(3)
    positions = [jnp.asarray(rng.uniform(0.5, side, (N, 2)))
                 for side in (11.5, 9.0, 7.0)]  # sparse to dense
    previous = []
    for x in positions:
        p = fns.allocate(x, radius=radius)
        history = jnp.where(p.idx[0] < N, jnp.arange(p.capacity, dtype=x.dtype) + 1.0, 0.0)
        previous.append(jg.PairList(**{**p.__dict__, "history": history}))
    own = {jg.PairListFns.capacity(p) for p in previous}
    assert len(own) == 3  # the members alone would not stack
    batch = fns.allocate_batch(positions, radius=[radius] * 3, previous=previous)
    room = jg.PairListFns.capacity(batch)
    assert room.pairs == max(c.pairs for c in own)
    for k, (x, p) in enumerate(zip(positions, previous)):
        alone = fns.allocate(x, radius=radius, previous=p, room=room)
        assert jg.PairListFns.capacity(alone) == room
        for name in ("idx", "history", "fan_in", "needed", "radius"):
            np.testing.assert_array_equal(np.asarray(getattr(batch, name))[k],
                                          np.asarray(getattr(alone, name)), err_msg=name)
        kept = np.asarray(batch.history)[k] != 0
        assert kept.sum() == int(np.sum(np.asarray(p.idx[0]) < N))  # every pair kept its history
