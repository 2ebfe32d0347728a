"""Gradients against central finite differences, where the maps are smooth, and finite at
the non-smooth points (just-touching, opening contacts, rattlers, slips). float64."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.gradients import (
    Adjoint,
    Path,
    equilibrium,
    member_output,
    padded_displacements,
    path_events,
    run_replay,
    system_tangent,
    with_params,
)
from jaxgran.gradients import forward
from jaxgran.gradients.dynamics import rollout

from conftest import make_scene

TIGHT = jg.Tolerance(force_tolerance=1e-10, kinetic_tolerance=1e-20)


def _fire(model, system, tolerance=TIGHT):
    bound = jg.critical_time_step(model, system.params, system.particles, 0.05)
    return jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=tolerance)


def _fd(f, x, h):
    """Fourth-order central difference of a scalar function at x with step h."""
    return (8 * (f(x + h) - f(x - h)) - (f(x + 2 * h) - f(x - 2 * h))) / (12 * h)


def _rel(a, b):
    return abs(float(a) - float(b)) / abs(float(b))


@pytest.fixture(scope="module", params=[False, True], ids=["frictionless", "friction"])
def relaxed(request):
    friction = request.param
    model = jg.ContactModel(friction=friction)
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7 if friction else 0.0, gamma_n=20.0,
                               gamma_t=10.0 if friction else 0.0, mu=0.3, mu_wall=0.3)
    model, pair_fns, system, state = make_scene(40, phi=0.87, seed=3, model=model,
                                                params=params)
    config = _fire(model, system)
    result = jg.relax(model, pair_fns, config, system, state, overlap=0.05)
    assert int(result.status) == jg.status.CONVERGED
    return model, pair_fns, config, system, state, result


def _pressure_of(model, system, relaxed_state, polish=0, **walls):
    sy = dataclasses.replace(system, walls=dataclasses.replace(system.walls, **walls))
    _, forces = equilibrium(model, sy, relaxed_state, polish=polish)
    return jg.pressure(forces.stress)


# --- reverse mode at equilibrium (implicit) ---------------------------------------------

@pytest.mark.integration  # finite-difference check
def test_implicit_gradient_of_pressure_matches_re_relaxing(relaxed):
    """dP/d(wall position) and dP/dk by the adjoint against relaxing again at +-h."""
    model, pair_fns, config, system, state, result = relaxed

    def p(params, lo):
        sy = jg.System(params, system.particles, dataclasses.replace(system.walls, lo=lo))
        _, forces = equilibrium(model, sy, result.state)
        return jg.pressure(forces.stress)

    g_params, g_lo = jax.jit(jax.grad(p, argnums=(0, 1)))(system.params, system.walls.lo)
    polished = jax.jit(lambda sy, s: jg.pressure(equilibrium(model, sy, s, polish=3)[1].stress))

    def relaxed_p(lo=None, **values):
        sy = jg.System(dataclasses.replace(system.params, **{
            k: jnp.asarray(v) for k, v in values.items()}), system.particles,
            dataclasses.replace(system.walls, lo=system.walls.lo if lo is None else lo))
        start = jg.initial_state(model, sy, result.state.position, result.state.pairs,
                                 wall_history=result.state.wall_history)
        again = jg.relax(model, pair_fns, config, sy, start, overlap=0.05)
        assert int(again.forces.num_contacts) == int(result.forces.num_contacts)
        return float(polished(sy, again.state))

    lo = np.asarray(system.walls.lo)
    e = np.array([1.0, 0.0])
    fd_lo = _fd(lambda t: relaxed_p(lo=jnp.asarray(lo + t * e)), 0.0, 1e-5)
    assert _rel(g_lo[0], fd_lo) < 1e-6
    assert float(g_lo[0]) > 0  # squeezing the box raises the pressure
    k_n = float(system.params.k_n)
    fd_kn = _fd(lambda t: relaxed_p(k_n=k_n * (1 + t)), 0.0, 1e-5) / k_n
    assert _rel(g_params.k_n, fd_kn) < 1e-6
    if model.friction:
        k_t = float(system.params.k_t)
        fd_kt = _fd(lambda t: relaxed_p(k_t=k_t * (1 + t)), 0.0, 1e-4) / k_t
        assert _rel(g_params.k_t, fd_kt) < 1e-6
        assert float(g_params.k_t) != 0.0
    # the static state holds no dashpot force, and no contact sits at its Coulomb limit
    assert float(g_params.gamma_n) == 0.0 and float(g_params.mu) == 0.0


@pytest.mark.integration  # Newton at shifted starts, ~45 s CPU
def test_implicit_gradient_with_respect_to_the_start(relaxed):
    """dx*/dx0 is carried by the tangential springs alone (zero without friction); checked
    against the anchored equilibrium solved by Newton at a shifted start."""
    model, pair_fns, config, system, state, result = relaxed
    x0 = state.position

    def energy(start):
        _, forces = equilibrium(model, system, result.state, start=start)
        return forces.normal_energy + forces.tangential_energy

    g = jax.jit(jax.grad(energy))(x0)
    assert np.all(np.isfinite(np.asarray(g)))
    if not model.friction:
        assert float(jnp.max(jnp.abs(g))) == 0.0
        return
    k = int(np.argmax(np.abs(np.asarray(g[:, 0]))))
    e = np.zeros(x0.shape)
    e[k, 0] = 1.0

    @jax.jit
    def anchored_energy(start):
        _, forces = equilibrium(model, system, result.state, start=start,
                                reference_start=x0, polish=4)
        return forces.normal_energy + forces.tangential_energy

    def anchored(t):
        return float(anchored_energy(x0 + t * e))

    fd = _fd(anchored, 0.0, 1e-5)
    assert _rel(g[k, 0], fd) < 1e-6


def test_implicit_gradient_is_finite_with_rattlers():
    """A disk with no contact is a zero mode of the stiffness: the gradient stays finite
    and the rattler carries none of it."""
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, mu=0.3, mu_wall=0.3)
    model, pair_fns, system, state = make_scene(40, phi=0.87, seed=3, model=model,
                                                params=params)
    result = jg.relax(model, pair_fns, _fire(model, system), system, state, overlap=0.05)
    # move one disk into the middle of the widest gap it fits: make it a rattler by
    # shrinking it until it touches nothing
    position = np.asarray(result.state.position)
    radius = np.asarray(system.particles.radius).copy()
    d = np.linalg.norm(position[:, None] - position[None], axis=-1) + np.eye(40) * 1e9
    gaps = (d - radius[None]).min(axis=1)
    k = int(np.argmax(gaps - radius))
    radius[k] = 0.5 * gaps[k]
    particles = jg.make_particles(radius, dtype=jnp.float64)
    sy = jg.System(system.params, particles, system.walls)
    start = jg.initial_state(model, sy, result.state.position, result.state.pairs,
                             wall_history=result.state.wall_history)
    again = jg.relax(model, pair_fns, _fire(model, sy), sy, start, overlap=0.05)

    def p(params):
        _, forces = equilibrium(model, jg.System(params, particles, sy.walls), again.state)
        return jg.pressure(forces.stress)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the adjoint converges despite the zero modes
        g = jax.grad(p)(sy.params)
    assert all(np.isfinite(float(x)) for x in jax.tree_util.tree_leaves(g))
    x_grad = jax.grad(lambda x: jg.pressure(equilibrium(
        model, sy, dataclasses.replace(again.state, position=x))[1].stress))(
        again.state.position)
    assert np.all(np.isfinite(np.asarray(x_grad)))


def test_adjoint_that_does_not_converge_is_reported(relaxed):
    model, pair_fns, config, system, state, result = relaxed

    def p(params):
        _, forces = equilibrium(model, jg.System(params, system.particles, system.walls),
                                result.state, adjoint=Adjoint(restart=2, maxiter=1))
        return jg.pressure(forces.stress)

    with pytest.warns(RuntimeWarning, match="implicit adjoint solve"):
        jax.block_until_ready(jax.grad(p)(system.params))


# --- forward mode through relaxations, steps and cycles ---------------------------------

@pytest.fixture(scope="module")
def sticking():
    """A jammed frictional packing with mu so large that nothing slips."""
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=10.0, mu_wall=10.0)
    model, pair_fns, system, state = make_scene(30, phi=0.87, seed=3, params=params)
    config = _fire(model, system)
    result = jg.relax(model, pair_fns, config, system, state, overlap=0.05)
    return model, pair_fns, config, system, result.state


@pytest.mark.integration  # finite-difference check
def test_jvp_through_a_mini_cycle_matches_finite_differences(sticking):
    """jvp through six quasi-static steps (FIRE inside, histories carried): dP_k/dk_t and
    the loop area's derivative against central differences of the same path."""
    model, pair_fns, config, system, state = sticking
    d = 2e-4 * float(system.walls.lengths[0])
    displacement = np.array([d, d, d, -d, -d, -d])
    (_, _, out), (_, _, d_out) = run_replay(model, pair_fns, config, system, state,
                                            displacement, tangent=system_tangent(system, k_t=1.0))
    path = Path(displacement=displacement, cycle=np.zeros(6, int),
                leg=np.array([0, 0, 0, 1, 1, 1]), landed=np.array([0, 0, 1, 0, 0, 0], bool),
                pressure=np.asarray(out.pressure), phi=np.asarray(out.phi))
    events = path_events(path, out, 30)
    assert events["total_contact_changes"] == 0 and events["total_slip_steps"] == 0
    k_t = float(system.params.k_t)

    def observed(value):
        _, _, o = run_replay(model, pair_fns, config, with_params(system, k_t=jnp.asarray(value)),
                             state, displacement)
        return o

    # The step is 1e-3 of k_t, not smaller: FIRE stops at the first iteration inside the
    # tolerance, and that iteration shifts by a few between nearby k_t, which moves P by
    # O(tolerance); divided by a step of 1e-5 that alone is a 4e-6 error. The path has no
    # contact change or slip, so P is smooth in k_t and the stencil's own error is tiny.
    plus, minus = observed(k_t * (1 + 1e-3)), observed(k_t * (1 - 1e-3))
    plus2, minus2 = observed(k_t * (1 + 2e-3)), observed(k_t * (1 - 2e-3))
    h = k_t * 1e-3
    fd = (8 * (plus.pressure - minus.pressure) - (plus2.pressure - minus2.pressure)) / (12 * h)
    err = np.max(np.abs(np.asarray(d_out.pressure) - np.asarray(fd))) / np.max(np.abs(fd))
    assert err < 1e-6
    area = lambda o: forward.loop_area(o.phi, o.pressure)  # noqa: E731
    _, d_area = jax.jvp(area, (out,), (d_out,))
    fd_area = (8 * (area(plus) - area(minus)) - (area(plus2) - area(minus2))) / (12 * h)
    assert _rel(d_area, fd_area) < 1e-6


