"""Two-disk contacts: closed-form Hertz and Hooke collisions, the Coulomb cap and reset."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.contact import contact_law, pair_geometry

from conftest import RTOL


def _collide(model, params, v0, dt, dtype, radius=(0.5, 0.5), steps=200_000):
    """Head-on collision of two free disks; returns (contact duration, restitution)."""
    radius = np.asarray(radius)
    particles = jg.make_particles(radius, dtype=dtype)
    walls = jg.make_walls([-50.0, -50.0], [50.0, 50.0], dtype)
    pair_fns = jg.PairListFns(box=(100.0, 100.0), max_diameter=2 * radius.max(),
                              mode="all_pairs")
    gap = 1e-3
    x = jnp.asarray([[-radius[0] - gap, 0.0], [radius[1] + gap, 0.0]], dtype)
    v = jnp.asarray([[0.5 * v0, 0.0], [-0.5 * v0, 0.0]], dtype)
    system = jg.System(params, particles, walls)
    state = jg.initial_state(model, system, x, pair_fns.allocate(x), velocity=v)

    @jax.jit
    def run(state):
        def cond(c):
            s, t, t_on, t_off, k = c
            return (t_off < 0) & (k < steps)

        def body(c):
            s, t, t_on, t_off, k = c
            s, res = jg.verlet_step(model, pair_fns, system, s, dt)
            t = t + dt
            touching = res.num_contacts > 0
            t_on = jnp.where((t_on < 0) & touching, t, t_on)
            t_off = jnp.where((t_on >= 0) & ~touching, t, t_off)
            return s, t, t_on, t_off, k + 1

        init = (state, jnp.zeros((), dtype), -jnp.ones((), dtype), -jnp.ones((), dtype), 0)
        return jax.lax.while_loop(cond, body, init)

    s, _, t_on, t_off, _ = run(state)
    v_out = float(s.velocity[1, 0] - s.velocity[0, 0])
    return float(t_off - t_on), v_out / v0


def _hertz_duration(params, v0, r_eff, m_eff):
    # 1/2 m v0^2 = (2/5) k sqrt(R) d^(5/2); t_c = 2 (d/v0) int_0^1 dx / sqrt(1 - x^(5/2))
    d_max = (5 * m_eff * v0**2 / (4 * float(params.k_n) * math.sqrt(r_eff))) ** 0.4
    integral = 0.4 * math.gamma(0.4) * math.gamma(0.5) / math.gamma(0.9)
    return 2 * d_max / v0 * integral


@pytest.mark.parametrize("radius", [(0.5, 0.5), (0.5, 0.7)])
def test_hertz_collision_duration_and_elastic_restitution(dtype, radius):
    params = jg.contact_params(k_n=1e4, k_t=0.0, dtype=dtype)
    model = jg.ContactModel(friction=False)
    v0 = 0.1
    r_eff = radius[0] * radius[1] / (radius[0] + radius[1])
    expected = _hertz_duration(params, v0, r_eff, 0.5)
    dt = expected / 2000
    duration, e = _collide(model, params, v0, dt, dtype, radius)
    assert abs(duration - expected) / expected < 2e-3
    assert abs(e - 1.0) < (1e-3 if dtype == jnp.float32 else 1e-6)


def test_hooke_collision_matches_damped_oscillator(dtype):
    k_n, gamma = 1e3, 6.0
    params = jg.contact_params(k_n=k_n, k_t=0.0, gamma_n=gamma, dtype=dtype)
    # Without the clamp the linear spring-dashpot is exactly a damped oscillator.
    model = jg.ContactModel(normal="hooke", friction=False, limit_damping=False)
    m_eff = 0.5
    omega0 = math.sqrt(k_n / m_eff)
    omega = math.sqrt(omega0**2 - gamma**2 / 4)  # damping force -gamma m_eff v
    t_c = math.pi / omega
    e_expected = math.exp(-gamma * t_c / 2)
    duration, e = _collide(model, params, 0.1, t_c / 4000, dtype)
    assert abs(duration - t_c) / t_c < 1e-3
    assert abs(e - e_expected) / e_expected < 1e-3


def test_hertz_damped_restitution_follows_viscoelastic_series():
    # The seed's dashpot gamma' m_eff sqrt(delta R) v_n is the viscoelastic (Kuwabara–Kono)
    # law. Its restitution depends on the impact speed as
    #   e = 1 - C1 x + C2 x^2 + O(x^3),  x = gamma' sqrt(R) rho^(-3/5) v^(1/5),
    # rho = k_n' sqrt(R) / m_eff, C1 = 1.15344, C2 = 0.79826
    # (Ramirez, Poeschel, Brilliantov, Schwager, PRE 60, 4465 (1999)).
    k_n, gamma, r_eff, m_eff = 1e4, 30.0, 0.25, 0.5
    params = jg.contact_params(k_n=k_n, k_t=0.0, gamma_n=gamma)
    model = jg.ContactModel(friction=False, limit_damping=False)
    rho = k_n * math.sqrt(r_eff) / m_eff
    for v0 in (0.02, 0.2):
        t_c = _hertz_duration(params, v0, r_eff, m_eff)
        e = _collide(model, params, v0, t_c / 4000, jnp.float64)[1]
        x = gamma * math.sqrt(r_eff) * rho ** -0.6 * v0**0.2
        expected = 1 - 1.15344 * x + 0.79826 * x**2
        assert abs(e - expected) < 3 * x**3


def _single_contact(params, model, history, v_t, dtype, dt=1e-3, overlap=0.01):
    r = jnp.asarray([[1.0 - overlap, 0.0]], dtype)
    geometry = pair_geometry(model, r, jnp.asarray([[0.0, v_t]], dtype), jnp.zeros(1, dtype),
                             jnp.zeros(1, dtype), jnp.full(1, 0.5, dtype),
                             jnp.full(1, 0.5, dtype), jnp.ones(1, dtype), jnp.ones(1, dtype),
                             jnp.ones(1, bool))
    return contact_law(model, params, geometry, jnp.asarray([history], dtype), dt, params.mu)


@pytest.mark.parametrize("reset_ratio", [0.8, 1.0])
def test_coulomb_bound_and_reset_ratio(dtype, reset_ratio):
    params = jg.contact_params(k_n=1e4, k_t=5e3, gamma_n=10.0, gamma_t=5.0, mu=0.3, mu_wall=0.3,
                               reset_ratio=reset_ratio, dtype=dtype)
    model = jg.ContactModel()
    history = 0.0
    slipped = False
    for _ in range(400):  # shear at constant rate until well past the first slip
        law = _single_contact(params, model, history, 0.05, dtype)
        f_n = float(law.normal_force[0])
        f_t = float(law.tangential_force[0])
        assert abs(f_t) <= params.mu * f_n * (1 + RTOL[dtype])
        if bool(law.sliding[0]):
            slipped = True
            assert abs(abs(f_t) - reset_ratio * float(params.mu) * f_n) <= RTOL[dtype] * f_n
            assert float(law.slip_energy[0]) > 0
        history = float(law.history[0])
    assert slipped


def test_reset_ratio_sets_history_consistently():
    params = jg.contact_params(k_n=1e4, k_t=5e3, gamma_n=10.0, gamma_t=5.0, mu=0.3, mu_wall=0.3,
                               reset_ratio=0.8)
    model = jg.ContactModel()
    law = _single_contact(params, model, 0.5, 0.05, jnp.float64)
    assert bool(law.sliding[0])
    a = math.sqrt(0.01 * 0.25)
    spring = -float(params.k_t) * a * float(law.history[0])
    damping = -float(params.gamma_t) * 0.5 * a * 0.05
    assert spring + damping == pytest.approx(float(law.tangential_force[0]), rel=1e-12)
    # the slip work: the force falls from mu F_n to r mu F_n across the slip trial - history
    trial = 0.5 + 1e-3 * 0.05
    limit = 0.3 * float(law.normal_force[0])
    slide = trial - float(law.history[0])
    assert abs(-float(params.k_t) * a * trial + damping) - 0.8 * limit == pytest.approx(
        float(params.k_t) * a * slide, rel=1e-12)
    assert float(law.slip_energy[0]) == pytest.approx(0.9 * limit * slide, rel=1e-12)


def _slip_split(mu, gamma_t, history, v_t, dt=1e-3):
    """A slipping contact's (law, spring energy the reset removed, dashpot power)."""
    params = jg.contact_params(k_n=1e4, k_t=5e3, gamma_n=10.0, gamma_t=gamma_t, mu=mu,
                               mu_wall=mu, reset_ratio=0.8)
    law = _single_contact(params, jg.ContactModel(), history, v_t, jnp.float64, dt=dt)
    a = math.sqrt(0.01 * 0.25)
    k_t = float(params.k_t) * a
    trial = history + dt * v_t
    removed = 0.5 * k_t * (trial**2 - float(law.history[0]) ** 2)
    gamma = float(params.gamma_t) * 0.5 * a
    # the normal dashpot does no work here (v_n = 0); the tangential one gamma v_t^2
    return law, removed, gamma * v_t**2


