"""The Verlet stability bound with contact dashpots (issue 12's damped regime).

An explicit step of a damped oscillator x'' = -omega^2 x - c x' is stable only for
dt < (2 / omega)(sqrt(1 + zeta^2) - zeta), zeta = c / (2 omega): at gamma' = 2000 the
tangential mode's bound is about a third of the undamped 2 / omega, and damped MD sized
from the undamped bound stalled (docs/performance.md 2b). Reduced units: length =
small-disk diameter, mass = disk mass.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from conftest import make_scene
from jaxgran.integrate import verlet_step


def _verlet_limit(omega, rate):
    """The largest stable dt of jaxgran's velocity Verlet (the dashpot sees the half-step
    velocity, as in :func:`jaxgran.integrate.kick`) for x'' = -omega^2 x - rate x',
    by bisection on the spectral radius of its one-step matrix."""
    def radius(dt):
        m = np.zeros((3, 3))
        for j, (x, v, f) in enumerate(np.eye(3)):
            vh = v + 0.5 * dt * f
            x2 = x + dt * vh
            f2 = -omega**2 * x2 - rate * vh
            m[:, j] = (x2, vh + 0.5 * dt * f2, f2)
        return np.max(np.abs(np.linalg.eigvals(m)))

    lo, hi = 0.0, 4.0 / omega
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if radius(mid) <= 1 + 1e-12 else (lo, mid)
    return lo


@pytest.mark.parametrize("gamma", [0.0, 50.0, 2000.0])
@pytest.mark.parametrize("normal", ["hooke", "hertz"])
def test_the_bound_is_the_verlet_limit_of_each_damped_mode(normal, gamma):
    model = jg.ContactModel(normal=normal)
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=gamma, gamma_t=gamma, mu=0.1)
    particles = jg.make_particles(np.array([0.5, 0.7]))
    overlap = 0.01
    m_eff = 0.5 * float(np.min(particles.mass))
    a = np.sqrt(overlap * 0.7) if normal == "hertz" else 1.0
    k_normal = 1.5 * 1e5 * a if normal == "hertz" else 1e5
    limits = [_verlet_limit(np.sqrt(k_normal / m_eff), gamma * a),
              _verlet_limit(np.sqrt(3 * 1e5 * 2 / 7 * a / m_eff), 3 * gamma * a)]
    bound = jg.critical_time_step(model, params, particles, overlap)
    np.testing.assert_allclose(bound, min(limits), rtol=1e-9)
    undamped = jg.critical_time_step(model, params, particles, overlap, dashpots=False)
    assert bound <= undamped
    if gamma == 2000.0:  # the regime where it matters: the tangential mode, at a third
        assert bound < 0.4 * undamped


def _squeezed_disk(gamma, dtype=jnp.float64):
    """One small disk (radius 0.5) pressed by the x walls to an overlap of 0.01 with each,
    frictionless Hooke contacts: a damped oscillator omega^2 = 2 k_n' / m, rate 2 gamma_n'
    (each wall contact: k_n' delta and gamma_n' m v, m_eff = m)."""
    model = jg.ContactModel(normal="hooke", friction=False)
    params = jg.contact_params(k_n=1e4, k_t=0.0, gamma_n=gamma, gamma_t=0.0, mu=0.0,
                               dtype=dtype)
    radius = np.array([0.5])
    particles = jg.make_particles(radius, dtype=dtype)
    lengths = np.array([0.98, 5.0])
    walls = jg.make_walls(np.zeros(2), lengths, dtype)
    pair_fns = jg.pair_list_fns(lengths, radius, skin=0.3)
    system = jg.System(params, particles, walls)
    position = jnp.asarray([[0.49 + 1e-5, 2.5]], dtype)  # a small push off the centre
    state = jg.initial_state(model, system, position, pair_fns.allocate(position,
                                                                        radius=radius))
    return model, pair_fns, system, state


@functools.lru_cache(maxsize=None)
def _steps(model, pair_fns, n):
    def run(system, state, dt):
        return jax.lax.fori_loop(0, n, lambda _, s: verlet_step(model, pair_fns, system, s,
                                                                dt)[0], state)
    return jax.jit(run)


@pytest.mark.parametrize("gamma", [5.0, 200.0])
def test_velocity_verlet_goes_unstable_just_above_the_damped_limit(gamma):
    """The limit the bound is built from holds in jaxgran's integrator itself: 2 % below
    it the push decays, 2 % above it grows, where the undamped 2 / omega is well above."""
    model, pair_fns, system, state = _squeezed_disk(gamma)
    mass = float(system.particles.mass[0])
    omega, rate = np.sqrt(2 * 1e4 / mass), 2 * gamma
    limit = _verlet_limit(omega, rate)
    assert limit < 0.99 * 2 / omega
    run = _steps(model, pair_fns, 400)
    push = 1e-5
    for factor, grows in ((0.98, False), (1.02, True)):
        end = run(system, state, factor * limit)
        offset = abs(float(end.position[0, 0]) - 0.49)
        assert np.isfinite(offset) and (offset > push) == grows, (factor, offset)


@pytest.fixture(scope="module")
def heavily_damped():
    """60 jammed disks with gamma_n' = gamma_t' = 2000 (the damped regime's dashpots)."""
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=2000.0, gamma_t=2000.0,
                               mu=0.3, mu_wall=0.3)
    return make_scene(60, phi=0.85, seed=4, params=params)


