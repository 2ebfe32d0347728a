"""The text report says where a fit is weak: one member (no bootstrap), few degrees of
freedom, an error as large as the value, failed resamples, cycle 1 inside the fit; missing
values keep the table aligned."""

import copy

import jax

jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402
from synthetic import synthetic_results  # noqa: E402

from jaxgran.analysis.report import analyze, format_report  # noqa: E402


@pytest.fixture(scope="module")
def one_member():
    return analyze(synthetic_results(6, members=1), n_boot=8)


@pytest.fixture(scope="module")
def four_cycles():
    return analyze(synthetic_results(4, members=3), n_boot=8)


def _fit_line(text, symbol):
    return next(line for line in text.splitlines() if line.startswith("fit ")
                and f": {symbol} = " in line)


def test_one_member_error_is_not_called_a_bootstrap(one_member):
    text = format_report(one_member)
    assert "bootstrap over" not in text
    line = _fit_line(text, "theta")
    assert "Gauss-Newton standard error, not a bootstrap: 1 member" in line
    assert one_member["fits"]["area"]["error_source"] == "gauss-newton"
    assert "note: one member: no bootstrap spread" in text  # the bootstrap's note, in text


def test_ensemble_error_is_a_bootstrap():
    analysis = analyze(synthetic_results(8, members=3), n_boot=8)
    assert analysis["fits"]["area"]["error_source"] == "bootstrap"
    line = _fit_line(format_report(analysis), "theta")
    assert "(bootstrap over 3 members, 8 of 8 resamples)" in line


def test_few_degrees_of_freedom_warned(four_cycles):
    text = format_report(four_cycles)
    assert ("warning: 4 points for 3 parameters leave 1 degree of freedom: theta is hardly "
            "constrained") in text
    assert "warning: 3 points for 2 parameters leave 1 degree of freedom: b" in text
    many = format_report(analyze(synthetic_results(8, members=3), n_boot=8))
    assert "degree of freedom: theta" not in many and "5 degrees of freedom" in many


def test_error_as_large_as_value_and_failed_resamples_reported(four_cycles):
    analysis = copy.deepcopy(four_cycles)
    assert "is not determined" not in format_report(analysis)
    fit = analysis["fits"]["area"]
    fit["exponent_err"] = 1.01 * abs(fit["exponent"])
    fit["failed"], fit["note"] = 3, "3 of 8 resamples did not converge; spread over the rest"
    text = format_report(analysis)
    assert ("warning: the error on theta is as large as theta itself: theta is not "
            "determined") in text
    assert "note: 3 of 8 resamples did not converge; spread over the rest" in text
    assert "5 of 8 resamples" in _fit_line(text, "theta")


def test_cycle_one_in_the_fit_suggests_n_min_2():
    results = synthetic_results(8, members=3)
    assert "`--n-min 2`" in format_report(analyze(results, n_boot=8))
    assert "--n-min" not in format_report(analyze(results, n_min=2, n_boot=8))


def test_missing_values_keep_the_table_aligned(one_member):
    lines = format_report(one_member).splitlines()
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith("n "))
    table = lines[start:start + 7]
    assert "nan" in table[1] and "nan" in table[-1]  # no sem, no network change, no X_n
    assert len({len(line) for line in table}) == 1
    # every column ends where its header ends
    header_ends = [i for i, c in enumerate(table[0]) if c != " " and (
        i + 1 == len(table[0]) or table[0][i + 1] == " ")]
    for row in table[1:]:
        assert all(row[i] != " " for i in header_ends)


def test_each_member_gets_its_own_compaction_exponent():
    import numpy as np

    from jaxgran.analysis.members import member_compaction_exponents

    n = np.arange(1, 31, dtype=float)
    rng = np.random.default_rng(1)
    x = np.stack([3e-4 * n ** -b * np.exp(0.05 * rng.normal(size=n.size))
                  for b in (1.0, 0.3, 0.6)])
    x[:, -1] = np.nan                  # X_n of the last cycle is not known yet
    x[1, 5] = -1e-5                    # a cycle that dilated: no logarithm
    x[2, 3:] = np.nan                  # a member only three cycles in
    out = member_compaction_exponents(x, n_min=2)
    assert abs(out["b"][0] - 1.0) < 0.05 and abs(out["b"][1] - 0.3) < 0.05
    assert out["b"][2] is None and out["points"] == [28, 27, 2]
    assert out["left_out"] == [0, 1, 0] and (out["n_min"], out["n_max"]) == (2, 29)
    assert out["min"] == out["b"][1] and out["max"] == out["b"][0]


def test_the_report_gives_the_members_spread_of_b():
    text = format_report(analyze(synthetic_results(8, members=3), n_boot=8, n_min=2))
    line = next(line for line in text.splitlines() if line.startswith("per member"))
    # the synthetic members compact as 2e-3 / n each: every member's b is near 1
    assert "n = 2..7" in line and "3 of 3 members with b >= 0.8" in line


def test_the_report_says_where_relaxations_did_not_converge():
    import numpy as np

    from jaxgran import status as st

    results = synthetic_results(5, members=2)
    status = results.rows["status"].copy()
    hit = np.flatnonzero((results.rows["member"] == 1) & (results.rows["cycle"] == 3)
                         & (results.rows["leg"] == 1))[2]
    status[hit] = st.MAX_STEPS
    results.rows["status"] = status
    results.header["not_converged"] = 1
    analysis = analyze(results, n_boot=4)
    assert analysis["run"]["not_converged_at"] == [dict(
        member=1, cycle=3, leg="decompress", pressure=float(results.rows["pressure"][hit]),
        status="max_steps")]
    assert "not converged: member 1, cycle 3, decompress at P = " in format_report(analysis)
    assert analyze(synthetic_results(5, members=2), n_boot=4)["run"]["not_converged_at"] == []


def test_a_table_without_compaction_is_analysed_without_the_members_b():
    # a readout run's table has no X_n (one cycle of training before the readout)
    results = synthetic_results(2, members=2)
    del results.table["compaction"]
    analysis = analyze(results, n_boot=4)
    assert "compaction_members" not in analysis["fits"]
    assert "per member" not in format_report(analysis)
