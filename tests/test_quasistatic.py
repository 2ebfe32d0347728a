"""The quasi-static tangent (one linear solve per relaxed step) against central differences
of the map it differentiates, against an exact scaling law, and against jvp through FIRE
where nothing slips. float64."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.gradients import quasistatic as qs
from jaxgran.gradients.tangent_run import loop_tangents, record_anchors
from jaxgran.gradients import run_replay, system_tangent, with_params

from conftest import make_scene

TIGHT = jg.Tolerance(force_tolerance=1e-10, kinetic_tolerance=1e-20)


def _path(mu):
    """30 relaxed disks at Phi = 0.87 (reset ratio 1), three compression and three
    decompression steps of strain 2e-4, replayed with their states kept."""
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=mu, mu_wall=mu,
                               reset_ratio=1.0)
    model, pair_fns, system, state = make_scene(30, phi=0.87, seed=5, params=params)
    bound = jg.critical_time_step(model, system.params, system.particles, 0.05)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=TIGHT)
    state = jg.relax(model, pair_fns, config, system, state, overlap=0.05).state
    d = 2e-4 * float(system.walls.lengths[0])
    displacement = np.array([d, d, d, -d, -d, -d])
    out, anchors, start = record_anchors(model, pair_fns, config, system, state,
                                            displacement)
    assert np.all(np.asarray(out.status) == jg.status.CONVERGED)
    return model, pair_fns, config, system, state, displacement, out, anchors, start


_COMPILED = {}


def _compiled(model, system, start, anchors, kind):
    """One jit per path and kind, shared by the tests (compiling dominates their cost)."""
    key = (id(anchors), kind)
    if key not in _COMPILED:
        if kind == "tangent":
            fn = lambda dp: qs.quasi_static_tangent(model, system, start, anchors, dp)  # noqa
        else:
            fn = lambda p: qs.anchored_path(model, system, start, anchors, p)  # noqa: E731
        _COMPILED[key] = (anchors, jax.jit(fn))
    return _COMPILED[key][1]


@pytest.fixture(scope="module")
def sliding_path():
    return _path(0.1)


@pytest.fixture(scope="module")
def sticking_path():
    return _path(10.0)


def _tangent(model, system, start, anchors, **direction):
    d_params = system_tangent(system, **direction).params
    return _compiled(model, system, start, anchors, "tangent")(d_params)


def _anchored_fd(model, system, start, anchors, name, h):
    fn = _compiled(model, system, start, anchors, "anchored")

    def pressure(step):
        params = with_params(system, **{
            name: getattr(system.params, name) + step}).params
        p, worst = fn(params)
        assert float(jnp.max(worst)) < 1e-8  # Newton converged
        return np.asarray(p)

    return (pressure(h) - pressure(-h)) / (2 * h)


@pytest.mark.integration  # finite-difference check
@pytest.mark.parametrize("name,relative_h", [("mu", 1e-6), ("k_t", 1e-6)])
def test_tangent_matches_central_differences_of_the_anchored_map(sliding_path, name,
                                                                 relative_h):
    """With contacts held sliding at their Coulomb limit, dP_k/dtheta at every step agrees
    with central differences of the Newton-solved anchored map to 1e-6."""
    model, _, _, system, _, _, _, anchors, start = sliding_path
    out = _tangent(model, system, start, anchors, **{name: 1.0})
    assert int(np.min(np.asarray(out.sliding))) > 0  # the sliding branch is exercised
    assert float(np.max(np.asarray(out.residual))) < 1e-8
    h = relative_h * float(getattr(system.params, name))
    fd = _anchored_fd(model, system, start, anchors, name, h)
    err = np.max(np.abs(np.asarray(out.pressure) - fd)) / np.max(np.abs(fd))
    assert err < 1e-6


def test_tangent_along_the_stiffness_scale_is_the_pressure(sliding_path):
    """Scaling k_n' and k_t' together scales every force (sliding ones too, mu F_n) and
    moves no disk: dP along (k_n', k_t') is P itself."""
    model, _, _, system, _, _, out, anchors, start = sliding_path
    tangent = _tangent(model, system, start, anchors, k_n=float(system.params.k_n),
                       k_t=float(system.params.k_t))
    np.testing.assert_allclose(np.asarray(tangent.pressure), np.asarray(out.pressure),
                               rtol=1e-4)
    assert float(np.max(np.abs(np.asarray(tangent.displacement)))) < 1e-6 * float(
        np.max(np.abs(np.asarray(anchors.position))))


def test_tangent_agrees_with_jvp_through_fire_where_nothing_slips(sticking_path):
    """Where every contact sticks, the tangent and the jvp through the FIRE iterations
    differ only by how the history is integrated over a step (a relative 8e-5 here, at
    a strain step of 2e-4)."""
    model, pair_fns, config, system, state, displacement, _, anchors, start = sticking_path
    tangent = _tangent(model, system, start, anchors, k_t=1.0)
    assert int(np.max(np.asarray(tangent.sliding))) == 0
    _, (_, _, d_out) = run_replay(model, pair_fns, config, system, state, displacement,
                                  tangent=system_tangent(system, k_t=1.0))
    fire = np.asarray(d_out.pressure)
    err = np.max(np.abs(np.asarray(tangent.pressure) - fire)) / np.max(np.abs(fire))
    assert err < 1e-3


def test_sticking_setting_ignores_the_coulomb_limit(sliding_path):
    """``Tangent(sliding=False)`` holds no contact sliding: no mu dependence is left."""
    model, _, _, system, _, _, _, anchors, start = sliding_path
    d_params = system_tangent(system, mu=1.0).params
    out = jax.jit(lambda a: qs.quasi_static_tangent(
        model, system, start, a, d_params, settings=qs.Tangent(sliding=False)))(anchors)
    assert int(np.max(np.asarray(out.sliding))) == 0
    assert float(np.max(np.abs(np.asarray(out.pressure)))) == 0.0


def test_bad_tangent_settings_are_refused():
    with pytest.raises(ValueError, match="solver"):
        qs.Tangent(solver="cg")
    with pytest.raises(ValueError, match="slide_tolerance"):
        qs.Tangent(slide_tolerance=1.0)


def test_reset_ratio_below_one_holds_no_contact_sliding(sliding_path):
    """Under the seed's reset ratio 0.8 a contact at its limit slips by a jump: the
    tangent holds it sticking (the same anchors hold 1–6 sliding with reset ratio 1)."""
    model, _, _, system, _, _, _, anchors, start = sliding_path
    seed_rule = with_params(system, reset_ratio=jnp.asarray(0.8))
    d_params = system_tangent(seed_rule, k_t=1.0).params
    out = jax.jit(lambda a: qs.quasi_static_tangent(model, seed_rule, start, a, d_params))(
        anchors)
    assert int(np.max(np.asarray(out.sliding))) == 0
    assert np.all(np.isfinite(np.asarray(out.pressure)))


@pytest.mark.integration  # about 45 s on 2 cores (its own compile)
def test_loop_tangents_of_a_run_are_the_tangent_of_its_loop(sliding_path):
    """``loop_tangents`` on a one-member run's rows gives the loop area's derivative that
    the per-step tangent implies, with the events and the sliding contacts reported."""
    from jaxgran.gradients import Path, cycle_observables

    model, pair_fns, config, system, state, displacement, out, anchors, start = sliding_path
    steps = displacement.size
    rows = dict(member=np.zeros(steps, int), cycle=np.zeros(steps, int),
                leg=np.array([0, 0, 0, 1, 1, 1]), landed=np.array([0, 0, 1, 0, 0, 0], bool),
                pressure=np.asarray(out.pressure), phi=np.asarray(out.phi),
                displacement=displacement)
    p_max = float(np.max(np.asarray(out.pressure)))
    stack = lambda tree: jax.tree_util.tree_map(lambda a: a[None], tree)  # noqa: E731
    result = loop_tangents(model, pair_fns, config, stack(system), stack(state), rows,
                              p_max, direction={"mu": 1.0})
    tangent = _tangent(model, system, start, anchors, mu=1.0)
    path = Path.from_rows(rows)
    _, d_obs = jax.jvp(lambda p: cycle_observables(path, dataclasses.replace(out, pressure=p),
                                                   [0], p_max), (out.pressure,),
                       (tangent.pressure,))
    np.testing.assert_allclose(result["d_area"][0, 0], float(d_obs["area"][0]), rtol=1e-9)
    assert result["replay_error"][0] < 1e-12
    assert result["sliding"][0, 0] > 0 and result["solve_residual"][0] < 1e-8
    assert np.isfinite(result["largest_du"][0, 0]) and result["largest_du"][0, 0] > 0


def _first_relaxed(system, start, anchors):
    """The first step's relaxed state and system, as a State for the implicit path."""
    first = jax.tree_util.tree_map(lambda a: a[0], anchors)
    state = dataclasses.replace(start, position=first.position, wall_history=first.wall_history,
                                pairs=dataclasses.replace(start.pairs, idx=first.idx,
                                                          history=first.pair_history))
    return dataclasses.replace(system, walls=first.walls), state