@pytest.mark.integration  # a minute or more on 2 cores
def test_replay_reproduces_a_recorded_training_cycle():
    """The recorded displacements replayed as one scan give the run's pressures again, and
    jvp through the whole cycle gives finite derivatives with their events counted."""
    from jaxgran import build as jgbuild
    from jaxgran.config import Config
    from jaxgran.protocol import cycle_table, run_cycles
    from jaxgran.protocol.ensemble import prepare_ensemble

    cfg = Config.from_toml("experiments/quick.toml").replace(
        run={"members": 2, "seed": 4}, packing={"n": 40, "phi": 0.7}, protocol={"n_cycles": 1})
    packings = jgbuild.build_packings(cfg)
    model, params = jgbuild.build_model(cfg)
    protocol = cfg.protocol
    relaxation, _ = jgbuild.build_relaxation(cfg, model, params, packings)
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    _, _, rows = run_cycles(model, pair_fns, relaxation, protocol, system, state,
                            overlap=cfg.relax.overlap)
    paths = [Path.from_rows(rows, k) for k in range(2)]
    table = cycle_table(rows, p_max=protocol.p_max)
    (_, _, out), (_, _, d_out) = run_replay(model, pair_fns, relaxation, system, state,
                                            padded_displacements(paths),
                                            tangent=system_tangent(system, mu=1.0))
    (_, _, plain) = run_replay(model, pair_fns, relaxation, system, state,
                               padded_displacements(paths))
    for k, path in enumerate(paths):
        o = member_output(plain, k, path.displacement.size)
        # The run went on with one member once the other had finished (a finished member
        # leaves the batch), the replay keeps both: under FMA contraction the rounding
        # depends on the batch's size (docs/design.md), a few 1e-11 here.
        np.testing.assert_allclose(np.asarray(o.pressure), path.pressure, rtol=1e-9, atol=1e-12)
        obs = forward.cycle_observables(path, o, [1], protocol.p_max)
        np.testing.assert_allclose(float(obs["area"][0]), table["area"][k, 0], rtol=1e-8)
        np.testing.assert_allclose(float(obs["phi_max"][0]), table["phi_max"][k, 0], rtol=1e-12)
        d = member_output(d_out, k, path.displacement.size)
        assert np.all(np.isfinite(np.asarray(d.pressure)))
        events = path_events(path, member_output(out, k, path.displacement.size), 40)
        assert events["total_slip_steps"] > 0  # a loose first cycle is full of slips


