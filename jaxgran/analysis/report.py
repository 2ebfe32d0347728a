"""``analyze(results)``: per-cycle ensemble statistics and the seed's power-law fits.

Runs on a finished (or checkpointed) results file without re-simulating. Per cycle n: the
ensemble mean and standard error of A_n, Φ_n(P_max), X_n, S_n, the loop's start and end Φ
and the contact-network change. Fits (bootstrap over members, see
:mod:`jaxgran.analysis.fit`): A_n = A_∞ + B n^−θ and X_n = a n^−b. A fit needs at least
four (A_n) or three (X_n) cycles; otherwise it is reported as not done, with the reason.

:func:`cycle_summary` is the per-cycle table alone (numpy, no fit), which the CSV export
(:func:`write_csv`, ``jaxgran analyze DIR --csv``) and the :class:`~jaxgran.results.Results`
displays show. :func:`format_report` says where a fit is weak: few degrees of freedom, an
error as large as the value, resamples that failed, one member (no bootstrap), and cycle 1
(the loose start's compaction) inside the fit.
"""

from __future__ import annotations

import csv
import math

import numpy as np

from jaxgran.analysis.fit import fit_compaction, fit_loop_areas
from jaxgran.analysis.members import member_compaction_exponents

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
    if math.isfinite(boot.exponent_std):
        err, source = boot.exponent_std, "bootstrap"
    else:  # one member, or too few converged resamples: the fit's own standard error
        err, source = f.exponent_error, "gauss-newton"
    return dict(ok=bool(f.converged), amplitude=f.amplitude, exponent=f.exponent,
                offset=f.offset, exponent_err=float(err), error_source=source,
                exponent_interval=list(boot.exponent_interval),
                amplitude_err=float(boot.amplitude_std), offset_err=float(boot.offset_std),
                n_boot=boot.n_boot, failed=boot.n_failed, weighting=f.weighting,
                chi2=f.chi2, dof=f.dof, n_used=f.n_used, members=boot.members,
                note=boot.note, reason="" if f.converged else f.message)


def cycle_summary(results) -> dict:
    """The per-cycle table of a :class:`Results`: ensemble mean and standard error of the
    mean over members (NaN with one member), no fit.

    Returns:
      A JSON-ready dict: ``n`` (cycle numbers from 1) and ``<field>_mean`` /
      ``<field>_sem`` lists for every field of :data:`PER_CYCLE` in the results (None for
      missing values).
    """
    table = results.table
    cycles = int(table["area"].shape[1]) if "area" in table else 0
    per = {"n": list(range(1, cycles + 1))}
    for key in PER_CYCLE:
        if key not in table:
            continue
        mean, sem = _stats(np.asarray(table[key], float))
        per[f"{key}_mean"] = mean.tolist()
        per[f"{key}_sem"] = sem.tolist()
    return _finite(per)


def write_csv(cycles: dict, file) -> None:
    """Write a :func:`cycle_summary` (or ``analyze(...)["cycles"]``) as CSV to the open
    text ``file``: a header row (``n``, ``area_mean``, ``area_sem``, ...), one row per
    cycle, ``nan`` for missing values."""
    columns = list(cycles)
    writer = csv.writer(file, lineterminator="\n")
    writer.writerow(columns)
    for values in zip(*(cycles[c] for c in columns)):
        writer.writerow(["nan" if v is None else repr(v) for v in values])


