"""The seed paper's figures from a finished results file (matplotlib, host only).

``plot(results, folder)`` writes, with labelled axes and the run's name, size and μ:

* ``fig3_loops.png``: the succession of hysteresis loops of member 0 in the P–Φ plane
  (compression blue, decompression red);
* ``fig4_area.png``: A_n − A_∞ against n, log-log, with the fit A_∞ + B n^−θ;
* ``fig5_compaction.png``: X_n = Φ_{n+1}(P_max) − Φ_n(P_max) against n, log-log, with the
  fit a n^−b;
* ``fig6_slip.png``: S_n = ΔE_f,n / ΔE_f,1 against n;
* ``fig8_low_high.png``: low-order against high-order loops;
* ``network.png``: the fraction of contacts that changed since the previous cycle.

Reduced units: length = small-disk diameter, mass = disk mass; P is a force per length.
"""

from __future__ import annotations

import pathlib

import numpy as np

BLUE, RED = "tab:blue", "tab:red"


def _arr(values) -> np.ndarray:
    """A per-cycle list from :func:`analyze` (None for missing) as a float array."""
    return np.array([np.nan if v is None else v for v in values], float)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _title(results) -> str:
    h = results.header
    mu = h["config"]["contact"]["mu"]
    return f"{h['config']['run']['name']}: {h['members']} x {h['n']} disks, $\\mu$ = {mu:g}"


def plot(results, folder, analysis: dict | None = None) -> list[pathlib.Path]:
    """Write the figures of ``results`` into ``folder``; returns their paths."""
    from jaxgran.analysis.report import analyze

    analysis = analysis or analyze(results)
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    plt = _pyplot()
    written = []
    for name, draw in (("fig3_loops.png", _loops), ("fig4_area.png", _area),
                       ("fig5_compaction.png", _compaction), ("fig6_slip.png", _slip),
                       ("fig8_low_high.png", _low_high), ("network.png", _network)):
        fig = draw(plt, results, analysis)
        if fig is None:
            continue
        fig.tight_layout()
        path = folder / name
        fig.savefig(path, dpi=130)
        plt.close(fig)
        written.append(path)
    return written


def _cycle_curves(rows, member, cycle):
    """(phi, P) of the compression and decompression legs of one cycle, starting from the
    state the cycle starts in."""
    sel = rows["member"] == member
    cyc, leg = rows["cycle"][sel], rows["leg"][sel]
    phi, p = rows["phi"][sel], rows["pressure"][sel]
    idx = np.flatnonzero(cyc == cycle)
    if cycle == 0:
        idx = idx[1:]  # row 0 is the relaxed start, prepended below
    if idx.size == 0:
        return None
    start = idx[0] - 1
    comp = np.concatenate([[start], idx[leg[idx] == 0]])
    dec = idx[leg[idx] == 1]
    if comp.size > 1:
        dec = np.concatenate([[comp[-1]], dec])
    return (phi[comp], p[comp]), (phi[dec], p[dec])


def _loops(plt, results, analysis):
    fig, ax = plt.subplots(figsize=(6, 4.5))
    cycles = results.cycles_done
    for n in range(cycles):
        curves = _cycle_curves(results.rows, 0, n)
        if curves is None:
            continue
        (pc, qc), (pd, qd) = curves
        ax.plot(pc, qc, "o-", color=BLUE, ms=2.5, lw=0.8,
                label="compression" if n == 0 else None)
        ax.plot(pd, qd, "o-", color=RED, ms=2.5, lw=0.8,
                label="decompression" if n == 0 else None)
    _zoom(ax, results)
    ax.set_xlabel(r"packing fraction $\Phi$")
    ax.set_ylabel(r"pressure $P$ [force/length, reduced units]")
    ax.set_title(f"{_title(results)}\nmember 0, cycles 1-{cycles} (Fig. 3)", fontsize=9)
    ax.legend()
    return fig


def _zoom(ax, results, member=0):
    """Limit Φ to the loaded part of the loops (the loose start of cycle 1 would squash
    them); the full range is in the rows."""
    rows = results.rows
    p_max = results.header["config"]["protocol"]["p_max"]
    sel = (rows["member"] == member) & (rows["pressure"] > 1e-3 * p_max)
    if sel.sum() > 1:
        lo, hi = rows["phi"][sel].min(), rows["phi"][sel].max()
        pad = 0.15 * (hi - lo)
        ax.set_xlim(lo - pad, hi + pad)


def _errorbar(ax, n, mean, sem, **kw):
    ok = np.isfinite(mean) & (mean > 0)
    ax.errorbar(n[ok], mean[ok], yerr=np.where(np.isfinite(sem), sem, 0)[ok], fmt="ko",
                ms=4, capsize=2, **kw)


