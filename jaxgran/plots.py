"""The seed paper's figures from a finished results file (matplotlib, host only).

Each figure has its own function, which returns a :class:`matplotlib.figure.Figure` drawn
without pyplot, so the global backend is never touched (a notebook's inline display and a
later ``plt.show()`` keep working):

* :func:`plot_loops` (``fig3_loops.png``): the succession of hysteresis loops of one member
  in the P–Φ plane, coloured by cycle (colour bar), compression solid, decompression dashed;
* :func:`plot_area` (``fig4_area.png``): A_n − A_∞ against n, log-log, with the fit
  A_∞ + B n^−θ and a dashed line of slope −1, the seed's (A_n itself when there is no fit);
* :func:`plot_compaction` (``fig5_compaction.png``): X_n = Φ_{n+1}(P_max) − Φ_n(P_max)
  against n, log-log, with the fit a n^−b and the seed's 1/n dashed (needs two cycles;
  X_n <= 0 cannot be shown);
* :func:`plot_slip` (``fig6_slip.png``): S_n = ΔE_f,n / ΔE_f,1 against n;
* :func:`plot_low_high` (``fig8_low_high.png``): the first and the last loops of one member
  side by side, each panel zoomed on its own Φ range (needs two cycles);
* :func:`plot_network` (``network.png``): the fraction of contacts that changed since the
  previous cycle (needs two cycles).

A figure that cannot be drawn raises :class:`NothingToPlot` with the reason; :func:`plot`
draws them all, skips those with a one-line note, and writes the files when given a
folder. Reduced units: length = small-disk diameter, mass = disk mass; P is a force per
length.

Example (in a notebook the returned :class:`Figures` shows every figure inline)::

    figures = plot(Results.load("out/quick"), member=2)
    figures["fig3_loops"]                  # one Figure
    figures.skipped                        # {name: why} for those not drawn
"""

from __future__ import annotations

import base64
import html
import io
import pathlib

import numpy as np
from matplotlib import cm, colormaps, colors, ticker
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

__all__ = ["Figures", "InlineFigure", "NothingToPlot", "plot", "plot_area",
           "plot_compaction", "plot_loops", "plot_low_high", "plot_network", "plot_slip"]

BLUE, RED = "tab:blue", "tab:red"
CYCLE_MAP = "viridis"


class NothingToPlot(ValueError):
    """The results hold nothing this figure can show (too few cycles, no positive data)."""


class InlineFigure(Figure):
    """A Figure that shows itself in a notebook (``_repr_png_``) even where pyplot's inline
    backend was never set up."""

    def _repr_png_(self) -> bytes:
        buffer = io.BytesIO()
        self.savefig(buffer, format="png", dpi=100)
        return buffer.getvalue()


class Figures(dict):
    """The figures of :func:`plot` by name (``"fig3_loops"``, ...), with ``skipped``
    (name -> the reason it was not drawn) and ``paths`` (the files written, if any)."""

    def __init__(self):
        super().__init__()
        self.skipped: dict[str, str] = {}
        self.paths: list[pathlib.Path] = []

    def notes(self) -> list[str]:
        """One line per skipped figure."""
        return [f"skipped {name}: {why}" for name, why in self.skipped.items()]

    def _repr_html_(self) -> str:
        parts = [f'<img src="data:image/png;base64,'
                 f'{base64.b64encode(fig._repr_png_()).decode()}" alt="{name}"/>'
                 for name, fig in self.items()]
        parts += [f"<p>{html.escape(note)}</p>" for note in self.notes()]
        return "\n".join(parts)


def plot(results, folder=None, analysis: dict | None = None, *, member: int = 0,
         dpi: int = 130) -> Figures:
    """Draw every figure of ``results``; write them as PNG into ``folder`` if given (a
    readout run's are those of :func:`jaxgran.plots_memory.memory_figures`).

    Args:
      results: a :class:`~jaxgran.results.Results`.
      folder: where to write ``<name>.png`` (created if needed); None writes nothing.
      analysis: the output of :func:`~jaxgran.analysis.report.analyze` (computed if None).
      member: the member whose loops Fig. 3 and Fig. 8 show.
      dpi: resolution of the files.

    Returns:
      :class:`Figures` (a dict name -> Figure, with ``skipped`` and ``paths``).
    """
    from jaxgran.analysis.report import analyze
    from jaxgran.plots_memory import memory_figures  # it imports this module

    _check_member(results, member)
    analysis = analysis or analyze(results)
    figures = Figures()
    # a readout run has its own figures (jaxgran.plots_memory), no training loops
    for name, draw in memory_figures(results) or (
                       ("fig3_loops", lambda: plot_loops(results, member=member)),
                       ("fig4_area", lambda: plot_area(results, analysis)),
                       ("fig5_compaction", lambda: plot_compaction(results, analysis)),
                       ("fig6_slip", lambda: plot_slip(results, analysis)),
                       ("fig8_low_high", lambda: plot_low_high(results, member=member)),
                       ("network", lambda: plot_network(results, analysis))):
        try:
            figures[name] = draw()
        except NothingToPlot as why:
            figures.skipped[name] = str(why)
    if folder is not None:
        folder = pathlib.Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name, fig in figures.items():
            fig.savefig(folder / f"{name}.png", dpi=dpi)
            figures.paths.append(folder / f"{name}.png")
    return figures


