"""``analyze(results)``: per-cycle ensemble statistics and the seed's power-law fits.

Runs on a finished (or checkpointed) results file without re-simulating. Per cycle n: the
ensemble mean and standard error of A_n, Φ_n(P_max), X_n, S_n, the loop's start and end Φ
and the contact-network change. Fits (bootstrap over members, see
:mod:`jaxgran.analysis.fit`): A_n = A_∞ + B n^−θ and X_n = a n^−b. A fit needs at least
four (A_n) or three (X_n) cycles; otherwise it is reported as not done, with the reason.
"""

from __future__ import annotations

import math

import numpy as np

from jaxgran.analysis.fit import fit_compaction, fit_loop_areas

PER_CYCLE = ("area", "phi_max", "compaction", "slip", "slip_normalised", "phi_start",
             "phi_end", "network_change_pmax", "network_change_end", "p_landed")


def _stats(values: np.ndarray):
    count = np.sum(np.isfinite(values), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(values, axis=0)
            std = np.nanstd(values, axis=0, ddof=1) if values.shape[0] > 1 else np.full(
                values.shape[1], np.nan)
    return mean, std / np.sqrt(np.maximum(count, 1))


def _fit_dict(boot, needed: int, cycles: int) -> dict:
    if boot is None:
        return dict(ok=False, reason=f"needs >= {needed} cycles, have {cycles}")
    f = boot.fit
    err = boot.exponent_std if math.isfinite(boot.exponent_std) else f.exponent_error
    return dict(ok=bool(f.converged), amplitude=f.amplitude, exponent=f.exponent,
                offset=f.offset, exponent_err=float(err),
                exponent_interval=list(boot.exponent_interval),
                amplitude_err=float(boot.amplitude_std), offset_err=float(boot.offset_std),
                n_boot=boot.n_boot, failed=boot.n_failed, weighting=f.weighting,
                chi2=f.chi2, dof=f.dof, n_used=f.n_used, note=boot.note,
                reason="" if f.converged else f.message)


def analyze(results, *, n_min: int = 1, n_boot: int = 200, seed: int = 0) -> dict:
    """Per-cycle table (ensemble mean, s.e.m.) and fits of a :class:`Results`.

    Returns:
      A JSON-ready dict: ``run`` (name, members, N, μ, P_max, cycles, relaxations not
      converged), ``cycles`` (``n`` and ``<field>_mean`` / ``<field>_sem`` lists) and
      ``fits`` (``area``: A_∞ + B n^−θ, ``compaction``: a n^−b, each with exponent ± error).
    """
    table, h = results.table, results.header
    cycles = int(table["area"].shape[1]) if "area" in table else 0
    per = {"n": list(range(1, cycles + 1))}
    for key in PER_CYCLE:
        if key not in table:
            continue
        mean, sem = _stats(np.asarray(table[key], float))
        per[f"{key}_mean"] = mean.tolist()
        per[f"{key}_sem"] = sem.tolist()
    usable = cycles - (n_min - 1)
    area = fit_loop_areas(table["area"], n_boot=n_boot, seed=seed,
                          n_min=n_min) if usable >= 4 else None
    # X_n exists for n = 1 .. cycles - 1
    compaction = fit_compaction(table["compaction"], n_boot=n_boot, seed=seed,
                                n_min=n_min) if usable - 1 >= 3 else None
    fits = dict(area=_fit_dict(area, 4 + n_min - 1, cycles),
                compaction=_fit_dict(compaction, 4 + n_min - 1, cycles))
    config = h.get("config", {})
    run = dict(name=config.get("run", {}).get("name"), members=h.get("members"), n=h.get("n"),
               mu=config.get("contact", {}).get("mu"),
               p_max=config.get("protocol", {}).get("p_max"), cycles=cycles,
               complete=h.get("complete"), relaxations=h.get("relaxations"),
               not_converged=h.get("not_converged"), wall_time_s=h.get("wall_time_s"),
               units=h.get("units"), n_min=n_min)
    return _finite(dict(run=run, cycles=per, fits=fits))


def _finite(value):
    """NaN and infinities as None, so that the JSON output is standard."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _num(value, fmt):
    return "nan" if value is None else format(value, fmt)


def format_report(analysis: dict) -> str:
    """The per-cycle table and the fits as text."""
    r, per, fits = analysis["run"], analysis["cycles"], analysis["fits"]
    lines = [f"run {r['name']}: {r['members']} x {r['n']} disks, mu = {r['mu']}, "
             f"P_max = {r['p_max']}, {r['cycles']} cycles"
             + ("" if r.get("complete") else " (unfinished)")
             + f"; {r['not_converged']} of {r['relaxations']} relaxations not converged",
             "units: reduced (length = small-disk diameter, mass = disk mass; P in "
             "force/length)", "",
             "    n        A_n     +-sem   Phi_n(Pmax)         X_n       S_n   Phi_start"
             "     Phi_end  dNet(Pmax)  dNet(P~0)"]
    for i, n in enumerate(per["n"]):
        def g(key, fmt, i=i):
            values = per.get(f"{key}_mean")
            return _num(values[i] if values else None, fmt)
        lines.append(f"{n:5d} {g('area', '10.4e')} {_num(per['area_sem'][i], '8.1e')} "
                     f"{g('phi_max', '13.6f')} {g('compaction', '11.3e')} "
                     f"{g('slip_normalised', '9.4f')} {g('phi_start', '11.6f')} "
                     f"{g('phi_end', '11.6f')} {g('network_change_pmax', '11.4f')} "
                     f"{g('network_change_end', '10.4f')}")
    lines.append("")
    for key, label, symbol in (("area", "A_n = A_inf + B n^-theta", "theta"),
                               ("compaction", "X_n = a n^-b", "b")):
        f = fits[key]
        if not f.get("ok"):
            lines.append(f"fit {label}: not done ({f.get('reason')})")
            continue
        extra = (f", A_inf = {_num(f['offset'], '.4g')} +- {_num(f['offset_err'], '.2g')}"
                 if key == "area" else "")
        lines.append(f"fit {label}: {symbol} = {_num(f['exponent'], '.4f')} +- "
                     f"{_num(f['exponent_err'], '.4f')} (bootstrap over members, "
                     f"{f['n_boot']} resamples), amplitude = {_num(f['amplitude'], '.4g')}"
                     f"{extra}")
    return "\n".join(lines)
