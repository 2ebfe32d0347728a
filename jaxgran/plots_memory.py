"""Figures of the memory protocols (issue 14) from a results file (matplotlib, host only).

As in :mod:`jaxgran.plots`, each function returns a Figure drawn without pyplot and
raises :class:`~jaxgran.plots.NothingToPlot` when the results hold nothing it can show:

* :func:`plot_readout_rates` (``readout_rates.png``): along the readout leg, against
  P / P_1, the slip-energy rate d(slip)/dP, the contact-change rate and the stiffness
  dP/dΦ, one curve per number n of training cycles (n = 0: the untrained control), with
  P_1 and the fitted memory pressures P* marked;
* :func:`plot_readout_memory` (``readout_memory.png``): against n, P* / P_1, the rate
  ratio across P_1 and the rates over the control's below and above P_1;
* :func:`plot_zero_pressure_memory` (``zero_pressure_memory.png``): the fraction of the
  contacts that changed since the previous cycle, at P_1 and at the loop's end (P ≈ 0),
  and |ΔΦ(P_1)|, against the cycle.

:func:`memory_figures` lists those a results file can give, for :func:`jaxgran.plots.plot`.
Reduced units: length = small-disk diameter, mass = disk mass; P is a force per length.
"""

from __future__ import annotations

import functools

import numpy as np
from matplotlib import colormaps

from jaxgran.analysis.readout import binned_rates, readout_legs, readout_summary
from jaxgran.plots import InlineFigure, NothingToPlot

__all__ = ["memory_figures", "plot_readout_memory", "plot_readout_rates",
           "plot_zero_pressure_memory"]


def _info(results) -> dict:
    info = results.header.get("readout")
    if not info:
        raise NothingToPlot("the results hold no readout (run a [readout] configuration)")
    return info


def _colour(n, ns):
    trained = sorted(k for k in ns if k > 0)
    if n == 0:
        return "k"
    return colormaps["viridis"](trained.index(n) / max(len(trained) - 1, 1) * 0.85)


def _label(n) -> str:
    return "control (n = 0)" if n == 0 else f"n = {n}"


