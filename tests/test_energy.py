"""Energy: conservation without dissipation (error ~ dt^2) and the dissipation bookkeeping."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg

from conftest import make_scene


def _total_energy(state, result, particles):
    return (float(state.kinetic_energy(particles)) + float(result.normal_energy)
            + float(result.tangential_energy))


def _energy_drift(model, params, fraction, t_end, *, speed, jammed, n=40, seed=3):
    """Largest relative energy error over ``t_end`` at dt = fraction * critical dt."""
    # Start from a packing without overlaps, so that collisions are the only contacts.
    start = None if jammed else jg.random_packing(n, phi=0.80, seed=seed).position
    _, pair_fns, system, state = make_scene(n, phi=0.88 if jammed else 0.80, seed=seed,
                                            model=model, params=params, packing=start)
    if jammed:  # vibrate around a relaxed packing: no contact opens or closes
        bound = jg.critical_time_step(model, params, system.particles, 0.05)
        config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound,
                               tolerance=jg.Tolerance(force_tolerance=1e-8))
        state = jg.relax(model, pair_fns, config, system, state, overlap=0.05).state
    rng = np.random.default_rng(seed)
    state = jg.State(**{**state.__dict__,
                        "velocity": jnp.asarray(rng.normal(size=(n, 2)) * speed),
                        "angular_velocity": jnp.asarray(
                            rng.normal(size=n) * (speed if model.friction else 0.0))})
    dt = fraction * jg.critical_time_step(model, params, system.particles, 0.05)
    steps = int(round(t_end / dt))

    @jax.jit
    def run(state):
        def body(s, _):
            s, res = jg.verlet_step(model, pair_fns, system, s, dt)
            energy = (s.kinetic_energy(system.particles) + res.normal_energy
                      + res.tangential_energy)
            return s, (energy, res.num_contacts + res.num_wall_contacts, res.num_sliding)
        return jax.lax.scan(body, state, None, length=steps)

    first = jg.compute_forces(model, system.params, system.particles, system.walls,
                              state.position, state.velocity, state.angular_velocity,
                              state.pairs.idx, state.pairs.history, state.wall_history, 0.0)
    e0 = _total_energy(state, first, system.particles)
    _, (energy, contacts, sliding) = run(state)
    return float(jnp.max(jnp.abs(energy - e0))) / e0, np.asarray(contacts), np.asarray(sliding)


def _check_dt_squared(drifts):
    assert drifts[-1] < 1e-3
    for coarse, fine in zip(drifts[:-1], drifts[1:]):
        assert 3.0 < coarse / fine < 5.5, drifts


@pytest.mark.integration  # dt-convergence scan
def test_hertz_energy_conserved_through_collisions_error_dt_squared():
    model = jg.ContactModel(friction=False)
    params = jg.contact_params(k_n=1e4, k_t=0.0)
    bound = jg.critical_time_step(model, params, jg.make_particles(jg.bidisperse_radii(40)),
                                  0.05)
    drifts = []
    for fraction in (0.02, 0.01, 0.005):
        drift, contacts, _ = _energy_drift(model, params, fraction, 100 * bound, speed=0.3,
                                           jammed=False)
        drifts.append(drift)
        assert contacts.max() > 10 and (np.diff(contacts) != 0).sum() > 50  # many collisions
    _check_dt_squared(drifts)


@pytest.mark.integration  # dt-convergence scan
def test_frictional_energy_conserved_with_rotation_error_dt_squared():
    # A linear tangential spring, mu so large that nothing slips, disks spinning: the SI's
    # midpoint lever arms make the tangential force do exactly F_t v_t work, so energy is
    # conserved. The packing stays jammed, because a Hooke contact that opened while
    # tangentially loaded would erase its spring energy (with finite mu a slip dissipates
    # it first). Hertz–Mindlin's k_t ~ sqrt(delta) is not conservative: its stored energy
    # changes with delta at fixed t, so it cannot be tested this way.
    model = jg.ContactModel(normal="hooke")
    params = jg.contact_params(k_n=1e3, k_t=4e2, mu=1e6, mu_wall=1000000.0)
    bound = jg.critical_time_step(model, params, jg.make_particles(jg.bidisperse_radii(40)),
                                  0.05)
    drifts = []
    for fraction in (0.04, 0.02, 0.01):
        drift, contacts, sliding = _energy_drift(model, params, fraction, 200 * bound,
                                                 speed=1e-3, jammed=True)
        drifts.append(drift)
        assert contacts.min() == contacts.max() > 60
        assert sliding.max() == 0
    _check_dt_squared(drifts)


def _stored_energy(model, params, system, s):
    """Kinetic plus elastic energy the state holds. The histories are read as they are: a
    law evaluation with the state's velocities could apply a Coulomb reset first (a dashpot
    alone above mu F_n), so evaluate without a cap and at rest (the elastic energies do not
    depend on velocities)."""
    held = jg.contact_params(k_n=params.k_n, k_t=params.k_t, mu=1e100, mu_wall=1e100)
    res = jg.compute_forces(model, held, system.particles, system.walls, s.position,
                            jnp.zeros_like(s.velocity), jnp.zeros_like(s.angular_velocity),
                            s.pairs.idx, s.pairs.history, s.wall_history, 0.0)
    return _total_energy(s, res, system.particles)


def _balance(params, fraction, global_damping, steps):
    """(relative energy imbalance, dissipation) of a Hooke run with everything on."""
    model = jg.ContactModel(normal="hooke")
    packing = jg.random_packing(40, phi=0.82, seed=5)
    _, pair_fns, system, state = make_scene(40, phi=0.82, model=model, params=params,
                                            packing=packing.position)
    rng = np.random.default_rng(5)
    state = jg.State(**{**state.__dict__, "velocity": jnp.asarray(rng.normal(size=(40, 2)))})
    e0 = _stored_energy(model, params, system, state)
    dt = fraction * jg.critical_time_step(model, params, system.particles, 0.05)
    final, _ = jg.simulate(model, pair_fns, system, state, steps, dt=dt,
                           global_damping=global_damping)
    d = final.dissipation
    lost = float(d.slip + d.contact_damping + d.global_damping)
    return (_stored_energy(model, params, system, final) + lost - e0) / e0, d, e0


def test_dashpot_and_global_damping_bookkeeping_closes_the_balance():
    # Smooth dissipation only (mu so large that nothing slips while loaded): the work
    # against dashpots and global damping plus the final energy is the initial energy.
    params = jg.contact_params(k_n=1e3, k_t=4e2, gamma_n=2.0, gamma_t=1.0, mu=1e6, mu_wall=1000000.0)
    imbalance, d, e0 = _balance(params, 0.01, 0.5, 4000)
    assert float(d.contact_damping) > 0.05 * e0 and float(d.global_damping) > 0.05 * e0
    assert abs(imbalance) < 2e-3


# (mu, gamma_t', reset ratio, bound on the imbalance at the finer dt): the seed's and
# LAMMPS's slip rules; mu = 0, where the tangential force vanishes (every evaluation of a
# moving contact caps it, so the O(dt) error is larger; the former tally gave a slip energy
# of -0.25 e0 here); a dashpot strong enough that a reset puts energy into the spring (the
# former tally summed to -12 e0). Measured imbalances: 3.7e-3, 3.5e-3, 2.1e-2, 3.0e-2.
SLIP_CASES = {"r0.8": (0.2, 1.0, 0.8, 1e-2), "r1": (0.2, 1.0, 1.0, 1e-2),
              "mu0": (0.0, 1.0, 0.8, 4e-2), "strong-dashpot": (0.2, 100.0, 0.8, 5e-2)}


@pytest.mark.integration  # dt-convergence scan
@pytest.mark.parametrize("case", list(SLIP_CASES))
def test_slip_bookkeeping_converges_at_first_order(case):
    # Coulomb slips are non-smooth: Verlet's work on the disks and the energy taken out of
    # the springs differ by O(dt) per unit time, so the balance closes at first order in dt
    # (docs/physics.md). It must halve when dt halves. The slip energy is never negative
    # and is exactly zero at mu = 0.
    mu, gamma_t, ratio, bound = SLIP_CASES[case]
    params = jg.contact_params(k_n=1e3, k_t=4e2, gamma_n=2.0, gamma_t=gamma_t, mu=mu,
                               mu_wall=mu, reset_ratio=ratio)
    coarse, d, e0 = _balance(params, 0.01, 0.5, 4000)
    fine, d_fine, _ = _balance(params, 0.005, 0.5, 8000)
    if mu == 0:
        assert float(d.slip) == float(d_fine.slip) == 0.0
        assert float(d.contact_damping) > 0.1 * e0
    else:
        assert float(d.slip) > 0.1 * e0 and float(d_fine.slip) > 0.1 * e0
    assert abs(fine) < bound
    assert 1.6 < coarse / fine < 2.6


@pytest.mark.parametrize("friction", [True, False])
def test_global_damping_books_the_kinetic_energy_it_removes(friction):
    # Four free disks (no contact: 0.1 apart in a box 6 wide), spinning and moving, damped
    # to 1e-3 of their energy: the booked work against the global damping equals the
    # kinetic energy lost up to the half kick still pending at the end (~ gamma dt KE_end).
    # Booked as gamma m u^2 dt at the half-step velocity u, it was off by ~ gamma dt / 2 of
    # the work (5e-3 here, measured 2026-12-22); the exact leapfrog work is 1e-5 off.
    model = jg.ContactModel(friction=friction)
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3,
                               mu_wall=0.3)
    position = np.array([[1.5, 1.5], [4.5, 1.5], [1.5, 4.5], [4.5, 4.5]])
    _, pair_fns, system, state = make_scene(4, model=model, params=params, packing=position)
    system = jg.System(params, system.particles, jg.make_walls(np.zeros(2), np.full(2, 6.0)))
    pair_fns = jg.pair_list_fns(np.full(2, 6.0), np.asarray(system.particles.radius))
    rng = np.random.default_rng(1)
    state = jg.initial_state(model, system, jnp.asarray(position), pair_fns.allocate(
        jnp.asarray(position)), velocity=rng.normal(size=(4, 2)) * 1e-2,
        angular_velocity=rng.normal(size=4) * 1e-2)
    gamma, dt = 1.0, 0.01
    final, _ = jg.simulate(model, pair_fns, system, state, 345, dt=dt, global_damping=gamma)
    e0, e1 = (float(s.kinetic_energy(system.particles)) for s in (state, final))
    booked = float(final.dissipation.global_damping)
    assert e1 < 2e-3 * e0
    assert float(jnp.max(jnp.abs(final.position - position))) < 0.05  # no disk touched
    assert abs(e0 - e1 - booked) < 1e-4 * booked, (e0 - e1, booked)
