"""Hard cases (issue 15): each gives the right answer or stops with an error that names the
cause; never a NaN, never a silent wrong number.

Small scenes (at most 64 disks, reduced units: length = small-disk diameter, mass = disk
mass). Relaxations of one scene share one compiled program (the contact constants are
leaves), so the file's cost is its compilations; the cases that took over ~40 s each on
the shared 2-core machine (compilation under load, roughly 20 s alone), and every case
that trains, replays or differentiates, are marked ``integration``.
"""

import dataclasses
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from conftest import make_scene
from jaxgran import checks
from jaxgran import status as st
from jaxgran.config import Config
from jaxgran.errors import ConfigError, UserError
from jaxgran.neighbors import PairListFns
from jaxgran.protocol.cycle import member_overlaps

K_N = 1e4


def _params(mu=0.3, **kw):
    return jg.contact_params(k_n=K_N, k_t=K_N * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=mu,
                             mu_wall=mu, **kw)


def _fire(system, overlap=0.01, fraction=0.3, tol=1e-6, max_steps=50_000):
    bound = jg.critical_time_step(jg.ContactModel(), system.params, system.particles, overlap)
    return jg.FireConfig(dt_start=fraction * bound / 6, dt_max=fraction * bound,
                         tolerance=jg.Tolerance(force_tolerance=tol, kinetic_tolerance=1e-8,
                                                max_steps=max_steps))


def _all_pair_contacts(position, radius):
    """Sorted keys i * N + j of every overlapping pair, by brute force."""
    x, r = np.asarray(position), np.asarray(radius)
    n = r.size
    i, j = np.triu_indices(n, 1)
    touching = np.linalg.norm(x[i] - x[j], axis=1) < r[i] + r[j]
    return np.sort(i[touching] * n + j[touching])


def _list_contacts(state, radius):
    from jaxgran.protocol.drive import contact_keys

    return contact_keys(np.asarray(state.position), np.asarray(radius),
                        np.asarray(state.pairs.idx))


def _assert_equilibrium(result, system, tol=1e-5):
    """Converged, finite, forces balanced to ``tol`` of the mean contact force."""
    assert int(result.status) == st.CONVERGED
    for leaf in jax.tree_util.tree_leaves(result.state):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(result.residual.force_ratio) <= tol


@pytest.fixture(scope="module")
def squeezed():
    """32 bidisperse disks placed at random at Φ = 0.88 (overlaps up to 0.2)."""
    return make_scene(32, phi=0.88, params=_params())


# --------------------------------------------------------------------------------------
# friction: none at all, and far more than any contact uses
# --------------------------------------------------------------------------------------


def test_mu_zero_and_mu_ten_relax_to_equilibria_with_their_friction_law(squeezed):
    model, fns, system, state = squeezed
    results = {}
    for mu in (0.0, 10.0):
        s = dataclasses.replace(system, params=_params(mu))
        results[mu] = r = jg.relax(model, fns, _fire(s, overlap=0.2), s, state)
        _assert_equilibrium(r, s)
    free, stuck = results[0.0], results[10.0]
    # mu = 0: no tangential force, so no torque and no slip dissipation at all
    assert float(jnp.max(jnp.abs(free.forces.torque))) == 0.0
    assert float(free.state.dissipation.slip) == 0.0
    # mu = 10: the contacts stick (none at its Coulomb limit), the torques balance too
    assert int(stuck.forces.num_sliding) == 0
    assert int(stuck.forces.num_contacts) > 0 and float(jg.pressure(stuck.forces.stress)) > 0


# --------------------------------------------------------------------------------------
# wide size ratios: the cell list must still find every contact
# --------------------------------------------------------------------------------------


