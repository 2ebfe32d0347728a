"""Love–Weber stress against the walls at mechanical equilibrium; packing fraction."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg

from conftest import make_scene


def _relaxed(mu_wall, dtype, seed=3):
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3,
                               mu_wall=mu_wall, dtype=dtype)
    model, pair_fns, system, state = make_scene(150, phi=0.87, seed=seed, dtype=dtype,
                                                params=params)
    bound = jg.critical_time_step(model, params, system.particles, 0.05)
    force_tol = 1e-9 if dtype == jnp.float64 else 1e-4
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound,
                           tolerance=jg.Tolerance(force_tolerance=force_tol,
                                                  kinetic_tolerance=1e-10))
    result = jg.relax(model, pair_fns, config, system, state, overlap=0.05, throw=True)
    return result, system


def test_bulk_stress_equals_boundary_stress_with_wall_friction(dtype):
    result, system = _relaxed(0.3, dtype)
    f = result.forces
    assert int(f.num_wall_contacts) > 10
    p = float(jg.pressure(f.stress))
    tol = 1e-7 if dtype == jnp.float64 else 2e-3
    np.testing.assert_allclose(np.asarray(f.stress), np.asarray(f.boundary_stress),
                               rtol=0, atol=tol * p)
    # at equilibrium the Love–Weber tensor is symmetric (torque balance on every disk)
    assert abs(float(f.stress[0, 1] - f.stress[1, 0])) <= tol * p


def test_bulk_stress_equals_wall_pressure_on_frictionless_walls(dtype):
    result, system = _relaxed(0.0, dtype)
    f = result.forces
    p_walls = np.asarray(jg.wall_pressure(f.wall_force, system.walls))
    tol = 1e-7 if dtype == jnp.float64 else 2e-3
    p = float(jg.pressure(f.stress))
    assert p > 0
    np.testing.assert_allclose(np.diag(np.asarray(f.stress)), p_walls, rtol=0, atol=tol * p)
    assert float(jg.stress_trace(f.stress)) == pytest.approx(2 * p, rel=1e-6)
    # opposite walls carry the same load
    wf = np.asarray(f.wall_force)
    assert wf[0, 0] == pytest.approx(-wf[1, 0], rel=tol * 10)


def test_packing_fraction_counts_disk_areas():
    walls = jg.make_walls([0.0, 0.0], [4.0, 5.0])
    radius = jnp.asarray([0.5, 0.7, 0.5])
    expected = np.pi * (0.25 + 0.49 + 0.25) / 20.0
    assert float(jg.packing_fraction(radius, walls)) == pytest.approx(expected, rel=1e-12)
    moved = jg.displace_walls(walls, 0, 0.5)
    assert float(jg.packing_fraction(radius, moved)) == pytest.approx(expected * 4 / 3,
                                                                       rel=1e-12)