def test_path_events_counts_contacts_made_and_broken():
    touching = np.array([[1, 1, 0], [1, 0, 0], [1, 0, 1]], bool)
    idx = np.tile(np.array([[0, 1, 2], [1, 2, 3]])[None], (3, 1, 1))
    walls = np.zeros((3, 4, 4), bool)
    walls[2, 0, 0] = True
    out = forward.ReplayOutput(pressure=np.zeros(3), phi=np.zeros(3),
                               slip=np.array([0.0, 0.0, 1e-9]), contacts=touching.sum(1),
                               status=np.zeros(3, int), iterations=np.zeros(3, int),
                               touching=touching, idx=idx, wall_touching=walls)
    path = Path(displacement=np.zeros(3), cycle=np.zeros(3, int), leg=np.zeros(3, int),
                landed=np.zeros(3, bool), pressure=np.zeros(3), phi=np.zeros(3))
    events = path_events(path, out, 4)
    np.testing.assert_array_equal(events["contact_changes"], [0, 1, 2])
    np.testing.assert_array_equal(events["slip_steps"], [False, False, True])


# --- reverse mode through short dynamics -----------------------------------------------

@pytest.mark.integration  # finite-difference check
def test_grad_through_checkpointed_dynamics_matches_finite_differences(sticking):
    model, pair_fns, config, system, state = sticking
    dt = 0.2 * jg.critical_time_step(model, system.params, system.particles, 0.05)
    v0 = jnp.asarray(np.random.default_rng(0).normal(size=(30, 2)) * 1e-4)

    def loss(params, velocity):
        sy = dataclasses.replace(system, params=params)
        s, _ = rollout(model, pair_fns, sy, dataclasses.replace(state, velocity=velocity),
                       dt, 100)
        return (1e3 * jnp.sum((s.position - state.position) ** 2)
                + s.kinetic_energy(sy.particles))

    g_params, g_v = jax.jit(jax.grad(loss, argnums=(0, 1)))(system.params, v0)
    value = jax.jit(loss)
    for name in ("k_n", "k_t"):
        x = float(getattr(system.params, name))
        fd = _fd(lambda t: float(value(dataclasses.replace(
            system.params, **{name: jnp.asarray(x * (1 + t))}), v0)), 0.0, 1e-5) / x
        assert _rel(getattr(g_params, name), fd) < 1e-6, name
    e = np.zeros((30, 2))
    e[3, 0] = 1e-4
    fd_v = _fd(lambda t: float(value(system.params, v0 + t * e)), 0.0, 1e-3) / 1e-4
    assert _rel(g_v[3, 0], fd_v) < 1e-4  # a small-velocity derivative: FD round-off limits


