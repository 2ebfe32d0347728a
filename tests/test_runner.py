"""A whole run from a Config: results file, checkpoint/resume, snapshots, CLI."""

import json
import os

import numpy as np
import pytest

import jaxgran as jg
from jaxgran.cli import main
from jaxgran.config import Config, ConfigError
from jaxgran.io.configuration import read_extxyz
from jaxgran.results import Results
from jaxgran.runner import run

from conftest import TINY_RUN, interrupted_run

TINY = TINY_RUN  # 2 x 40 disks, 2 cycles to P_max = 10 (conftest)


@pytest.fixture(scope="module")
def straight(trained_run):
    """The session's tiny run (trained once, shared with the docs examples)."""
    return trained_run.folder, trained_run.results


def test_results_file_is_self_describing(straight):
    out, results = straight
    back = Results.load(out)
    h = back.header
    assert h["complete"] and h["cycles_done"] == 2
    assert h["config"] == TINY.to_dict()
    assert h["seeds"] == [3, 4] and h["members"] == 2 and h["n"] == 40
    assert "small-disk diameter" in h["units"] and h["precision"] == "float64"
    for key in ("jaxgran", "jax", "numpy", "python", "relaxation", "cycle_wall_time_s"):
        assert key in h
    # rows, turning points and table all count cycles from 1, and the header says so
    assert "cycles count from 1" in h["cycle_numbering"]
    assert back.rows["cycle"].min() == 1 and back.rows["cycle"].max() == h["cycles_done"]
    assert [c for c, _, _ in back.contact_keys[0]] == [1, 1, 2, 2]
    assert back.table["area"].shape[1] == h["cycles_done"]
    assert h["relaxation"]["dt_max"] < h["relaxation"]["verlet_bound"]
    assert len(h["cycle_wall_time_s"]) == 2
    assert back.table["area"].shape == (2, 2)
    np.testing.assert_array_equal(back.rows["pressure"], results.rows["pressure"])
    assert back.rows["stress"].shape[1:] == (2, 2)
    assert back.rows["wall_force"].shape[1:] == (4, 2)
    assert np.all(back.rows["status"] == jg.status.CONVERGED)
    assert h["not_converged"] == 0 and h["relaxations"] == back.rows["status"].size
    # every turning point has its contacts; areas are positive
    assert [len(k) for k in back.contact_keys] == [4, 4]
    assert np.all(back.table["area"] > 0)
    assert not (out / "results.npz.tmp").exists()


def test_a_version_2_file_is_read_with_cycles_from_one(straight, tmp_path):
    """Files of format version 2 counted row_cycle and keys_cycle from 0: read back, they
    say what a version-3 file says (and a resume merges them with new rows correctly)."""
    _, results = straight
    old = Results(header=dict(results.header, version=2, cycle_numbering="row_cycle counts "
                              "from 0"),
                  rows=dict(results.rows, cycle=results.rows["cycle"] - 1),
                  table=results.table, checkpoint=results.checkpoint,
                  contact_keys=[[(c - 1, l, k) for c, l, k in e] for e in results.contact_keys])
    old.save(tmp_path)
    back = Results.load(tmp_path)
    assert "cycles count from 1" in back.header["cycle_numbering"]
    np.testing.assert_array_equal(back.rows["cycle"], results.rows["cycle"])
    assert [[(c, l) for c, l, _ in e] for e in back.contact_keys] == [
        [(c, l) for c, l, _ in e] for e in results.contact_keys]
    np.testing.assert_array_equal(jg.protocol.cycle_table(back.rows, back.contact_keys)["area"],
                                  jg.protocol.cycle_table(results.rows,
                                                          results.contact_keys)["area"])
    # saved again (as a resumed run saves it), it stays numbered from 1
    back.save(tmp_path)
    again = Results.load(tmp_path)
    assert again.header["version"] == results.header["version"]
    np.testing.assert_array_equal(again.rows["cycle"], results.rows["cycle"])
    assert [[(c, l) for c, l, _ in e] for e in again.contact_keys] == [
        [(c, l) for c, l, _ in e] for e in results.contact_keys]