def _fire(model, system, dashpots, tolerance):
    bound = jg.critical_time_step(model, system.params, system.particles, 0.2,
                                  dashpots=dashpots)
    return jg.FireConfig(dt_start=0.5 * bound / 6, dt_max=0.5 * bound, tolerance=tolerance,
                         dashpots=dashpots)


@pytest.mark.integration  # two relaxations of 60 disks, 5 500 iterations: ~30 s
def test_fire_without_dashpots_reaches_an_equilibrium_of_the_damped_law(heavily_damped):
    """FIRE whose dynamics leaves the dashpots out (its velocity control is the
    dissipation) stops where the law with dashpots is balanced too, in fewer iterations
    than FIRE under the dashpots at their own (smaller) stable step."""
    model, pair_fns, system, state = heavily_damped
    # (measured: 481 iterations without the dashpots, 23 399 with them)
    tol = jg.Tolerance(force_tolerance=1e-6, kinetic_tolerance=1e-12, max_steps=5_000)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        with_them = jg.relax(model, pair_fns, _fire(model, system, True, tol), system, state,
                             overlap=0.2)
    without = jg.relax(model, pair_fns, _fire(model, system, False, tol), system, state,
                       overlap=0.2)
    assert int(without.status) == jg.status.CONVERGED
    # under the dashpots: still relaxing at 10 times the iterations (flagged)
    assert int(with_them.status) == jg.status.MAX_STEPS
    # the end state, at rest, judged under the damped law itself (FIRE's velocities are
    # its own: a disk at rest feels no dashpot)
    at_rest = dataclasses.replace(without.state, velocity=0 * without.state.velocity,
                                  angular_velocity=0 * without.state.angular_velocity)
    forces = jg.integrate.evaluate(model, system, at_rest, at_rest.pairs, 0.0)
    largest = max(float(jnp.max(jnp.linalg.norm(forces.force, axis=1))),
                  float(jnp.max(jnp.abs(forces.torque) / system.particles.radius)))
    assert largest / float(forces.mean_contact_force) <= 1.01e-6
    assert int(without.iterations) < 1_000


def test_heavy_dashpots_under_fire_are_warned_about_with_the_key_to_change():
    from jaxgran.checks import preflight
    from jaxgran.config import Config

    heavy = Config().replace(contact={"gamma_n": 2000.0, "gamma_t": 2000.0})
    notes = preflight(heavy)
    assert any("[relax].fire_dashpots = false" in n for n in notes), notes
    assert not any("fire_dashpots" in n for n in preflight(Config()))  # gamma' = 50, 25
    assert not any("fire_dashpots" in n for n in preflight(
        heavy.replace(relax={"fire_dashpots": False})))
    assert not any("fire_dashpots" in n for n in preflight(
        heavy.replace(relax={"method": "damped"})))


def _loose_hooke_relaxation(dt):
    """Iterations of FIRE relaxing a fresh loose Hooke packing (64 disks at phi 0.76, the
    matched constants of experiments/sweep_law.toml): a contact network whose residual
    overlaps FIRE removes; ``dt`` the [relax] fraction of the Verlet bound (None: the law's)."""
    from jaxgran.build import build
    from jaxgran.engine import relax

    relax_keys = {"fire_delay": 20} | ({} if dt is None else {"dt": dt})
    config = jg.Config.from_dict({
        "run": {"members": 1}, "packing": {"n": 64, "phi": 0.76},
        "contact": {"normal": "hooke", "k_n": 2000.0, "k_t": 2000.0 * 2 / 7,
                    "gamma_n": 0.9, "gamma_t": 0.45, "mu": 0.1},
        "relax": relax_keys})
    run = build(config)
    one = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)  # noqa: E731
    result = relax(run.model, run.pair_fns, run.relaxation, one(run.system), one(run.state))
    assert int(result.status) == jg.status.CONVERGED
    return int(result.iterations), config.relax.dt


def test_a_hooke_network_relaxes_at_the_law_s_default_step_not_at_half_the_bound():
    """A Hooke contact is as stiff at every overlap, so a disk held by several contacts
    goes unstable below the one-contact bound: at 0.5 of it FIRE keeps halving its step.
    The Hooke default (0.35) relaxes the same loose start in a fraction of the iterations."""
    default, fraction = _loose_hooke_relaxation(None)
    half, _ = _loose_hooke_relaxation(0.5)
    assert fraction == 0.35
    assert default < 0.5 * half, (default, half)
