"""FIRE and damped MD reach mechanical equilibrium; failures are flagged, never silent."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg

from conftest import make_scene


def _fire(system, model, tolerance, dt_fraction=(0.05, 0.3)):
    bound = jg.critical_time_step(model, system.params, system.particles, 0.05)
    return jg.FireConfig(dt_start=dt_fraction[0] * bound, dt_max=dt_fraction[1] * bound,
                         tolerance=tolerance)


@pytest.fixture(scope="module")
def jammed_300():
    return make_scene(300, phi=0.87, seed=2)


def test_fire_reaches_tolerance_on_jammed_packing(jammed_300):
    model, pair_fns, system, state = jammed_300
    tol = jg.Tolerance(force_tolerance=1e-7, kinetic_tolerance=1e-14)
    result = jg.relax(model, pair_fns, _fire(system, model, tol), system, state, overlap=0.05)
    assert int(result.status) == jg.status.CONVERGED
    assert float(result.residual.force_ratio) <= 1e-7
    # recompute the residual from scratch: largest |F| and |tau|/R over the mean force
    f = result.forces
    largest = max(float(jnp.max(jnp.linalg.norm(f.force, axis=1))),
                  float(jnp.max(jnp.abs(f.torque) / system.particles.radius)))
    assert largest / float(f.mean_contact_force) <= 1e-7
    assert int(f.num_contacts) > 2 * 300 * 0.8  # jammed: mean coordination well above 1.6
    assert float(result.state.dissipation.slip) > 0  # friction was active on the way


@pytest.mark.integration  # long damped-MD relaxation
def test_damped_md_reaches_the_same_kind_of_equilibrium(jammed_300):
    model, pair_fns, system, state = jammed_300
    tol = jg.Tolerance(force_tolerance=1e-6, kinetic_tolerance=1e-12, max_steps=400_000)
    bound = jg.critical_time_step(model, system.params, system.particles, 0.05)
    damped = jg.relax(model, pair_fns, jg.DampedConfig(dt=0.1 * bound, global_damping=2.0, tolerance=tol),
                      system, state, overlap=0.05)
    fire = jg.relax(model, pair_fns, _fire(system, model, tol), system, state, overlap=0.05)
    assert int(damped.status) == jg.status.CONVERGED
    assert int(fire.iterations) < int(damped.iterations)
    # friction makes the end state path dependent, but both are jammed at similar pressure
    p_fire = float(jg.pressure(fire.forces.stress))
    p_damped = float(jg.pressure(damped.forces.stress))
    assert abs(p_fire - p_damped) / p_damped < 0.3


def test_non_converged_relaxation_is_flagged(jammed_300):
    model, pair_fns, system, state = jammed_300
    tol = jg.Tolerance(force_tolerance=1e-7, max_steps=20)
    config = _fire(system, model, tol)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        result = jg.relax(model, pair_fns, config, system, state, overlap=0.05)
    assert int(result.status) == jg.status.MAX_STEPS
    assert int(result.iterations) == 20
    with pytest.raises(jg.status.NotConvergedError, match="max_steps"):
        jg.relax(model, pair_fns, config, system, state, overlap=0.05, throw=True)


def test_nan_stops_with_a_message_naming_the_cause():
    model, pair_fns, system, state = make_scene(40, phi=0.86, seed=1)
    bad = jg.State(**{**state.__dict__, "velocity": state.velocity.at[3, 0].set(jnp.nan)})
    config = _fire(system, model, jg.Tolerance())
    with pytest.raises(jg.status.NonFiniteError, match="non-finite .* at iteration"):
        jg.relax(model, pair_fns, config, system, bad, overlap=0.05)


def test_time_step_above_the_bound_is_refused_before_work():
    model, pair_fns, system, state = make_scene(40, phi=0.86, seed=1)
    bound = jg.critical_time_step(model, system.params, system.particles, 0.05)
    config = jg.FireConfig(dt_start=0.5 * bound, dt_max=2.0 * bound)
    with pytest.raises(ValueError, match="exceeds the Verlet stability bound"):
        jg.relax(model, pair_fns, config, system, state, overlap=0.05)
    with pytest.raises(ValueError, match="exceeds the Verlet stability bound"):
        jg.simulate(model, pair_fns, system, state, 10, dt=1.5 * bound, overlap=0.05)


def test_frictionless_relaxation_pays_for_no_history_or_rotation():
    model = jg.ContactModel(friction=False)
    params = jg.contact_params(k_n=1e4, k_t=0.0)
    model, pair_fns, system, state = make_scene(100, phi=0.87, seed=4, model=model,
                                                params=params)
    result = jg.relax(model, pair_fns, _fire(system, model, jg.Tolerance()), system, state,
                      overlap=0.05)
    assert int(result.status) == jg.status.CONVERGED
    assert float(jnp.max(jnp.abs(result.state.angular_velocity))) == 0.0
    assert float(jnp.max(jnp.abs(result.state.pairs.history))) == 0.0


@pytest.mark.parametrize("bad", [dict(radius=[0.5, -0.1]), dict(radius=[0.5, np.nan]),
                                 dict(radius=[0.5, 0.7], mass=[1.0])])
def test_bad_particles_rejected(bad):
    with pytest.raises(ValueError):
        jg.make_particles(**bad)


@pytest.mark.parametrize("bad", [dict(k_n=-1.0, k_t=0.0), dict(k_n=1.0, k_t=1.0, mu=-0.1),
                                 dict(k_n=1.0, k_t=1.0, reset_ratio=1.2),
                                 dict(k_n=0.0, k_t=1.0), dict(k_n=np.inf, k_t=1.0)])
def test_bad_contact_params_rejected(bad):
    with pytest.raises(ValueError):
        jg.contact_params(**bad)