def analyze(results, *, n_min: int = 1, n_boot: int = 200, seed: int = 0,
            a_inf: dict | None = None) -> dict:
    """Per-cycle table (ensemble mean, s.e.m.) and fits of a :class:`Results`.

    Args:
      a_inf: a measured A_∞ (:func:`jaxgran.analysis.asymptote.a_inf_of`: ``a_inf``,
        ``sem``, ``source``): then ``fits["area_fixed"]`` is A_n − A_∞ = B n^−θ with it held.

    Returns:
      A JSON-ready dict: ``run`` (name, members, N, μ, P_max, cycles, relaxations not
      converged), ``cycles`` (``n`` and ``<field>_mean`` / ``<field>_sem`` lists) and
      ``fits`` (``area``: A_∞ + B n^−θ, ``compaction``: a n^−b, each with exponent ± error;
      ``area_fixed`` with ``a_inf``).
    """
    table, h = results.table, results.header
    per = cycle_summary(results)
    cycles = len(per["n"])
    usable = cycles - (n_min - 1)
    area = fit_loop_areas(table["area"], n_boot=n_boot, seed=seed,
                          n_min=n_min) if usable >= 4 else None
    # X_n exists for n = 1 .. cycles - 1
    compaction = fit_compaction(table["compaction"], n_boot=n_boot, seed=seed,
                                n_min=n_min) if usable - 1 >= 3 else None
    fits = dict(area=_fit_dict(area, 4 + n_min - 1, cycles),
                compaction=_fit_dict(compaction, 4 + n_min - 1, cycles))
    if "compaction" in table:  # a table of one cycle (a readout's control) has no X_n
        fits["compaction_members"] = member_compaction_exponents(table["compaction"],
                                                                 n_min=n_min)
    if a_inf is not None:
        from jaxgran.analysis.asymptote import a_inf_margin, fit_with_a_inf, regular_area

        regular = regular_area(results)  # a run perturbed later: its regular cycles only
        fixed, shifted = (fit_with_a_inf(regular, a_inf["a_inf"], a_inf["sem"],
                                         n_min=n_min, n_boot=n_boot, seed=seed)
                          if regular.shape[1] - (n_min - 1) >= 3 else (None, {}))
        fits["area_fixed"] = dict(_fit_dict(fixed, 3 + n_min - 1, regular.shape[1]),
                                  a_inf=a_inf, **shifted)
        if regular.shape[1] - (n_min - 1) >= 1:
            fits["area_fixed"]["margin"] = a_inf_margin(regular, a_inf["a_inf"],
                                                        a_inf["sem"], n_min=n_min)
    from jaxgran.analysis.asymptote import measured_a_inf, perturbed_cycles

    if perturbed_cycles(results).size - (n_min - 1) >= 2:  # a perturbed run: A_inf itself
        fits["a_inf_measured"] = measured_a_inf(results, skip=max(
            0, n_min - 1 - int(perturbed_cycles(results)[0])))
    config = h.get("config", {})
    run = dict(name=config.get("run", {}).get("name"), members=h.get("members"), n=h.get("n"),
               mu=config.get("contact", {}).get("mu"),
               p_max=config.get("protocol", {}).get("p_max"), cycles=cycles,
               complete=h.get("complete"), relaxations=h.get("relaxations"),
               not_converged=h.get("not_converged"), wall_time_s=h.get("wall_time_s"),
               units=h.get("units"), n_min=n_min)
    run["not_converged_at"] = not_converged_at(results.rows)
    return _finite(dict(run=run, cycles=per, fits=fits))


#: how many non-converged relaxations :func:`not_converged_at` lists
LIST_AT_MOST = 20


def not_converged_at(rows: dict) -> list[dict]:
    """Where the relaxations that did not converge were: member, cycle, leg (compress or
    decompress), P and the status name, in row order, at most :data:`LIST_AT_MOST`."""
    from jaxgran import status as st
    from jaxgran.progress import LEGS

    if "status" not in rows:
        return []
    where = np.flatnonzero(np.asarray(rows["status"]) != st.CONVERGED)[:LIST_AT_MOST]
    return [dict(member=int(rows["member"][i]), cycle=int(rows["cycle"][i]),
                 leg=LEGS[int(rows["leg"][i])] if 0 <= int(rows["leg"][i]) < len(LEGS)
                 else int(rows["leg"][i]), pressure=float(rows["pressure"][i]),
                 status=st.NAMES.get(int(rows["status"][i]), str(int(rows["status"][i]))))
            for i in where]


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
    """``value`` formatted with ``fmt``; missing values as ``nan`` in the same width."""
    return format(math.nan if value is None else value, fmt)


def _fit_lines(key: str, label: str, symbol: str, f: dict) -> list[str]:
    if not f.get("ok"):
        return [f"fit {label}: not done ({f.get('reason')})"]
    extra = (f", A_inf = {_num(f['offset'], '.4g')} +- {_num(f['offset_err'], '.2g')}"
             if key == "area" and f.get("error_source") == "bootstrap" else
             f", A_inf = {_num(f['offset'], '.4g')}" if key == "area" else "")
    if f.get("error_source") == "bootstrap":
        error = (f" +- {_num(f['exponent_err'], '.4f')} (bootstrap over {f['members']} "
                 f"members, {f['n_boot'] - f['failed']} of {f['n_boot']} resamples)")
    elif f.get("exponent_err") is not None:
        error = (f" +- {_num(f['exponent_err'], '.4f')} (the fit's Gauss-Newton standard "
                 f"error, not a bootstrap: {f['members']} member"
                 f"{'' if f['members'] == 1 else 's'})")
    else:
        error = " (no error available)"
    lines = [f"fit {label}: {symbol} = {_num(f['exponent'], '.4f')}{error}, amplitude = "
             f"{_num(f['amplitude'], '.4g')}{extra}; {f['n_used']} points, "
             f"{f['dof']} degree{'' if f['dof'] == 1 else 's'} of freedom"]
    params = f["n_used"] - f["dof"]
    if f["dof"] < 3:
        lines.append(f"  warning: {f['n_used']} points for {params} parameters leave "
                     f"{f['dof']} degree{'' if f['dof'] == 1 else 's'} of freedom: "
                     f"{symbol} is hardly constrained; run more cycles")
    err = f.get("exponent_err")
    if err is not None and f["exponent"] is not None and err >= abs(f["exponent"]):
        lines.append(f"  warning: the error on {symbol} is as large as {symbol} itself: "
                     f"{symbol} is not determined by these data")
    if f.get("note"):
        lines.append(f"  note: {f['note']}")
    return lines


