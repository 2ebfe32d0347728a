"""`jaxgran sweep`: the grid, its validation, per-member contact params in one ensemble,
the summary and collapse, and a tiny end-to-end sweep whose points equal their runs alone."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import jaxgran as jg
from jaxgran.build import build, build_model, stiffest_params
from jaxgran.config import Config
from jaxgran.engine import check_relax_config
from jaxgran.errors import ConfigError
from jaxgran.packing import Packing, box_lengths
from jaxgran.protocol.ensemble import prepare_ensemble
from jaxgran.results import FORMAT, VERSION, Results
from jaxgran.sweep import format_summary, load_sweep, summarize, write_summary
from jaxgran.sweep.collapse import plot_collapse

SCRIPT = os.path.join(os.path.dirname(__file__), "scripts", "sweep_alone.py")
TINY = """
[sweep]
name = "tiny"

[grid]
"contact.mu" = [0.1, 0.3]

[base.run]
members = 1
[base.packing]
n = 32
phi = 0.70
[base.protocol]
strain_step = 1e-3
n_cycles = 2
[base.output]
snapshots = false
"""


def _write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# --- the grid ------------------------------------------------------------------------------

def test_grid_is_the_outer_product_grouped_by_what_an_ensemble_can_share(tmp_path):
    (tmp_path / "base.toml").write_text("[run]\nmembers = 2\n[contact]\nmu = 0.2\n")
    sweep = load_sweep(_write(tmp_path, """
[sweep]
name = "g"
base = "base.toml"
[grid]
packing.size_ratio = [1.4, 1.2]
"contact.mu" = [0.05, 1]
[base.protocol]
n_cycles = 3
"""))
    names = [p.name for p in sweep.points]
    assert names == ["size_ratio=1.4__mu=0.05", "size_ratio=1.4__mu=1",
                     "size_ratio=1.2__mu=0.05", "size_ratio=1.2__mu=1"]
    c = sweep.points[3].config
    assert (c.packing.size_ratio, c.contact.mu, c.protocol.n_cycles, c.run.members) == (
        1.2, 1.0, 3, 2)  # grid over base file over inline base
    assert c.run.name == "g/size_ratio=1.2__mu=1"
    groups = sweep.groups()  # mu is a params leaf, size_ratio is not
    assert [[p.name for p in g.points] for g in groups] == [names[:2], names[2:]]
    assert groups[0].slices == [(0, 2), (2, 4)] and groups[0].members == 4
    assert groups[0].key != groups[1].key
    merged = groups[0].merged_config("g")
    assert merged.run.members == 4 and merged.packing.size_ratio == 1.4


def test_linked_keys_and_static_switches_split_ensembles(tmp_path):
    sweep = load_sweep(_write(tmp_path, """