def test_phi_max_is_interpolated_at_p_max(straight):
    _, results = straight
    t = results.table
    # landed rows lie within the window above P_max; the interpolated Phi lies below them
    assert np.all(t["p_landed"] >= 10.0) and np.all(t["p_landed"] <= 10.0 * 1.02)
    assert np.all(t["phi_max"] <= t["phi_landed"])
    assert np.all(t["phi_landed"] - t["phi_max"] < 3e-3 * 0.8)


def test_snapshots_at_every_turning_point(straight):
    out, results = straight
    frames = read_extxyz(out / "snapshots" / "member_01.xyz")
    assert [(f["info"]["cycle"], f["info"]["point"]) for f in frames] == [
        (1, "P_max"), (1, "P_zero"), (2, "P_max"), (2, "P_zero")]
    r = results.rows
    sel = (r["member"] == 1) & r["landed"]
    np.testing.assert_allclose([f["info"]["P"] for f in frames[::2]], r["pressure"][sel])
    assert frames[0]["position"].shape == (40, 2)
    # the walls in the frame are the compressed ones: Phi from the frame matches the row
    f = frames[0]
    area = np.prod(f["hi"] - f["lo"])
    np.testing.assert_allclose(np.pi * np.sum(f["radius"] ** 2) / area, f["info"]["phi"],
                               rtol=1e-9)


def test_resume_continues_exactly(straight, tmp_path):
    _, whole = straight
    first = run(TINY.replace(protocol={"n_cycles": 1}), tmp_path, progress=False)
    assert first.cycles_done == 1 and first.checkpoint is not None
    resumed = run(TINY, tmp_path, progress=False)
    assert resumed.cycles_done == 2 and resumed.header["resumed"]
    for key in ("pressure", "phi", "slip", "cycle", "leg", "iterations"):
        np.testing.assert_allclose(resumed.rows[key], whole.rows[key], rtol=1e-9, atol=1e-12,
                                   err_msg=key)
    np.testing.assert_allclose(resumed.table["area"], whole.table["area"], rtol=1e-9)
    # a finished run is returned as it is, not recomputed
    again = run(TINY, tmp_path, progress=False)
    assert again.header["wall_time_s"] == resumed.header["wall_time_s"]


@pytest.mark.integration  # one more cycle of the tiny run, compiled for its time step
def test_a_resumed_run_keeps_the_time_step_it_started_with(straight, tmp_path):
    """The header's Verlet bound, not this jaxgran's, sizes a resumed run's time step (a
    later jaxgran that computes the bound differently resumes an older run bit for bit)."""
    import io

    _, whole = straight
    relaxation = dict(whole.header["relaxation"])
    relaxation["verlet_bound"] *= 0.8
    Results(header=dict(whole.header, relaxation=relaxation), rows=whole.rows,
            table=whole.table, checkpoint=whole.checkpoint,
            contact_keys=whole.contact_keys).save(tmp_path)
    stream = io.StringIO()
    more = run(TINY.replace(protocol={"n_cycles": 3}), tmp_path, stream=stream)
    kept = TINY.relax.dt * relaxation["verlet_bound"]
    assert f"with the time step it started with ({kept:.4g})" in stream.getvalue()
    assert more.cycles_done == 3 and more.header["relaxation"] == relaxation


def test_resume_after_any_chunk_is_bit_identical(straight, tmp_path, monkeypatch):
    """Interrupted right after the third checkpoint (chunks of 300 iterations, a
    checkpoint after every chunk), resumed: every row and the table equal the
    uninterrupted run's (chunks of 4000) bit for bit."""
    _, whole = straight
    interrupted_run(monkeypatch, TINY, tmp_path, lambda results, saves: saves == 3,
                    chunk_iterations=300)
    assert Results.load(tmp_path).cycles_done < 2
    resumed = run(TINY, tmp_path, progress=False, chunk_iterations=300)
    assert resumed.header["resumed"]
    assert set(resumed.rows) == set(whole.rows)
    for key, value in whole.rows.items():
        np.testing.assert_array_equal(resumed.rows[key], value, err_msg=key)
    for key, value in whole.table.items():
        np.testing.assert_array_equal(resumed.table[key], value, err_msg=key)


