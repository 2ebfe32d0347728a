"""Reading a memory back: rates along the readout leg, the memory pressure P*, and the
zero-pressure memory of training (host numpy, from the rows of a readout run).

Along each member's readout leg (``leg = READOUT``, from the state it starts in, the end
of its training or the relaxed start for the control n = 0) the coordinate is the largest
pressure reached so far, P̂ = max P up to the step (P can fall at a rearrangement; the
slips and contact changes of that step are then booked at the P̂ it happened at). Three
cumulative curves of P̂:

* ``slip``: frictional slip energy dissipated since the leg started, per disk;
* ``changes``: contacts made plus contacts broken since the leg started, per disk;
* ``phi``: the packing fraction (its slope is the inverse of the stiffness dP/dΦ).

Their slopes are the rates of the issue: d(slip)/dP, contact changes per dP, and dΦ/dP
(reported as dP/dΦ). A memory of P_1 is a kink in the first two at P̂ ≈ P_1: nearly
elastic below it, plastic above. :func:`change_point` fits the kink as a smoothed hinge,
``y = a + b x + c w softplus((x − P*) / w)``, by least squares on a grid of P* and w (a, b,
c linear), to the ensemble of a given n pooled; the error of P* is the standard deviation
over members resampled with replacement (bootstrap). Sharpness: ``ratio``, the mean rate
in [P_1, 1.5 P_1] over that in [0.5 P_1, P_1] (model free; 1: no memory), and the fitted
width ``w`` (in units of P_1). Against the untrained control of the same packing,
:func:`relative_to_control` gives each rate over the control's below and above P_1: a
memory suppresses it below P_1 only. Pressures in reduced units: force per length,
length = small-disk diameter.
"""

from __future__ import annotations

import numpy as np

from jaxgran.protocol.observables import cycle_table
from jaxgran.protocol.readout import READOUT

CURVES = ("slip", "changes", "phi")


def readout_legs(rows: dict, members=None, n_disks: int = 1) -> list[dict]:
    """Each member's readout leg as arrays ``p, p_hat, phi, slip, changes, contacts``
    (``slip`` and ``changes`` cumulative from the leg's start, per disk); the first entry
    is the state the leg starts from. ``members``: which (default all with a readout)."""
    if members is None:
        members = np.unique(rows["member"][rows["leg"] == READOUT])
    legs = []
    for m in members:
        sel = np.flatnonzero(rows["member"] == m)
        reading = sel[rows["leg"][sel] == READOUT]
        if not reading.size:
            raise ValueError(f"member {m} has no readout rows")
        index = np.concatenate([[reading[0] - 1], reading])
        p = rows["pressure"][index]
        changed = np.nan_to_num(rows["made"][index] + rows["broken"][index])
        changed[0] = 0.0
        legs.append(dict(member=int(m), p=p, p_hat=np.maximum.accumulate(p),
                         phi=rows["phi"][index], contacts=rows["contacts"][index],
                         slip=(rows["slip"][index] - rows["slip"][index[0]]) / n_disks,
                         changes=np.cumsum(changed) / n_disks))
    return legs


def binned_rates(legs: list[dict], edges: np.ndarray) -> dict:
    """Pooled rates per bin of P̂: Σ Δslip / Σ ΔP̂, Σ Δchanges / Σ ΔP̂ and Σ ΔP / Σ ΔΦ over
    the steps of every leg whose P̂ ends in the bin (NaN where no step does)."""
    sums = {k: np.zeros(edges.size - 1) for k in ("slip", "changes", "dp_hat", "dp", "dphi")}
    for leg in legs:
        where = np.digitize(leg["p_hat"][1:], edges) - 1
        ok = (where >= 0) & (where < edges.size - 1)
        for key, value in (("slip", leg["slip"]), ("changes", leg["changes"]),
                           ("dp_hat", leg["p_hat"]), ("dp", leg["p"]), ("dphi", leg["phi"])):
            np.add.at(sums[key], where[ok], np.diff(value)[ok])
    with np.errstate(invalid="ignore", divide="ignore"):
        return dict(p=0.5 * (edges[1:] + edges[:-1]),
                    slip_rate=np.where(sums["dp_hat"] > 0, sums["slip"] / sums["dp_hat"],
                                       np.nan),
                    change_rate=np.where(sums["dp_hat"] > 0,
                                         sums["changes"] / sums["dp_hat"], np.nan),
                    stiffness=np.where(sums["dphi"] > 0, sums["dp"] / sums["dphi"], np.nan))


def _hinge_fit(x, y, centres, widths):
    """The least-squares smoothed hinge over the grid ``centres`` x ``widths``:
    ``(centre, width, (a, b, c))``; normal equations for all grid points at once."""
    c, w = (g.ravel()[:, None] for g in np.meshgrid(centres, widths))
    u = (x[None, :] - c) / w
    bend = w * np.where(u > 30, u, np.log1p(np.exp(np.minimum(u, 30))))
    ones = np.ones_like(bend)
    xs = np.broadcast_to(x, bend.shape)
    columns = (ones, xs, bend)
    gram = np.stack([np.stack([np.sum(a * b, axis=1) for b in columns], -1)
                     for a in columns], -2)
    rhs = np.stack([np.sum(a * y, axis=1) for a in columns], -1)
    coef = np.linalg.solve(gram + 1e-12 * np.eye(3), rhs[..., None])[..., 0]
    sse = np.sum(y * y) - np.sum(coef * rhs, axis=1)
    best = int(np.argmin(sse))
    return float(c[best, 0]), float(w[best, 0]), coef[best]


