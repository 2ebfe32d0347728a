"""Cyclic training protocol: landing on P_max, turning points, ensemble = members alone."""

import numpy as np
import pytest

import jaxgran as jg
from jaxgran.protocol import LoadingProtocol, cycle_table, loop_area, network_change, run_cycles
from jaxgran.protocol.ensemble import prepare_ensemble

PROTOCOL = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=2, p_tolerance=0.02)


def _setup(seeds, n=40, phi=0.76):
    packings = [jg.random_packing(n, phi=phi, seed=s) for s in seeds]
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.1,
                               mu_wall=0.0)
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    bound = jg.critical_time_step(model, params, packings[0].particles(), 0.01)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound,
                           tolerance=jg.Tolerance(force_tolerance=1e-6, kinetic_tolerance=1e-12,
                                                  absolute_force=1e-5, energy_floor=1e-14))
    return model, pair_fns, config, system, state, packings


@pytest.fixture(scope="module")
def ensemble_run():
    model, pair_fns, config, system, state, packings = _setup([0, 1])
    _, _, rows = run_cycles(model, pair_fns, config, PROTOCOL, system, state)
    return rows, packings


def test_every_member_lands_on_p_max_and_unloads(ensemble_run):
    rows, _ = ensemble_run
    assert np.all(rows["status"] == jg.status.CONVERGED)
    for m in (0, 1):
        sel = rows["member"] == m
        p, leg, cyc, landed = (rows["pressure"][sel], rows["leg"][sel], rows["cycle"][sel],
                               rows["landed"][sel])
        assert landed.sum() == PROTOCOL.n_cycles
        assert np.all(p[landed] >= PROTOCOL.p_max)
        assert np.all(p[landed] <= PROTOCOL.p_max * (1 + PROTOCOL.p_tolerance))
        # no accepted compression row overshoots: nobody is dragged past its turning point
        assert np.all(p[leg == 0] <= PROTOCOL.p_max * (1 + PROTOCOL.p_tolerance))
        assert cyc.min() == 1 and cyc.max() == PROTOCOL.n_cycles  # cycles count from 1
        for n in range(1, PROTOCOL.n_cycles + 1):
            c = cyc == n
            last = np.flatnonzero(c)[-1]
            assert leg[last] == 1 and p[last] <= PROTOCOL.p_zero * PROTOCOL.p_max
            # within a cycle: compression rows, then decompression rows
            assert np.all(np.diff(leg[c]) >= 0)


def test_ensemble_member_equals_the_member_run_alone(ensemble_run):
    rows, _ = ensemble_run
    model, pair_fns, config, system, state, _ = _setup([1])
    _, _, alone = run_cycles(model, pair_fns, config, PROTOCOL, system, state)
    sel = rows["member"] == 1
    assert sel.sum() == alone["phi"].size
    np.testing.assert_allclose(rows["phi"][sel], alone["phi"], rtol=1e-12)
    # With FMA contraction on, the batched and the solo programs round differently by an
    # ulp, and a long quasi-static path amplifies that near unloading (2.5e-6 relative at
    # P = 0.075 after the slip tally of issue 15 changed the compiled law). The bit-exact
    # equality is tested with FMA off: test_inflight.py::test_member_equals_itself_alone_
    # bit_for_bit. Here: the same path, to a tolerance far below the physics.
    # The same ulp can move FIRE's stopping iteration (3293 against 3308, and 394 against
    # 490 in one step since P is the disk-disk stress of issue 15, defect 13): the total
    # work agrees to 5 %, not each step's. The largest P difference is 8.2e-5 at P ~ 1
    # (P_max = 10): agreement to 1e-4 P_max, far below what moves a loop area.
    np.testing.assert_allclose(rows["pressure"][sel], alone["pressure"], rtol=1e-5,
                               atol=1e-4 * PROTOCOL.p_max)
    np.testing.assert_allclose(rows["iterations"][sel].sum(), alone["iterations"].sum(),
                               rtol=0.05)


def test_cycle_table_observables(ensemble_run):
    rows, packings = ensemble_run
    phi0 = np.array([np.pi * np.sum(p.radius**2) / np.prod(p.hi - p.lo) for p in packings])
    table = cycle_table(rows)
    assert table["area"].shape == (2, PROTOCOL.n_cycles)
    assert np.all(table["area"] > 0)
    assert np.all(table["slip"] > 0)  # every loop dissipates by frictional slips
    np.testing.assert_allclose(table["slip_normalised"][:, 0], 1.0)
    np.testing.assert_allclose(table["compaction"][:, 0],
                               table["phi_max"][:, 1] - table["phi_max"][:, 0])
    np.testing.assert_allclose(table["phi_start"][:, 0], phi0)
    np.testing.assert_allclose(table["phi_start"][:, 1], table["phi_end"][:, 0])
    assert np.all((table["network_change_pmax"][:, 1] >= 0)
                  & (table["network_change_pmax"][:, 1] <= 1))


