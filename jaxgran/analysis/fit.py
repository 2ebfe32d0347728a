"""Power-law fits of per-cycle observables: y_n = y_inf + B n^(-theta), with a bootstrap.

The seed paper fits the ensemble mean of the hysteresis loop area, A_n = A_inf + B n^-theta
(theta ~ 1, A_inf >= 0), and of the compaction, X_n = a n^-b (b ~ 1). This module does that
on finished results, the ``(members, cycles)`` arrays of
:func:`jaxgran.protocol.cycle_table`; nothing is re-simulated.

Weighting. The loss is the weighted least-squares sum chi^2 = sum_n (model_n - y_n)^2 / s_n^2
over the finite points with n >= n_min. With per-point standard errors ``sigma``, s_n = sigma_n
(the bootstrap passes the standard error of the member mean). Without them, s_n = |y_n|:
relative residuals, so that late cycles, whose values are decades smaller, count as much as
the first ones (absolute residuals would let n = 1..3 fix the exponent alone).

Parametrisation (:mod:`jaxgran.analysis.lbfgs_fit`): L-BFGS on (log B, theta, u) with
y_inf = median|y| * softplus(u), so B > 0 and y_inf >= 0 hold without constraints. Initial values come from weighted log-log regressions of y - c on n over a grid of trial
offsets c (just c = 0 without an offset).

Standard errors come from the Gauss-Newton covariance (J^T J)^-1 of the weighted residuals
in the physical parameters (B, theta, y_inf). With ``sigma`` they are taken as absolute;
with relative weighting the covariance is scaled by the reduced chi^2 = chi^2 / dof.

Example::

    table = cycle_table(...)                      # dict of (members, cycles) arrays
    area = fit_loop_areas(table["area"])          # A_n = A_inf + B n^-theta
    print(area.fit.exponent, area.exponent_interval)
    compaction = fit_compaction(table["compaction"])   # X_n = a n^-b (NaN last cycle ok)
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxgran.analysis.lbfgs_fit import device_data, from_params, solve_many, solve_one, to_params

# Trial offsets, as fractions of min(y), for the log-log initial guess.
_OFFSET_GRID = np.linspace(0.0, 0.95, 20)
_MAX_ITERATIONS, _TOL = 2000, 1e-12
_CHUNK = 64  # bootstrap resamples per vmapped solve


@dataclasses.dataclass(frozen=True)
class PowerLawFit:
    """A fit of y = offset + amplitude * n^(-exponent).

    Attributes:
      amplitude, exponent, offset: the parameters (offset is 0.0 when it was not fitted).
      amplitude_error, exponent_error, offset_error: Gauss-Newton standard errors; absolute
        when ``sigma`` was given, scaled by the reduced chi^2 under relative weighting
        (``offset_error`` is 0.0 when the offset was not fitted).
      chi2: sum of squared weighted residuals at the optimum; dof: n_used - parameters.
      iterations: L-BFGS iterations; converged: whether the step criterion (``tol``) was met.
      n_used: points that entered the fit; weighting: ``"sigma"`` or ``"relative"``.
      message: empty when converged, otherwise what went wrong and what to change.
    """

    amplitude: float
    exponent: float
    offset: float
    amplitude_error: float
    exponent_error: float
    offset_error: float
    chi2: float
    dof: int
    iterations: int
    converged: bool
    n_used: int
    weighting: str
    message: str = ""

    def predict(self, n) -> np.ndarray:
        """The fitted model at cycle numbers ``n`` (array-like, positive)."""
        return self.offset + self.amplitude * np.asarray(n, float) ** -self.exponent

    def to_dict(self) -> dict:
        """Plain Python scalars, ready for ``json.dump``."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class BootstrapFit:
    """A fit of the member mean with its spread over member resamples.

    Attributes:
      fit: the :class:`PowerLawFit` of the member mean.
      amplitude_std, exponent_std, offset_std: standard deviations over the successful
        resamples (NaN with fewer than two).
      amplitude_interval, exponent_interval, offset_interval: (low, high) percentile
        interval holding ``confidence`` of the successful resamples.
      confidence, n_boot, seed, members: what was asked for and how many members there were.
      n_failed: resamples left out because they did not converge or had too few points.
      note: empty, or why the spread is missing or thin.
      draws: (n_boot, 3) per-resample (amplitude, exponent, offset), NaN rows for failures;
        not part of :meth:`to_dict`.
    """

    fit: PowerLawFit
    amplitude_std: float
    exponent_std: float
    offset_std: float
    amplitude_interval: tuple[float, float]
    exponent_interval: tuple[float, float]
    offset_interval: tuple[float, float]
    confidence: float
    n_boot: int
    n_failed: int
    seed: int
    members: int
    note: str = ""
    draws: np.ndarray = dataclasses.field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """Plain Python scalars and lists (no ``draws``), ready for ``json.dump``."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("fit", "draws")}
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}
        return dict(fit=self.fit.to_dict(), **out)


def _usable(n, y, scale, n_min):
    """Mask of the finite points with n >= n_min (scale may be None)."""
    mask = np.isfinite(n) & np.isfinite(y) & (n >= n_min)
    return mask if scale is None else mask & np.isfinite(scale)


def _initial_guess(n, y, scale, offset):
    """(amplitude, exponent, offset) from log-log regressions over trial offsets."""
    best, best_chi2 = (float(np.median(np.abs(y))), 1.0, 0.0), np.inf
    trials = _OFFSET_GRID * y.min() if offset and y.min() > 0 else [0.0]
    for c in trials:
        z = y - c
        keep = z > 0
        if np.unique(n[keep]).size < 2:
            continue
        # d(log z) = dz / z, so weights z / s turn log residuals into weighted ones.
        slope, intercept = np.polyfit(np.log(n[keep]), np.log(z[keep]), 1,
                                      w=z[keep] / scale[keep])
        guess = (float(np.exp(intercept)), float(-slope), float(c))
        chi2 = np.sum(((c + guess[0] * n ** -guess[1] - y) / scale) ** 2)
        if np.isfinite(chi2) and chi2 < best_chi2:
            best, best_chi2 = guess, chi2
    return best


def _check_init(init, offset):
    if isinstance(init, PowerLawFit):
        init = (init.amplitude, init.exponent, init.offset)
    init = tuple(float(v) for v in init) + (0.0,) * (3 - len(init))
    if len(init) != 3 or not init[0] > 0 or (offset and not init[2] >= 0):
        raise ValueError(f"init must be (amplitude > 0, exponent[, offset >= 0]), got {init}")
    return init


def fit_power_law(n, y, *, sigma=None, offset=True, n_min=1, init=None,
                  max_iterations=_MAX_ITERATIONS, tol=_TOL, dtype=None) -> PowerLawFit:
    """Weighted least-squares fit of y = offset + amplitude * n^(-exponent).

    Args:
      n: (N,) positive cycle numbers.
      y: (N,) values; non-finite entries and points with n < n_min are ignored.
      sigma: optional (N,) positive standard errors; without them residuals are relative.
      offset: fit the offset (kept >= 0); if False it is fixed to 0.
      n_min: smallest cycle number used (to drop the first, transient cycles).
      init: optional (amplitude, exponent[, offset]) or a :class:`PowerLawFit` to start from;
        by default a log-log regression.
      max_iterations: L-BFGS iteration cap.
      tol: converged when the Gauss-Newton step from the current parameters (log B, theta,
        u) is below ``tol * (1 + |parameter|)`` in each; floored at 100 machine epsilons of
        ``dtype`` (2e-14 in float64, 1e-5 in float32).
      dtype: working dtype; default float64 if ``jax_enable_x64`` is on, else float32.

    Returns:
      A :class:`PowerLawFit`; check ``converged`` (``message`` says what to change).

    Raises:
      ValueError: mismatched shapes, non-positive n, sigma <= 0, y = 0 under relative
        weighting, or fewer usable points than parameters + 1.

    Example::

        n = np.arange(1, 51)
        fit = fit_power_law(n, 0.01 + 0.095 * n**-1.03)
        fit.exponent, fit.predict(100)
    """
    n, y = np.asarray(n, float), np.asarray(y, float)
    if n.ndim != 1 or n.shape != y.shape:
        raise ValueError(f"n and y must be 1-D arrays of the same shape, got {n.shape} and "
                         f"{y.shape}")
    if sigma is not None:
        sigma = np.asarray(sigma, float)
        if sigma.shape != y.shape:
            raise ValueError(f"sigma must have the shape of y {y.shape}, got {sigma.shape}")
    if np.any(n[np.isfinite(n)] <= 0):
        raise ValueError(f"n must be positive (cycles are numbered from 1), got min(n) = "
                         f"{np.nanmin(n)}")
    mask = _usable(n, y, sigma, n_min)
    n_params = 3 if offset else 2
    if mask.sum() < n_params + 1:
        raise ValueError(f"need at least {n_params + 1} finite points with n >= n_min = "
                         f"{n_min} to fit {n_params} parameters, got {mask.sum()}")
    scale = np.abs(y) if sigma is None else sigma
    if np.any(scale[mask] <= 0):
        what = "y = 0 under relative weighting (pass sigma)" if sigma is None else "sigma <= 0"
        raise ValueError(f"{what} at n = {n[mask & (scale <= 0)].tolist()}")

    y_scale = float(np.median(np.abs(y[mask]))) or 1.0
    guess = (_initial_guess(n[mask], y[mask], scale[mask], offset) if init is None
             else _check_init(init, offset))
    dtype = jnp.result_type(float) if dtype is None else dtype
    data = device_data(n, y, scale, mask, y_scale, dtype)
    params, iterations, converged = solve_one(
        jnp.asarray(to_params(guess, y_scale, offset), dtype), data, max_iterations, tol,
        offset=offset)
    amplitude, exponent, y_inf = (float(v) for v in from_params(
        np.asarray(params, float), y_scale, offset))
    iterations, converged = int(iterations), bool(converged)

    # Gauss-Newton covariance of the weighted residuals, on the host in float64.
    nu, su = n[mask], scale[mask]
    power = nu ** -exponent
    r = (y_inf + amplitude * power - y[mask]) / su
    jac = np.stack([power, -amplitude * power * np.log(nu), np.ones_like(nu)][:n_params], 1)
    jac = jac / su[:, None]
    chi2, dof = float(r @ r), int(mask.sum()) - n_params
    try:
        cov = np.linalg.inv(jac.T @ jac) * (chi2 / dof if sigma is None else 1.0)
        errors = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        errors = np.full(n_params, np.nan)
    errors = np.append(errors, 0.0)[:3]
    message = "" if converged else (
        f"not converged after {iterations} iterations: raise max_iterations or tol, or pass "
        f"init" if iterations >= max_iterations else
        f"stalled after {iterations} iterations above tol: raise tol, or pass init")
    return PowerLawFit(amplitude, exponent, y_inf, *(float(e) for e in errors), chi2, dof,
                       iterations, converged, int(mask.sum()),
                       "relative" if sigma is None else "sigma", message)


def _member_mean(samples, axis):
    """NaN-aware mean over ``axis`` and its standard error (NaN where < 2 finite values)."""
    finite = np.isfinite(samples)
    count = finite.sum(axis)
    mean = np.where(finite, samples, 0.0).sum(axis) / np.maximum(count, 1)
    mean = np.where(count > 0, mean, np.nan)
    deviation = np.where(finite, samples - np.expand_dims(mean, axis), 0.0)
    variance = (deviation ** 2).sum(axis) / np.maximum(count - 1, 1)
    return mean, np.where(count > 1, np.sqrt(variance / np.maximum(count, 1)), np.nan)


def bootstrap_power_law(n, samples, *, offset=True, n_boot=200, seed=0, n_min=1,
                        confidence=0.68) -> BootstrapFit:
    """Fit the member mean of ``samples`` and bootstrap the fit over members.

    The mean over members is fitted with sigma = its standard error per cycle (nanstd with
    ddof=1 over sqrt(count)); where that is unavailable (one member, a zero spread, or a
    cycle with a single finite value) the fit falls back to relative weighting. Members are
    then resampled with replacement ``n_boot`` times and every resample is refitted the same
    way, all resamples at once under ``jax.vmap``, started from the central fit.

    Args:
      n: (cycles,) positive cycle numbers.
      samples: (members, cycles) values, NaN for missing entries.
      offset, n_min: as for :func:`fit_power_law`.
      n_boot: number of resamples (>= 2).
      seed: seed of the ``numpy.random.Generator`` drawing the resamples.
      confidence: probability mass of the percentile intervals, in (0, 1).

    Returns:
      A :class:`BootstrapFit`. With one member the spreads and intervals are NaN and
      ``note`` says why.

    Example::

        n = np.arange(1, 51)
        area = (0.01 + 0.095 * n**-1.0) * rng.lognormal(0.0, 0.05, (10, 50))
        boot = bootstrap_power_law(n, area)
        boot.fit.exponent, boot.exponent_std, boot.exponent_interval
    """
    samples = np.asarray(samples, float)
    if samples.ndim != 2 or samples.shape[1] != np.shape(n)[0]:
        raise ValueError(f"samples must be (members, cycles) with cycles = len(n) = "
                         f"{np.shape(n)[0]}, got shape {samples.shape} (wrap one series "
                         f"as samples[None])")
    if n_boot < 2 or not 0 < confidence < 1:
        raise ValueError(f"need n_boot >= 2 and 0 < confidence < 1, got n_boot = {n_boot}, "
                         f"confidence = {confidence}")
    n = np.asarray(n, float)
    members = samples.shape[0]

    def weights(mean, sem, allowed=True):
        """Used points and s_n: the sem, or |mean| if any used point lacks a positive sem."""
        used = _usable(n, mean, None, n_min)
        with_sigma = allowed & np.all(~used | (np.isfinite(sem) & (sem > 0)), axis=-1,
                                      keepdims=True)
        return used, with_sigma, np.where(with_sigma, sem, np.abs(mean))

    mean, sem = _member_mean(samples, 0)
    used, with_sigma, _ = weights(mean, sem)
    dtype = jnp.result_type(float)
    fit = fit_power_law(n, mean, sigma=sem if with_sigma[0] else None, offset=offset,
                        n_min=n_min, max_iterations=_MAX_ITERATIONS, tol=_TOL, dtype=dtype)
    nan2 = (np.nan, np.nan)
    if members < 2:
        return BootstrapFit(fit, np.nan, np.nan, np.nan, nan2, nan2, nan2, confidence,
                            n_boot, 0, seed, members,
                            "one member: no bootstrap spread (NaN); run more members",
                            np.full((n_boot, 3), np.nan))

    draw = np.random.default_rng(seed).integers(0, members, size=(n_boot, members))
    # Padded to whole chunks with copies of the first resample: one compilation per
    # (dtype, padded length, offset) whatever n_boot.
    draw = np.concatenate([draw, np.repeat(draw[:1], -n_boot % _CHUNK, 0)])
    means, sems = _member_mean(samples[draw], 1)
    # Resamples keep the central weighting, unless a resample lacks a sem somewhere.
    y_scale = float(np.median(np.abs(mean[used]))) or 1.0
    used, _, scale = weights(means, sems, with_sigma)
    used &= np.isfinite(scale) & (scale > 0)
    params0 = to_params((fit.amplitude, fit.exponent, fit.offset), y_scale, offset)
    params0 = jnp.asarray(np.broadcast_to(params0, (_CHUNK, params0.size)), dtype)
    params, converged = [], []
    for c in range(0, len(draw), _CHUNK):
        chunk = slice(c, c + _CHUNK)
        data = device_data(n, means[chunk], scale[chunk], used[chunk],
                            np.full(_CHUNK, y_scale), dtype)
        result = solve_many(params0, data, _MAX_ITERATIONS, _TOL, offset=offset)
        params.append(np.asarray(result[0], float))
        converged.append(np.asarray(result[2]))
    ok = (np.concatenate(converged) & (used.sum(1) >= params0.shape[1] + 1))[:n_boot]
    draws = np.stack(from_params(np.concatenate(params)[:n_boot], y_scale, offset), 1)
    draws[~ok] = np.nan
    good = draws[ok]
    note = ("" if len(good) == n_boot else
            f"{n_boot - len(good)} of {n_boot} resamples did not converge or had too few "
            f"points; spread over the rest" if len(good) >= 2 else
            f"only {len(good)} of {n_boot} resamples converged: no spread (NaN)")
    if len(good) >= 2:
        with np.errstate(over="ignore"):  # a resample's runaway amplitude: its spread is inf
            std = good.std(0, ddof=1)
        low, high = np.percentile(good, [50 * (1 - confidence), 50 * (1 + confidence)], 0)
        intervals = [(float(lo), float(hi)) for lo, hi in zip(low, high)]
    else:
        std, intervals = np.full(3, np.nan), [nan2] * 3
    return BootstrapFit(fit, *(float(s) for s in std), *intervals, confidence, n_boot,
                        int(n_boot - ok.sum()), seed, members, note, draws)


def fit_loop_areas(area, *, n_boot=200, seed=0, n_min=1, confidence=0.68) -> BootstrapFit:
    """Fit A_n = A_inf + B n^-theta to (members, cycles) loop areas, cycles from n = 1.

    Example::

        boot = fit_loop_areas(table["area"]); theta = boot.fit.exponent
    """
    area = np.asarray(area, float)
    return bootstrap_power_law(np.arange(1, np.shape(area)[-1] + 1), area, offset=True,
                               n_boot=n_boot, seed=seed, n_min=n_min, confidence=confidence)


def fit_compaction(compaction, *, n_boot=200, seed=0, n_min=1,
                   confidence=0.68) -> BootstrapFit:
    """Fit X_n = a n^-b to (members, cycles) compaction (NaN last cycle ignored), n from 1.

    Example::

        boot = fit_compaction(table["compaction"]); b = boot.fit.exponent
    """
    compaction = np.asarray(compaction, float)
    return bootstrap_power_law(np.arange(1, np.shape(compaction)[-1] + 1), compaction,
                               offset=False, n_boot=n_boot, seed=seed, n_min=n_min,
                               confidence=confidence)