def _area(plt, results, analysis):
    fig, ax = plt.subplots(figsize=(6, 4.5))
    per = analysis["cycles"]
    n = _arr(per["n"])
    fit = analysis["fits"].get("area")
    if fit and fit.get("ok"):
        a_inf = fit["offset"]
        y = _arr(per["area_mean"]) - a_inf
        _errorbar(ax, n, y, _arr(per["area_sem"]), label=r"$A_n - A_\infty$ (data)")
        grid = np.geomspace(n.min(), n.max(), 100)
        ax.plot(grid, fit["amplitude"] * grid ** -fit["exponent"], "r-",
                label=(f"fit: {fit['amplitude']:.3g} $n^{{-{fit['exponent']:.3f}}}$, "
                       f"$\\theta$ = {fit['exponent']:.3f} $\\pm$ {fit['exponent_err']:.3f}"
                       f"\n$A_\\infty$ = {a_inf:.3g}"))
        ax.set_ylabel(r"$A_n - A_\infty$ [force/length]")
    else:
        _errorbar(ax, n, _arr(per["area_mean"]), _arr(per["area_sem"]),
                  label=r"$A_n$ (no fit: %s)" % (fit or {}).get("reason", "too few cycles"))
        ax.set_ylabel(r"$A_n = \oint P\,d\Phi$ [force/length]")
    return _log_log(ax, fig, f"{_title(results)}\nloop area, ensemble mean $\\pm$ s.e.m. "
                    f"(Fig. 4)")


def _log_log(ax, fig, title):
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("cycle $n$")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return fig


def _compaction(plt, results, analysis):
    fig, ax = plt.subplots(figsize=(6, 4.5))
    per = analysis["cycles"]
    n = _arr(per["n"])
    _errorbar(ax, n, _arr(per["compaction_mean"]), _arr(per["compaction_sem"]),
              label=r"$X_n$ (data)")
    fit = analysis["fits"].get("compaction")
    if fit and fit.get("ok"):
        grid = np.geomspace(1, n.max(), 100)
        ax.plot(grid, fit["amplitude"] * grid ** -fit["exponent"], "b-",
                label=(f"fit: {fit['amplitude']:.3g} $n^{{-{fit['exponent']:.3f}}}$, "
                       f"b = {fit['exponent']:.3f} $\\pm$ {fit['exponent_err']:.3f}"))
    ax.set_ylabel(r"$X_n = \Phi_{n+1}(P_{max}) - \Phi_n(P_{max})$")
    return _log_log(ax, fig, f"{_title(results)}\ncompaction per cycle (Fig. 5)")


def _slip(plt, results, analysis):
    fig, ax = plt.subplots(figsize=(6, 4.5))
    per = analysis["cycles"]
    n = _arr(per["n"])
    ax.errorbar(n, _arr(per["slip_normalised_mean"]),
                yerr=np.nan_to_num(_arr(per["slip_normalised_sem"])), fmt="ko-", ms=4,
                capsize=2, lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("cycle $n$")
    ax.set_ylabel(r"$S_n = \Delta E_{f,n} / \Delta E_{f,1}$")
    ax.set_title(f"{_title(results)}\nfrictional slip dissipation per cycle (Fig. 6)",
                 fontsize=9)
    return fig


def _low_high(plt, results, analysis):
    cycles = results.cycles_done
    if cycles < 2:
        return None
    k = max(1, min(3, cycles // 2))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, chosen, label in ((axes[0], range(k), "low-order"),
                              (axes[1], range(cycles - k, cycles), "high-order")):
        for n in chosen:
            curves = _cycle_curves(results.rows, 0, n)
            if curves is None:
                continue
            (pc, qc), (pd, qd) = curves
            ax.plot(pc, qc, "o-", color=BLUE, ms=2.5, lw=0.8)
            ax.plot(pd, qd, "o-", color=RED, ms=2.5, lw=0.8)
            ax.annotate(f"n={n + 1}", (pc[-1], qc[-1]), fontsize=7)
        _zoom(ax, results)
        ax.set_xlabel(r"packing fraction $\Phi$")
        ax.set_title(f"{label} loops (cycles {chosen.start + 1}-{chosen.stop})", fontsize=9)
    axes[0].set_ylabel(r"pressure $P$ [force/length]")
    fig.suptitle(f"{_title(results)}, member 0 (Fig. 8)", fontsize=9)
    return fig


def _network(plt, results, analysis):
    per = analysis["cycles"]
    n = _arr(per["n"])
    if n.size < 2:
        return None
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for key, label, colour in (("network_change_pmax", r"at $P_{max}$", BLUE),
                               ("network_change_end", r"at $P \approx 0$", RED)):
        ax.errorbar(n[1:], _arr(per[f"{key}_mean"])[1:],
                    yerr=np.nan_to_num(_arr(per[f"{key}_sem"])[1:]), fmt="o-",
                    color=colour, ms=4, capsize=2, lw=0.8, label=label)
    ax.set_xscale("log")
    ax.set_xlabel("cycle $n$")
    ax.set_ylabel(r"contacts changed since cycle $n-1$, $|A \triangle B| / |A \cup B|$")
    ax.set_title(f"{_title(results)}\ncontact-network change", fontsize=9)
    ax.legend()
    return fig