@pytest.mark.parametrize("dropped", [("fan_in", "wall_list"), ("wall_list",)],
                         ids=["before-fan-in-tables", "before-disk-wall-lists"])
def test_an_older_checkpoint_resumes_the_same_state(tmp_path, dropped):
    """A results file written before the pair lists carried fan-in tables (2026-12-23) or
    disk-wall lists (2026-12-24) lacks those leaves. It is put back with the tables rebuilt
    from its pair indices (every leaf equals the one restored from the current format) and
    the disk-wall lists rebuilt at the positions of the last rebuild: every entry touching
    now is listed, so the forces are the same. A checkpoint missing anything else is
    refused."""
    import jax

    from jaxgran.build import build
    from jaxgran.checkpoint import restore_members
    from jaxgran.walls import wall_gaps

    run(TINY.replace(protocol={"n_cycles": 1}), tmp_path, progress=False)
    saved = Results.load(tmp_path)
    r = build(TINY, bound=saved.header["relaxation"]["verlet_bound"])
    members = restore_members(r, saved.checkpoint, saved.header)
    paths = jax.tree_util.tree_flatten_with_path(members)[0]
    names = [tuple(getattr(key, "name", None) for key in path) for path, _ in paths]
    older = {k for k, name in enumerate(names) if set(name) & set(dropped)}
    walls = {k for k, name in enumerate(names) if "wall_list" in name}
    assert len(paths) == len(saved.checkpoint) and len(walls) == 6
    assert len(older) == 6 + 2 * ("fan_in" in dropped)
    kept = [saved.checkpoint[f"leaf{k:03d}"] for k in range(len(paths)) if k not in older]
    older_file = {f"leaf{k:03d}": value for k, value in enumerate(kept)}
    again = restore_members(r, older_file, saved.header)
    for k, ((path, want), got) in enumerate(zip(paths, jax.tree_util.tree_leaves(again))):
        if k not in walls:
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want),
                                          err_msg=jax.tree_util.keystr(path))
    for state, system in ((again.loop.state, again.system),
                          (again.base_state, again.base_system)):
        for b in range(state.position.shape[0]):
            gaps = wall_gaps(jax.tree_util.tree_map(lambda a: a[b], system.walls),
                             state.position[b]) - system.particles.radius[b][:, None]
            touching = set(np.flatnonzero(np.asarray(gaps).ravel() < 0).tolist())
            assert touching <= set(np.asarray(state.pairs.wall_list.slots[b]).tolist())
    del older_file[f"leaf{len(kept) - 1:03d}"]
    with pytest.raises(ConfigError, match="another jaxgran version"):
        restore_members(r, older_file, saved.header)


def test_another_configuration_is_refused(straight):
    out, _ = straight
    with pytest.raises(ConfigError, match="another configuration"):
        run(TINY.replace(contact={"mu": 0.3}), out, progress=False)


def test_interrupted_write_leaves_the_previous_file(straight, monkeypatch, tmp_path):
    _, results = straight
    path = results.save(tmp_path)
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", crash)
    with pytest.raises(KeyboardInterrupt):
        results.save(tmp_path)
    assert path.read_bytes() == before
    assert Results.load(tmp_path).cycles_done == 2


