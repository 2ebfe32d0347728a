"""The exponents against system size: θ of A_n − A_∞ = B n^−θ and b of X_n = a n^−b for
several runs on one panel pair (issue 17's comparison figure, ``exponents.png``).

Each run enters as the output of :func:`jaxgran.analysis.report.analyze` (a run folder
analysed on the spot, or an ``analysis.json`` written by ``jaxgran analyze --json``), so
runs whose results files are too large to keep can still be compared through their saved
analysis. Points are placed at the run's N (disks per member), coloured by μ, with the bars
the bootstrap errors over members; the seed's values (N = 4000, 10 configurations) are the
stars. Where a run has a fit with a measured A_∞ (``area_fixed``) its θ is drawn beside the
free fit's, as an open marker, unless that A_∞ is not below the run's trained loops (its
``margin``, :func:`jaxgran.analysis.asymptote.a_inf_margin`): then that θ measures nothing
and is left out. Reduced units do not enter: exponents are dimensionless.

Example::

    jaxgran plot docs/data/paper_1024 --to docs/figures/paper_1024 \\
        --compare docs/figures/paper_lite/analysis.json docs/figures/lite_mu03/analysis.json
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
from matplotlib import ticker

from jaxgran.plots import InlineFigure

__all__ = ["SEED_EXPONENTS", "exponent_points", "load_analysis", "plot_exponents"]

#: the seed's fits at N = 4000 (μ -> (θ, b)); b is quoted for μ = 0.1 only
SEED_EXPONENTS = {0.1: (1.03, 1.02), 0.3: (1.005, None)}
SEED_N = 4000
_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange")


def load_analysis(path, *, n_min: int = 1) -> dict:
    """The analysis of ``path``: an ``analysis.json`` file as written, or a run folder (or
    its ``results.npz``) analysed with fits from cycle ``n_min``."""
    path = pathlib.Path(path)
    if path.suffix == ".json":
        return json.loads(path.read_text())
    from jaxgran.analysis.report import analyze
    from jaxgran.results import Results

    return analyze(Results.load(path), n_min=n_min)


def _exponent(fit):
    if not fit or not fit.get("ok"):
        return None
    return float(fit["exponent"]), float(fit.get("exponent_err", np.nan))


def _held(fit):
    """θ with a measured A_∞ held, None where that A_∞ is not below the trained loops."""
    margin = (fit or {}).get("margin")
    return None if margin is not None and not margin.get("below") else _exponent(fit)


def exponent_points(analyses) -> list[dict]:
    """One dict per analysis: name, N, members, μ, cycles, n_min, and (value, error)
    pairs ``theta``, ``theta_fixed`` (with a measured A_∞) and ``b``, None where a fit is
    missing or failed."""
    points = []
    for a in analyses:
        run, fits = a["run"], a.get("fits", {})
        points.append(dict(name=run.get("name"), n=int(run["n"]), members=run.get("members"),
                           mu=float(run["mu"]), cycles=run.get("cycles"),
                           n_min=int(run.get("n_min", 1)),
                           theta=_exponent(fits.get("area")),
                           theta_fixed=_held(fits.get("area_fixed")),
                           b=_exponent(fits.get("compaction"))))
    return points


def plot_exponents(analyses) -> InlineFigure:
    """θ (left) and b (right) against N for every analysis, with the seed's values."""
    points = exponent_points(analyses)
    if not points:
        raise ValueError("no runs to compare")
    mus = sorted({p["mu"] for p in points} | set(SEED_EXPONENTS))
    colour = {mu: _COLOURS[k % len(_COLOURS)] for k, mu in enumerate(mus)}
    fig = InlineFigure(figsize=(10, 4.2))
    axes = fig.subplots(1, 2, sharex=True)
    labelled = set()
    shift = {mu: 1.0 + 0.06 * (k - (len(mus) - 1) / 2) for k, mu in enumerate(mus)}
    repeats: dict = {}  # runs at the same N and μ (other ensembles) side by side
    for p in points:
        k = repeats[p["n"], p["mu"]] = repeats.get((p["n"], p["mu"]), -1) + 1
        c, at = colour[p["mu"]], shift[p["mu"]] * (1.0 + 0.14 * k)
        tag = f"μ = {p['mu']:g}"
        for ax, key, dx, marker, fill in ((axes[0], "theta", at, "o", c),
                                          (axes[0], "theta_fixed", at * 1.03, "s", "none"),
                                          (axes[1], "b", at, "o", c)):
            if p[key] is None:
                continue
            value, err = p[key]
            label = None
            if (key, p["mu"]) not in labelled:
                labelled.add((key, p["mu"]))
                label = tag + (", A_∞ measured" if key == "theta_fixed" else "")
            ax.errorbar(p["n"] * dx, value, yerr=None if np.isnan(err) else err, fmt=marker,
                        color=c, mfc=fill, capsize=3, label=label)
            ax.annotate(f"{p['members']}×{p['n']}, {p['cycles']} cyc, n≥{p['n_min']}",
                        (p["n"] * dx, value), textcoords="offset points", xytext=(5, -10),
                        fontsize=7, color=c)
    for mu, (theta, b) in SEED_EXPONENTS.items():
        c = colour[mu]
        axes[0].plot(SEED_N * shift[mu], theta, "*", ms=12, color=c, label=f"seed, μ = {mu:g}")
        if b is not None:
            axes[1].plot(SEED_N * shift[mu], b, "*", ms=12, color=c, label=f"seed, μ = {mu:g}")
    for ax, what in ((axes[0], "θ of A_n − A_∞ = B n^−θ"), (axes[1], "b of X_n = a n^−b")):
        ax.axhline(1.0, color="0.6", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
        ax.set_xlabel("N (disks per configuration)")
        ax.set_ylabel(what)
        ax.legend(fontsize=7, loc="best")
    sizes = sorted({p["n"] for p in points} | {SEED_N})
    axes[0].set_xlim(sizes[0] / 1.5, sizes[-1] * 1.5)
    axes[0].set_xticks(sizes)
    fig.suptitle("Training exponents against system size (± bootstrap over members; "
                 "dashed: 1)", fontsize=10)
    fig.tight_layout()
    return fig