def _rate(legs, key, lo, hi):
    """Σ Δy / Σ ΔP̂ over the steps with P̂ in (lo, hi] of every leg."""
    dy = dx = 0.0
    for leg in legs:
        x = leg["p_hat"]
        inside = (x[1:] > lo) & (x[1:] <= hi)
        dy += float(np.sum(np.diff(leg[key])[inside]))
        dx += float(np.sum(np.diff(x)[inside]))
    return dy / dx if dx > 0 else np.nan


def change_point(legs: list[dict], key: str, p1: float, *, window=(0.25, 1.9),
                 n_boot: int = 100, seed: int = 0) -> dict:
    """P* (the kink of the cumulative curve ``key`` against P̂), its width and the rate
    ratio across P_1, pooled over ``legs``; errors by resampling the legs (members).

    Returns a dict (pressures in units of P_1): ``p_star, p_star_err, width, width_err,
    slope_below, slope_above`` (of the fitted hinge, per unit P/P_1), ``ratio,
    ratio_err`` (rate in [1, 1.5] P_1 over rate in [0.5, 1] P_1), ``members``.
    """
    centres = np.linspace(window[0] + 0.05, window[1] - 0.05, 120)
    widths = np.geomspace(0.01, 0.5, 12)

    def estimate(sample):
        x = np.concatenate([leg["p_hat"] for leg in sample]) / p1
        y = np.concatenate([leg[key] for leg in sample])
        keep = (x >= window[0]) & (x <= window[1])
        # each leg's own offset at the window's start is removed: the fit is of the shape
        offsets = [np.interp(window[0], leg["p_hat"] / p1, leg[key]) for leg in sample]
        y = y - np.concatenate([np.full(leg["p"].size, o) for leg, o in zip(sample, offsets)])
        c, w, coef = _hinge_fit(x[keep], y[keep], centres, widths)
        below = _rate(sample, key, 0.5 * p1, p1)
        ratio = _rate(sample, key, p1, 1.5 * p1) / below if below > 0 else np.nan
        return c, w, coef[1], coef[1] + coef[2], ratio

    c, w, below, above, ratio = estimate(legs)
    rng = np.random.default_rng(seed)
    boots = np.array([estimate([legs[i] for i in rng.integers(0, len(legs), len(legs))])
                      for _ in range(n_boot if len(legs) > 1 else 0)]).reshape(-1, 5)
    err = np.nanstd(boots, axis=0, ddof=1) if boots.shape[0] > 1 else np.full(5, np.nan)
    return dict(p_star=float(c), p_star_err=float(err[0]), width=float(w),
                width_err=float(err[1]), slope_below=float(below), slope_above=float(above),
                ratio=float(ratio), ratio_err=float(err[4]), members=len(legs))


def relative_to_control(legs: list[dict], control: list[dict], key: str, p1: float,
                        windows=((0.5, 1.0), (1.0, 1.5))) -> dict:
    """The rate of ``key`` of trained legs over the control's of the same packing (legs
    and control paired in order), in each window of P̂ / P_1: a memory of P_1 suppresses
    it below P_1 (< 1) and not above (-> 1). Mean and s.e.m. over the packings."""
    q = np.array([[_rate([a], key, lo * p1, hi * p1) / _rate([b], key, lo * p1, hi * p1)
                   for lo, hi in windows] for a, b in zip(legs, control)])
    sem = (np.std(q, axis=0, ddof=1) / np.sqrt(q.shape[0]) if q.shape[0] > 1
           else np.full(len(windows), np.nan))
    return dict(windows=[list(w) for w in windows], mean=q.mean(axis=0).tolist(),
                sem=sem.tolist())


def zero_pressure_memory(rows: dict, contact_keys: list, members, p_max: float) -> dict:
    """The seed's perfect memory at zero pressure, from ordinary training: after each
    decompression to ~0 the recompressed packing returns to Φ(P_max) and to the contacts
    at P_max. Per cycle n >= 2 (mean and s.e.m. over ``members``): ``network_change`` the
    fraction of contacts at P_max that differ from cycle n − 1's (|A △ B| / |A ∪ B|),
    ``network_change_zero`` the same at the loop's end (P ~ 0), and ``delta_phi``
    Φ_n(P_max) − Φ_{n−1}(P_max)."""
    changes, at_zero, deltas = [], [], []
    for m in members:
        sel = (rows["member"] == m) & (rows["leg"] != READOUT)
        own = {k: v[sel] for k, v in rows.items() if np.ndim(v) and len(v) == sel.size}
        own["member"] = np.zeros(int(sel.sum()), int)
        keys = [(c, l, k) for c, l, k in contact_keys[int(m)] if l != READOUT]
        table = cycle_table(own, [keys], p_max=p_max)
        changes.append(table["network_change_pmax"][0, 1:])
        at_zero.append(table["network_change_end"][0, 1:])
        deltas.append(np.diff(table["phi_max"][0]))
    size = min(len(c) for c in changes)
    changes, at_zero, deltas = (np.array([c[:size] for c in a])
                                for a in (changes, at_zero, deltas))
    sem = lambda a: (np.std(a, axis=0, ddof=1) / np.sqrt(a.shape[0])  # noqa: E731
                     if a.shape[0] > 1 else np.full(a.shape[1], np.nan))
    return dict(n=np.arange(2, size + 2), network_change=changes.mean(axis=0),
                network_change_sem=sem(changes), network_change_zero=at_zero.mean(axis=0),
                network_change_zero_sem=sem(at_zero), delta_phi=deltas.mean(axis=0),
                delta_phi_sem=sem(deltas), members=len(changes))


