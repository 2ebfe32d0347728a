"""The sweep's summary: per point the fitted laws, as a table (text, CSV) and the collapse.

Per point, from ``DIR/<point>/results.npz`` (fits of :mod:`jaxgran.analysis.fit`, ± the
standard deviation over bootstrap resamples of the members):

* θ, B and A_∞ of A_n = A_∞ + B n^−θ: the free three-parameter fit, or, when the point has
  a perturbed companion run in ``DIR/<point>/perturbed/`` (the acoustic perturbation of
  issue 14, which forces the packing to its asymptotic state), A_∞ measured as the mean
  A_n of its perturbed cycles and B, θ fitted to A_n − A_∞ with it held fixed
  (:mod:`jaxgran.analysis.asymptote`);
* b and a of X_n = a n^−b;
* the S_n plateau: S_n averaged over the last half of the cycles (n >= 2) per member, then
  over members.

The collapse figure draws (A_n − A_∞)/B and X_n/a against n for every point on one log-log
panel each: if the training law is universal the points fall on n^−θ and n^−b.
Reduced units: A_n and B are areas in the (Φ, P) plane (force/length), the ratios are
dimensionless.
"""

from __future__ import annotations

import csv
import math
import pathlib

import numpy as np

from jaxgran.analysis.asymptote import fit_with_a_inf, measured_a_inf, regular_area
from jaxgran.analysis.report import analyze
from jaxgran.results import Results

PERTURBED = "perturbed"  # a point's companion run, whose flat A_n is A_inf
UNITS = ("reduced units: length = small-disk diameter, mass = disk mass; A_n, B, A_inf in "
         "force/length (loop areas in the (Phi, P) plane); (A_n - A_inf)/B, X_n/a, S_n "
         "dimensionless; +- is the standard deviation over bootstrap resamples of members")
COLUMNS = ("point", "members", "n", "cycles", "theta", "theta_err", "B", "B_err", "A_inf",
           "A_inf_err", "A_inf_source", "b", "b_err", "a", "a_err", "S_plateau",
           "S_plateau_err", "not_converged")


def summarize(sweep, out, *, n_min: int = 1, n_boot: int = 200, seed: int = 0) -> dict:
    """The summary of the points found under ``out`` (a point not run yet is listed with
    ``missing``), and the curves of the collapse figure.

    Returns:
      A JSON-ready dict: ``sweep``, ``units``, ``n_min`` and ``points`` (one dict per point
      with the :data:`COLUMNS` and ``curves``: ``n``, ``area``, ``area_sem``,
      ``compaction``, ``compaction_sem``).
    """
    out = pathlib.Path(out)
    points = []
    for point in sweep.points:
        folder = out / point.name
        if not (folder / "results.npz").exists():
            points.append(dict(point=point.name, missing=True))
            continue
        points.append(point_summary(point.name, Results.load(folder), folder / PERTURBED,
                                    n_min=n_min, n_boot=n_boot, seed=seed))
    return dict(sweep=sweep.name, source=sweep.source, units=UNITS, n_min=n_min,
                points=points)


def point_summary(name: str, results: Results, companion, *, n_min=1, n_boot=200,
                  seed=0) -> dict:
    """One point's row (see :data:`COLUMNS`) and curves."""
    analysis = analyze(results, n_min=n_min, n_boot=n_boot, seed=seed)
    per, fits = analysis["cycles"], analysis["fits"]
    area, compaction = fits["area"], fits["compaction"]
    row = dict(point=name, members=results.members, n=results.header.get("n"),
               cycles=len(per["n"]), not_converged=results.header.get("not_converged"),
               A_inf_source="free fit")
    measured = companion_a_inf(companion)
    if measured is not None:
        row.update(A_inf=measured["a_inf"], A_inf_err=measured["sem"],
                   A_inf_source=f"measured ({companion})")
        area = fixed_offset_fit(regular_area(results), measured, n_min=n_min,
                                n_boot=n_boot, seed=seed)
    else:
        row.update(A_inf=_ok(area, "offset"), A_inf_err=_ok(area, "offset_err"))
    row.update(theta=_ok(area, "exponent"), theta_err=_ok(area, "exponent_err"),
               B=_ok(area, "amplitude"), B_err=_ok(area, "amplitude_err"),
               b=_ok(compaction, "exponent"), b_err=_ok(compaction, "exponent_err"),
               a=_ok(compaction, "amplitude"), a_err=_ok(compaction, "amplitude_err"))
    row["S_plateau"], row["S_plateau_err"] = slip_plateau(
        results.table.get("slip_normalised"), n_boot=n_boot, seed=seed)
    row["fit_notes"] = [f"{k}: {f.get('reason') or f.get('note')}"
                        for k, f in (("area", area), ("compaction", compaction))
                        if not f.get("ok") or f.get("note")]
    row["curves"] = dict(n=per["n"], area=per.get("area_mean"), area_sem=per.get("area_sem"),
                         compaction=per.get("compaction_mean"),
                         compaction_sem=per.get("compaction_sem"))
    return row


def companion_a_inf(companion) -> dict | None:
    """The measured A_inf of a point's perturbed companion run
    (:func:`jaxgran.analysis.asymptote.measured_a_inf`: the mean A_n of its perturbed
    cycles, ± the standard error over members); None when there is none.

    This is the sweep's hook for the acoustic perturbation (issue 14, part 1):
    ``jaxgran run PERTURBED.toml --out DIR/<point>/perturbed``, with ``[perturbation]``
    from cycle 1 on the point's configuration, gives the point its measured A_inf."""
    companion = pathlib.Path(companion)
    if not (companion / "results.npz").exists():
        return None
    return measured_a_inf(Results.load(companion))