def test_implicit_and_tangent_hold_the_same_contacts_sliding(sliding_path):
    """Issue 15, defect 8: the implicit adjoint classed contacts at their Coulomb limit as
    sticking (strict >), the tangent as sliding, so with reset ratio 1 the implicit dP/dmu
    was 0 and dP/dk_t' 8 % off. Both now take the sets from held.sliding_sets: at the
    first relaxed state of the path (no history carried in, no shift) the implicit
    gradient is the tangent's first step, and each backward pass reports the contacts at
    their limit."""
    from jaxgran.gradients import equilibrium, edge_contacts

    model, _, _, system, _, _, _, anchors, start = sliding_path
    step_system, relaxed = _first_relaxed(system, start, anchors)
    edges = edge_contacts(model, step_system, relaxed)
    assert int(edges.near_limit) > 0  # contacts at their limit: the case at issue

    def p_of(params):
        _, forces = equilibrium(model, dataclasses.replace(step_system, params=params),
                                relaxed, polish=2)
        return jg.pressure(forces.pair_stress)  # the tangent's P: the seed's, disk-disk

    with pytest.warns(RuntimeWarning, match=rf"{int(edges.near_limit)} contact\(s\) within "
                                            r"0.001 of their Coulomb limit"):
        grad = jax.jit(jax.grad(p_of))(system.params)
    for name in ("mu", "k_t"):
        tangent = _tangent(model, system, start, anchors, **{name: 1.0})
        expected = float(np.asarray(tangent.pressure)[0])
        # measured 1.0e-6 apart (the tangent differentiates FIRE's path, whose derivative
        # settles more slowly than its value); the defect was 100 % (mu) and 8 % (k_t)
        assert abs(float(getattr(grad, name)) - expected) < 3e-6 * abs(expected), name
    assert float(grad.mu) != 0.0