def plot_readout_rates(results, summary: dict | None = None, *, bins: int = 24):
    """The three rates along the readout leg against P / P_1, one curve per n."""
    info = _info(results)
    summary = summary or readout_summary(results)
    p1, member_n = float(info["p1"]), np.asarray(info["member_n"])
    ns = sorted(set(member_n.tolist()))
    edges = np.linspace(0.0, float(info["p_readout"]), bins + 1)
    fig = InlineFigure(figsize=(6.5, 8.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    fits = {g["n"]: g for g in summary["groups"]}
    for n in ns:
        legs = readout_legs(results.rows, np.flatnonzero(member_n == n),
                            n_disks=int(results.header["n"]))
        rates = binned_rates(legs, edges)
        for ax, key, fit in zip(axes, ("slip_rate", "change_rate", "stiffness"),
                                ("slip", "changes", None)):
            ax.plot(rates["p"] / p1, rates[key], marker="o", ms=3, lw=1, color=_colour(n, ns),
                    ls="--" if n == 0 else "-", label=_label(n))
            if fit is not None and n > 0:
                ax.axvline(fits[n][fit]["p_star"], color=_colour(n, ns), lw=0.6, ls=":")
    for ax, label in zip(axes, ("slip-energy rate\nd$E_{slip}$/d$P$ per disk",
                                "contact changes\nper disk per unit $P$",
                                "stiffness d$P$/d$\\Phi$")):
        ax.axvline(1.0, color="0.6", lw=1.5, zorder=0)
        ax.set_ylabel(label)
        ax.set_yscale("log")
    axes[0].legend(fontsize=8, title="trained at $P_1$ for", title_fontsize=8)
    axes[-1].set_xlabel("$P / P_1$ (largest pressure reached on the readout leg)")
    axes[0].set_title(f"{results.header['config']['run']['name']}: readout to "
                      f"{float(info['p_readout']) / p1:g} $P_1$, {len(set(info['member_packing']))}"
                      f" packings x {results.header['n']} disks (grey: $P_1$, dotted: $P^*$)",
                      fontsize=9)
    return fig


def plot_readout_memory(results, summary: dict | None = None):
    """Against n: P* / P_1 (the fitted kink), the rate ratio across P_1, and the rates over
    the control's below and above P_1, of the slip-energy and contact-change curves."""
    _info(results)
    summary = summary or readout_summary(results)
    groups = summary["groups"]
    x = np.arange(len(groups))
    fig = InlineFigure(figsize=(6, 8.5), layout="constrained")
    top, middle, bottom = fig.subplots(3, 1, sharex=True)
    for shift, key, label, colour in ((-0.1, "slip", "slip energy", "tab:blue"),
                                      (0.1, "changes", "contact changes", "tab:orange")):
        for ax, value in ((top, "p_star"), (middle, "ratio")):
            ax.errorbar(x + shift, [g[key][value] for g in groups],
                        yerr=[g[key][f"{value}_err"] for g in groups], fmt="o", capsize=3,
                        color=colour, label=label)
        trained = [(i, g[key]["to_control"]) for i, g in enumerate(groups)
                   if "to_control" in g[key]]
        for k, (marker, where) in enumerate((("v", "below $P_1$"), ("^", "above $P_1$"))):
            bottom.errorbar([i + shift + 0.05 * (2 * k - 1) for i, _ in trained],
                            [q["mean"][k] for _, q in trained],
                            yerr=[q["sem"][k] for _, q in trained], fmt=marker, capsize=3,
                            color=colour, mfc="white" if k else colour,
                            label=f"{label}, {where}")
    for ax in (top, middle, bottom):
        ax.axhline(1.0, color="0.6", lw=1.5, zorder=0)
    top.set_ylabel("$P^* / P_1$ (fitted kink)")
    middle.set_ylabel("rate in [1, 1.5] $P_1$ /\nrate in [0.5, 1] $P_1$")
    bottom.set_ylabel("rate / control's\n(same packing)")
    bottom.set_xticks(x, ["control" if g["n"] == 0 else str(g["n"]) for g in groups])
    bottom.set_xlabel("training cycles $n$ at $P_1$")
    top.legend(fontsize=8)
    bottom.legend(fontsize=7, ncol=2)
    top.set_title("memory read back (errors: bootstrap / s.e.m. over packings)", fontsize=9)
    return fig


def plot_zero_pressure_memory(results, summary: dict | None = None):
    """Contacts changed at P_1 and |ΔΦ(P_1)| from cycle to cycle (zero-pressure memory)."""
    _info(results)
    summary = summary or readout_summary(results)
    zero = summary.get("zero_pressure")
    if not zero:
        raise NothingToPlot("needs members trained for >= 2 cycles")
    fig = InlineFigure(figsize=(6, 6), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True)
    n = np.asarray(zero["n"])
    top.errorbar(n, zero["network_change"], yerr=zero["network_change_sem"], fmt="o-",
                 capsize=3, label="at $P_1$ (after recompression)")
    top.errorbar(n, zero["network_change_zero"], yerr=zero["network_change_zero_sem"],
                 fmt="s--", capsize=3, color="0.4", label="at the loop's end ($P \\approx 0$)")
    top.legend(fontsize=8)
    bottom.errorbar(n, np.abs(zero["delta_phi"]), yerr=zero["delta_phi_sem"], fmt="s-",
                    capsize=3, color="tab:red")
    top.set_ylabel("contacts changed\nsince cycle $n - 1$ (fraction)")
    bottom.set_ylabel("$|\\Phi_n(P_1) - \\Phi_{n-1}(P_1)|$")
    for ax in (top, bottom):
        ax.set_yscale("log")
    bottom.set_xlabel("cycle $n$ (each after a decompression to $P \\approx 0$)")
    top.set_title(f"zero-pressure memory: {zero['members']} packings", fontsize=9)
    return fig


def memory_figures(results) -> tuple:
    """``(name, draw)`` pairs of the memory figures ``results`` can give (one analysis
    shared between them); empty for an ordinary training run."""
    if not results.header.get("readout"):
        return ()
    summary = functools.lru_cache(maxsize=1)(lambda: readout_summary(results))
    return (("readout_rates", lambda: plot_readout_rates(results, summary())),
            ("readout_memory", lambda: plot_readout_memory(results, summary())),
            ("zero_pressure_memory", lambda: plot_zero_pressure_memory(results, summary())))