def fixed_offset_fit(area, measured: dict, *, n_min=1, n_boot=200, seed=0) -> dict:
    """B and θ of A_n − A_inf = B n^−θ with the measured A_inf held fixed
    (:func:`jaxgran.analysis.asymptote.fit_with_a_inf`, bootstrap over members), in the
    keys of :func:`jaxgran.analysis.report.analyze`'s fits."""
    try:
        boot, _ = fit_with_a_inf(area, measured["a_inf"], measured["sem"], n_min=n_min,
                                 n_boot=n_boot, seed=seed)
    except ValueError as err:
        return dict(ok=False, reason=str(err))
    return dict(ok=bool(boot.fit.converged), exponent=boot.fit.exponent,
                exponent_err=boot.exponent_std, amplitude=boot.fit.amplitude,
                amplitude_err=boot.amplitude_std, offset=measured["a_inf"], note=boot.note,
                reason=boot.fit.message)


def slip_plateau(slip_normalised, *, n_boot=200, seed=0) -> tuple[float | None, float | None]:
    """The mean S_n over the last half of the cycles (n >= 2), ± bootstrap over members."""
    if slip_normalised is None:
        return None, None
    s = np.asarray(slip_normalised, float)
    cycles = s.shape[1]
    if cycles < 2:
        return None, None
    late = s[:, max(1, cycles // 2):]
    per_member = np.array([np.nanmean(m) if np.isfinite(m).any() else np.nan for m in late])
    per_member = per_member[np.isfinite(per_member)]
    if per_member.size == 0:
        return None, None
    if per_member.size < 2:
        return float(per_member.mean()), None
    draws = np.random.default_rng(seed).integers(0, per_member.size,
                                                 (n_boot, per_member.size))
    return float(per_member.mean()), float(per_member[draws].mean(1).std(ddof=1))


def _ok(fit: dict, key: str):
    return fit.get(key) if fit.get("ok") else None


def format_summary(summary: dict) -> str:
    """The summary table as text (one line per point) with its units."""
    lines = [f"sweep {summary['sweep']} ({summary['source']}), fits from n = "
             f"{summary['n_min']}", summary["units"], "",
             f"{'point':<32} {'M x N':>9} {'cyc':>4} {'theta':>15} {'B':>19} "
             f"{'A_inf':>19} {'b':>15} {'a':>19} {'S plateau':>17} {'n.c.':>5}"]
    for p in summary["points"]:
        if p.get("missing"):
            lines.append(f"{p['point']:<32} (not run yet)")
            continue
        lines.append(
            f"{p['point']:<32} {p['members']:>3} x {p['n']:<4} {p['cycles']:>4} "
            f"{_pm(p['theta'], p['theta_err'], '.3f'):>15} {_pm(p['B'], p['B_err'], '.2e'):>19} "
            f"{_pm(p['A_inf'], p['A_inf_err'], '.2e'):>19} {_pm(p['b'], p['b_err'], '.3f'):>15} "
            f"{_pm(p['a'], p['a_err'], '.2e'):>19} "
            f"{_pm(p['S_plateau'], p['S_plateau_err'], '.4f'):>17} {p['not_converged']:>5}")
    for p in summary["points"]:
        if not p.get("missing") and p["A_inf_source"] != "free fit":
            lines.append(f"{p['point']}: A_inf {p['A_inf_source']}")
        for note in p.get("fit_notes", []):
            lines.append(f"{p['point']}: {note}")
    return "\n".join(lines)


def write_summary_csv(summary: dict, file) -> None:
    """The table as CSV into the open text ``file`` (columns :data:`COLUMNS`, ``nan``
    for what is missing); the first line is a comment with the units."""
    file.write(f"# {summary['units']}\n")
    writer = csv.writer(file, lineterminator="\n")
    writer.writerow(COLUMNS)
    for p in summary["points"]:
        writer.writerow([_cell(p.get(c)) for c in COLUMNS])


def _cell(value):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "nan"
    return repr(value) if isinstance(value, float) else value


def _pm(value, err, fmt) -> str:
    if value is None:
        return "-"
    return f"{value:{fmt}}" if err is None else f"{value:{fmt}}+-{err:.2g}"


def write_summary(summary: dict, folder) -> list[pathlib.Path]:
    """Write ``summary.txt``, ``summary.csv``, ``summary.json`` and ``collapse.png`` into
    ``folder``; returns their paths."""
    import json

    from jaxgran.sweep.collapse import plot_collapse

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / name for name in ("summary.txt", "summary.csv", "summary.json",
                                        "collapse.png")]
    paths[0].write_text(format_summary(summary) + "\n", encoding="utf-8")
    with open(paths[1], "w", newline="", encoding="utf-8") as file:
        write_summary_csv(summary, file)
    paths[2].write_text(json.dumps(_finite(summary), indent=1, allow_nan=False)
                        + "\n", encoding="utf-8")
    plot_collapse(summary).savefig(paths[3], dpi=130)
    return paths


def _finite(value):
    """Plain JSON data: numpy scalars as Python numbers, NaN and infinities as None."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