@pytest.mark.integration
@pytest.mark.parametrize("ratio", [5.0, 10.0])
def test_size_ratio_1_to_5_and_1_to_10_find_every_contact(ratio):
    radius = jg.bidisperse_radii(24, ratio)
    area = np.pi * np.sum(radius**2) / 0.84
    lengths = np.array([np.sqrt(area), np.sqrt(area)])
    rng = np.random.default_rng(4)
    x = rng.uniform(radius[:, None], lengths - radius[:, None], (radius.size, 2))
    model = jg.ContactModel()
    particles = jg.make_particles(radius)
    system = jg.System(_params(), particles, jg.make_walls(np.zeros(2), lengths,
                                                           jnp.float64))
    fns = jg.pair_list_fns(lengths, radius)
    state = jg.initial_state(model, system, jnp.asarray(x), fns.allocate(x, radius=radius))
    result = jg.relax(model, fns, _fire(system, overlap=0.05), system, state)
    _assert_equilibrium(result, system)
    found = _list_contacts(result.state, radius)
    np.testing.assert_array_equal(found, _all_pair_contacts(result.state.position, radius))
    n = radius.size
    big = found // n % 2 == 1  # odd disks are the large ones
    assert found.size > n and np.any(big != (found % n % 2 == 1))  # small-large contacts


# --------------------------------------------------------------------------------------
# a rattler in a cage, coincident disks, a disk exactly at a wall
# --------------------------------------------------------------------------------------


def _cage(small_velocity=(0.0, 0.0)):
    """Four large disks squeezed into a 2 x 2 box (a cage) and a small disk rattling in
    the hole between them (0.107 from each)."""
    radius = np.array([0.5, 0.5, 0.5, 0.5, 0.1])
    lengths = np.array([1.98, 1.98])
    x = np.array([[0.5, 0.5], [1.48, 0.5], [0.5, 1.48], [1.48, 1.48], [0.99, 0.99]])
    v = np.zeros_like(x)
    v[4] = small_velocity
    model = jg.ContactModel()
    system = jg.System(_params(), jg.make_particles(radius),
                       jg.make_walls(np.zeros(2), lengths, jnp.float64))
    fns = jg.pair_list_fns(lengths, radius)
    state = jg.initial_state(model, system, jnp.asarray(x), fns.allocate(x, radius=radius),
                             velocity=jnp.asarray(v))
    return model, fns, system, state


@pytest.mark.integration
def test_a_caged_rattler_converges_without_force_or_contact():
    model, fns, system, state = _cage(small_velocity=(0.3, 0.2))
    result = jg.relax(model, fns, _fire(system), system, state)
    _assert_equilibrium(result, system)
    x = np.asarray(result.state.position)
    gap = np.linalg.norm(x[:4] - x[4], axis=1) - 0.6
    assert np.all(gap > 0)  # still inside, touching nothing
    assert float(jnp.linalg.norm(result.forces.force[4])) == 0.0
    assert int(result.forces.num_contacts) == 4  # the cage's own contacts
    assert float(jg.pressure(result.forces.stress)) > 0


@pytest.mark.integration
def test_coincident_disks_are_pushed_apart_not_left_overlapping():
    radius = np.array([0.5, 0.5, 0.7])
    lengths = np.array([4.0, 4.0])
    model = jg.ContactModel()
    system = jg.System(_params(), jg.make_particles(radius),
                       jg.make_walls(np.zeros(2), lengths, jnp.float64))
    fns = jg.pair_list_fns(lengths, radius)
    x = jnp.asarray([[2.0, 2.0], [2.0, 2.0], [1.0, 3.0]])
    state = jg.initial_state(model, system, x, fns.allocate(x, radius=radius))
    assert np.all(np.isfinite(np.asarray(state.force)))
    assert float(jnp.linalg.norm(state.force[0])) > 0  # a direction is chosen
    np.testing.assert_allclose(state.force[0], -state.force[1])  # Newton's third law
    result = jg.relax(model, fns, _fire(system), system, state)
    _assert_equilibrium(result, system)
    assert float(result.max_overlap) == 0.0


