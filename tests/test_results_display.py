"""Displaying a Results: a short repr, an HTML per-cycle table, a pandas DataFrame and the
CSV export (``jaxgran analyze DIR --csv``), all from the same per-cycle summary."""

import csv
import io
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from synthetic import synthetic_results  # noqa: E402

from jaxgran.analysis.report import cycle_summary, write_csv  # noqa: E402
from jaxgran.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def results():
    return synthetic_results(6, members=3)


def _sem(values):
    return np.std(values, axis=0, ddof=1) / np.sqrt(values.shape[0])


def test_repr_is_short_and_says_what_the_run_is(results):
    text = repr(results)
    assert len(text) < 250 and "\n" not in text
    for part in ("synthetic: 3 members x 40 disks", "6 of 6 cycles done", "mu = 0.5",
                 "P_max = 2.0", "cycle 6:"):
        assert part in text
    area = np.mean(results.table["area"][:, -1])
    assert f"<A_n> = {area:.4g}" in text
    assert f"<Phi_n(P_max)> = {np.mean(results.table['phi_max'][:, -1]):.5f}" in text


def test_html_is_the_per_cycle_table(results):
    page = results._repr_html_()
    assert page.count("<tr>") == 1 + 6  # header and one row per cycle
    for title in ("A_n", "&Phi;_n(P_max)", "X_n", "S_n", "&Delta;net(P_max)"):
        assert f"<th>{title}</th>" in page
    t = results.table
    first = f"<td>1</td><td>{np.mean(t['area'][:, 0]):.4g} &plusmn; {_sem(t['area'])[0]:.2g}"
    assert first in page
    long = synthetic_results(25, members=2)._repr_html_()
    assert long.count("<tr>") == 1 + 20 + 1  # first 10, "...", last 10
    assert "<td>10</td>" in long and "<td>11</td>" not in long and "<td>25</td>" in long


def test_to_dataframe_matches_the_table(results):
    pandas = pytest.importorskip("pandas")
    frame = results.to_dataframe()
    assert isinstance(frame, pandas.DataFrame)
    assert frame.index.name == "n" and frame.index.tolist() == [1, 2, 3, 4, 5, 6]
    t = results.table
    np.testing.assert_allclose(frame["area_mean"], np.mean(t["area"], axis=0))
    np.testing.assert_allclose(frame["area_sem"], _sem(t["area"]))
    assert np.isnan(frame["compaction_mean"].iloc[-1])  # X_n needs the next cycle
    assert np.isnan(frame["network_change_pmax_mean"].iloc[0])


def test_to_dataframe_without_pandas_says_how_to_get_it(results, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas -> ImportError
    with pytest.raises(ImportError, match=r"pip install 'jaxgran\[pandas\]'"):
        results.to_dataframe()


def _read_csv(text):
    rows = list(csv.reader(io.StringIO(text)))
    return rows[0], np.array(rows[1:], float)


def test_csv_holds_the_summary(results):
    buffer = io.StringIO()
    summary = cycle_summary(results)
    write_csv(summary, buffer)
    header, values = _read_csv(buffer.getvalue())
    assert header[:3] == ["n", "area_mean", "area_sem"] and header == list(summary)
    np.testing.assert_array_equal(values[:, 0], np.arange(1, 7))
    np.testing.assert_array_equal(values[:, 1], np.mean(results.table["area"], axis=0))
    assert np.isnan(values[-1, header.index("compaction_mean")])


def test_cli_csv_to_stdout_and_to_a_file(results, tmp_path, capsys):
    results.save(tmp_path)
    assert main(["analyze", str(tmp_path), "--csv"]) == 0
    header, values = _read_csv(capsys.readouterr().out)
    assert values.shape == (6, len(header))
    target = tmp_path / "table.csv"
    assert main(["analyze", str(tmp_path), "--csv", str(target)]) == 0
    assert f"wrote {target}" in capsys.readouterr().err
    np.testing.assert_array_equal(_read_csv(target.read_text())[1], values)


def test_the_turning_point_keys_load_back_equal_and_as_views_of_one_array(results, tmp_path):
    # an archive decompresses an array again on every access: reading keys_values per
    # entry held one whole copy per entry, 24 GB when the 100-member study resumed
    from jaxgran.results import Results

    back = Results.load(results.save(tmp_path))
    entries = [k for member in back.contact_keys for _, _, k in member]
    assert len(entries) == 3 * 6 * 2
    assert len({id(k.base) for k in entries}) == 1
    for saved, loaded in zip(results.contact_keys, back.contact_keys):
        assert [(c, l) for c, l, _ in saved] == [(c, l) for c, l, _ in loaded]
        assert all(np.array_equal(a, b) for (_, _, a), (_, _, b) in zip(saved, loaded))
