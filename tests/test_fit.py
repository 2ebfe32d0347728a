"""Power-law fits of the analysis layer: recovery, error bars, bootstrap, NaNs, bad input.

Synthetic data with the seed paper's shapes: A_n = A_inf + B n^-theta with A_inf = 0.01,
B = 0.095, theta ~ 1, and X_n = a n^-b with a = 0.02, b = 1.02, over 50 cycles.
"""

import json

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxgran.analysis import (  # noqa: E402
    bootstrap_power_law,
    fit_compaction,
    fit_loop_areas,
    fit_power_law,
)

N = np.arange(1, 51)
A_INF, B = 0.01, 0.095
# Noise-free recovery: float32 is limited by round-off of the residuals (~1e-7 relative).
RTOL = {jnp.float32: 1e-4, jnp.float64: 1e-6}


def ensemble(theta, *, members=10, noise=0.05, seed=0, offset=A_INF, amplitude=B):
    """(members, 50) values times lognormal noise of relative size ``noise``."""
    rng = np.random.default_rng(seed)
    return (offset + amplitude * N**-theta) * rng.lognormal(0.0, noise, (members, N.size))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("theta, offset, amplitude",
                         [(1.03, A_INF, B), (0.5, 0.03, 0.2), (2.0, 0.002, 0.5)])
def test_noise_free_offset_power_law_recovered(dtype, theta, offset, amplitude):
    fit = fit_power_law(N, offset + amplitude * N**-theta, dtype=dtype)
    assert fit.converged, fit.message
    assert fit.iterations >= 1 and fit.n_used == 50 and fit.dof == 47
    rtol = RTOL[dtype]
    np.testing.assert_allclose([fit.exponent, fit.amplitude, fit.offset],
                               [theta, amplitude, offset], rtol=rtol)
    np.testing.assert_allclose(fit.predict(200), offset + amplitude * 200.0**-theta,
                               rtol=rtol)


def test_no_offset_recovered_exactly():
    fit = fit_power_law(N, 0.02 * N**-1.02, offset=False)
    assert fit.converged, fit.message
    np.testing.assert_allclose([fit.amplitude, fit.exponent], [0.02, 1.02], rtol=1e-10)
    assert fit.offset == 0.0 and fit.offset_error == 0.0 and fit.dof == 48
    assert fit.chi2 < 1e-20


@pytest.mark.parametrize("weighting", ["sigma", "relative"])
def test_standard_errors_match_scatter_of_refits(weighting):
    """Gauss-Newton errors against the scatter of 100 fits to independent noise draws."""
    rng = np.random.default_rng(3)
    truth = A_INF + B * N**-1.0
    sigma = 0.03 * truth
    fits = []
    for _ in range(100):
        if weighting == "sigma":
            fits.append(fit_power_law(N, truth + sigma * rng.standard_normal(N.size),
                                      sigma=sigma))
        else:
            fits.append(fit_power_law(N, truth * rng.lognormal(0.0, 0.03, N.size)))
    assert all(f.converged and f.weighting == weighting for f in fits)
    for name in ("exponent", "amplitude", "offset"):
        scatter = np.std([getattr(f, name) for f in fits], ddof=1)
        reported = np.median([getattr(f, name + "_error") for f in fits])
        # 100 draws: the scatter itself is known to ~7%.
        assert reported == pytest.approx(scatter, rel=0.25), name
    chi2_per_dof = np.mean([f.chi2 / f.dof for f in fits])
    assert chi2_per_dof == pytest.approx(1.0 if weighting == "sigma" else 0.03**2, rel=0.1)


def test_bootstrap_interval_covers_true_exponent():
    boot = bootstrap_power_law(N, ensemble(1.0, seed=1), confidence=0.95)
    assert boot.fit.converged and boot.fit.weighting == "sigma"
    assert boot.n_failed == 0 and boot.note == "" and boot.members == 10
    low, high = boot.exponent_interval
    assert low <= 1.0 <= high
    assert 0 < boot.exponent_std < 0.2
    assert abs(boot.fit.exponent - 1.0) < 3 * boot.exponent_std
    # The bootstrap spread and the Gauss-Newton error of the mean fit are the same size.
    assert 0.5 < boot.exponent_std / boot.fit.exponent_error < 2.0
    assert boot.offset_interval[0] <= A_INF <= boot.offset_interval[1]
    json.dumps(boot.to_dict())


def test_bootstrap_matches_single_fits_of_the_same_resamples():
    """The vmapped refits against a Python loop of :func:`fit_power_law`."""
    samples = ensemble(1.0, seed=1)
    boot = bootstrap_power_law(N, samples, n_boot=20, seed=7)
    draw = np.random.default_rng(7).integers(0, 10, size=(20, 10))
    for b in (0, 9, 19):
        resample = samples[draw[b]]
        fit = fit_power_law(N, resample.mean(0), sigma=resample.std(0, ddof=1) / np.sqrt(10))
        np.testing.assert_allclose(boot.draws[b], [fit.amplitude, fit.exponent, fit.offset],
                                   rtol=1e-7)