def test_a_disk_exactly_touching_a_wall_has_finite_gradients_and_relaxes():
    model, fns, system, state = _cage()
    x = state.position.at[0, 0].set(0.5)  # disk 0 touches the x_lo wall exactly
    forces = lambda p: jg.compute_forces(  # noqa: E731
        model, system.params, system.particles, system.walls, p, jnp.zeros_like(p),
        jnp.zeros(p.shape[0]), state.pairs.idx, state.pairs.history, state.wall_history,
        0.0)
    grad = jax.grad(lambda p: jnp.sum(forces(p).force[:, 0]))(x)
    assert np.all(np.isfinite(np.asarray(grad)))
    grad_k = jax.grad(lambda k: jg.pressure(jg.compute_forces(
        model, dataclasses.replace(system.params, k_n=k), system.particles, system.walls,
        x, jnp.zeros_like(x), jnp.zeros(x.shape[0]), state.pairs.idx, state.pairs.history,
        state.wall_history, 0.0).stress))(system.params.k_n)
    assert np.isfinite(float(grad_k))
    result = jg.relax(model, fns, _fire(system), system,
                      dataclasses.replace(state, position=x))
    _assert_equilibrium(result, system)


# --------------------------------------------------------------------------------------
# loading that gives 5 % overlaps; time steps at 0.9 and 1.5 of the bound
# --------------------------------------------------------------------------------------


def _small_run(**sections):
    base = {"run": {"name": "hard", "members": 2, "seed": 5}, "packing": {"n": 16},
            "protocol": {"p_max": 2.0, "strain_step": 1e-3, "n_cycles": 1},
            "output": {"figures": False, "snapshots": False}}
    for key, values in sections.items():
        base.setdefault(key, {}).update(values)
    return Config.from_dict(base)


def test_p_max_giving_five_percent_overlaps_is_refused_before_any_work_unless_allowed():
    from jaxgran.build import packing_radii

    config = _small_run(protocol={"p_max": 600.0})  # k_n' = 1e5: overlaps ~0.05
    delta = checks.loading_overlap(config, packing_radii(config))
    assert 0.05 < delta < 0.07
    with pytest.raises(ConfigError, match=r"\[protocol\]\.p_max = 600 .* lower p_max"):
        checks.preflight(config)
    allowed = config.replace(relax={"allow_large_overlaps": True})
    checks.preflight(allowed)  # allowed: the run goes on (the overlaps are watched)


def test_five_percent_overlaps_relax_and_both_overlap_measures_agree():
    model, fns, system, state = make_scene(24, phi=0.93, params=_params(), seed=2)
    result = jg.relax(model, fns, _fire(system, overlap=0.3), system, state)
    _assert_equilibrium(result, system)
    x = np.asarray(result.state.position)
    r = np.asarray(system.particles.radius)
    measured = checks.max_overlap(x, r, system.walls.lo, system.walls.hi,
                                  _all_pair_contacts(x, r))
    assert measured > 0.05  # the case: overlaps beyond 5 % of a diameter
    np.testing.assert_allclose(float(result.max_overlap), measured, rtol=1e-12)


def _damped(system, fraction, overlap):
    bound = jg.critical_time_step(jg.ContactModel(), system.params, system.particles, overlap)
    return jg.DampedConfig(dt=fraction * bound, global_damping=5.0,
                           tolerance=jg.Tolerance(force_tolerance=1e-6,
                                                  kinetic_tolerance=1e-8, max_steps=200_000))


def test_time_step_at_one_and_a_half_of_the_bound_is_refused():
    model, fns, system, state = _cage()
    with pytest.raises(ValueError, match="exceeds the Verlet stability bound"):
        jg.relax(model, fns, _damped(system, 1.5, 0.01), system, state, overlap=0.01)
    with pytest.raises(ConfigError, match=r"\[relax\]\.dt = 1\.5"):
        _small_run(relax={"dt": 1.5})