def _arr(values) -> np.ndarray:
    """A per-cycle list from :func:`analyze` (None for missing) as a float array."""
    return np.array([np.nan if v is None else v for v in values], float)


def _figure(**kw) -> Figure:
    return InlineFigure(figsize=kw.pop("figsize", (6, 4.5)), layout="constrained", **kw)


def _title(results) -> str:
    h = results.header
    mu = h["config"]["contact"]["mu"]
    return f"{h['config']['run']['name']}: {h['members']} x {h['n']} disks, $\\mu$ = {mu:g}"


def _check_member(results, member):
    if not 0 <= member < results.members:
        raise ValueError(f"member {member} does not exist: the run has {results.members} "
                         f"members (0 .. {results.members - 1})")


def _analysis(results, analysis):
    if analysis is not None:
        return analysis
    from jaxgran.analysis.report import analyze

    return analyze(results)


def _cycle_curves(rows, member, cycle):
    """(phi, P) of the compression and decompression legs of cycle ``cycle`` (from 1, as
    the rows), starting from the state the cycle starts in."""
    sel = rows["member"] == member
    cyc, leg = rows["cycle"][sel], rows["leg"][sel]
    phi, p = rows["phi"][sel], rows["pressure"][sel]
    idx = np.flatnonzero(cyc == cycle)
    if cycle == 1:
        idx = idx[1:]  # row 0 is the relaxed start, prepended below
    if idx.size == 0:
        return None
    start = idx[0] - 1
    comp = np.concatenate([[start], idx[leg[idx] == 0]])
    dec = idx[leg[idx] == 1]
    if comp.size > 1:
        dec = np.concatenate([[comp[-1]], dec])
    return (phi[comp], p[comp]), (phi[dec], p[dec])


def _draw_loops(ax, results, member, cycles, colour) -> np.ndarray:
    """Draw the loops of ``cycles`` (n from 1) in ``colour(n)``; returns their loaded Φ."""
    p_max = results.header["config"]["protocol"]["p_max"]
    loaded = []
    for n in cycles:
        curves = _cycle_curves(results.rows, member, n)
        if curves is None:
            continue
        for (phi, p), style in zip(curves, ("-", "--")):
            ax.plot(phi, p, style, marker="o", color=colour(n), ms=2.5, lw=0.8)
            loaded.append(phi[p > 1e-3 * p_max])
    return np.concatenate(loaded) if loaded else np.zeros(0)


def _zoom(ax, phi):
    """Limit Φ to the loaded part of the loops drawn (the loose start of cycle 1 would
    squash them); the full range is in the rows."""
    if phi.size > 1 and np.ptp(phi) > 0:
        pad = 0.08 * np.ptp(phi)
        ax.set_xlim(phi.min() - pad, phi.max() + pad)


def _leg_legend(ax, **kw):
    handles = [Line2D([], [], color="k", ls="-", lw=0.8, label="compression"),
               Line2D([], [], color="k", ls="--", lw=0.8, label="decompression")]
    return ax.legend(handles=handles, fontsize=8, **kw)


def plot_loops(results, *, member: int = 0) -> Figure:
    """Fig. 3: every loop of ``member`` in the P–Φ plane, coloured by cycle."""
    _check_member(results, member)
    cycles = results.cycles_done
    if cycles < 1:
        raise NothingToPlot("no finished cycle")
    norm, cmap = colors.Normalize(1, max(cycles, 2)), colormaps[CYCLE_MAP]
    fig = _figure()
    ax = fig.subplots()
    _zoom(ax, _draw_loops(ax, results, member, range(1, cycles + 1), lambda n: cmap(norm(n))))
    if cycles > 1:  # one loop needs no colour scale
        bar = fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="cycle $n$")
        bar.locator = ticker.MaxNLocator(integer=True)
        bar.update_ticks()
    _leg_legend(ax)
    ax.set_xlabel(r"packing fraction $\Phi$")
    ax.set_ylabel(r"pressure $P$ [force/length, reduced units]")
    which = f"cycles 1-{cycles}" if cycles > 1 else "cycle 1"
    ax.set_title(f"{_title(results)}\nmember {member}, {which} (Fig. 3)", fontsize=9)
    return fig