@pytest.mark.integration  # a minute or more on 2 cores
def test_checkpointed_dynamics_memory_grows_as_the_square_root(sticking):
    model, pair_fns, config, system, state = sticking
    dt = 0.2 * jg.critical_time_step(model, system.params, system.particles, 0.05)

    def temp_bytes(steps, checkpoint):
        def loss(params):
            s, _ = rollout(model, pair_fns, dataclasses.replace(system, params=params), state,
                           dt, steps, checkpoint=checkpoint)
            return s.kinetic_energy(system.particles)

        analysis = jax.jit(jax.grad(loss)).lower(system.params).compile().memory_analysis()
        if analysis is None:
            pytest.skip("this backend reports no memory analysis")
        return analysis.temp_size_in_bytes

    small, large = temp_bytes(64, True), temp_bytes(1024, True)
    plain_small, plain_large = temp_bytes(64, False), temp_bytes(1024, False)
    # 16x the steps: sqrt gives 4x, linear 16x
    assert large / small < 6
    assert plain_large / plain_small > 10
    assert large < plain_large / 10


# --- safe at the edges -----------------------------------------------------------------

@pytest.mark.parametrize("gap", [1e-15, 0.0, -1e-15, -1e-3], ids=[
    "just-touching", "touching-exactly", "just-open", "open"])