@pytest.mark.integration
def test_time_step_at_nine_tenths_of_the_bound_stops_or_gives_the_small_step_equilibrium():
    """0.9 of the single-contact bound at the largest overlap seen (the cage's start): each
    method reaches the equilibrium that 0.05 of the bound reaches, or stops with a
    NonFiniteError that names the time step and the bound (a disk with several contacts
    is stiffer than one contact). Frictionless: one equilibrium."""
    model, fns, system, state = _cage()
    system = dataclasses.replace(system, params=_params(0.0))
    x, r = np.asarray(state.position), np.asarray(system.particles.radius)
    largest = checks.max_overlap(x, r, system.walls.lo, system.walls.hi,
                                 _all_pair_contacts(x, r))
    assert largest > 0.01
    fine = jg.relax(model, fns, _damped(system, 0.05, largest), system, state,
                    overlap=largest)
    _assert_equilibrium(fine, system)
    assert float(fine.max_overlap) <= largest
    configs = {"damped": _damped(system, 0.9, largest),
               "fire": _fire(system, overlap=largest, fraction=0.9)}
    outcomes = {}
    for name, config in configs.items():
        try:
            coarse = jg.relax(model, fns, config, system, state, overlap=largest)
        except st.NonFiniteError as error:
            outcomes[name] = "stopped"
            assert re.search(r"overlaps up to .*Verlet bound is .*time step .*lower dt",
                             str(error))
            continue
        outcomes[name] = "converged"
        _assert_equilibrium(coarse, system)
        np.testing.assert_allclose(coarse.state.position[:4], fine.state.position[:4],
                                   atol=1e-6)
        np.testing.assert_allclose(jg.pressure(coarse.forces.stress),
                                   jg.pressure(fine.forces.stress), rtol=1e-4)
    assert outcomes["fire"] == "converged"  # FIRE's step backs off where it is unstable


# --------------------------------------------------------------------------------------
# defect 5: the time step against the overlap a run reaches
# --------------------------------------------------------------------------------------


def test_time_step_error_names_the_keys_and_its_advice_passes():
    from jaxgran.build import build_model

    config = _small_run(relax={"method": "damped", "dt": 1.0, "overlap": 1e-4})
    model, params = build_model(config)
    particles = jg.make_particles(jg.bidisperse_radii(16))
    bound_at = lambda d: jg.critical_time_step(model, params, particles, d)  # noqa: E731
    dt = config.relax.dt * bound_at(config.relax.overlap)
    where = lambda k: f"member {k} reached"  # noqa: E731
    assert checks.time_step_error(config, dt, bound_at, [5e-5, 1e-4], where) is None
    error = checks.time_step_error(config, dt, bound_at, [1e-4, 3.3e-3], where)
    assert isinstance(error, UserError)
    text = str(error)
    assert text.startswith("member 1 reached an overlap of 0.0033")
    assert "[relax].overlap >= 0.0033" in text and "[relax].dt to at most" in text
    # each remedy it names passes: the overlap it asks for, or the dt fraction
    raised = config.replace(relax={"overlap": 0.0033})
    assert checks.time_step_error(raised, raised.relax.dt * bound_at(0.0033), bound_at,
                                  [3.3e-3], where) is None
    fraction = float(text.split("[relax].dt to at most ")[1].split()[0])
    assert checks.time_step_error(config, fraction * bound_at(1e-4), bound_at, [3.3e-3],
                                  where) is None
    assert checks.time_step_error(config, dt, bound_at, [np.nan], where) is None


def test_member_overlaps_match_the_all_pairs_measure(squeezed):
    model, fns, system, state = squeezed
    add = lambda tree: jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], tree)  # noqa
    found = member_overlaps(add(state), add(system))
    x, r = np.asarray(state.position), np.asarray(system.particles.radius)
    expected = checks.max_overlap(x, r, system.walls.lo, system.walls.hi,
                                  _all_pair_contacts(x, r))
    np.testing.assert_allclose(found, [expected], rtol=1e-12)
    nan = add(dataclasses.replace(state, position=state.position.at[3, 0].set(jnp.nan)))
    assert np.isnan(member_overlaps(nan, add(system))[0])


