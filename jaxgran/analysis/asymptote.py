"""A_∞ measured by the acoustic perturbation, and the training law fitted with it fixed.

The seed's experiment measures the asymptotic loop area A_∞ directly: a packing perturbed
after every quasi-static step has no memory to train, and its loops have the area A_∞ from
the first cycle on (the blue squares). With that A_∞ held fixed, the regular run's
A_n − A_∞ = B n^−θ is a two-parameter fit, which breaks the degeneracy of the free
three-parameter fit of A_∞, B and θ on a few tens of cycles.

* :func:`measured_a_inf`: A_∞ ± its standard error from a perturbed run's A_n (cycles from
  ``[perturbation].from_cycle`` on), with the slope of A_n in n (flat if the perturbation
  erased the memory) and its error.
* :func:`fit_with_a_inf`: B and θ of A_n − A_∞ with A_∞ fixed, bootstrapped over members,
  and θ again at A_∞ ± its standard error (the part of θ's error that A_∞'s carries).
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

from jaxgran.analysis.fit import BootstrapFit, bootstrap_power_law


def perturbed_cycles(results) -> np.ndarray:
    """0-based indices of the cycles of ``results`` that were perturbed."""
    section = results.header.get("config", {}).get("perturbation", {})
    first = int(section.get("from_cycle", 0))
    cycles = int(np.shape(results.table.get("area", np.zeros((0, 0))))[-1])
    if first <= 0 or first > cycles:
        return np.zeros(0, int)
    return np.arange(first - 1, cycles)


def regular_area(results) -> np.ndarray:
    """(members, cycles) A_n of the cycles before the first perturbed one (all of a
    regular run's): the trained loops a measured A_∞ is subtracted from."""
    area = np.asarray(results.table["area"], float)
    perturbed = perturbed_cycles(results)
    return area[:, :perturbed[0]] if perturbed.size else area


def measured_a_inf(results, *, skip: int = 0) -> dict:
    """A_∞ from a perturbed run: the mean of its perturbed cycles' A_n.

    Args:
      results: a :class:`~jaxgran.results.Results` of a run with ``[perturbation]``.
      skip: perturbed cycles left out at the start (the first perturbed cycle of a run
        from a loose packing still carries the first compaction).

    Returns:
      A JSON-ready dict: ``a_inf`` (mean over members of each member's mean A_n over the
      used cycles), ``sem`` (standard error over members; with one member, over cycles),
      ``slope`` and ``slope_err`` (least-squares slope of the ensemble-mean A_n against n,
      and its standard error), ``cycles`` (1-based cycles used), ``members``, ``source``.

    Raises:
      ValueError: the run has no perturbed cycles, or fewer than 2 after ``skip``.
    """
    used = perturbed_cycles(results)[skip:]
    if used.size < 2:
        raise ValueError(f"{_name(results)} has {used.size} perturbed cycles after skipping "
                         f"{skip}: A_∞ needs a run with [perturbation].from_cycle set and at "
                         f"least 2 perturbed cycles")
    area = np.asarray(results.table["area"], float)[:, used]
    per_member = np.nanmean(area, axis=1)
    members = int(np.sum(np.isfinite(per_member)))
    a_inf = float(np.nanmean(per_member))
    if members >= 2:
        sem = float(np.nanstd(per_member, ddof=1) / math.sqrt(members))
    else:
        values = area[np.isfinite(area)]
        sem = float(np.std(values, ddof=1) / math.sqrt(values.size))
    n = used + 1.0
    mean = np.nanmean(area, axis=0)
    slope, slope_err = _slope(n, mean)
    return dict(a_inf=a_inf, sem=sem, slope=slope, slope_err=slope_err,
                cycles=[int(c) for c in n], members=members, source=_name(results))


def _slope(n, y):
    if n.size < 3:
        return float("nan"), float("nan")
    a = np.stack([n - n.mean(), np.ones_like(n)], 1)
    coef, residual, *_ = np.linalg.lstsq(a, y, rcond=None)
    dof = n.size - 2
    s2 = float(np.sum((y - a @ coef) ** 2)) / dof
    return float(coef[0]), float(math.sqrt(s2 / np.sum((n - n.mean()) ** 2)))


def fit_with_a_inf(area, a_inf: float, a_inf_sem: float = 0.0, *, n_min: int = 1,
                   n_boot: int = 200, seed: int = 0) -> tuple[BootstrapFit, dict]:
    """Fit A_n − A_∞ = B n^−θ to (members, cycles) loop areas with A_∞ fixed.

    Returns:
      ``(boot, shifted)``: the :class:`~jaxgran.analysis.fit.BootstrapFit` (``offset`` 0)
      and ``shifted``: θ refitted at A_∞ − sem and A_∞ + sem (``theta_low``,
      ``theta_high``: NaN where that fit fails).
    """
    area = np.asarray(area, float)
    n = np.arange(1, area.shape[-1] + 1)
    boot = bootstrap_power_law(n, area - a_inf, offset=False, n_boot=n_boot, seed=seed,
                               n_min=n_min)
    shifted = {}
    for name, value in (("theta_low", a_inf - a_inf_sem), ("theta_high", a_inf + a_inf_sem)):
        if a_inf_sem > 0:
            try:
                shifted[name] = float(bootstrap_power_law(
                    n, area - value, offset=False, n_boot=2, seed=seed,
                    n_min=n_min).fit.exponent)
            except ValueError:
                shifted[name] = float("nan")
        else:
            shifted[name] = float(boot.fit.exponent)
    return boot, shifted


#: the last trained cycles whose mean loop area :func:`a_inf_margin` sets against A_∞
LAST_CYCLES = 10


def a_inf_margin(area, a_inf: float, a_inf_sem: float = 0.0, *, n_min: int = 1) -> dict:
    """Whether a held A_∞ lies below the trained loops it is subtracted from.

    A_n − A_∞ = B n^−θ describes training only while A_n stays above A_∞; an A_∞ at or
    above the late loops (a perturbation whose loops have not levelled off below them)
    leaves the late differences as noise around zero, and the fitted θ then measures
    nothing.

    Args:
      area: (members, cycles) loop areas of the trained run.

    Returns:
      ``above``: how many of the fitted cycles (n >= ``n_min``) have an ensemble-mean A_n
      above A_∞, of ``cycles``; ``last_mean``, ``last_sem``: the mean over members of each
      member's mean A_n over the ``last`` cycles (:data:`LAST_CYCLES`, or the last
      quarter of a shorter run), and its s.e.m.;
      ``sigma``: (last_mean − A_∞) over their combined s.e.m.; ``below``: sigma >= 2.
    """
    area = np.asarray(area, float)
    fitted = area[:, n_min - 1:].mean(axis=0)
    last = max(1, min(LAST_CYCLES, area.shape[1] // 4))
    late = area[:, -last:].mean(axis=1)
    last_sem = float(late.std(ddof=1) / np.sqrt(late.size)) if late.size > 1 else 0.0
    error = float(np.hypot(last_sem, a_inf_sem))
    sigma = (float(late.mean()) - a_inf) / error if error > 0 else float("nan")
    return dict(above=int(np.sum(fitted > a_inf)), cycles=int(fitted.size),
                last_mean=float(late.mean()), last_sem=last_sem, last=last, sigma=sigma,
                below=bool(sigma >= 2))


def a_inf_of(spec, *, skip: int = 0) -> dict:
    """A measured A_∞ from ``spec``: a number (sem 0) or a perturbed run's folder (its
    first ``skip`` perturbed cycles left out, see :func:`measured_a_inf`)."""
    try:
        return dict(a_inf=float(spec), sem=0.0, source="given")
    except (TypeError, ValueError):
        pass
    from jaxgran.results import Results

    return measured_a_inf(Results.load(pathlib.Path(spec)), skip=skip)


def _name(results) -> str:
    return str(results.header.get("config", {}).get("run", {}).get("name", "the run"))


__all__ = ["a_inf_of", "fit_with_a_inf", "measured_a_inf", "perturbed_cycles",
           "regular_area"]
