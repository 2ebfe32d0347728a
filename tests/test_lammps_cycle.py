"""The LAMMPS damped-MD training cycle of :mod:`jaxgran.io.lammps_cycle`.

One quick cycle of 64 disks (coarse strain step, low P_max) checked against the protocol's
turning points and against jaxgran's own Love--Weber pressure, and the state restore that
the protocol's undo relies on (pair tangential history included). Skipped only when
``lammps`` cannot be imported.
"""

import tempfile
import types

import numpy as np
import pytest

pytest.importorskip("lammps")

import jaxgran as jg  # noqa: E402

pytestmark = [pytest.mark.lammps, pytest.mark.integration]

@pytest.fixture(scope="module")
def lc():
    """The cycle, the simulation and the LAMMPS helpers under one name."""
    from jaxgran.io import lammps, lammps_cycle, lammps_sim

    return types.SimpleNamespace(**{**vars(lammps), **vars(lammps_sim), **vars(lammps_cycle)})


@pytest.fixture(scope="module")
def packing():
    return jg.random_packing(64, phi=0.78, seed=0)


def test_cycle_turns_at_pmax_and_unloads_with_converged_relaxations(lc, packing):
    p_max, p_zero, p_tol = 0.5, 1e-3, 0.02
    r = lc.run_lammps_cycle(packing, p_max=p_max, strain_step=1e-3, p_zero=p_zero,
                            p_tolerance=p_tol, mu=0.1)
    p, phi, leg = r["pressure"], r["phi"], r["leg"]
    assert r["completed"]
    assert r["converged"].all() and r["converged_relaxations"] == r["relaxations"]
    assert r["md_steps"].sum() + r["rejected_md_steps"] == r["total_md_steps"]
    # one compression leg, then one decompression leg
    turn = int(np.argmax(leg == lc.DECOMPRESS))
    assert turn > 1 and np.all(leg[:turn] == lc.COMPRESS) and np.all(leg[turn:] == lc.DECOMPRESS)
    # compression reaches p_max only on its last row, and (undo + halving) not far beyond
    assert np.all(p[:turn - 1] < p_max)
    assert p_max <= p[turn - 1] <= p_max * (1 + p_tol)
    assert r["p_landed"] == p[turn - 1]
    # decompression ends unloaded, and only there
    assert p[-1] <= p_zero * p_max
    assert np.all(p[turn:-1] > p_zero * p_max)
    # the walls moved: Phi rose while compressing and fell while decompressing
    assert np.all(np.diff(phi[:turn]) > 0) and np.all(np.diff(phi[turn - 1:]) < 0)
    assert phi[0] == pytest.approx(0.78, abs=1e-9)
    assert r["loop_area"] > 0
    assert phi[turn - 2] < r["phi_at_pmax"] <= phi[turn - 1]

    # The boundary pressure of the loaded state equals jaxgran's Love--Weber pressure on
    # the same positions up to the residual force: the two differ by sum_i x_i . F_i / 2V
    # (origin at the box centre), at most sum_i |x_i - c| force_tol / 2V.
    x, lo, hi = r["landed_position"], r["landed_lo"], r["landed_hi"]
    ours = lc.love_weber_pressure(x, packing.radius, packing.mass, lo, hi, mu=0.1)
    area = float(np.prod(hi - lo))
    bound = np.sum(np.linalg.norm(x - 0.5 * (lo + hi), axis=1)) * r["force_tol"] / (2 * area)
    assert abs(ours - r["p_landed"]) <= 2 * bound
    assert abs(ours - r["p_landed"]) <= 1e-3 * p_max


def test_restore_brings_back_the_pair_history(lc, packing):
    """write_restart / read_restart continue the trajectory bit for bit, and the same
    state without its tangential history would not (so the check has teeth)."""
    a = lc.packing_arrays(packing)
    c = 0.5 * (a["lo"] + a["hi"])
    s = 0.96  # squeezed: many frictional contacts
    a.update(position=c + s * (a["position"] - c), lo=c + s * (a["lo"] - c),
             hi=c + s * (a["hi"] - c))
    kw = dict(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.3, dt=1e-3,
              gamma=1.0, skin=0.25, box_margin=2.0)
    n = a["radius"].size
    with tempfile.TemporaryDirectory() as tmp:
        sim = lc.WalledSim(a, workdir=tmp, **kw)
        try:
            sim.lmp.command("run 2000")
            sim.save()
            x0 = sim.positions()
            nlocal, order = lc.local_order(sim.lmp, n)
            v0 = lc.gather_sorted(sim.lmp, "v", nlocal, order)[:, :2]
            w0 = lc.gather_sorted(sim.lmp, "omega", nlocal, order)[:, 2]
            sim.lmp.command("run 1000")
            x_ref = sim.positions()
            for _ in range(2):
                sim.restore()
                sim.lmp.command("run 1000")
                np.testing.assert_array_equal(sim.positions(), x_ref)
        finally:
            sim.close()
    with tempfile.TemporaryDirectory() as tmp:
        a["position"] = x0
        fresh = lc.WalledSim(a, workdir=tmp, **kw)
        try:
            nlocal, _ = lc.local_order(fresh.lmp, n)
            ids = np.array(fresh.lmp.numpy.extract_atom("id"))[:nlocal]
            fresh.lmp.numpy.extract_atom("v")[:nlocal, :2] = v0[ids - 1]
            fresh.lmp.numpy.extract_atom("omega")[:nlocal, 2] = w0[ids - 1]
            fresh.lmp.command("run 1000")
            assert np.max(np.abs(fresh.positions() - x_ref)) > 1e-6
        finally:
            fresh.close()