@pytest.mark.integration
def test_a_run_whose_start_is_too_stiff_for_its_time_step_is_refused_before_work(tmp_path):
    """Issue 15 defect 5: damped MD sized for overlaps of 1e-4 at the whole bound, from a
    packing with overlaps of ~1e-2, went NaN after 183 s and saved nothing."""
    from jaxgran.io.configuration import save_packing

    _, _, system, state = make_scene(16, phi=0.8, seed=3)
    x, r = np.asarray(state.position), np.asarray(system.particles.radius)
    start = checks.max_overlap(x, r, system.walls.lo, system.walls.hi,
                               _all_pair_contacts(x, r))
    assert start > 1e-3
    save_packing(tmp_path / "start.npz", jg.Packing(
        position=x, radius=r, mass=np.ones(r.size), lo=np.asarray(system.walls.lo),
        hi=np.asarray(system.walls.hi), seed=None))
    config = _small_run(run={"members": 1}, packing={"files": [str(tmp_path / "start.npz")]},
                        relax={"method": "damped", "dt": 1.0, "overlap": 1e-4})
    with pytest.raises(ConfigError) as caught:
        jg.run(config, tmp_path / "out", progress=False)
    text = str(caught.value)
    assert text.startswith(f"the starting packing of member 0 has an overlap of {start:.3g}")
    asked = float(text.split("[relax].overlap >= ")[1].split()[0])
    assert start <= asked <= 1.1 * start
    assert not (tmp_path / "out" / "results.npz").exists()


def test_run_errors_are_user_errors_and_keep_their_classes():
    assert issubclass(st.NonFiniteError, st.RelaxationError)
    assert issubclass(st.NonFiniteError, UserError)
    assert issubclass(st.StuckError, st.RelaxationError) and issubclass(st.StuckError,
                                                                        UserError)
    assert not issubclass(st.NotConvergedError, UserError)  # a caller asked to throw


NAN_RUN = """[run]
name = "nan"
members = 2
[packing]
n = 32
phi = 0.78
[protocol]
p_max = 100.0
strain_step = 1e-3
n_cycles = 2
[relax]
method = "damped"
dt = 1.0
overlap = 0.03
[output]
figures = false
"""


@pytest.mark.integration
def test_a_run_that_goes_nan_saves_and_stops_with_one_line_naming_the_keys(tmp_path):
    """Damped MD at the whole single-contact bound of [relax].overlap: disks with several
    contacts are stiffer, the relaxation of the start goes NaN (issue 15 defect 5)."""
    (tmp_path / "run.toml").write_text(NAN_RUN)
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "jaxgran.cli", "run",
                           str(tmp_path / "run.toml"), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 2, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in done.stderr
    line = errors[0]
    assert line.startswith("jaxgran run: error: non-finite state of member")
    assert "[relax].dt" in line and "[relax].overlap" in line
    assert f"finished cycles are saved in {out / 'results.npz'}" in line
    results = jg.Results.load(out)
    assert results.header["stopped"] in line
    assert results.header["complete"] is False
    for values in results.rows.values():
        if np.issubdtype(np.asarray(values).dtype, np.floating):
            assert np.all(np.isfinite(values))


# --------------------------------------------------------------------------------------
# float32 asked for a balance its positions cannot resolve
# --------------------------------------------------------------------------------------


def test_float32_with_a_tolerance_below_its_resolution_is_refused_before_work():
    from jaxgran.runner import check_inputs

    config = _small_run(run={"precision": "float32"}, relax={"force_tolerance": 1e-7})
    with pytest.raises(ConfigError, match=r'force_tolerance = 1e-07 cannot be reached with '
                       r'\[run\]\.precision = "float32".*force_tolerance >= '):
        check_inputs(config)
    with pytest.warns(RuntimeWarning, match="float32"):  # reachable, but tight: warned
        check_inputs(config.replace(relax={"force_tolerance": 1e-4}))
    check_inputs(config.replace(run={"precision": "float64"}))  # float64: fine


# --------------------------------------------------------------------------------------
# pair-list overflow, forced, in every driver: no contact is dropped
# --------------------------------------------------------------------------------------


def _tight_and_ample(n=24, phi=0.8):
    """The same scene with a list of no head-room (overflows at the first new pair or
    crowded cell) and with ample buffers."""
    tight = make_scene(n, phi=phi, seed=7, params=_params(), capacity_multiplier=1.0)
    ample = make_scene(n, phi=phi, seed=7, params=_params(), capacity_multiplier=3.0)
    return tight, ample


@pytest.fixture(scope="module")
def scenes():
    return _tight_and_ample()


def _grew(before, after) -> bool:
    a, b = PairListFns.capacity(before), PairListFns.capacity(after)
    return (b.pairs, b.candidates, b.cells) != (a.pairs, a.candidates, a.cells)