def integer_n_axis(ax, n):
    """Log x axis over the cycles ``n`` with plain integer labels (1, 2, 5, 10, ...),
    never the "2x10^0" of matplotlib's minor log labels."""
    ax.set_xscale("log")
    ax.set_xlim(0.8 * np.nanmin(n), 1.25 * np.nanmax(n))
    ax.xaxis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(ticker.FuncFormatter(
        lambda v, _: f"{v:.0f}" if v >= 1 and abs(v - round(v)) < 1e-6 else ""))
    ax.xaxis.set_minor_formatter(ticker.NullFormatter())
    ax.set_xlabel("cycle $n$")


def _positive(n, mean, sem, what):
    """The points that a log y axis can show; NothingToPlot if there are none."""
    ok = np.isfinite(mean) & (mean > 0)
    if not ok.any():
        raise NothingToPlot(f"no positive {what} to draw on log axes")
    return ok, n[ok], mean[ok], np.where(np.isfinite(sem), sem, 0.0)[ok]


def plot_area(results, analysis: dict | None = None) -> Figure:
    """Fig. 4: A_n - A_inf against n (log-log) with the fit; A_n alone without a fit."""
    analysis = _analysis(results, analysis)
    per = analysis["cycles"]
    n, fit = _arr(per["n"]), analysis["fits"].get("area") or {}
    fitted = bool(fit.get("ok"))
    a_inf = fit["offset"] if fitted else 0.0
    label = r"$A_n - A_\infty$" if fitted else r"$A_n$"
    ok, n_ok, y, err = _positive(n, _arr(per["area_mean"]) - a_inf, _arr(per["area_sem"]),
                                 label)
    fig = _figure()
    ax = fig.subplots()
    data = "(data)" if fitted else f"(no fit: {fit.get('reason', 'too few cycles')})"
    ax.errorbar(n_ok, y, yerr=err, fmt="ko", ms=4, capsize=2, label=f"{label} {data}")
    if fitted:
        grid = np.geomspace(n_ok.min(), n_ok.max(), 100)
        ax.plot(grid, fit["amplitude"] * grid ** -fit["exponent"], "r-",
                label=(f"fit: {fit['amplitude']:.3g} $n^{{-{fit['exponent']:.3f}}}$, "
                       f"$\\theta$ = {_pm(fit)}\n$A_\\infty$ = {a_inf:.3g}"))
        _seed_slope(ax, grid, fit, "the seed: $\\theta$ = 1.03 at $\\mu$ = 0.1, 1.005 at 0.3")
    ax.set_yscale("log")
    ax.set_ylabel(label + r" [force/length]")
    return _finish_n_plot(ax, fig, results, n_ok,
                          "loop area, ensemble mean $\\pm$ s.e.m. (Fig. 4)",
                          hidden=np.sum(~ok & np.isfinite(_arr(per["area_mean"]))))


def _seed_slope(ax, grid, fit, seed):
    """A dashed 1/n line through the fit at the middle (geometric) of ``grid``: the slope
    the seed reports, drawn to compare with the fitted one."""
    middle = np.sqrt(grid[0] * grid[-1])
    at = fit["amplitude"] * middle ** -fit["exponent"]
    ax.plot(grid, at * middle / grid, "--", color="0.5", lw=1, label=f"slope $-1$ ({seed})")


def _pm(fit) -> str:
    err = fit.get("exponent_err")
    return (f"{fit['exponent']:.3f}" if err is None
            else f"{fit['exponent']:.3f} $\\pm$ {err:.3f}")


