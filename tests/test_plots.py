"""Figures from synthetic results: pyplot's backend untouched, Figure objects returned,
runs of any length (one cycle skips the figures it cannot draw, with a note), colour by
cycle, the member option, plain integer cycle ticks."""

import io
import pathlib
import re
import subprocess
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from synthetic import synthetic_results  # noqa: E402

from jaxgran.analysis.report import analyze  # noqa: E402
from jaxgran.cli import main  # noqa: E402
from jaxgran.plots import (  # noqa: E402
    Figures,
    NothingToPlot,
    plot,
    plot_area,
    plot_loops,
    plot_low_high,
)

ALL = ["fig3_loops", "fig4_area", "fig5_compaction", "fig6_slip", "fig8_low_high", "network"]
TWO_CYCLES_OR_MORE = {"fig5_compaction", "fig8_low_high", "network"}


def _draw(fig):
    fig.savefig(io.BytesIO(), format="png")  # lays the figure out: tick labels exist


def test_plotting_leaves_pyplot_backend_alone():
    # A fresh interpreter: the user picked a backend and has pyplot open.
    code = f"""
import sys
sys.path.insert(0, {str(pathlib.Path(__file__).parent)!r})
import matplotlib
matplotlib.use("svg")
import matplotlib.pyplot as plt
import jaxgran.plots
from synthetic import synthetic_results
figures = jaxgran.plots.plot(synthetic_results(2))
print(matplotlib.get_backend(), plt.get_fignums(), len(figures))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    # backend still the user's, no figure registered with pyplot (a later plt.show() shows
    # the user's own figures only), all six drawn
    assert out == ["svg", "[]", "6"]


def test_plot_returns_figures_and_writes_files(tmp_path):
    results = synthetic_results(8)
    figures = plot(results, tmp_path, analyze(results, n_boot=8))
    assert isinstance(figures, Figures) and list(figures) == ALL
    assert all(isinstance(fig, Figure) for fig in figures.values())
    assert figures.skipped == {} and figures.notes() == []
    assert figures.paths == [tmp_path / f"{name}.png" for name in ALL]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in figures.paths)
    # the notebook display: one inline image per figure
    assert figures._repr_html_().count("<img src=\"data:image/png;base64,") == len(ALL)
    assert figures["fig3_loops"]._repr_png_()[:4] == b"\x89PNG"
    assert plot(results, analysis=analyze(results, n_boot=8)).paths == []


@pytest.mark.parametrize("cycles", [1, 2])
def test_short_runs_plot_and_note_what_is_skipped(cycles, tmp_path):
    figures = plot(synthetic_results(cycles), tmp_path)
    skipped = TWO_CYCLES_OR_MORE if cycles == 1 else set()
    assert set(figures.skipped) == skipped
    assert list(figures) == [name for name in ALL if name not in skipped]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}.png" for n in figures)
    for note in figures.notes():
        assert "\n" not in note and re.search(r"needs? at least 2 cycles, the run has 1$", note)
    # a colour bar by cycle from two cycles on; one loop has none
    assert len(figures["fig3_loops"].axes) == (1 if cycles == 1 else 2)
    if cycles == 1:
        with pytest.raises(NothingToPlot, match="at least 2 cycles"):
            plot_low_high(synthetic_results(1))


def test_cli_plot_member_and_notes(tmp_path, capsys):
    synthetic_results(1).save(tmp_path)
    assert main(["plot", str(tmp_path), "--member", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line for line in out if line.startswith("wrote")] == [
        f"wrote {tmp_path / 'figures' / name}.png" for name in ALL
        if name not in TWO_CYCLES_OR_MORE]
    assert sorted(line.split(":")[0] for line in out if line.startswith("skipped")) == sorted(
        f"skipped {name}" for name in TWO_CYCLES_OR_MORE)
    assert main(["plot", str(tmp_path), "--member", "3"]) == 2
    assert "--member 3: the run has 3 members (0 .. 2)" in capsys.readouterr().err


def test_loops_coloured_by_cycle_with_colour_bar_for_the_member_asked():
    results = synthetic_results(5)
    fig = plot_loops(results, member=2)
    ax, bar = fig.axes
    assert bar.get_ylabel() == "cycle $n$"
    lines = ax.get_lines()
    assert len(lines) == 2 * 5  # a compression and a decompression curve per cycle
    colours = [tuple(line.get_color()) for line in lines[::2]]
    assert len(set(colours)) == 5
    # solid compression, dashed decompression, in the cycle's colour
    assert [line.get_linestyle() for line in lines[:2]] == ["-", "--"]
    assert lines[0].get_color() == lines[1].get_color()
    rows = results.rows
    member2 = rows["phi"][(rows["member"] == 2) & (rows["cycle"] == 5) & (rows["leg"] == 0)]
    np.testing.assert_array_equal(lines[8].get_xdata()[1:], member2)
    assert "member 2" in ax.get_title()
    with pytest.raises(ValueError, match="member 3 does not exist: the run has 3 members"):
        plot_loops(results, member=3)


def test_cycle_axis_ticks_are_plain_integers():
    results = synthetic_results(12)
    fig = plot_area(results, analyze(results, n_boot=8))
    _draw(fig)
    ax = fig.axes[0]
    low, high = ax.get_xlim()
    labels = [t.get_text() for t in ax.get_xticklabels()
              if low <= t.get_position()[0] <= high and t.get_text()]
    assert labels == ["1", "2", "5", "10"]
    assert all(not t.get_text() for t in ax.get_xticklabels(minor=True))


def test_low_high_panels_zoom_separately_with_legends():
    fig = plot_low_high(synthetic_results(8), member=1)
    left, right = fig.axes
    assert left.get_xlim() != right.get_xlim()
    # each panel spans its own loops only: the late loops sit at higher packing fraction
    assert right.get_xlim()[0] > left.get_xlim()[0]
    for ax, cycles in ((left, ["n = 1", "n = 2", "n = 3"]), (right, ["n = 6", "n = 7", "n = 8"])):
        legends = [a for a in ax.get_children() if type(a).__name__ == "Legend"]
        texts = [[t.get_text() for t in legend.get_texts()] for legend in legends]
        assert cycles in texts and ["compression", "decompression"] in texts
        assert not any(re.match(r"n=\d", t.get_text()) for t in ax.texts)  # no annotations


def test_cli_plot_compare_draws_exponents_against_n_from_runs_and_saved_analyses(
        tmp_path, capsys):
    import json

    from jaxgran.plots_compare import exponent_points, load_analysis

    run, other = tmp_path / "run", tmp_path / "other"
    synthetic_results(8).save(run)
    synthetic_results(6).save(other)
    saved = analyze(synthetic_results(7), n_boot=8)
    saved["run"]["n"], saved["run"]["mu"] = 4 * saved["run"]["n"], 0.3
    (tmp_path / "analysis.json").write_text(json.dumps(saved))
    assert main(["plot", str(run), "--to", str(tmp_path / "figs"), "--compare", str(other),
                 str(tmp_path / "analysis.json")]) == 0
    assert f"wrote {tmp_path / 'figs' / 'exponents.png'}" in capsys.readouterr().out
    assert (tmp_path / "figs" / "exponents.png").read_bytes()[:4] == b"\x89PNG"
    # a saved analysis enters as written; a folder is analysed with the fits' n_min
    points = exponent_points([load_analysis(tmp_path / "analysis.json"),
                              load_analysis(other, n_min=2)])
    assert points[0]["n"] == saved["run"]["n"] and points[0]["mu"] == 0.3
    assert points[0]["theta"][0] == saved["fits"]["area"]["exponent"]
    assert points[1]["n_min"] == 2 and points[1]["theta"] is not None
    assert main(["plot", str(run), "--compare", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert "--compare" in err and "nothing" in err and "Traceback" not in err


def test_area_and_compaction_figures_show_the_seeds_slope_beside_the_fit():
    from jaxgran.plots import plot_compaction

    results = synthetic_results(8)
    analysis = analyze(results, n_boot=8)
    for fig in (plot_area(results, analysis), plot_compaction(results, analysis)):
        lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
        (name,) = [k for k in lines if k.startswith("slope $-1$")]
        x, y = (np.asarray(v, float) for v in lines[name].get_data())
        assert np.allclose(x * y, x[0] * y[0])  # a 1/n line
        assert any(k.startswith("fit:") for k in lines)


def test_the_comparison_leaves_out_a_theta_whose_held_a_inf_is_above_the_loops():
    from jaxgran.plots_compare import exponent_points

    res = synthetic_results(8)
    below = analyze(res, n_boot=8, a_inf=dict(a_inf=0.0, sem=0.0, source="given"))
    late = float(np.asarray(res.table["area"])[:, -3:].mean())  # the last loops' level
    above = analyze(res, n_boot=8, a_inf=dict(a_inf=late, sem=0.0, source="given"))
    assert below["fits"]["area_fixed"]["margin"]["below"]
    # the fit itself goes through: only the margin leaves its theta out
    assert above["fits"]["area_fixed"]["ok"]
    assert not above["fits"]["area_fixed"]["margin"]["below"]
    kept, left_out = exponent_points([below, above])
    assert kept["theta_fixed"][0] == below["fits"]["area_fixed"]["exponent"]
    assert left_out["theta_fixed"] is None and left_out["theta"] is not None