@pytest.mark.integration
@pytest.mark.parametrize("method", ["fire", "damped"])
def test_relaxation_with_a_list_that_overflows_equals_an_ample_one(scenes, method):
    results = []
    for model, fns, system, state in scenes:
        config = (_fire(system, overlap=0.2) if method == "fire"
                  else _damped(system, 0.1, 0.2))
        result = jg.relax(model, fns, config, system, state, overlap=0.2)
        _assert_equilibrium(result, system)
        results.append((state, result))
    (tight_in, tight), (_, ample) = results
    assert _grew(tight_in.pairs, tight.state.pairs)  # the tight list did overflow
    np.testing.assert_allclose(tight.state.position, ample.state.position, atol=1e-10)
    r = scenes[0][2].particles.radius
    np.testing.assert_array_equal(_list_contacts(tight.state, r),
                                  _list_contacts(ample.state, r))
    np.testing.assert_array_equal(_list_contacts(tight.state, r),
                                  _all_pair_contacts(tight.state.position, r))


def _moving(model, system, state):
    """``state`` with random velocities (seed 0) and an MD step far inside the bound."""
    moving = dataclasses.replace(state, velocity=jnp.asarray(
        np.random.default_rng(0).normal(0, 0.5, state.position.shape)))
    return moving, 0.05 * jg.critical_time_step(model, system.params, system.particles, 0.2)


@pytest.mark.integration
def test_md_with_a_list_that_overflows_equals_an_ample_one(scenes):
    finals = []
    for model, fns, system, state in scenes:
        moving, dt = _moving(model, system, state)
        final, _ = jg.simulate(model, fns, system, moving, 400, dt=dt, record_every=100,
                               overlap=0.2)
        finals.append((state, final))
    (tight_in, tight), (_, ample) = finals
    assert _grew(tight_in.pairs, tight.pairs)
    np.testing.assert_allclose(tight.position, ample.position, atol=1e-10)
    r = scenes[0][2].particles.radius
    np.testing.assert_array_equal(_list_contacts(tight, r), _all_pair_contacts(tight.position,
                                                                               r))


@pytest.mark.integration
def test_equilibrium_after_a_list_overflow_equals_an_ample_list(scenes):
    """The implicit derivatives at a state relaxed with a list that overflowed (and was
    regrown) are those of the state relaxed with ample buffers: no contact lost."""
    from jaxgran.gradients.implicit import equilibrium

    values = []
    for model, fns, system, state in scenes:
        relaxed = jg.relax(model, fns, _fire(system, overlap=0.2), system, state,
                           overlap=0.2).state

        def p_of(k_n, system=system, relaxed=relaxed, model=model):
            s = dataclasses.replace(system, params=dataclasses.replace(system.params,
                                                                       k_n=k_n))
            _, forces = equilibrium(model, s, relaxed)
            return jg.pressure(forces.stress), forces.num_contacts

        (p, contacts), dp = jax.value_and_grad(p_of, has_aux=True)(system.params.k_n)
        r = system.particles.radius
        assert int(contacts) == _all_pair_contacts(relaxed.position, r).size
        values.append((float(p), float(dp)))
    (p_tight, dp_tight), (p_ample, dp_ample) = values
    assert np.isfinite(dp_tight) and dp_tight != 0
    np.testing.assert_allclose([p_tight, dp_tight], [p_ample, dp_ample], rtol=1e-8)


@pytest.mark.integration
def test_rollout_with_a_list_sized_past_its_overflow_equals_an_ample_one(scenes):
    from jaxgran.gradients.dynamics import rollout, with_room

    finals = []
    for model, fns, system, state in scenes:
        moving, dt = _moving(model, system, state)
        sized = with_room(model, fns, system, moving, dt, 400)
        final, _ = jax.jit(lambda s, fns=fns, system=system, model=model, dt=dt: rollout(
            model, fns, system, s, dt, 400))(sized)
        assert not bool(final.pairs.overflow)
        finals.append((moving, sized, final))
    (tight_in, tight_sized, tight), (_, _, ample) = finals
    assert _grew(tight_in.pairs, tight_sized.pairs)  # the tight list had to be grown
    np.testing.assert_allclose(tight.position, ample.position, atol=1e-10)


