"""The seed's experimental figure: trained loops against the acoustically measured A_∞.

:func:`plot_memory` (``fig_memory.png``) draws on one log-log panel, against the cycle n:

* the regular run's A_n − A_∞ (circles), with A_∞ measured by a perturbed run held, and the
  fit B n^−θ of :func:`jaxgran.analysis.asymptote.fit_with_a_inf` (dotted, and the title
  says so in red, where that A_∞ is not below the trained loops:
  :func:`~jaxgran.analysis.asymptote.a_inf_margin`);
* the perturbed run's A_n (squares: the seed's blue squares), flat at A_∞, with the band
  A_∞ ± its standard error;
* optionally a run whose memory was destroyed mid-training (``[perturbation].from_cycle``
  = m > 1: triangles, the seed's green ones), its A_n.

Ensemble means ± s.e.m. over members. Reduced units: A_n in force/length (P–Φ area).
"""

from __future__ import annotations

import numpy as np

from jaxgran.analysis.asymptote import (a_inf_margin, fit_with_a_inf, measured_a_inf,
                                        perturbed_cycles, regular_area)
from jaxgran.analysis.report import cycle_summary
from jaxgran.plots import InlineFigure, NothingToPlot, integer_n_axis

__all__ = ["plot_memory"]


def _mean_sem(results):
    per = cycle_summary(results)
    as_array = lambda v: np.array([np.nan if x is None else x for x in v], float)  # noqa: E731
    return as_array(per["n"]), as_array(per["area_mean"]), as_array(per["area_sem"])


def _name(results):
    return results.header.get("config", {}).get("run", {}).get("name", "run")


def plot_memory(regular, perturbed, destroyed=None, *, n_min: int = 1, skip: int = 0):
    """The figure; ``regular``, ``perturbed``, ``destroyed``: :class:`~jaxgran.results.
    Results` (the perturbed one from cycle 1, or from some cycle on; A_∞ from its
    perturbed cycles after the first ``skip``)."""
    a = measured_a_inf(perturbed, skip=skip)
    fig = InlineFigure(figsize=(6.2, 4.6), layout="constrained")
    ax = fig.subplots()
    n, mean, sem = _mean_sem(regular)
    area = regular_area(regular)  # a run perturbed later on: its regular cycles only
    n, mean, sem = n[:area.shape[1]], mean[:area.shape[1]], sem[:area.shape[1]]
    shown = np.isfinite(mean - a["a_inf"]) & (mean - a["a_inf"] > 0)
    if not shown.any():
        raise NothingToPlot("no regular cycle has A_n above the measured A_inf")
    ax.errorbar(n[shown], (mean - a["a_inf"])[shown], yerr=np.nan_to_num(sem[shown]),
                fmt="o", color="tab:red", ms=4, capsize=2,
                label=fr"regular ({_name(regular)}): $A_n - A_\infty$")
    margin = a_inf_margin(area, a["a_inf"], a["sem"], n_min=n_min)
    if area.shape[1] - (n_min - 1) >= 3:
        boot, _ = fit_with_a_inf(area, a["a_inf"], a["sem"], n_min=n_min, n_boot=50)
        if boot.fit.converged:
            void = "" if margin["below"] else " (measures nothing)"
            grid = np.geomspace(max(n_min, 1), n.max(), 100)
            err = boot.exponent_std
            pm = "" if not np.isfinite(err) else fr" $\pm$ {err:.2f}"
            ax.plot(grid, boot.fit.amplitude * grid ** -boot.fit.exponent,
                    color="tab:red", lw=1,
                    ls="-" if margin["below"] else ":",
                    label=fr"fit {boot.fit.amplitude:.3g} $n^{{-\theta}}$, "
                          fr"$\theta$ = {boot.fit.exponent:.2f}{pm}{void}")
    pn, pmean, psem = _mean_sem(perturbed)
    sel = pn >= perturbed_cycles(perturbed)[0] + 1  # all its perturbed cycles
    ax.errorbar(pn[sel], pmean[sel], yerr=np.nan_to_num(psem[sel]), fmt="s",
                color="tab:blue", ms=4, capsize=2,
                label=fr"perturbed ({_name(perturbed)}): $A_n$")
    ax.axhspan(a["a_inf"] - a["sem"], a["a_inf"] + a["sem"], color="tab:blue", alpha=0.15,
               label=fr"$A_\infty$ = {a['a_inf']:.3g} $\pm$ {a['sem']:.2g} (cycles "
                     fr"{a['cycles'][0]}-{a['cycles'][-1]})")
    top = n.max()
    if destroyed is not None:
        dn, dmean, dsem = _mean_sem(destroyed)
        ok = np.isfinite(dmean) & (dmean > 0)
        from_cycle = destroyed.header.get("config", {}).get("perturbation", {}).get(
            "from_cycle", 0)
        ax.errorbar(dn[ok], dmean[ok], yerr=np.nan_to_num(dsem[ok]), fmt="^",
                    color="tab:green", ms=4, capsize=2,
                    label=fr"{_name(destroyed)}: $A_n$, perturbed from cycle {from_cycle}")
        if from_cycle:
            ax.axvline(from_cycle - 0.5, color="tab:green", lw=0.8, ls=":")
        top = max(top, dn.max())
    ax.set_yscale("log")
    integer_n_axis(ax, np.array([1.0, top]))
    ax.set_ylabel(r"loop area [force/length]")
    ax.set_title("memory and its erasure: regular loops against the acoustically "
                 "measured $A_\\infty$\n(ensemble means $\\pm$ s.e.m.; reduced units)"
                 + ("" if margin["below"] else
                    f"\n$A_\\infty$ is NOT below the trained loops (last {margin['last']} "
                    f"cycles: {margin['sigma']:.1f}$\\sigma$ above it): no $\\theta$"),
                 fontsize=9, color="black" if margin["below"] else "tab:red")
    ax.legend(fontsize=7)
    return fig