def test_gradients_finite_at_the_contact_edge(gap):
    """sqrt(delta) has an infinite derivative at delta = 0: the double-where guard keeps the
    force's gradient finite for delta -> 0+, at 0, and for an open contact."""
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3, mu_wall=0.3)
    radius = np.array([0.5, 0.7])
    particles = jg.make_particles(radius, dtype=jnp.float64)
    walls = jg.make_walls(np.zeros(2), np.array([10.0, 10.0]), jnp.float64)
    idx = jnp.array([[0], [1]])

    def total(x, v, p):
        f = jg.compute_forces(model, p, particles, walls, x, v, jnp.array([0.3, -0.2]), idx,
                              jnp.array([1e-4]), jnp.zeros((2, 4)), 1e-3)
        return jnp.sum(f.force ** 2) + jnp.sum(f.torque ** 2) + f.normal_energy

    x = jnp.array([[3.0, 5.0], [3.0 + 1.2 - gap, 5.0]])
    v = jnp.array([[0.01, 0.02], [-0.01, 0.0]])
    grads = jax.grad(total, argnums=(0, 1, 2))(x, v, params)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))


@pytest.mark.integration  # two relaxations through a slip, ~35 s CPU
def test_gradients_finite_through_a_slip_and_an_opening_contact():
    """A dynamics window in which contacts slip and open: gradients finite, never NaN."""
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.1, mu_wall=0.1)
    model, pair_fns, system, state = make_scene(30, phi=0.87, seed=3, params=params)
    state = jg.relax(model, pair_fns, _fire(model, system), system, state, overlap=0.05).state
    dt = 0.2 * jg.critical_time_step(model, system.params, system.particles, 0.05)
    v0 = jnp.asarray(np.random.default_rng(1).normal(size=(30, 2)) * 0.5)

    def run(params):
        s, seen = rollout(model, pair_fns, dataclasses.replace(system, params=params),
                          dataclasses.replace(state, velocity=v0), dt, 100,
                          observe=lambda s, f: (f.num_sliding, f.num_contacts))
        return s.kinetic_energy(system.particles) + s.dissipation.slip, seen

    (value, (sliding, contacts)), g = jax.value_and_grad(run, has_aux=True)(system.params)
    assert int(np.max(sliding)) > 0  # slips happened inside the window
    assert int(np.min(contacts)) < int(np.max(contacts))  # contacts opened or closed
    assert all(np.isfinite(float(x)) for x in jax.tree_util.tree_leaves(g))
    assert float(g.mu) != 0.0