# --------------------------------------------------------------------------------------
# the training run, its replay, a near-floppy decompression, stuck and NaN stops
# --------------------------------------------------------------------------------------

TRAIN = _small_run(packing={"n": 24, "phi": 0.70}, protocol={"p_max": 5.0,
                                                              "strain_step": 2e-3})


@pytest.fixture(scope="module")
def trained():
    """One cycle of 2 x 24 disks on a list with no head-room and on an ample one."""
    from jaxgran.build import build
    from jaxgran.protocol.cycle import run_cycles

    r = build(TRAIN)
    runs = {}
    for name, multiplier in (("tight", 1.0), ("ample", 3.0)):
        fns = dataclasses.replace(r.pair_fns, capacity_multiplier=multiplier,
                                  pair_headroom=multiplier)
        pairs = fns.allocate_batch(r.state.position, radius=r.system.particles.radius)
        state = dataclasses.replace(r.state, pairs=pairs)
        system, final, rows = run_cycles(r.model, fns, r.relaxation, TRAIN.protocol,
                                         r.system, state, overlap=TRAIN.relax.overlap)
        runs[name] = (fns, state, final, rows)
    return r, runs


@pytest.mark.integration
def test_training_run_with_a_list_that_overflows_equals_an_ample_one(trained):
    r, runs = trained
    _, tight_in, tight_final, tight = runs["tight"]
    _, _, _, ample = runs["ample"]
    assert _grew(tight_in.pairs, tight_final.pairs)
    # Other buffer sizes sum the same forces in another order: the loose states (P ~ 1e-5,
    # judged on the loading's absolute scale) differ at 1e-7 of themselves, nothing more.
    np.testing.assert_array_equal(tight["member"], ample["member"])
    np.testing.assert_allclose(tight["pressure"], ample["pressure"], rtol=1e-6,
                               atol=1e-9 * TRAIN.protocol.p_max)
    np.testing.assert_allclose(tight["phi"], ample["phi"], rtol=1e-9)
    for k in range(2):
        for (c, leg, keys), (_, _, keys_ample) in zip(tight["contact_keys"][k],
                                                      ample["contact_keys"][k]):
            np.testing.assert_array_equal(keys, keys_ample)
    assert np.all(tight["status"] == st.CONVERGED)


@pytest.mark.integration
def test_replay_with_a_list_that_overflows_retraces_the_run(trained):
    from jaxgran.gradients.forward import Path, run_replay

    r, runs = trained
    rows = runs["ample"][3]
    path = Path.from_rows(rows, 0)
    one = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)  # noqa: E731
    outputs = []
    for name in ("tight", "ample"):
        fns, state = runs[name][0], runs[name][1]
        _, _, out = run_replay(r.model, fns, r.relaxation, one(r.system), one(state),
                               jnp.asarray(path.displacement), affine=TRAIN.protocol.affine)
        outputs.append(out)
    tight, ample = outputs
    np.testing.assert_allclose(tight.pressure, ample.pressure, rtol=1e-10)
    np.testing.assert_array_equal(tight.contacts, ample.contacts)
    np.testing.assert_allclose(tight.pressure, path.pressure, rtol=1e-6, atol=1e-9)


@pytest.mark.integration
def test_near_floppy_decompression_unloads_or_stops_naming_the_keys():
    """P_max barely above jamming (overlaps ~1e-4): the decompression reaches P ~ 0
    through nearly isostatic states, judged on the loading's scale."""
    from jaxgran.build import build
    from jaxgran.protocol.cycle import run_cycles

    config = TRAIN.replace(protocol={"p_max": 0.05})
    r = build(config)
    try:
        _, _, rows = run_cycles(r.model, r.pair_fns, r.relaxation, config.protocol,
                                r.system, r.state, overlap=config.relax.overlap)
    except st.StuckError as error:  # the other honest outcome: named, with its keys
        assert "max_steps_per_leg" in str(error) and "strain_step" in str(error)
        return
    for key in ("pressure", "phi"):
        assert np.all(np.isfinite(rows[key]))
    for k in range(2):
        mine = rows["member"] == k
        p, leg, status = rows["pressure"][mine], rows["leg"][mine], rows["status"][mine]
        assert np.all(status == st.CONVERGED)
        assert p[rows["landed"][mine]][0] >= 0.05
        assert p[-1] <= config.protocol.p_zero * 0.05 and leg[-1] == 1  # unloaded
        assert rows["phi"][mine][rows["landed"][mine]][0] > rows["phi"][mine][-1]