# the text table's column titles and widths (the row format below follows them)
_COLUMNS = (("n", 5), ("A_n", 10), ("+-sem", 8), ("Phi_n(Pmax)", 13), ("X_n", 11), ("S_n", 9),
            ("Phi_start", 11), ("Phi_end", 11), ("dNet(Pmax)", 11), ("dNet(P~0)", 10))


def format_report(analysis: dict) -> str:
    """The per-cycle table and the fits as text, with warnings where a fit is weak."""
    r, per, fits = analysis["run"], analysis["cycles"], analysis["fits"]
    lines = [f"run {r['name']}: {r['members']} x {r['n']} disks, mu = {r['mu']}, "
             f"P_max = {r['p_max']}, {r['cycles']} cycles"
             + ("" if r.get("complete") else " (unfinished)")
             + f"; {r['not_converged']} of {r['relaxations']} relaxations not converged",
             "units: reduced (length = small-disk diameter, mass = disk mass; P in "
             "force/length); ensemble means" + (", +-sem over members" if r["members"] != 1
                                                 else " (one member: no sem)"), "",
             " ".join(title.rjust(width) for title, width in _COLUMNS)]
    at = r.get("not_converged_at") or []
    if at:
        lines[1:1] = ["not converged: " + "; ".join(
            f"member {w['member']}, cycle {w['cycle']}, {w['leg']} at P = {w['pressure']:.3g} "
            f"({w['status']})" for w in at)
            + (f" (the first {len(at)})" if len(at) < (r.get("not_converged") or 0) else "")]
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
        lines += _fit_lines(key, label, symbol, fits[key])
    m = fits.get("compaction_members")
    if m and m["median"] is not None and r["members"] != 1:
        b = [v for v in m["b"] if v is not None]
        lines.append(f"per member, X_n = a n^-b (a line through log X_n, n = {m['n_min']}.."
                     f"{m['n_max']}, X_n > 0): b median {m['median']:.2f}, quartiles "
                     f"{m['q25']:.2f}..{m['q75']:.2f}, range {m['min']:.2f}..{m['max']:.2f}; "
                     f"{sum(v >= 0.8 for v in b)} of {len(b)} members with b >= 0.8")
    if "a_inf_measured" in fits:
        m = fits["a_inf_measured"]
        # the slope needs 3 perturbed cycles: before, NaN (None once JSON-ready)
        known = all(v is not None and v == v for v in (m["slope"], m["slope_err"]))
        flat = abs(m["slope"]) <= 2 * m["slope_err"] if known else None
        lines.append(f"A_inf measured (perturbed cycles {m['cycles'][0]}-{m['cycles'][-1]}, "
                     f"{m['members']} members): {m['a_inf']:.4g} +- {m['sem']:.2g} (sem); "
                     f"slope dA_n/dn = {_num(m['slope'], '.2g')} +- "
                     f"{_num(m['slope_err'], '.2g')}"
                     + ("" if flat is None else " (flat within 2 sigma)" if flat
                        else " (NOT flat: memory not erased, or a transient)"))
    if "area_fixed" in fits:
        f = fits["area_fixed"]
        a = f["a_inf"]
        lines += _fit_lines("area_fixed", f"A_n - A_inf = B n^-theta with A_inf = "
                            f"{a['a_inf']:.4g} +- {a['sem']:.2g} measured ({a['source']})",
                            "theta", f)
        if f.get("ok") and a["sem"] > 0:
            lines.append(f"  theta at A_inf -+ its sem: {_num(f.get('theta_low'), '.4f')} .. "
                         f"{_num(f.get('theta_high'), '.4f')}")
        g = f.get("margin")
        if g is not None:
            lines.append(
                f"  A_inf against the trained loops: <A_n> > A_inf in {g['above']} of "
                f"{g['cycles']} fitted cycles; the last {g['last']} cycles' <A_n> = "
                f"{g['last_mean']:.4g} +- {g['last_sem']:.2g}, {_num(g['sigma'], '.1f')} sigma "
                f"above A_inf" + ("" if g["below"] else
                                  " (NOT below the trained loops: A_n - A_inf is noise at "
                                  "the late cycles and theta measures nothing; the "
                                  "perturbed loops must level off below the trained ones)"))
    if r.get("n_min", 1) <= 1 and any(f.get("ok") for f in fits.values()):
        lines += ["note: the fits start at cycle 1, which holds the compaction of the loose "
                  "random start (a transient, not the trained response): it can pull A_inf "
                  "to zero and bias the exponents; compare with `--n-min 2`"]
    return "\n".join(lines)