@pytest.mark.parametrize("mu, gamma_t, history, v_t", [
    (0.3, 2000.0, 1e-4, 0.05),   # the dashpot alone exceeds mu F_n: the reset loads the spring
    (0.0, 5.0, 2e-3, 0.05),      # mu = 0: no tangential force, no slip work
    (0.3, 5.0, 0.5, 0.05),       # an ordinary slip
], ids=["strong-dashpot", "mu0", "ordinary"])
def test_slip_energy_is_non_negative_and_the_rest_is_booked_as_damping(mu, gamma_t, history,
                                                                      v_t):
    dt = 1e-3
    law, removed, dashpot = _slip_split(mu, gamma_t, history, v_t, dt)
    assert bool(law.sliding[0])
    slip = float(law.slip_energy[0])
    assert slip >= 0.0
    if mu == 0:
        assert slip == 0.0 and float(law.tangential_force[0]) == 0.0
    if gamma_t > 100:
        assert removed < 0  # what the former tally booked as the slip energy
    # slip + damping is what the contact gave up: the spring energy the reset removed and
    # the dashpot's own work
    booked = slip + dt * float(law.damping_power[0])
    assert booked == pytest.approx(removed + dt * dashpot, rel=1e-10, abs=1e-18)


def test_normal_force_never_attractive():
    params = jg.contact_params(k_n=1e4, k_t=0.0, gamma_n=1e3)
    model = jg.ContactModel(friction=False)
    r = jnp.asarray([[0.999, 0.0]])
    separating = pair_geometry(model, r, jnp.asarray([[5.0, 0.0]]), jnp.zeros(1), jnp.zeros(1),
                               jnp.full(1, 0.5), jnp.full(1, 0.5), jnp.ones(1), jnp.ones(1),
                               jnp.ones(1, bool))
    law = contact_law(model, params, separating, None, 0.0, params.mu)
    assert float(law.normal_force[0]) == 0.0
    unclamped = contact_law(jg.ContactModel(friction=False, limit_damping=False), params,
                            separating, None, 0.0, params.mu)
    assert float(unclamped.normal_force[0]) < 0.0


def test_python_defaults_match_the_toml_defaults():
    """A Python user of ``contact_params`` gets the walls a TOML user gets (issue 12): the
    optional terms default to off, and ``[contact].mu_wall`` defaults to off too."""
    from jaxgran.config_sections import ContactSection

    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, mu=0.3)
    assert float(params.mu_wall) == ContactSection().mu_wall == 0.0
    assert float(params.mu) == 0.3
