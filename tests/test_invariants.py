"""Newton's third law, angular momentum balance, translation and rotation invariance."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg

from conftest import RTOL, make_scene


def _evaluate(model, system, state, dt=1e-4):
    return jg.compute_forces(model, system.params, system.particles, system.walls,
                             state.position, state.velocity, state.angular_velocity,
                             state.pairs.idx, state.pairs.history, state.wall_history, dt)


def _moving(state, seed=1, scale=0.05):
    rng = np.random.default_rng(seed)
    dtype = state.position.dtype
    v = jnp.asarray(rng.normal(size=state.position.shape) * scale, dtype)
    w = jnp.asarray(rng.normal(size=state.angular_velocity.shape) * scale, dtype)
    return jg.State(**{**state.__dict__, "velocity": v, "angular_velocity": w})


@pytest.mark.parametrize("contact_point", ["midpoint", "lammps"])
def test_newton_third_law_and_angular_momentum(dtype, contact_point):
    model = jg.ContactModel(contact_point=contact_point)
    model, _, system, state = make_scene(80, dtype=dtype, model=model)
    state = _moving(state)
    res = _evaluate(model, system, state)
    assert int(res.num_contacts) > 50 and int(res.num_wall_contacts) >= 2
    scale = float(jnp.max(jnp.abs(res.force)))
    # total force on the disks is what the walls exert on them
    total = jnp.sum(res.force, axis=0) + jnp.sum(res.wall_force, axis=0)
    assert float(jnp.max(jnp.abs(total))) <= RTOL[dtype] * scale * 80
    # angular momentum: sum of torques + r x F equals the walls' moment on the disks
    x = state.position
    moment = jnp.sum(x[:, 0] * res.force[:, 1] - x[:, 1] * res.force[:, 0]) + jnp.sum(res.torque)
    wall_only = jg.compute_forces(model, system.params, system.particles, system.walls,
                                  x, state.velocity, state.angular_velocity,
                                  jnp.full_like(state.pairs.idx, x.shape[0]),
                                  state.pairs.history, state.wall_history, 1e-4)
    wall_moment = (jnp.sum(x[:, 0] * wall_only.force[:, 1] - x[:, 1] * wall_only.force[:, 0])
                   + jnp.sum(wall_only.torque))
    assert abs(float(moment - wall_moment)) <= RTOL[dtype] * scale * float(jnp.max(x)) * 80


def test_translation_invariance(dtype):
    model, pair_fns, system, state = make_scene(60, dtype=dtype)
    state = _moving(state)
    shift = jnp.asarray([3.25, -1.5], dtype)
    walls = jg.make_walls(system.walls.lo + shift, system.walls.hi + shift, dtype)
    moved = jg.System(system.params, system.particles, walls)
    a = _evaluate(model, system, state)
    b = _evaluate(model, moved, jg.State(**{**state.__dict__,
                                              "position": state.position + shift}))
    scale = float(jnp.max(jnp.abs(a.force)))
    assert float(jnp.max(jnp.abs(a.force - b.force))) <= 10 * RTOL[dtype] * scale
    assert float(jnp.max(jnp.abs(a.torque - b.torque))) <= 10 * RTOL[dtype] * scale
    np.testing.assert_allclose(a.pair_history, b.pair_history, rtol=0,
                               atol=10 * RTOL[dtype] * float(jnp.max(jnp.abs(a.pair_history))))


def test_rotation_invariance(dtype):
    # A cluster far from every wall: rotating positions and velocities rotates the forces and
    # leaves torques, scalar tangential histories and energies unchanged.
    model, pair_fns, system, state = make_scene(40, dtype=dtype)
    far = jg.make_walls([-100.0, -100.0], [100.0, 100.0], dtype)
    system = jg.System(system.params, system.particles, far)
    state = _moving(state)
    theta = 0.7
    rot = jnp.asarray([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]], dtype)
    rotated = jg.State(**{**state.__dict__, "position": state.position @ rot.T,
                          "velocity": state.velocity @ rot.T})
    a = _evaluate(model, system, state)
    b = _evaluate(model, system, rotated)
    assert int(a.num_contacts) > 20 and int(a.num_wall_contacts) == 0
    scale = float(jnp.max(jnp.abs(a.force)))
    assert float(jnp.max(jnp.abs(a.force @ rot.T - b.force))) <= 10 * RTOL[dtype] * scale
    assert float(jnp.max(jnp.abs(a.torque - b.torque))) <= 10 * RTOL[dtype] * scale
    assert float(jnp.abs(a.normal_energy - b.normal_energy)) <= 10 * RTOL[dtype] * float(
        a.normal_energy)


def test_frictionless_walls_built_without_tangential_terms_give_the_same_motion():
    # At mu_wall = 0 the walls' capped tangential force is exactly zero, so leaving the
    # tangential wall terms out (wall_friction False, what build_model does there) must
    # give the same forces and torques, and a trajectory equal to the last bit; only the
    # frictionless wall's phantom bookkeeping (sliding, spring energy, history) goes.
    import dataclasses

    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0,
                               mu=0.3, mu_wall=0.0)
    full, pair_fns, system, state = make_scene(80, params=params)
    lean = dataclasses.replace(full, wall_friction=False)
    state = _moving(state)
    a, b = _evaluate(full, system, state), _evaluate(lean, system, state)
    assert int(a.num_wall_contacts) >= 2
    np.testing.assert_array_equal(a.force, b.force)
    np.testing.assert_array_equal(a.torque, b.torque)
    np.testing.assert_array_equal(a.pair_history, b.pair_history)
    np.testing.assert_array_equal(a.wall_force, b.wall_force)
    assert float(a.slip_energy) == float(b.slip_energy)
    # what the frictional-wall law books at mu_wall = 0 and the lean one does not
    assert float(jnp.max(jnp.abs(a.wall_history))) > 0 and not np.any(b.wall_history)
    assert int(a.num_sliding) - int(b.num_sliding) == int(a.num_wall_contacts)
    dt = 1e-3

    def run(model, s):
        for _ in range(60):
            s = jg.verlet_step(model, pair_fns, system, s, dt)[0]
        return s

    sa, sb = run(full, state), run(lean, state)
    np.testing.assert_array_equal(sa.position, sb.position)
    np.testing.assert_array_equal(sa.angular_velocity, sb.angular_velocity)
    # with friction at the walls the lean law is not the same physics
    rough = jg.System(dataclasses.replace(params, mu_wall=jnp.asarray(0.3)), system.particles,
                      system.walls)
    assert not np.array_equal(_evaluate(full, rough, state).torque,
                              _evaluate(lean, rough, state).torque)
