"""A_∞ measured from a perturbed run, and A_n − A_∞ = B n^−θ fitted with it held
(host-side analysis on synthetic tables with known answers)."""

import subprocess
import sys

import numpy as np
import pytest

from jaxgran.analysis.asymptote import a_inf_margin, fit_with_a_inf, measured_a_inf
from jaxgran.analysis.report import analyze, format_report
from jaxgran.config import Config
from jaxgran.results import Results

from synthetic import synthetic_results


def _results(area, from_cycle):
    config = Config().replace(run={"name": "perturbed"},
                              perturbation={"from_cycle": from_cycle})
    header = dict(config=config.to_dict(), members=area.shape[0], n=64,
                  cycles_done=area.shape[1])
    return Results(header=header, rows={}, table={"area": area},
                   contact_keys=[[] for _ in range(area.shape[0])])


def test_a_flat_perturbed_run_gives_its_mean_and_no_slope():
    rng = np.random.default_rng(1)
    area = 0.01 * (1 + 0.1 * rng.normal(size=(8, 12)))
    area[:, :2] = 0.05  # two regular cycles first: not part of A_inf
    m = measured_a_inf(_results(area, from_cycle=3))
    assert m["cycles"] == list(range(3, 13)) and m["members"] == 8
    assert abs(m["a_inf"] - 0.01) < 3 * m["sem"] and 0 < m["sem"] < 1e-3
    assert abs(m["slope"]) < 3 * m["slope_err"]
    # a trained (decaying) run is not flat: its slope is significant
    n = np.arange(1, 13)
    decaying = 0.01 + 0.05 / n + 1e-4 * rng.normal(size=(8, 12))
    m = measured_a_inf(_results(decaying, from_cycle=3))
    assert m["slope"] < 0 and abs(m["slope"]) > 5 * m["slope_err"]


def test_no_perturbed_cycles_is_refused():
    with pytest.raises(ValueError, match="from_cycle"):
        measured_a_inf(_results(np.ones((2, 5)), from_cycle=0))


def test_theta_is_recovered_with_the_measured_a_inf_held():
    rng = np.random.default_rng(2)
    n = np.arange(1, 41)
    a_inf, b, theta = 0.012, 0.095, 1.03
    area = (a_inf + b * n**-theta) * rng.lognormal(0.0, 0.03, (10, 40))
    boot, shifted = fit_with_a_inf(area, a_inf, 5e-4, n_boot=50)
    assert boot.fit.offset == 0.0
    assert boot.fit.exponent == pytest.approx(theta, abs=3 * boot.exponent_std + 0.02)
    assert boot.fit.amplitude == pytest.approx(b, rel=0.1)
    # a larger A_inf leaves less to decay: the fitted law steepens
    assert shifted["theta_low"] < boot.fit.exponent < shifted["theta_high"]


def test_the_report_prints_the_fixed_fit():
    res = synthetic_results(cycles=8, members=3)
    analysis = analyze(res, n_boot=20, a_inf=dict(a_inf=1e-5, sem=1e-6, source="given"))
    fixed = analysis["fits"]["area_fixed"]
    assert fixed["ok"] and fixed["offset"] == 0.0 and fixed["a_inf"]["a_inf"] == 1e-5
    text = format_report(analysis)
    assert "A_n - A_inf = B n^-theta with A_inf = 1e-05" in text


def test_an_a_inf_not_below_the_trained_loops_is_flagged():
    rng = np.random.default_rng(3)
    n = np.arange(1, 41)
    area = (0.012 + 0.095 * n**-1.0) * rng.lognormal(0.0, 0.03, (10, 40))
    good = a_inf_margin(area, 0.012, 5e-4, n_min=2)
    assert good["below"] and good["above"] == good["cycles"] == 39 and good["sigma"] > 2
    assert good["last_mean"] == pytest.approx(area[:, -10:].mean())
    # an A_inf at the late loops' level (a perturbation that has not levelled off below
    # them): the late cycles straddle it
    late = float(area[:, -10:].mean())
    bad = a_inf_margin(area, late, 5e-4, n_min=2)
    assert not bad["below"] and abs(bad["sigma"]) < 1 and bad["above"] < bad["cycles"]
    res = synthetic_results(cycles=8, members=3)
    text = format_report(analyze(res, n_boot=20, a_inf=dict(
        a_inf=float(res.table["area"].max()), sem=0.0, source="given")))
    assert "NOT below the trained loops" in text and "> A_inf in 0 of 8" in text


