"""The collapse figure of a sweep: (A_n − A_∞)/B and X_n/a against n, every point.

If the training law does not depend on the details of the contacts, the points fall on
one curve, n^−θ (left) and n^−b (right). Reduced units: both ratios are dimensionless.
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps, ticker
from matplotlib.figure import Figure


def plot_collapse(summary: dict) -> Figure:
    """Two log-log panels, one curve per point that has the fit; points without it are
    named in the title, panel by panel. Values <= 0 (after subtracting A_inf) cannot be
    drawn and are counted per point in the legend. Every cycle is drawn, also those before
    the fits' ``n_min``."""
    fig = Figure(figsize=(11, 4.6), layout="constrained")
    left, right = fig.subplots(1, 2)
    points = [p for p in summary["points"] if not p.get("missing")]
    colours = colormaps["viridis"](np.linspace(0.0, 0.9, max(len(points), 1)))
    skipped, drawn_n = {"A_n": [], "X_n": []}, []
    for p, colour in zip(points, colours):
        c = p["curves"]
        n = np.asarray(c["n"], float)
        if not (p.get("B") and p.get("A_inf") is not None and c["area"] and _draw(
                left, n, (_arr(c["area"]) - p["A_inf"]) / p["B"],
                _arr(c["area_sem"]) / p["B"], colour,
                f"{p['point']} ($\\theta$ = {p['theta']:.2f})", drawn_n)):
            skipped["A_n"].append(p["point"])
        if not (p.get("a") and c["compaction"] and _draw(
                right, n, _arr(c["compaction"]) / p["a"], _arr(c["compaction_sem"]) / p["a"],
                colour, f"{p['point']} (b = {p['b']:.2f})", drawn_n)):
            skipped["X_n"].append(p["point"])
    if drawn_n:
        grid = np.geomspace(1, max(drawn_n), 50)
        for ax in (left, right):
            ax.plot(grid, grid ** -1.0, "k--", lw=0.8, label="$n^{-1}$ (the seed)")
    for ax, label in ((left, r"$(A_n - A_\infty) / B$"), (right, r"$X_n / a$")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(ticker.FuncFormatter(
            lambda v, _: f"{v:.0f}" if v >= 1 and abs(v - round(v)) < 1e-6 else ""))
        ax.set_xlabel("cycle $n$")
        ax.set_ylabel(label + " (dimensionless)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    sources = sorted({p["A_inf_source"].split(" (")[0] for p in points})
    fig.suptitle(f"sweep {summary['sweep']}: collapse, ensemble means $\\pm$ s.e.m.; "
                 f"A_inf {' / '.join(sources) or '-'}; fits from n = {summary['n_min']}; "
                 f"reduced units" + "".join(f"\nno {what} fit to draw: {', '.join(names)}"
                                            for what, names in skipped.items() if names),
                 fontsize=9)
    return fig


def _draw(ax, n, y, err, colour, label, drawn_n) -> bool:
    ok = np.isfinite(y) & (y > 0)
    if not ok.any():
        return False
    hidden = int(np.sum(np.isfinite(y) & ~ok))
    ax.errorbar(n[ok], y[ok], yerr=np.nan_to_num(err[ok]), fmt="o-", ms=3, lw=0.8,
                capsize=2, color=colour,
                label=label + (f", {hidden} values <= 0 not shown" if hidden else ""))
    drawn_n.append(float(n[ok].max()))
    return True


def _arr(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], float)