@pytest.mark.parametrize("theta", [0.5, 2.0])
def test_other_exponents_recovered_from_noisy_ensemble(theta):
    boot = fit_loop_areas(ensemble(theta, seed=0), n_boot=100)
    assert boot.n_failed == 0
    assert abs(boot.fit.exponent - theta) < 3 * boot.exponent_std
    assert boot.fit.exponent == pytest.approx(theta, rel=0.05)


def test_compaction_without_offset():
    compaction = 0.02 * N**-1.02 * np.random.default_rng(2).lognormal(0.0, 0.05, (10, 50))
    compaction[:, -1] = np.nan  # X_n needs cycle n + 1
    boot = fit_compaction(compaction, n_boot=100)
    assert boot.fit.n_used == 49 and boot.fit.offset == 0.0 and boot.n_failed == 0
    assert abs(boot.fit.exponent - 1.02) < 3 * boot.exponent_std < 0.05
    assert boot.fit.amplitude == pytest.approx(0.02, rel=0.02)


def test_nan_entries_are_ignored():
    y = A_INF + B * N**-1.0 * np.random.default_rng(4).lognormal(0.0, 0.05, N.size)
    holes = np.zeros(N.size, bool)
    holes[[0, 7, 30, 49]] = True
    with_nan = fit_power_law(N, np.where(holes, np.nan, y))
    without = fit_power_law(N[~holes], y[~holes])
    assert with_nan.n_used == without.n_used == 46
    np.testing.assert_allclose(
        [with_nan.exponent, with_nan.amplitude, with_nan.offset, with_nan.exponent_error],
        [without.exponent, without.amplitude, without.offset, without.exponent_error],
        rtol=1e-9)

    # A whole missing cycle in the ensemble is the same as a run without that cycle, down
    # to every bootstrap draw; a single missing entry only thins that cycle's mean.
    samples = ensemble(1.0, seed=5)
    samples[:, 20] = np.nan
    keep = np.arange(N.size) != 20
    with_nan = bootstrap_power_law(N, samples, n_boot=30)
    without = bootstrap_power_law(N[keep], samples[:, keep], n_boot=30)
    np.testing.assert_allclose(with_nan.draws, without.draws, rtol=1e-9)
    samples[3, 10] = np.nan
    thinned = bootstrap_power_law(N, samples, n_boot=30)
    assert thinned.fit.n_used == 49 and thinned.n_failed == 0
    assert thinned.fit.exponent != with_nan.fit.exponent


@pytest.mark.parametrize("call, match", [
    (lambda: fit_power_law(N, N[:-1] ** -1.0), "same shape"),
    (lambda: fit_power_law(N, N**-1.0, sigma=np.ones(3)), "sigma must have the shape"),
    (lambda: fit_power_law(N - 1, N**-1.0), "n must be positive"),
    (lambda: fit_power_law(N, N**-1.0, sigma=np.where(N == 5, 0.0, 1.0)), "sigma <= 0"),
    (lambda: fit_power_law(N, np.where(N <= 3, 1.0, np.nan)), "need at least 4 finite"),
    (lambda: fit_power_law(N, N**-1.0, n_min=48), "need at least 4 finite"),
    (lambda: fit_power_law(N, np.where(N == 9, 0.0, N**-1.0)), "y = 0 under relative"),
    (lambda: fit_power_law(N, N**-1.0, init=(-1.0, 1.0)), "init must be"),
    (lambda: bootstrap_power_law(N, N**-1.0), r"samples must be \(members, cycles\)"),
    (lambda: bootstrap_power_law(N, ensemble(1.0), n_boot=1), "n_boot >= 2"),
])
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_single_member_gives_fit_without_spread():
    boot = fit_loop_areas(ensemble(1.0, members=1, noise=0.01, seed=6))
    assert boot.fit.converged and boot.fit.weighting == "relative"
    assert boot.fit.exponent == pytest.approx(1.0, rel=0.1)
    assert np.isnan(boot.exponent_std) and np.all(np.isnan(boot.exponent_interval))
    assert "one member" in boot.note and boot.n_failed == 0
    record = json.loads(json.dumps(boot.to_dict()))
    assert record["members"] == 1 and record["fit"]["exponent"] == boot.fit.exponent


def test_offset_pinned_at_zero_when_there_is_none():
    """y_inf = 0 sits on the softplus boundary: the fit must still converge there."""
    fit = fit_power_law(N, 0.02 * N**-1.02, offset=True)
    assert fit.converged, fit.message
    np.testing.assert_allclose([fit.amplitude, fit.exponent], [0.02, 1.02], rtol=1e-9)
    assert 0.0 <= fit.offset < 1e-12