def _finish_n_plot(ax, fig, results, n, what, hidden=0):
    integer_n_axis(ax, n)
    note = f", {hidden} values <= 0 not shown" if hidden else ""
    ax.set_title(f"{_title(results)}\n{what}{note}", fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return fig


def plot_compaction(results, analysis: dict | None = None) -> Figure:
    """Fig. 5: X_n against n (log-log) with the fit a n^-b."""
    analysis = _analysis(results, analysis)
    per = analysis["cycles"]
    if results.cycles_done < 2:
        raise NothingToPlot("X_n = Phi_(n+1)(P_max) - Phi_n(P_max) needs at least 2 cycles, "
                            f"the run has {results.cycles_done}")
    n, mean = _arr(per["n"]), _arr(per["compaction_mean"])
    ok, n_ok, y, err = _positive(n, mean, _arr(per["compaction_sem"]), "X_n")
    fig = _figure()
    ax = fig.subplots()
    ax.errorbar(n_ok, y, yerr=err, fmt="ko", ms=4, capsize=2, label=r"$X_n$ (data)")
    fit = analysis["fits"].get("compaction") or {}
    if fit.get("ok"):
        grid = np.geomspace(1, n_ok.max(), 100)
        ax.plot(grid, fit["amplitude"] * grid ** -fit["exponent"], "b-",
                label=(f"fit: {fit['amplitude']:.3g} $n^{{-{fit['exponent']:.3f}}}$, "
                       f"b = {_pm(fit)}"))
        _seed_slope(ax, grid, fit, "the seed: b = 1.02")
    ax.set_yscale("log")
    ax.set_ylabel(r"$X_n = \Phi_{n+1}(P_{max}) - \Phi_n(P_{max})$")
    return _finish_n_plot(ax, fig, results, n_ok, "compaction per cycle (Fig. 5)",
                          hidden=np.sum(~ok & np.isfinite(mean)))


def plot_slip(results, analysis: dict | None = None) -> Figure:
    """Fig. 6: S_n = dE_f,n / dE_f,1 against n (log n)."""
    per = _analysis(results, analysis)["cycles"]
    n, s = _arr(per["n"]), _arr(per["slip_normalised_mean"])
    ok = np.isfinite(s)
    if not ok.any():
        raise NothingToPlot("no finite S_n (no slip dissipation in cycle 1)")
    fig = _figure()
    ax = fig.subplots()
    ax.errorbar(n[ok], s[ok], yerr=np.nan_to_num(_arr(per["slip_normalised_sem"])[ok]),
                fmt="ko-", ms=4, capsize=2, lw=0.8)
    ax.set_ylabel(r"$S_n = \Delta E_{f,n} / \Delta E_{f,1}$")
    return _finish_n_plot(ax, fig, results, n[ok],
                          "frictional slip dissipation per cycle (Fig. 6)")


def plot_low_high(results, *, member: int = 0) -> Figure:
    """Fig. 8: the first k and the last k loops of ``member`` (k <= 3), each panel on its
    own Φ range, a legend per panel."""
    _check_member(results, member)
    cycles = results.cycles_done
    if cycles < 2:
        raise NothingToPlot(f"low- against high-order loops need at least 2 cycles, the run "
                            f"has {cycles}")
    k = max(1, min(3, cycles // 2))
    fig = _figure(figsize=(10, 4.2))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, chosen, label, cmap in ((axes[0], range(1, k + 1), "low-order",
                                     colormaps["Blues"]),
                                    (axes[1], range(cycles - k + 1, cycles + 1), "high-order",
                                     colormaps["Reds"])):
        shade = {n: cmap(0.45 + 0.55 * i / max(k - 1, 1)) for i, n in enumerate(chosen)}
        _zoom(ax, _draw_loops(ax, results, member, chosen, shade.get))
        handles = [Line2D([], [], color=shade[n], marker="o", ms=3, lw=0.8,
                          label=f"n = {n}") for n in chosen]
        ax.add_artist(ax.legend(handles=handles, fontsize=8, loc="upper left"))
        _leg_legend(ax, loc="lower right")
        ax.set_xlabel(r"packing fraction $\Phi$")
        ax.set_title(f"{label} loops (cycles {chosen.start}-{chosen.stop - 1})", fontsize=9)
    axes[0].set_ylabel(r"pressure $P$ [force/length]")
    fig.suptitle(f"{_title(results)}, member {member} (Fig. 8)", fontsize=9)
    return fig


def plot_network(results, analysis: dict | None = None) -> Figure:
    """The fraction of contacts changed since the previous cycle, at P_max and at P ~ 0."""
    per = _analysis(results, analysis)["cycles"]
    n = _arr(per["n"])
    if n.size < 2:
        raise NothingToPlot(f"network change needs at least 2 cycles, the run has {n.size}")
    fig = _figure()
    ax = fig.subplots()
    for key, label, colour in (("network_change_pmax", r"at $P_{max}$", BLUE),
                               ("network_change_end", r"at $P \approx 0$", RED)):
        ax.errorbar(n[1:], _arr(per[f"{key}_mean"])[1:],
                    yerr=np.nan_to_num(_arr(per[f"{key}_sem"])[1:]), fmt="o-",
                    color=colour, ms=4, capsize=2, lw=0.8, label=label)
    ax.set_ylabel(r"contacts changed since cycle $n-1$, $|A \triangle B| / |A \cup B|$")
    return _finish_n_plot(ax, fig, results, n[1:], "contact-network change")
