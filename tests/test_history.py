"""Tangential history: rigid rotation of a contacting pair, erasure on separation, remap."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.pair_ops import remap_history


def _pair(dtype, overlap=0.01):
    particles = jg.make_particles([0.5, 0.7], dtype=dtype)
    walls = jg.make_walls([-50.0, -50.0], [50.0, 50.0], dtype)
    params = jg.contact_params(k_n=1e4, k_t=3e3, mu=0.5, mu_wall=0.5, dtype=dtype)
    d = 1.2 - overlap
    position = jnp.asarray([[0.0, 0.0], [d, 0.0]], dtype)
    return particles, walls, params, position


@functools.partial(jax.jit, static_argnums=0)  # one compile, not 500 eager evaluations
def _forces(model, params, particles, walls, position, velocity, omega, history, dt):
    idx = jnp.asarray([[0], [1]])
    return jg.compute_forces(model, params, particles, walls, position, velocity, omega, idx,
                             history, jnp.zeros((2, 4), position.dtype), dt)


@pytest.mark.parametrize("update", ["endpoint", "midpoint"])
def test_history_rotates_rigidly_with_the_pair(dtype, update):
    model = jg.ContactModel(history_update=update)  # the SI's midpoint lever arms
    particles, walls, params, position = _pair(dtype)
    history = jnp.asarray([2e-3], dtype)  # a loaded contact, below the Coulomb limit
    omega_rigid = 0.3
    dt = 1e-3
    centre = jnp.mean(position, axis=0)
    f0 = _forces(model, params, particles, walls, position, jnp.zeros_like(position),
                 jnp.zeros(2, dtype), history, 0.0)
    theta = 0.0
    for _ in range(500):  # a quarter turn and more, as rigid-body kinematics
        theta += omega_rigid * dt
        rot = jnp.asarray([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]],
                          dtype)
        x = (position - centre) @ rot.T + centre
        v = omega_rigid * jnp.stack([-(x[:, 1] - centre[1]), x[:, 0] - centre[0]], axis=-1)
        res = _forces(model, params, particles, walls, x, v, jnp.full(2, omega_rigid, dtype),
                      history, dt)
        history = res.pair_history
    tol = 1e-5 if dtype == jnp.float32 else 1e-12
    # No slip velocity at the contact point: the history is unchanged in the rotating frame.
    # The endpoint rule sees exactly zero; the midpoint rule takes the chord x(n+1) - dt v/2
    # for the arc, an O(dt^2) error per unit time: dt |r| w (dt w / 2)^2 per step.
    steps, dt_w, dist = 500, omega_rigid * dt, 1.2 - 0.01
    bound = 0.0 if update == "endpoint" else 1.01 * steps * dt_w * dist * (dt_w / 2) ** 2
    assert abs(float(history[0]) - 2e-3) <= bound + tol * 2e-3 * steps
    # the force on disk 0 turned with the pair by theta, with the same magnitude
    expected = f0.force[0] @ rot.T
    spring_drift = float(params.k_t) * np.sqrt(0.01 * 0.35 / 1.2) * bound
    atol = tol * 500 * float(jnp.max(jnp.abs(f0.force))) + 1.01 * spring_drift
    np.testing.assert_allclose(res.force[0], expected, rtol=0, atol=atol)
    magnitude = float(jnp.linalg.norm(f0.force[0]))
    assert abs(float(jnp.linalg.norm(res.force[0])) - magnitude) < atol


def test_history_erased_on_separation_and_restarts_from_zero(dtype):
    model = jg.ContactModel()
    particles, walls, params, position = _pair(dtype)
    v_t = jnp.asarray([[0.0, 0.0], [0.0, 0.1]], dtype)
    zero_w = jnp.zeros(2, dtype)
    res = _forces(model, params, particles, walls, position, v_t, zero_w,
                  jnp.zeros(1, dtype), 1e-3)
    assert float(res.pair_history[0]) != 0.0
    apart = position.at[1, 0].add(0.02)  # overlap 0.01 -> gap 0.01
    res = _forces(model, params, particles, walls, apart, v_t, zero_w, res.pair_history, 1e-3)
    assert float(res.pair_history[0]) == 0.0
    assert float(res.tangential_energy) == 0.0
    res = _forces(model, params, particles, walls, position, v_t, zero_w, res.pair_history,
                  1e-3)
    # a new contact starts from zero: one step of dt * v_t. Here n = (-1, 0), so
    # t = z x n = (0, -1) and v_t = (v_0 - v_1) . t = +0.1.
    assert abs(float(res.pair_history[0]) - 1e-3 * 0.1) < 1e-6 * 1e-4


def test_remap_follows_pairs_not_slots():
    rng = np.random.default_rng(0)
    n = 50
    pairs = {(int(i), int(j)) for i, j in rng.integers(0, n, (200, 2)) if i < j}
    pairs = sorted(pairs)
    old_idx = np.array(pairs).T
    old_hist = rng.normal(size=old_idx.shape[1])
    keep = rng.permutation(len(pairs))[: len(pairs) // 2]
    new_pairs = [pairs[k] for k in keep] + [(0, n - 1)] if (0, n - 1) not in pairs else []
    new_idx = np.array(new_pairs).T
    pad = np.full((2, 7), n)
    new_idx = np.concatenate([new_idx, pad], axis=1)
    out = np.asarray(remap_history(jnp.asarray(old_idx), jnp.asarray(old_hist),
                                   jnp.asarray(new_idx), n))
    lookup = dict(zip(pairs, old_hist))
    for k, (i, j) in enumerate(new_idx.T):
        assert out[k] == lookup.get((int(i), int(j)), 0.0)


def test_jit_and_eager_agree():
    from conftest import make_scene
    model, pair_fns, system, state = make_scene(60)
    eager = jg.verlet_step(model, pair_fns, system, state, 1e-3)[0]
    jitted = jax.jit(lambda s, x: jg.verlet_step(model, pair_fns, s, x, 1e-3)[0])(system, state)
    for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