def test_edge_contacts_counts_the_limit_and_the_zero_gaps():
    """A touching pair exactly at zero gap, and a pair whose tangential force sits at
    mu F_n: each counted once; moved off the edges, none."""
    from jaxgran.gradients import edge_contacts

    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, mu=0.3, mu_wall=0.3, reset_ratio=1.0)
    radius = np.array([0.5, 0.5, 0.5, 0.5])
    particles = jg.make_particles(radius)
    walls = jg.make_walls(np.zeros(2), np.array([10.0, 10.0]), jnp.float64)
    pair_fns = jg.PairListFns(box=(10.0, 10.0), max_diameter=1.0, mode="all_pairs")
    x = jnp.asarray([[2.0, 2.0], [3.0, 2.0], [2.0, 6.0], [2.99, 6.0]])  # gap 0; overlap 0.01
    pairs = pair_fns.allocate(x)
    system = jg.System(params, particles, walls)
    # history of pair (2, 3) at its Coulomb limit: k_t' a |t| = mu k_n' a delta
    keys = np.asarray(pairs.idx[0]) * 4 + np.asarray(pairs.idx[1])
    at_limit = float(params.mu) * float(params.k_n) * 0.01 / float(params.k_t)
    history = jnp.where(jnp.asarray(keys) == 2 * 4 + 3, at_limit, 0.0)
    state = jg.initial_state(model, system, x, dataclasses.replace(pairs, history=history))
    state = dataclasses.replace(state, pairs=dataclasses.replace(state.pairs, history=history))
    edges = edge_contacts(model, system, state)
    assert (int(edges.near_limit), int(edges.zero_gap)) == (1, 1)
    off = dataclasses.replace(state, position=x.at[1, 0].set(3.1), pairs=dataclasses.replace(
        state.pairs, history=0.5 * history))
    edges = edge_contacts(model, system, off)
    assert (int(edges.near_limit), int(edges.zero_gap)) == (0, 0)