def test_cli_analyze_json_and_plot(straight, capsys):
    out, results = straight
    assert main(["analyze", str(out), "--json", "--bootstrap", "20"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["run"]["members"] == 2 and data["cycles"]["n"] == [1, 2]
    np.testing.assert_allclose(data["cycles"]["area_mean"],
                               np.mean(results.table["area"], axis=0))
    assert data["fits"]["area"]["ok"] is False  # two cycles: too few for a fit, and said so
    assert "needs" in data["fits"]["area"]["reason"]
    assert main(["plot", str(out)]) == 0
    for name in ("fig3_loops.png", "fig4_area.png", "fig6_slip.png", "fig8_low_high.png"):
        assert os.path.getsize(out / "figures" / name) > 1000


def test_a_compacted_copy_analyses_as_its_source_and_refuses_a_resume(straight, tmp_path,
                                                                        capsys):
    out, results = straight
    assert main(["compact", str(out), "--to", str(tmp_path / "small")]) == 0
    assert "no checkpoint" in capsys.readouterr().out
    small = Results.load(tmp_path / "small")
    assert small.checkpoint is None and "stress" not in small.rows
    assert "stress" in small.header["compacted"]["dropped_rows"]
    assert (tmp_path / "small" / "results.npz").stat().st_size < (
        out / "results.npz").stat().st_size
    for key in ("phi", "pressure", "slip", "cycle", "leg", "member"):
        np.testing.assert_array_equal(small.rows[key], results.rows[key])
    from jaxgran.analysis.report import analyze
    from jaxgran.protocol.observables import cycle_table

    assert analyze(small, n_boot=4)["cycles"] == analyze(results, n_boot=4)["cycles"]
    # the rows kept are those the per-cycle table is computed from
    again = cycle_table(small.rows, small.contact_keys, p_max=TINY.protocol.p_max)
    np.testing.assert_array_equal(again["area"], results.table["area"])
    # an unfinished compacted copy cannot be resumed, and says what to do
    Results(header=dict(small.header, complete=False, cycles_done=1), rows=small.rows,
            table=small.table, contact_keys=small.contact_keys).save(tmp_path / "again")
    with pytest.raises(ConfigError, match="compacted copy"):
        run(TINY, tmp_path / "again", progress=False)


def test_a_subset_of_members_is_a_run_of_its_own(straight, capsys):
    out, results = straight
    second = results.select(1, 2)
    assert second.members == 1 and second.header["members"] == 1
    assert second.header["seeds"] == results.header["seeds"][1:]
    assert second.cycles_done == 2 and second.checkpoint is None
    own = results.rows["member"] == 1
    np.testing.assert_array_equal(second.rows["phi"], results.rows["phi"][own])
    assert np.all(second.rows["member"] == 0)
    np.testing.assert_array_equal(second.table["area"], results.table["area"][1:])
    assert second.header["relaxations"] == int(own.sum())
    from jaxgran.errors import InputError

    with pytest.raises(InputError, match="give A:B"):
        results.select(0, 3)
    assert main(["analyze", str(out), "--members", "1:2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["run"]["members"] == 1
    np.testing.assert_allclose(data["cycles"]["area_mean"], results.table["area"][1])


def test_a_reader_that_leaves_early_gets_no_traceback(straight, tmp_path, monkeypatch):
    import sys

    out, _ = straight

    class Gone:  # the pipe of `jaxgran analyze DIR | head -1` once head has left
        def __init__(self, fh):
            self.fh = fh

        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            pass

        def fileno(self):
            return self.fh.fileno()

    with open(tmp_path / "stdout", "wb") as fh:
        monkeypatch.setattr(sys, "stdout", Gone(fh))
        assert main(["analyze", str(out)]) == 0


def test_cli_errors_name_the_problem(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[contact]\nfriction_coefficient = 0.3\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "friction_coefficient" in capsys.readouterr().err
    assert main(["analyze", str(tmp_path / "nothing")]) == 2
    assert "no results file" in capsys.readouterr().err
    assert main([]) == 2
    assert "jaxgran run" in capsys.readouterr().out


def test_float64_needs_x64():
    import jax

    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ConfigError, match="jax_enable_x64"):
            run(TINY, None, progress=False)
    finally:
        jax.config.update("jax_enable_x64", True)


def test_packings_from_files_and_polydisperse(tmp_path):
    from jaxgran.io.configuration import save_packing
    from jaxgran.io.lammps import write_data
    from jaxgran.build import build_packings

    made = build_packings(TINY)
    save_packing(tmp_path / "a.npz", made[0])
    write_data(tmp_path / "b.data", made[1].position, made[1].radius, made[1].lo, made[1].hi)
    toml = tmp_path / "files.toml"
    toml.write_text('[packing]\nfiles = ["a.npz", "b.data"]\n')
    loaded = build_packings(Config.from_toml(toml))
    assert len(loaded) == 2
    np.testing.assert_array_equal(loaded[0].position, made[0].position)
    np.testing.assert_allclose(loaded[1].position, made[1].position, rtol=1e-12)
    np.testing.assert_allclose(loaded[1].radius, made[1].radius, rtol=1e-12)
    poly = build_packings(Config.from_dict({"run": {"members": 1}, "packing": {
        "n": 40, "dispersity": "polydisperse", "diameters": [1.0, 1.1, 1.2, 1.4]}}))
    diameters, counts = np.unique(np.round(2 * poly[0].radius, 12), return_counts=True)
    np.testing.assert_allclose(diameters, [1.0, 1.1, 1.2, 1.4])
    assert list(counts) == [10, 10, 10, 10]


def test_float32_with_a_tolerance_it_cannot_reach_warns():
    import warnings

    from jaxgran.runner import check_precision

    with pytest.warns(RuntimeWarning, match="float32 positions limit the force balance"):
        check_precision(TINY.replace(run={"precision": "float32"}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_precision(TINY.replace(run={"precision": "float32"},
                                     relax={"force_tolerance": 1e-3}))
        check_precision(TINY)


def test_members_run_in_turn_on_a_cpu_and_none_idles(straight):
    """On a CPU each member runs its own share of every chunk (drive.IN_TURN_PLATFORMS):
    no force evaluation is spent on a member that has finished, and the members' counts
    are their own (a batch would give every member the slowest one's count;
    tests/test_inflight.py and tests/scripts/sharded_ensemble.py run the batch)."""
    _, results = straight
    evaluations = np.asarray(results.header["evaluations"])
    idle = np.asarray(results.header["idle_evaluations"])
    assert evaluations[0] != evaluations[1]
    assert np.all(idle == 0)
    # each member's count at its cycle ends (the progress line's costing), from 0 to its
    # last (two cycles ending in one chunk share its evaluations)
    for ends, total in zip(results.header["cycle_end_evaluations"], evaluations):
        cycles, counts = np.asarray(ends).T
        assert list(cycles) == [0, 1, 2] and counts[0] == 0
        assert np.all(np.diff(counts) > 0) and counts[-1] <= total


@pytest.mark.integration
def test_sigterm_interrupts_a_cli_run_like_ctrl_c_and_saves_it(tmp_path):
    # A scheduler's (or `kill`'s) SIGTERM: the run stops with the interrupt message and
    # exit 130, its file saved, instead of dying with whatever it had not written yet.
    import signal
    import subprocess
    import sys

    (tmp_path / "long.toml").write_text(
        '[run]\nname = "long"\nmembers = 2\nseed = 3\n[packing]\nn = 40\nphi = 0.76\n'
        '[protocol]\np_max = 10.0\nstrain_step = 3e-3\nn_cycles = 200\n'
        '[output]\nfigures = false\n')
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "jaxgran", "run", str(tmp_path / "long.toml"),
                             "--out", str(out)], stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith("cycle 1/200 done"):
            proc.send_signal(signal.SIGTERM)
            break
    rest = proc.communicate(timeout=600)[1]
    assert proc.returncode == 130, "".join(lines) + rest
    assert "interrupted:" in rest and "rerun the same command to resume" in rest
    assert "Traceback" not in rest
    saved = Results.load(out)
    assert 1 <= saved.cycles_done < 200 and not saved.header["complete"]
