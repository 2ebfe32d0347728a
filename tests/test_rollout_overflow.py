"""Issue 15, defect 7: a rollout never loses contacts to a pair-list overflow.

Two disks collide head-on from outside each other's list reach, with a list allocated with
no head-room (the first rebuild that meets them overflows). Before the fix they passed
through each other with zero force and a zero gradient."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.gradients.dynamics import rollout, with_room
from jaxgran.neighbors import Capacity, PairListFns

RADIUS = np.array([0.5, 0.7, 0.5])
STEPS = 1600


@pytest.fixture(scope="module")
def collision():
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3,
                               mu_wall=0.3)
    particles = jg.make_particles(RADIUS)
    walls = jg.make_walls(np.zeros(2), np.array([8.0, 8.0]), jnp.float64)
    system = jg.System(params, particles, walls)
    x = jnp.asarray([[2.0, 3.0], [6.0, 3.0], [4.0, 6.0]])
    v = jnp.asarray([[2.0, 0.0], [-2.0, 0.0], [0.0, 0.0]])
    dt = 0.1 * jg.critical_time_step(model, params, particles, 0.05)

    def start(multiplier):
        fns = jg.pair_list_fns(np.array([8.0, 8.0]), RADIUS, skin=0.1,
                               capacity_multiplier=multiplier, pair_headroom=multiplier)
        pairs = fns.allocate(x, radius=RADIUS)
        return fns, jg.initial_state(model, system, x, pairs, velocity=v)

    return model, system, dt, start


def _run(model, fns, system, state, dt, check=True):
    def loss(params):
        s, seen = rollout(model, fns, dataclasses.replace(system, params=params), state, dt,
                          STEPS, observe=lambda s, f: f.num_contacts, check=check)
        return jnp.sum(s.position[0] ** 2), (s, seen)
    (value, (s, seen)), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(system.params)
    return value, s, seen, grad


@pytest.mark.integration  # a differentiated rollout twice, ~30 s
def test_tight_list_is_sized_on_the_host_and_matches_an_ample_one(collision):
    model, system, dt, start = collision
    tight_fns, tight = start(1.0)
    sized = with_room(model, tight_fns, system, tight, dt, STEPS)
    assert PairListFns.capacity(sized.pairs) != PairListFns.capacity(tight.pairs)
    value, s, seen, grad = _run(model, tight_fns, system, sized, dt)
    assert not bool(s.pairs.overflow)
    assert int(np.max(seen)) == 1  # the pair collided...
    assert float(s.position[0, 0]) < float(s.position[1, 0])  # ...and bounced back
    # an ample list from the start: room for every pair, nothing to regrow
    ample = dataclasses.replace(tight, pairs=tight_fns.allocate(
        tight.position, radius=RADIUS, room=Capacity(pairs=3, candidates=8, cells=8)))
    assert with_room(model, tight_fns, system, ample, dt, STEPS).pairs.capacity == 3
    value_ample, s_ample, _, grad_ample = _run(model, tight_fns, system, ample, dt)
    np.testing.assert_allclose(np.asarray(s.position), np.asarray(s_ample.position),
                               rtol=0, atol=1e-12)
    assert float(value) == pytest.approx(float(value_ample), rel=1e-12)
    for name in ("k_n", "k_t", "gamma_n", "mu"):
        assert float(getattr(grad, name)) == pytest.approx(float(getattr(grad_ample, name)),
                                                           rel=1e-9, abs=1e-15), name
    assert float(grad.k_n) != 0.0  # the collision is in the gradient


def test_rollout_that_overflows_raises_instead_of_losing_contacts(collision):
    model, system, dt, start = collision
    fns, tight = start(1.0)
    with pytest.raises(Exception, match="pair list overflowed"):
        _run(model, fns, system, tight, dt)
    # what the check guards against: unchecked, the disks pass through each other
    _, s, seen, _ = _run(model, fns, system, tight, dt, check=False)
    assert bool(s.pairs.overflow) and int(np.max(seen)) == 0
    assert float(s.position[0, 0]) > float(s.position[1, 0])