def test_loose_steps_grow_but_loaded_legs_keep_the_resolution(ensemble_run):
    rows, packings = ensemble_run
    for m, packing in enumerate(packings):
        sel = (rows["member"] == m) & (rows["cycle"] == 1) & (rows["leg"] == 0)
        phi, p = rows["phi"][sel], rows["pressure"][sel]
        # one requested step shortens L by s L0: Phi -> Phi L / (L - s L0), L / L0 = phi0 / Phi
        s = PROTOCOL.strain_step
        full = phi[:-1] * s / (phi[0] / phi[:-1] - s) * (1 + 1e-9)
        dphi = np.diff(phi)
        loaded = p[:-1] >= PROTOCOL.loose_ceiling * PROTOCOL.p_max
        assert np.all(dphi[loaded] <= full[loaded])   # the loaded leg at full resolution
        # and no enlarged step jumped far into the loaded regime
        jumped = dphi > 1.5 * full
        assert np.all(p[1:][jumped] <= PROTOCOL.loose_ceiling * PROTOCOL.p_max)


def test_a_loose_start_is_crossed_with_growing_steps():
    model, pair_fns, config, system, state, _ = _setup([2], phi=0.70)
    protocol = LoadingProtocol(p_max=10.0, strain_step=1e-3, n_cycles=1, loose_growth=2.0,
                               loose_max_factor=16.0)
    _, _, rows = run_cycles(model, pair_fns, config, protocol, system, state)
    comp = (rows["cycle"] == 1) & (rows["leg"] == 0)
    phi, p = rows["phi"][comp], rows["pressure"][comp]
    s = protocol.strain_step
    # wall travel per step in requested steps: L / L0 = phi0 / Phi
    ratio = -np.diff(phi[0] / phi) / s
    loose = p[:-1] < protocol.p_zero * protocol.p_max
    # steps double while loose, up to 16 requested steps
    assert ratio[loose].max() == pytest.approx(16, rel=1e-9)
    assert ratio.max() < 16 * (1 + 1e-9)
    np.testing.assert_allclose(ratio[:5], [1, 2, 4, 8, 16], rtol=1e-9)
    # with fixed steps crossing 0.70 -> jamming would take > 100 steps; here far fewer
    first_loaded = np.flatnonzero(p >= protocol.p_zero * protocol.p_max)[0]
    assert (phi[first_loaded] - phi[0]) / (phi[0] * protocol.strain_step) > 3 * first_loaded
    assert np.all(rows["status"] == jg.status.CONVERGED)


def test_phi_at_p_max_is_interpolated(ensemble_run):
    rows, _ = ensemble_run
    raw = cycle_table(rows)
    exact = cycle_table(rows, p_max=PROTOCOL.p_max)
    np.testing.assert_array_equal(raw["phi_max"], raw["phi_landed"])
    for m in range(2):
        sel = rows["member"] == m
        phi, p, landed = rows["phi"][sel], rows["pressure"][sel], rows["landed"][sel]
        for n, k in enumerate(np.flatnonzero(landed)):
            expect = np.interp(PROTOCOL.p_max, p[k - 1:k + 1], phi[k - 1:k + 1])
            assert exact["phi_max"][m, n] == pytest.approx(expect, rel=1e-14)
            assert phi[k - 1] <= exact["phi_max"][m, n] <= phi[k]


def test_loop_area_of_known_polygons():
    # rectangle 0.1 x 2 traversed up one side and down the other, closed along P = 0
    phi = np.array([0.80, 0.80, 0.90, 0.90])
    p = np.array([0.0, 2.0, 2.0, 0.0])
    assert loop_area(phi, p) == pytest.approx(0.2, rel=1e-12)
    # compression straight line, decompression along the same line: no area
    line = np.linspace(0.8, 0.9, 5)
    assert loop_area(np.concatenate([line, line[::-1]]),
                     np.concatenate([10 * (line - 0.8), 10 * (line[::-1] - 0.8)])) == (
        pytest.approx(0.0, abs=1e-14))
    # triangle: up from (0.8, 0) to (0.9, 1), back down vertically, closed along P = 0
    assert loop_area(np.array([0.8, 0.9, 0.9]), np.array([0.0, 1.0, 0.0])) == pytest.approx(
        0.05, rel=1e-12)


def test_network_change():
    a = np.array([1, 2, 3, 4])
    assert network_change(a, a) == 0.0
    assert network_change(a, np.array([1, 2, 3, 5])) == pytest.approx(2 / 5)
    assert network_change(np.array([], np.int64), np.array([], np.int64)) == 0.0


def test_start_above_p_max_is_refused_before_training():
    model, pair_fns, config, system, state, _ = _setup([1], phi=0.80)  # jammed at P ~ 70
    protocol = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=1)
    with pytest.raises(ValueError, match="already compressed past the turning point"):
        run_cycles(model, pair_fns, config, protocol, system, state)


def test_bad_protocol_rejected():
    with pytest.raises(ValueError, match="p_max"):
        LoadingProtocol(p_max=-1.0, strain_step=1e-3, n_cycles=1)
    with pytest.raises(ValueError, match="strain_step"):
        LoadingProtocol(p_max=1.0, strain_step=0.5, n_cycles=1)