def readout_summary(results, *, n_boot: int = 100) -> dict:
    """Per trained n of a readout run's :class:`~jaxgran.results.Results` (0: the
    control): the change points of the slip, contact-change and Φ curves, the slip and
    contact-change rates over the control's (``to_control``, :func:`relative_to_control`),
    and the zero-pressure memory of the members trained longest (if they had >= 2
    cycles). JSON-ready (numpy arrays as lists)."""
    rows, header = results.rows, results.header
    info = header["readout"]
    member_n, p1, disks = np.asarray(info["member_n"]), float(info["p1"]), int(header["n"])
    out = {"p1": p1, "p_readout": float(info["p_readout"]), "groups": []}
    control = (readout_legs(rows, np.flatnonzero(member_n == 0), n_disks=disks)
               if np.any(member_n == 0) else None)
    for n in sorted(set(member_n.tolist())):
        legs = readout_legs(rows, np.flatnonzero(member_n == n), n_disks=disks)
        group = {"n": int(n), "members": len(legs)}
        for key in CURVES:
            group[key] = change_point(legs, key, p1, n_boot=n_boot)
            if control is not None and n > 0 and key != "phi":
                group[key]["to_control"] = relative_to_control(legs, control, key, p1)
        out["groups"].append(group)
    longest = int(member_n.max())
    if longest >= 2:
        memory = zero_pressure_memory(rows, results.contact_keys,
                                      np.flatnonzero(member_n == longest), p1)
        out["zero_pressure"] = {k: np.asarray(v).tolist() for k, v in memory.items()}
    return out


def format_readout(summary: dict) -> str:
    """The table of :func:`readout_summary` as text (pressures in units of P_1)."""
    lines = [f"memory readout: P_1 = {summary['p1']:g}, readout to P_2 = "
             f"{summary['p_readout']:g}; P* (fitted kink) and width in units of P_1; ratio ="
             f" rate in [1, 1.5] P_1 / rate in [0.5, 1] P_1; /control: the rate over the "
             f"control's (same packing) in [0.5, 1] P_1 and in [1, 1.5] P_1; errors: "
             f"bootstrap over packings (P*, width, ratio), s.e.m. over packings (/control)",
             f"{'':>11}{'slip energy':-^60}  {'contact changes':-^60}",
             f"{'n':>3} {'members':>7}" + 2 * (f"  {'P*':>12} {'width':>12} {'ratio':>12} "
                                               f"{'/control <P1':>12} {'>P1':>8}")]
    for g in summary["groups"]:
        cells = []
        for key in ("slip", "changes"):
            f = g[key]
            q = f.get("to_control", {"mean": [np.nan] * 2, "sem": [np.nan] * 2})
            cells.append(f"  {_pm(f['p_star'], f['p_star_err']):>12} "
                         f"{_pm(f['width'], f['width_err']):>12} "
                         f"{_pm(f['ratio'], f['ratio_err']):>12} "
                         f"{_pm(q['mean'][0], q['sem'][0], '.2f'):>12} "
                         f"{_pm(q['mean'][1], q['sem'][1], '.2f'):>8}")
        lines.append(f"{g['n']:>3} {g['members']:>7}" + "".join(cells))
    zero = summary.get("zero_pressure")
    if zero:
        lines.append(f"zero-pressure memory (members trained {zero['n'][-1]} cycles): "
                     "fraction of contacts changed since the previous cycle at P_1 and at "
                     "the loop's end (P ~ 0), and Delta Phi(P_1):")
        for n, c, ce, z, ze, d, de in zip(
                zero["n"], zero["network_change"], zero["network_change_sem"],
                zero["network_change_zero"], zero["network_change_zero_sem"],
                zero["delta_phi"], zero["delta_phi_sem"]):
            lines.append(f"  cycle {n:>3}: {_pm(c, ce, '.4f'):>16} {_pm(z, ze, '.3f'):>14} "
                         f"{_pm(d, de, '.2e'):>18}")
    return "\n".join(lines)


def _pm(value, err, fmt=".3f") -> str:
    if not np.isfinite(value):
        return "-"
    return f"{value:{fmt}}" + ("" if not np.isfinite(err) else f"±{err:.2g}")