[grid]
"contact.normal+contact.k_n" = [["hertz", 1e5], ["hooke", 2000.0]]
"contact.reset_ratio" = [0.8, 1.0]
"""))
    assert [p.name for p in sweep.points] == [
        "normal=hertz__reset_ratio=0.8", "normal=hertz__reset_ratio=1",
        "normal=hooke__reset_ratio=0.8", "normal=hooke__reset_ratio=1"]
    hooke = sweep.points[2].config.contact
    assert (hooke.normal, hooke.k_n, hooke.reset_ratio) == ("hooke", 2000.0, 0.8)
    assert [len(g.points) for g in sweep.groups()] == [2, 2]


def test_presets_parse():
    mu = load_sweep("experiments/sweep_mu.toml")
    assert [p.config.contact.mu for p in mu.points] == [0.05, 0.1, 0.3, 1.0]
    assert len(mu.groups()) == 1 and mu.groups()[0].members == 40
    law = load_sweep("experiments/sweep_law.toml")
    assert [g.members for g in law.groups()] == [20, 20]
    assert [p.config.relax.dt for p in law.points] == [0.5, 0.5, 0.35, 0.35]


def test_a_runner_error_names_the_point_that_owns_the_member(tmp_path):
    from jaxgran.sweep.execute import in_point_terms

    sweep = load_sweep(_write(tmp_path, '[grid]\n"contact.mu" = [0.1, 0.3]\n'
                                        '[base.run]\nmembers = 2\nseed = 5\n'))
    group = sweep.groups()[0]
    text = in_point_terms("member 3 (seed 8) relaxes to P = 3 >= [protocol].p_max = 2: "
                          "lower [packing].phi", group, "s.toml")
    assert text == ("s.toml: point mu=0.3: member 1 (seed 6) relaxes to P = 3 >= "
                    "[protocol].p_max = 2: lower [packing].phi")
    assert in_point_terms("member 0 reached an overlap", group, "s.toml") == (
        "s.toml: point mu=0.1: member 0 reached an overlap")


def test_an_ensemble_run_with_other_contact_constants_is_not_resumed(tmp_path):
    from jaxgran.sweep.execute import check_member_params

    def group(mus, cycles):
        return load_sweep(_write(tmp_path, f'[sweep]\nname = "k"\n[grid]\n"contact.mu" = '
                                           f'{mus}\n[base.run]\nmembers = 1\n[base.protocol]\n'
                                           f'n_cycles = {cycles}\n')
                          ).groups()[0]

    old, longer, other = group([0.1, 0.3], 2), group([0.1, 0.3], 5), group([0.1, 0.5], 2)
    assert old.key == longer.key != other.key  # n_cycles may grow on a resume
    params = [build_model(p.config)[1] for p in old.points]
    area = np.ones((2, 1))
    results = _fake_results(area, area, area, "k")
    results.header["member_params"] = [{k: float(v) for k, v in vars(p).items()}
                                       for p in params]
    results.save(tmp_path / "ensemble")
    check_member_params(longer, tmp_path / "ensemble", params, "s.toml")  # the same: fine
    changed = [params[0], build_model(other.points[1].config)[1]]
    with pytest.raises(ConfigError, match=r"s.toml: point mu=0.3: .* other contact constants "
                                          r"\(\[contact\].mu 0.3 -> 0.5\)"):
        check_member_params(old, tmp_path / "ensemble", changed, "s.toml")


# --- validation: one line, exit code 2 -----------------------------------------------------

BAD = [
    ('[grid]\n"contact.muu" = [0.1]\n', r"unknown key \[grid\].contact.muu \(did you mean "
     r"'contact.mu'\?\)"),
    ('[grid]\n"contact.mu" = [0.1, -1.0]\n', r"point mu=-1: \[contact\].mu = -1.0: must be a "
     r"number >= 0"),
    ('[grid]\n"contact.mu" = 0.1\n', r"\[grid\].contact.mu = 0.1: must be a non-empty list"),
    ('[grid]\n"contact.mu" = [0.1, 0.1]\n', r"lists a value twice"),
    ('[grid]\n', r"\[grid\] is empty"),
    ('[grids]\n"contact.mu" = [0.1]\n', r"unknown table \[grids\] \(did you mean 'grid'\?\)"),
    ('[sweep]\nbase = "nope.toml"\n[grid]\n"contact.mu" = [0.1]\n',
     r"\[sweep\].base = 'nope.toml': no such file"),
    ('[grid]\n"contact.mu" = [0.1]\n[base.contct]\nmu = 1\n',
     r"unknown section \[base.contct\] \(did you mean 'contact'\?\)"),
    ('[grid]\n"contact.normal+contact.k_n" = [["hertz"]]\n', r"a linked key takes a list"),
    ('[grid]\n"run.name" = ["a"]\n', r"run name is set by the sweep"),
]


@pytest.mark.parametrize("text, message", BAD)
def test_a_bad_sweep_file_is_refused_naming_the_key(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        load_sweep(_write(tmp_path, text))


# the first in a subprocess (a process start costs ~5 s), the others through the same
# entry point in this process; all three in subprocesses in the integration tier
@pytest.mark.parametrize("text, message, via", [
    (*BAD[0], "subprocess"), (*BAD[1], "main"), (*BAD[6], "main"),
    pytest.param(*BAD[1], "subprocess", marks=pytest.mark.integration),
    pytest.param(*BAD[6], "subprocess", marks=pytest.mark.integration)])
def test_the_cli_refuses_it_in_one_line_with_exit_code_2(tmp_path, text, message, via,
                                                         capsys):
    path = _write(tmp_path, text)
    args = ["sweep", str(path), "--out", str(tmp_path / "out")]
    if via == "subprocess":
        out = subprocess.run([sys.executable, "-m", "jaxgran", *args], capture_output=True,
                             text=True, timeout=300)
        code, err = out.returncode, out.stderr
    else:
        from jaxgran.cli import main

        capsys.readouterr()
        code, err = main(args), capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("jaxgran sweep: error: ") and str(path) in lines[0]
    import re
    assert re.search(message, lines[0])
    assert not (tmp_path / "out").exists()  # refused before anything ran


# --- per-member params ---------------------------------------------------------------------

def _packings(k=2, n=24):
    """k copies of n disks on a square lattice, loose (no overlap: nothing to relax)."""
    radius = jg.bidisperse_radii(n)
    lengths = box_lengths(radius, 0.5, 1.0)
    side = int(np.ceil(np.sqrt(n)))
    grid = (np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n]
            + 0.5) * lengths / side
    return [Packing(position=grid, radius=radius, mass=np.ones(n), lo=np.zeros(2), hi=lengths,
                    seed=s) for s in range(k)]


def test_prepare_ensemble_carries_one_params_set_per_member():
    model = jg.ContactModel()
    mus = [0.1, 0.3, 1.0]
    member_params = [jg.contact_params(k_n=1e5, k_t=2e4, mu=m) for m in mus]
    _, system, _ = prepare_ensemble(model, None, _packings(3), member_params=member_params)
    np.testing.assert_array_equal(np.asarray(system.params.mu), mus)
    np.testing.assert_array_equal(np.asarray(system.params.k_n), [1e5] * 3)
    one = member_params[0]
    with pytest.raises(ValueError, match="not both"):
        prepare_ensemble(model, one, _packings(3), member_params=member_params)
    with pytest.raises(ValueError, match="not both and not neither"):
        prepare_ensemble(model, None, _packings(3))
    with pytest.raises(ValueError, match="3 entries for 2 packings"):
        prepare_ensemble(model, None, _packings(2), member_params=member_params)


def test_the_time_step_is_sized_for_the_stiffest_member():
    soft = Config().replace(packing={"n": 24}, run={"members": 1})
    stiff = soft.replace(contact={"k_n": 9e5, "k_t": 9e5 * 2 / 7})
    params = [build_model(c)[1] for c in (soft, stiff)]
    r = build(soft.replace(run={"members": 2}), _packings(2), member_params=params)
    alone_stiff = build(stiff, _packings(1))
    alone_soft = build(soft, _packings(1))
    assert r.bound == pytest.approx(alone_stiff.bound, rel=1e-12)
    assert r.bound < 0.7 * alone_soft.bound  # sized for the stiff one, not the first
    assert r.relaxation.dt_max == pytest.approx(alone_stiff.relaxation.dt_max, rel=1e-12)
    np.testing.assert_array_equal(np.asarray(r.system.params.k_n), [1e5, 9e5])
    assert float(stiffest_params(params).k_n) == 9e5
    check_relax_config(r.model, r.relaxation, r.system, soft.relax.overlap)
    with pytest.raises(ValueError, match="exceeds the Verlet stability bound"):
        # the first (soft) member's own time step would not be stable for the stiff one
        check_relax_config(r.model, alone_soft.relaxation, r.system,
                                     soft.relax.overlap)


# --- the summary and the collapse ----------------------------------------------------------

def _fake_results(area, compaction, slip, name):
    members, cycles = area.shape
    header = dict(format=FORMAT, version=VERSION, members=members, n=64, cycles_done=cycles,
                  not_converged=0, relaxations=10, complete=True,
                  config=Config().replace(run={"name": name, "members": members}).to_dict())
    return Results(header=header, rows={"member": np.zeros(0, int)},
                   table=dict(area=area, compaction=compaction, slip_normalised=slip),
                   contact_keys=[[] for _ in range(members)])


def _laws(rng, a_inf, b_amp, theta, members=6, cycles=12, noise=0.02):
    n = np.arange(1, cycles + 1)
    area = (a_inf + b_amp * n ** -theta) * rng.lognormal(0, noise, (members, cycles))
    compaction = 2e-3 * n ** -1.0 * rng.lognormal(0, noise, (members, cycles))
    compaction[:, -1] = np.nan
    slip = np.where(n == 1, 1.0, 0.02) * rng.lognormal(0, noise, (members, cycles))
    return area, compaction, slip


def test_summary_fits_every_point_and_uses_a_measured_a_inf(tmp_path):
    rng = np.random.default_rng(1)
    sweep = load_sweep(_write(tmp_path, '[sweep]\nname = "fake"\n[grid]\n'
                                        '"contact.mu" = [0.1, 0.3, 1.0]\n'))
    out = tmp_path / "out"
    for point, theta in zip(sweep.points[:2], (1.0, 0.6)):
        _fake_results(*_laws(rng, 1e-4, 1e-3, theta), point.name).save(out / point.name)
    # a perturbed companion for mu = 0.3: flat A_n at the true A_inf
    flat = 1e-4 * rng.lognormal(0, 0.02, (4, 8))
    companion = _fake_results(flat, flat * np.nan, flat, "companion")
    companion.header["config"]["perturbation"]["from_cycle"] = 1  # perturbed from cycle 1
    companion.save(out / "mu=0.3" / "perturbed")
    summary = summarize(sweep, out, n_boot=50)
    free, measured, missing = summary["points"]
    assert missing == dict(point="mu=1", missing=True)
    assert free["A_inf_source"] == "free fit" and measured["A_inf_source"].startswith("measured")
    assert measured["A_inf"] == pytest.approx(np.mean(flat), rel=1e-12)
    assert free["theta"] == pytest.approx(1.0, abs=0.15)
    assert measured["theta"] == pytest.approx(0.6, abs=0.05)  # with A_inf held fixed
    for p in (free, measured):
        assert p["b"] == pytest.approx(1.0, abs=0.05) and p["a"] == pytest.approx(2e-3, rel=0.1)
        assert p["S_plateau"] == pytest.approx(0.02, rel=0.05) and p["S_plateau_err"] > 0
        assert p["theta_err"] > 0 and p["B_err"] > 0
    text = format_summary(summary)
    assert "reduced units" in text and "mu=1" in text and "(not run yet)" in text
    paths = write_summary(summary, out)
    csv = paths[1].read_text().splitlines()
    assert csv[0].startswith("# reduced units") and csv[1].startswith("point,members")
    assert len(csv) == 2 + 3
    assert json.loads(paths[2].read_text())["points"][0]["point"] == "mu=0.1"
    assert paths[3].stat().st_size > 10_000


def test_collapse_draws_every_fitted_point_rescaled():
    points = []
    for k, (b_amp, a) in enumerate(((1e-3, 2e-3), (3e-3, 5e-4))):
        n = np.arange(1, 11)
        points.append(dict(point=f"p{k}", theta=1.0, B=b_amp, A_inf=1e-4, a=a, b=1.0,
                           A_inf_source="free fit", curves=dict(
                               n=n.tolist(), area=(1e-4 + b_amp / n).tolist(),
                               area_sem=[0.0] * 10, compaction=(a / n).tolist(),
                               compaction_sem=[0.0] * 10)))
    points.append(dict(point="nofit", theta=None, B=None, A_inf=None, a=None, b=None,
                       A_inf_source="free fit", curves=dict(n=[1], area=[1.0], area_sem=[0],
                                                            compaction=[None],
                                                            compaction_sem=[None])))
    fig = plot_collapse(dict(sweep="s", n_min=1, points=points))
    left, right = fig.axes
    for ax in (left, right):
        drawn = [c for c in ax.containers if c.get_label().startswith("p")]
        assert len(drawn) == 2
        for container in drawn:  # both points on 1/n after rescaling
            x, y = container.lines[0].get_data()
            np.testing.assert_allclose(y, 1.0 / np.asarray(x), rtol=1e-12)
    assert "no A_n fit to draw: nofit" in fig.get_suptitle()
    assert "no X_n fit to draw: nofit" in fig.get_suptitle()


# --- end to end, and a member equals itself alone -------------------------------------------

@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    sweep_file = folder / "tiny.toml"
    sweep_file.write_text(TINY)
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_max_isa=AVX")
    out = subprocess.run([sys.executable, SCRIPT, str(sweep_file), str(folder)], env=env,
                         capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stderr[-3000:]
    return folder, json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.integration
def test_tiny_sweep_writes_points_summary_and_figure(tiny_sweep):
    folder, verdict = tiny_sweep
    assert verdict["code"] == 0 and verdict["again"] == 0
    out = folder / "sweep"
    for name in ("mu=0.1", "mu=0.3"):
        results = Results.load(out / name)  # what jaxgran analyze and plot read
        assert results.members == 1 and results.cycles_done == 2
        assert results.header["config"]["contact"]["mu"] == float(name[3:])
        from jaxgran.analysis.report import analyze
        from jaxgran.plots import plot
        assert len(analyze(results, n_boot=10)["cycles"]["n"]) == 2
        assert plot(results).skipped.keys() <= {"fig4_area", "fig5_compaction"}
    ensembles = list((out / ".ensembles").iterdir())
    assert len(ensembles) == 1 and Results.load(ensembles[0]).members == 2
    for name in ("summary.txt", "summary.csv", "summary.json", "collapse.png"):
        assert (out / name).stat().st_size > 0
    assert len((out / "summary.csv").read_text().splitlines()) == 2 + 2


@pytest.mark.integration
def test_a_finished_sweep_reruns_without_work(tiny_sweep):
    _, verdict = tiny_sweep
    assert verdict["again_s"] < 60  # resumed: nothing left to run, only the summary


@pytest.mark.integration
def test_each_point_equals_its_run_alone_bit_for_bit(tiny_sweep):
    _, verdict = tiny_sweep
    for name, mu in (("mu=0.1", 0.1), ("mu=0.3", 0.3)):
        v = verdict["points"][name]
        assert v["mu"] == [mu] and v["cycles"] == 2
        assert v["rows"][0] == v["rows"][1] > 0
        assert len(v["equal"]) == 11, v["equal"]  # every row field, bit for bit
        assert v["table_equal"] == v["table_keys"]
        assert v["keys_equal"]
    a, b = verdict["points"]["mu=0.1"], verdict["points"]["mu=0.3"]
    assert a["slip"] != b["slip"]  # same packing, its own mu: other slips