def test_cli_a_inf_from(tmp_path):
    res = synthetic_results(cycles=6, members=2)
    res.save(tmp_path / "run")
    cmd = [sys.executable, "-m", "jaxgran", "analyze", str(tmp_path / "run"), "--bootstrap",
           "10"]
    ok = subprocess.run(cmd + ["--a-inf-from", "1e-5"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "with A_inf = 1e-05" in ok.stdout
    # a run with no perturbed cycles: one line naming it, exit code 2, no traceback
    bad = subprocess.run(cmd + ["--a-inf-from", str(tmp_path / "run")], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "--a-inf-from" in bad.stderr and "from_cycle" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_the_memory_figure_draws_all_three_curves():
    from jaxgran.plots_perturbation import plot_memory

    rng = np.random.default_rng(3)
    n = np.arange(1, 21)
    regular = _results((0.01 + 0.05 * n**-1.0) * rng.lognormal(0, 0.03, (4, 20)), 0)
    perturbed = _results(0.01 * rng.lognormal(0, 0.03, (4, 8)), 1)
    destroyed_area = np.concatenate([(0.01 + 0.05 * n[:10]**-1.0)[None].repeat(4, 0),
                                     0.01 * rng.lognormal(0, 0.03, (4, 10))], 1)
    destroyed = _results(destroyed_area, 11)
    fig = plot_memory(regular, perturbed, destroyed)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and ax.get_xscale() == "log"
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("perturbed from cycle 11" in t for t in labels)
    theta = [t for t in labels if t.startswith("fit")][0]
    assert abs(float(theta.split("= ")[1].split(" ")[0]) - 1.0) < 0.15
    assert "NOT below" not in ax.get_title() and "measures nothing" not in theta
    # perturbed loops level with the late trained ones: the figure says the fit is void
    level = _results(np.full((4, 8), regular.table["area"][:, -5:].mean()), 1)
    ax = plot_memory(regular, level).axes[0]
    assert "NOT below the trained loops" in ax.get_title()
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("fit") and "measures nothing" in t for t in labels)


def test_analyze_reports_a_perturbed_runs_own_a_inf():
    rng = np.random.default_rng(4)
    res = _results(0.01 * rng.lognormal(0, 0.05, (4, 6)), 1)
    res.table.update(compaction=1e-3 / np.arange(1, 7) * rng.lognormal(0, 0.1, (4, 6)))
    analysis = analyze(res, n_boot=10)
    m = analysis["fits"]["a_inf_measured"]
    assert m["cycles"] == [1, 2, 3, 4, 5, 6]
    assert abs(m["a_inf"] - 0.01) < 4 * m["sem"]


def test_a_run_perturbed_later_is_fitted_on_its_regular_cycles_only():
    n = np.arange(1, 16)
    area = np.where(n <= 10, 0.01 + 0.05 / n, 5.0) * np.ones((3, 1))  # 5.0: perturbed
    res = _results(area * np.random.default_rng(5).lognormal(0, 0.02, (3, 15)), 11)
    res.table.update(compaction=1e-3 / n * np.ones((3, 1)))
    fixed = analyze(res, n_boot=10, a_inf=dict(a_inf=0.01, sem=0.0, source="given"))[
        "fits"]["area_fixed"]
    assert fixed["n_used"] == 10 and abs(fixed["exponent"] - 1.0) < 0.1


def test_the_report_of_a_perturbed_run_of_two_cycles_has_a_inf_and_no_slope():
    # two perturbed cycles give A_inf but no slope (it needs three): the report says so
    # instead of failing (it raised a TypeError on the JSON-ready None)
    rng = np.random.default_rng(5)
    res = _results(0.01 * rng.lognormal(0, 0.05, (4, 2)), 1)
    res.table.update(compaction=np.full((4, 2), 1e-3))
    analysis = analyze(res, n_boot=10)
    m = analysis["fits"]["a_inf_measured"]
    assert m["cycles"] == [1, 2] and m["slope"] is None
    line = [x for x in format_report(analysis).splitlines() if x.startswith("A_inf measured")]
    assert len(line) == 1 and "flat" not in line[0] and f"{m['a_inf']:.4g}" in line[0]