@pytest.mark.integration
def test_a_leg_that_never_turns_and_a_start_above_p_max_are_named_user_errors(trained):
    from jaxgran.protocol.cycle import run_cycles

    r, runs = trained
    fns, state = runs["ample"][0], runs["ample"][1]
    stuck = dataclasses.replace(TRAIN.protocol, max_steps_per_leg=2)
    with pytest.raises(st.StuckError, match=r"max_steps_per_leg"):
        run_cycles(r.model, fns, r.relaxation, stuck, r.system, state,
                   overlap=TRAIN.relax.overlap)
    above = dataclasses.replace(TRAIN.protocol, p_max=1e-9)
    with pytest.raises(ConfigError, match=r"\[protocol\]\.p_max"):
        run_cycles(r.model, fns, r.relaxation, above, r.system, state,
                   overlap=TRAIN.relax.overlap)


@pytest.mark.integration
def test_a_cell_list_that_overflows_is_regrown_and_finds_every_contact(scenes):
    """A list allocated with one disk per cell (a spread-out configuration), then used
    where cells hold several: the first rebuild overflows the cell buffer."""
    (model, fns, system, state), (_, ample_fns, _, ample_state) = scenes
    n = state.position.shape[0]
    margin = np.asarray(fns.offset)
    span = np.asarray(fns.box)
    grid = np.stack(np.meshgrid((np.arange(4) + 0.5) / 4, (np.arange(6) + 0.5) / 6),
                    -1).reshape(-1, 2)[:n]
    spread = jnp.asarray(grid * span - margin)
    sparse = fns.allocate(spread, radius=system.particles.radius)
    crowded = dataclasses.replace(state, pairs=sparse)
    result = jg.relax(model, fns, _fire(system, overlap=0.2), system, crowded, overlap=0.2)
    _assert_equilibrium(result, system)
    before, after = PairListFns.capacity(sparse), PairListFns.capacity(result.state.pairs)
    assert after.cells > before.cells  # the cell buffer overflowed and was regrown
    reference = jg.relax(model, ample_fns, _fire(system, overlap=0.2), system, ample_state,
                         overlap=0.2)
    np.testing.assert_allclose(result.state.position, reference.state.position, atol=1e-10)
    r = system.particles.radius
    np.testing.assert_array_equal(_list_contacts(result.state, r),
                                  _all_pair_contacts(result.state.position, r))


@pytest.mark.integration
def test_a_run_whose_overlaps_outgrow_its_time_step_stops_saved_naming_the_keys(tmp_path):
    """FIRE at the whole bound of [relax].overlap = 0.03: the start passes (overlaps below
    0.03), the compression to P_max = 100 makes them larger; the run stops at the first
    chunk that measures an overlap where dt exceeds the bound, before any NaN."""
    (tmp_path / "run.toml").write_text(NAN_RUN.replace('method = "damped"',
                                                       'method = "fire"'))
    config = Config.from_toml(tmp_path / "run.toml")
    out = tmp_path / "out"
    with pytest.raises(ConfigError) as caught:
        jg.run(config, out, progress=False, chunk_iterations=500)
    text = str(caught.value)
    assert re.match(r"member \d in cycle 1 reached an overlap of 0\.0\d+ small diameters, "
                    r"where the time step", text)
    assert "[relax].overlap >=" in text and "finished cycles are saved" in text
    results = jg.Results.load(out)
    assert results.header["stopped"] in text
    reached = float(text.split("an overlap of ")[1].split()[0])
    assert reached > config.relax.overlap