# --- calibration ---------------------------------------------------------------------

@pytest.mark.integration  # a calibration run, ~30 s
def test_calibration_recovers_a_hidden_stiffness_from_a_csv_loop(sticking, tmp_path):
    """A loop made with a hidden k_n', written to CSV and read back: Adam on the jvp
    gradient recovers k_n' (a smooth, sticking path), and the CSV rebuilds the wall path."""
    from jaxgran.calibration import (LoopFit, LoopTarget, calibrate, save_csv,
                                     target_from_csv)

    model, pair_fns, config, system, state = sticking
    d = 2e-4 * float(system.walls.lengths[0])
    displacement = np.array([d, d, d, -d, -d, -d])
    hidden = with_params(system, k_n=jnp.asarray(1.2e4), k_t=jnp.asarray(1.2e4 * 2 / 7))
    _, _, out = run_replay(model, pair_fns, config, hidden, state, displacement)
    made = LoopTarget(displacement=displacement, phi=np.asarray(out.phi),
                      pressure=np.asarray(out.pressure), p_max=float(np.max(out.pressure)),
                      source="hidden k_n = 1.2e4")
    save_csv(made, tmp_path / "loop.csv")
    radius = np.asarray(system.particles.radius)
    target = target_from_csv(tmp_path / "loop.csv", disk_area=float(np.pi * np.sum(radius**2)),
                             lengths=np.asarray(system.walls.lengths), p_max=made.p_max)
    np.testing.assert_allclose(target.displacement, displacement, rtol=0, atol=1e-12)
    fit = LoopFit(model, pair_fns, config, system, state, target, names=("k_n",))
    assert fit.loss(np.log([1.2e4])) < 1e-20
    result = calibrate(fit, {"k_n": 1e4}, steps=25, learning_rate=0.05)
    assert abs(result.values["k_n"] - 1.2e4) / 1.2e4 < 1e-2
    assert result.loss < fit.loss(np.log([1e4])) * 1e-3
    assert result.values["k_t"] == pytest.approx(result.values["k_n"] * 2 / 7)


@pytest.mark.integration  # replays a cycle twice, ~50 s
def test_replay_that_overflows_its_pair_list_is_regrown_not_truncated():
    """No contact is dropped in a replay: a path that outgrows the list's capacity is rerun
    with more room and gives the pressures of a replay that had room from the start."""
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3, mu_wall=0.3)
    results = []
    for multiplier in (1.0, 3.0):
        model, pair_fns, system, state = make_scene(30, phi=0.8, seed=3, params=params,
                                                    capacity_multiplier=multiplier)
        config = _fire(model, system, jg.Tolerance(force_tolerance=1e-6,
                                                   kinetic_tolerance=1e-12))
        state = jg.relax(model, pair_fns, config, system, state, overlap=0.05).state
        # a list allocated at the relaxed positions with `multiplier` times the room
        state = dataclasses.replace(state, pairs=pair_fns.allocate(state.position,
                                                                   previous=state.pairs))
        d = 1e-2 * float(system.walls.lengths[0])
        capacity = int(state.pairs.capacity)
        _, s, out = run_replay(model, pair_fns, config, system, state, np.full(10, d))
        results.append((capacity, int(s.pairs.capacity), np.asarray(out.pressure)))
    (cap_small, grown, p_small), (cap_large, _, p_large) = results
    assert grown > cap_small  # it did overflow and was regrown
    np.testing.assert_allclose(p_small, p_large, rtol=1e-9, atol=1e-12)
