"""Bad input, as a careless or hostile user writes it (issue 15).

Every case goes through the command line, either in a subprocess (``python -m
jaxgran.cli``, marked ``cli``) or in this process through ``jaxgran.cli.main`` (``api``,
the same code without the process start), and asserts: exit code 2, exactly one line on
stderr, ``jaxgran <cmd>: error: ...`` naming the offending key or file, no traceback, and
an existing results folder byte-identical afterwards. Nearly all of them are refused
before anything is compiled; one tiny run (2 x 32 disks from a .npz and a LAMMPS data
file, one cycle) is shared by the module, and the regressions of issue 15's defects 1-4,
6 and 11 are checked on it too.
"""

import hashlib
import json
import pathlib
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest

import jaxgran as jg
from jaxgran import checks, digest
from jaxgran.cli import main
from jaxgran.config import Config, ConfigError
from jaxgran.errors import InputError, UserError
from jaxgran.io.configuration import read_extxyz, save_packing
from jaxgran.io.lammps import write_data
from jaxgran.results import Results
from jaxgran.runner import run

N = 32
P_MAX = 10.0
BASE = """[run]
name = "bad-input"
[packing]
files = ["a.npz", "b.data"]
[protocol]
p_max = 10.0
strain_step = 5e-3
n_cycles = 1
[relax]
overlap = 0.002
[output]
figures = false
"""


def _digest(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A finished one-cycle run from a .npz (with seed) and a LAMMPS file (without), into a
    folder that held an older run's snapshot (defect 2)."""
    root = tmp_path_factory.mktemp("inputs")
    a = jg.random_packing(N, phi=0.70, seed=11)
    b = jg.random_packing(N, phi=0.70, seed=12)
    save_packing(root / "a.npz", a)
    write_data(root / "b.data", b.position, b.radius, b.lo, b.hi)
    (root / "run.toml").write_text(BASE)
    out = root / "done"
    (out / "snapshots").mkdir(parents=True)
    (out / "snapshots" / "member_00.xyz").write_text(
        '1\nLattice="9 0 0 0 9 0 0 0 1" Properties=species:S:1:pos:R:3:radius:R:1 '
        'cycle=99\nS 1.0 1.0 0.0 0.5\n')
    with pytest.warns(RuntimeWarning, match=r"\[relax\]\.overlap"):
        results = run(Config.from_toml(root / "run.toml"), out, progress=False)
    return root, out, results


@pytest.fixture
def folder(done, tmp_path):
    """A copy of the finished run's folder, and its digest."""
    copy = tmp_path / "old"
    shutil.copytree(done[1], copy)
    return copy, _digest(copy)


def _cli(args, via, capsys):
    if via == "cli":
        proc = subprocess.run([sys.executable, "-m", "jaxgran.cli", *map(str, args)],
                              capture_output=True, text=True, timeout=300)
        return proc.returncode, proc.stderr
    capsys.readouterr()
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def _refused(args, named, via, capsys, folder=None, command="run"):
    code, err = _cli(args, via, capsys)
    lines = err.strip().splitlines()
    assert "Traceback" not in err, err
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"jaxgran {command}: error: "), err
    for name in [named] if isinstance(named, str) else named:
        assert name in lines[0], (name, lines[0])
    if folder is not None:
        assert _digest(folder[0]) == folder[1], "the results folder was changed"
    return lines[0]


# A case marked "cli" runs in this process in the fast tier, and again in a subprocess in
# the integration tier (a process start costs ~5 s; the code path after it is the same).
# These few keep their subprocess run in the fast tier, one per kind of input.
SUBPROCESS_IN_FAST_TIER = {"mu_string", "negative_radius"}
VIA = ["api", pytest.param("cli", marks=pytest.mark.integration, id="subprocess")]


def _tiered(cases):
    """pytest params of ``(name, via, *rest)`` cases, "cli" ones split as above."""
    params = []
    for name, via, *rest in cases:
        if via == "cli" and name not in SUBPROCESS_IN_FAST_TIER:
            params.append(pytest.param("api", *rest, id=name))
            params.append(pytest.param("cli", *rest, id=f"{name}-subprocess",
                                       marks=pytest.mark.integration))
        else:
            params.append(pytest.param(via, *rest, id=name))
    return params


# --------------------------------------------------------------------------------------
# TOML values and types
# --------------------------------------------------------------------------------------

TOML = [
    ("mu_string", "cli", '[contact]\nmu = "0.1"\n', ["[contact].mu", "without quotes"]),
    ("k_n_string", "api", '[contact]\nk_n = "1e5"\n', "[contact].k_n"),
    ("n_cycles_float", "api", "[protocol]\nn_cycles = 2.5\n", "[protocol].n_cycles"),
    ("n_cycles_zero", "api", "[protocol]\nn_cycles = 0\n", "[protocol].n_cycles"),
    ("members_bool", "api", "[run]\nmembers = true\n", "[run].members"),
    ("friction_string", "cli", '[contact]\nfriction = "yes"\n', "[contact].friction"),
    ("precision", "api", '[run]\nprecision = "float16"\n', "[run].precision"),
    ("method_list", "api", '[relax]\nmethod = ["fire"]\n', "[relax].method"),
    ("p_max_negative", "api", "[protocol]\np_max = -1.0\n", "[protocol].p_max"),
    ("p_max_nan", "api", "[protocol]\np_max = nan\n", "[protocol].p_max"),
    ("strain_inf", "api", "[protocol]\nstrain_step = inf\n", "[protocol].strain_step"),
    ("typo_key", "cli", "[contact]\nmuu = 0.3\n", ["[contact].muu", "did you mean 'mu'"]),
    ("typo_section", "api", "[protokol]\np_max = 1.0\n", ["[protokol]", "'protocol'"]),
    ("section_not_table", "api", "contact = 5\n", "[contact]"),
    ("files_string", "api", '[packing]\nfiles = "a.npz"\n', "[packing].files"),
    ("files_numbers", "api", "[packing]\nfiles = [1, 2]\n", "[packing].files"),
    ("diameters_small", "api", "[packing]\ndispersity = \"polydisperse\"\n"
     "diameters = [0.5, 1.0]\n", "[packing].diameters"),
    ("flag_int", "api", "[relax]\nallow_large_overlaps = 1\n", "[relax].allow_large_overlaps"),
    ("skin_zero", "api", "[run]\nskin = 0\n", "[run].skin"),
    ("toml_syntax", "api", "[run\nmembers = 2\n", "not valid TOML"),
    # defect 6: 0.099 moves each wall of a 256-disk box ~0.6 diameters per step
    ("strain_huge", "cli", "[protocol]\nstrain_step = 0.099\n",
     ["[protocol].strain_step", "set strain_step <="]),
    # defect 4: P_max = 1000 implies overlaps ~0.07 at P_max
    ("overlap_huge", "api", "[protocol]\np_max = 1000.0\n",
     ["[protocol].p_max", "[relax].allow_large_overlaps"]),
]


@pytest.mark.parametrize("via, text, named", _tiered(TOML))
def test_toml_values_and_types(via, text, named, folder, capsys):
    path = folder[0].parent / "bad.toml"
    path.write_text(text)
    _refused(["run", path, "--out", folder[0]], named, via, capsys, folder)


def test_cycles_option_is_validated(folder, capsys):
    path = folder[0].parent / "ok.toml"
    path.write_text("[run]\nmembers = 2\n")
    _refused(["run", path, "--out", folder[0], "--cycles", "0"], "[protocol].n_cycles",
             "api", capsys, folder)


@pytest.mark.parametrize("via", VIA)
def test_config_path_is_a_folder(folder, capsys, via):
    _refused(["run", folder[0].parent, "--out", folder[0]], "is a folder", via, capsys,
             folder)


def test_config_not_utf8(folder, capsys):
    path = folder[0].parent / "latin1.toml"
    path.write_bytes('[run]\nname = "d\xe9j\xe0"\n'.encode("latin-1"))
    _refused(["run", path, "--out", folder[0]], [str(path), "UTF-8"], "api", capsys, folder)


def test_config_missing(folder, capsys):
    _refused(["run", folder[0].parent / "nope.toml", "--out", folder[0]], "does not exist",
             "api", capsys, folder)


def test_mu_string_is_a_config_error_not_a_type_error():
    with pytest.raises(ConfigError, match=r"\[contact\]\.mu = '0\.1'"):
        Config.from_dict({"contact": {"mu": "0.1"}})
    with pytest.raises(ConfigError, match=r"\[contact\]\.gamma_t"):
        Config.from_dict({"contact": {"gamma_t": [1.0]}})


def test_debug_shows_the_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[contact]\nmu = "0.1"\n')
    with pytest.raises(ConfigError, match=r"\[contact\]\.mu"):
        main(["--debug", "run", str(path), "--out", str(tmp_path / "o")])
    assert issubclass(ConfigError, UserError) and issubclass(InputError, UserError)
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------------------
# packing files
# --------------------------------------------------------------------------------------


def _grid_packing(n=8):
    """n disks on a loose grid between walls (numpy only: nothing is compiled)."""
    radius = jg.bidisperse_radii(n)
    cells = np.stack([np.arange(n) % 4, np.arange(n) // 4], axis=1)
    hi = np.array([4.0, -(-n // 4)]) * 1.6
    return jg.Packing(position=cells * 1.6 + 0.8, radius=radius, mass=np.ones(n),
                      lo=np.zeros(2), hi=hi)


def _npz(path, **change):
    p = _grid_packing()
    arrays = dict(position=p.position, radius=p.radius, mass=p.mass, lo=p.lo, hi=p.hi)
    for key, value in change.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = value(arrays[key].copy())
    np.savez(path, **arrays)


def _set(index, value):
    def change(a):
        a[index] = value
        return a
    return change


NPZ = [
    ("negative_radius", "cli", dict(radius=_set(3, -0.5)), "radius must be > 0"),
    ("zero_radius", "api", dict(radius=_set(0, 0.0)), "radius must be > 0"),
    ("nan_radius", "api", dict(radius=_set(2, np.nan)), "radius has non-finite"),
    ("nan_position", "api", dict(position=_set((1, 0), np.nan)), "position has non-finite"),
    ("outside_walls", "cli", dict(position=_set((4, 0), 50.0)), "not inside the walls"),
    ("walls_swapped", "api", dict(hi=lambda h: -h), "must exceed lo"),
    ("missing_hi", "api", dict(hi=None), "missing array(s) hi"),
    ("no_disks", "api", dict(position=lambda x: x[:0], radius=lambda r: r[:0],
                             mass=lambda m: m[:0]), "0 disk(s)"),
    ("radius_shape", "api", dict(radius=lambda r: r[:-1]), "radius must have shape"),
]


def _files_toml(folder, *files):
    path = folder[0].parent / "files.toml"
    path.write_text(BASE.replace('files = ["a.npz", "b.data"]',
                                 "files = [" + ", ".join(f'"{f}"' for f in files) + "]"))
    return path


@pytest.mark.parametrize("via, change, named", _tiered(NPZ))
def test_packing_npz(via, change, named, folder, capsys):
    _npz(folder[0].parent / "p.npz", **change)
    toml = _files_toml(folder, "p.npz", "p.npz")
    _refused(["run", toml, "--out", folder[0]], ["p.npz", named], via, capsys, folder)


BROKEN = [
    ("empty_npz", "p.npz", b"", "not a readable packing .npz"),
    ("text_npz", "p.npz", b"position,radius\n1,2\n", "not a readable packing .npz"),
    ("empty_data", "p.data", b"", "not a readable LAMMPS data file"),
    ("binary_data", "p.data", bytes(range(256)) * 4, "not a readable LAMMPS data file"),
]


@pytest.mark.parametrize("name, content, named", [c[1:] for c in BROKEN],
                         ids=[c[0] for c in BROKEN])
def test_packing_file_unreadable(name, content, named, folder, capsys):
    (folder[0].parent / name).write_bytes(content)
    toml = _files_toml(folder, name, name)
    _refused(["run", toml, "--out", folder[0]], [name, named], "api", capsys, folder)


def test_packing_npz_truncated(done, folder, capsys):
    whole = (done[0] / "a.npz").read_bytes()
    (folder[0].parent / "cut.npz").write_bytes(whole[: len(whole) // 2])
    toml = _files_toml(folder, "cut.npz", "cut.npz")
    _refused(["run", toml, "--out", folder[0]], ["cut.npz", "not a readable"], "api", capsys,
             folder)


def test_packing_npz_pickled_object(folder, capsys):
    np.savez(folder[0].parent / "obj.npz", position=np.array([{"x": 1}], dtype=object),
             radius=np.ones(1), lo=np.zeros(2), hi=np.ones(2))
    toml = _files_toml(folder, "obj.npz", "obj.npz")
    _refused(["run", toml, "--out", folder[0]], ["obj.npz", "not a readable"], "api", capsys,
             folder)


def test_packing_file_missing(folder, capsys):
    toml = _files_toml(folder, "gone.npz", "gone.npz")
    _refused(["run", toml, "--out", folder[0]], ["gone.npz", "no such packing file"], "api",
             capsys, folder)


def _data(done, folder, name, edit):
    text = (done[0] / "b.data").read_text()
    (folder[0].parent / name).write_text(edit(text))
    return _files_toml(folder, name, name)


@pytest.mark.parametrize("via", VIA)
def test_lammps_wrong_atom_style(done, folder, capsys, via):
    toml = _data(done, folder, "atomic.data", lambda t: t.replace("Atoms # sphere",
                                                                   "Atoms # atomic"))
    _refused(["run", toml, "--out", folder[0]], ["atomic.data", "atom_style 'atomic'"], via,
             capsys, folder)


def test_lammps_wrong_atom_count(done, folder, capsys):
    toml = _data(done, folder, "count.data", lambda t: t.replace(f"{N} atoms", f"{N + 1} atoms"))
    _refused(["run", toml, "--out", folder[0]], ["count.data", f"header says {N + 1} atoms"],
             "api", capsys, folder)


def test_lammps_atomic_columns(done, folder, capsys):
    def atomic(text):  # id type x y z: the diameter and density columns dropped
        head, atoms = text.split("Atoms # sphere\n\n")
        rows = [" ".join(line.split()[:2] + line.split()[4:7]) for line in
                atoms.strip().splitlines()]
        return head + "Atoms\n\n" + "\n".join(rows) + "\n"

    toml = _data(done, folder, "columns.data", atomic)
    _refused(["run", toml, "--out", folder[0]], ["columns.data", "atom_style sphere needs"],
             "api", capsys, folder)


def test_lammps_negative_diameter(done, folder, capsys):
    def negative(text):
        head, atoms = text.split("Atoms # sphere\n\n")
        rows = atoms.strip().splitlines()
        words = rows[0].split()
        words[2] = "-" + words[2]
        return head + "Atoms # sphere\n\n" + "\n".join([" ".join(words)] + rows[1:]) + "\n"

    toml = _data(done, folder, "neg.data", negative)
    _refused(["run", toml, "--out", folder[0]], ["neg.data", "radius must be > 0"], "api",
             capsys, folder)


def test_packings_of_different_sizes(done, folder, capsys):
    _npz(folder[0].parent / "small.npz")
    toml = _files_toml(folder, str(done[0] / "a.npz"), "small.npz")
    _refused(["run", toml, "--out", folder[0]], ["small.npz", "same number of disks"], "api",
             capsys, folder)


def test_packing_already_above_p_max_is_refused_before_relaxing(done, folder, capsys):
    """Defect 11: the P_max snapshot of the finished run, as a starting packing with a
    lower P_max, is refused before the first relaxation, naming [protocol].p_max."""
    frame = read_extxyz(done[1] / "snapshots" / "member_01.xyz")[0]
    start = jg.Packing(position=frame["position"], radius=frame["radius"], mass=np.ones(N),
                       lo=frame["lo"], hi=frame["hi"])
    save_packing(folder[0].parent / "pmax.npz", start)
    config = Config.from_toml(_files_toml(folder, "pmax.npz", "pmax.npz"))
    p, residual = checks.start_pressure(config, start)
    np.testing.assert_allclose(p, frame["info"]["P"], rtol=1e-6)  # P of the recorded row
    assert residual < checks.BALANCED  # frictional equilibrium: within the Coulomb caps
    frictionless = config.replace(contact={"mu": 0.0})
    assert checks.start_pressure(frictionless, start)[1] > 0.05  # the tangential forces
    text = folder[0].parent / "files.toml"
    text.write_text(text.read_text().replace("p_max = 10.0", "p_max = 5.0"))
    _refused(["run", text, "--out", folder[0]], ["pmax.npz", "[protocol].p_max = 5"], "api",
             capsys, folder)
    checks.check_start_pressure(config.replace(protocol={"p_max": 2 * p}), start, "pmax.npz")


def test_packing_that_relaxes_above_p_max_is_a_one_line_error(done, tmp_path, capsys):
    """Defect 11, the case that needs a relaxation: the P_max snapshot with its tangential
    histories lost is not checked early (its normal forces are out of balance by up to
    mu F_n per contact, and P is within 10 % of p_max); after the first relaxation it is
    refused as a user error naming the file and [protocol].p_max, not a traceback."""
    frame = read_extxyz(done[1] / "snapshots" / "member_00.xyz")[0]
    save_packing(tmp_path / "dense.npz", jg.Packing(
        position=frame["position"], radius=frame["radius"], mass=np.ones(N), lo=frame["lo"],
        hi=frame["hi"]))
    p_max = 0.95 * frame["info"]["P"]
    toml = tmp_path / "dense.toml"
    toml.write_text(BASE.replace('files = ["a.npz", "b.data"]', 'files = ["dense.npz"]')
                    .replace("p_max = 10.0", f"p_max = {p_max!r}"))
    code, err = _cli(["run", toml, "--out", tmp_path / "out", "--quiet"], "api", capsys)
    assert code == 2 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("jaxgran run: error: ") and "dense.npz" in last, last
    assert "[protocol].p_max" in last and "relaxes to P" in last, last


# --------------------------------------------------------------------------------------
# results folders
# --------------------------------------------------------------------------------------


def _replace_results(folder, content: bytes):
    (folder[0] / "results.npz").write_bytes(content)
    return folder[0], _digest(folder[0])


@pytest.mark.parametrize("via", VIA)
def test_results_foreign_npz(done, folder, capsys, via):
    import io

    buffer = io.BytesIO()
    np.savez(buffer, data=np.arange(3))
    copy = _replace_results(folder, buffer.getvalue())
    _refused(["run", done[0] / "run.toml", "--out", copy[0]], ["results.npz", "no header"],
             via, capsys, copy)


def test_results_other_format(done, folder, capsys):
    import io

    buffer = io.BytesIO()
    np.savez(buffer, header=np.array(json.dumps({"format": "lammps-dump"})))
    copy = _replace_results(folder, buffer.getvalue())
    _refused(["run", done[0] / "run.toml", "--out", copy[0]], "'lammps-dump'", "api", capsys,
             copy)


def test_results_newer_version(done, folder, capsys):
    r = Results.load(folder[0])
    r.header["version"] = 99
    r.save(folder[0])
    copy = folder[0], _digest(folder[0])
    _refused(["analyze", copy[0]], ["version 99", "upgrade"], "api", capsys, copy,
             command="analyze")


@pytest.mark.parametrize("via", VIA)
def test_results_truncated(done, folder, capsys, via):
    whole = (folder[0] / "results.npz").read_bytes()
    copy = _replace_results(folder, whole[: len(whole) // 3])
    _refused(["run", done[0] / "run.toml", "--out", copy[0]],
             ["results.npz", "not a readable jaxgran results file"], via, capsys, copy)


def test_results_garbage_for_analyze_and_plot(folder, capsys):
    copy = _replace_results(folder, b"not a zip file at all\n")
    _refused(["analyze", copy[0]], "not a readable jaxgran results file", "api", capsys, copy,
             command="analyze")
    _refused(["plot", copy[0]], "not a readable jaxgran results file", "api", capsys, copy,
             command="plot")


def test_results_header_lacks_members(done, folder, capsys):
    with np.load(folder[0] / "results.npz") as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(str(arrays["header"]))
    del header["members"]
    arrays["header"] = np.array(json.dumps(header))
    np.savez(folder[0] / "results.npz", **arrays)
    copy = folder[0], _digest(folder[0])
    _refused(["run", done[0] / "run.toml", "--out", copy[0]], "lacks 'members'", "api",
             capsys, copy)


def test_out_is_a_file(done, tmp_path, capsys):
    target = tmp_path / "plain"
    target.write_text("keep me\n")
    _refused(["run", done[0] / "run.toml", "--out", target], [str(target), "is a file"], "api",
             capsys)
    assert target.read_text() == "keep me\n"


def test_no_results_for_analyze(tmp_path, capsys):
    _refused(["analyze", tmp_path / "nothing"], "no results file", "api", capsys,
             command="analyze")


# --------------------------------------------------------------------------------------
# resume mismatches (defect 3)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("old, new, named", [
    ("mu = 0.1", "mu = 0.3", "[contact].mu 0.1 -> 0.3"),
    ("p_max = 10.0", "p_max = 12.0", "[protocol].p_max 10.0 -> 12.0"),
    ("strain_step = 5e-3", "strain_step = 4e-3", "[protocol].strain_step 0.005 -> 0.004"),
    ('name = "bad-input"', 'name = "renamed"', "[run].name"),
], ids=["mu", "p_max", "strain_step", "name"])
def test_resume_with_changed_keys(done, folder, old, new, named, capsys):
    text = BASE.replace("[contact]\n", "") + "[contact]\nmu = 0.1\n"
    path = done[0] / f"changed_{new.split()[0]}.toml"
    path.write_text(text.replace(old, new))
    line = _refused(["run", path, "--out", folder[0]], [named, "another --out folder",
                                                        "delete"], "api", capsys, folder)
    assert line.count("->") == 1  # only what changed is named


@pytest.mark.parametrize("via", VIA)
def test_resume_with_changed_packing_contents(done, folder, capsys, via):
    """Replacing one radius of a packing file, same path: refused, naming the file."""
    path = done[0] / "a.npz"
    original = path.read_bytes()
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
        arrays["radius"][5] *= 1.01
        np.savez(path, **arrays)
        _refused(["run", done[0] / "run.toml", "--out", folder[0]],
                 [str(path), "contents", "changed"], via, capsys, folder)
    finally:
        path.write_bytes(original)


def test_resume_with_the_same_inputs_is_accepted(done, folder):
    """The control: unchanged inputs pass the check (a finished run is returned as is)."""
    again = run(Config.from_toml(done[0] / "run.toml"), folder[0], progress=False)
    assert again.header["wall_time_s"] == done[2].header["wall_time_s"]
    assert _digest(folder[0]) == folder[1]
    # the flag that only allows large overlaps may change on resume
    config = Config.from_toml(done[0] / "run.toml").replace(relax={"allow_large_overlaps": True})
    assert digest.resume_mismatch(done[2].header, config) is None


# --------------------------------------------------------------------------------------
# regressions of issue 15, on the shared run
# --------------------------------------------------------------------------------------


def test_run_from_files_without_seed_saves_and_writes_snapshots(done):
    """Defect 1: the LAMMPS member has no seed; its snapshots omit the field, the run
    finishes and its results are saved."""
    root, out, results = done
    assert Results.load(out).cycles_done == 1 and results.header["complete"]
    assert results.header["seeds"] == [11, None]
    with_seed = read_extxyz(out / "snapshots" / "member_00.xyz")
    without = read_extxyz(out / "snapshots" / "member_01.xyz")
    assert [f["info"]["seed"] for f in with_seed] == [11, 11]
    assert all("seed" not in f["info"] for f in without) and len(without) == 2


def test_results_are_saved_before_the_snapshots(done, tmp_path, monkeypatch):
    """Defect 1: a failure while writing a snapshot comes after the results are saved, so
    it costs no finished work."""
    import jaxgran.io.configuration as configuration

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(configuration, "write_extxyz", broken)
    with pytest.raises(OSError, match="disk full"):
        run(Config.from_toml(done[0] / "run.toml"), tmp_path, progress=False)
    saved = Results.load(tmp_path)
    finished = saved.rows["leg"] == 1  # rows of a decompression: a member finished cycle 1
    assert saved.checkpoint is not None and finished.any()


def test_fresh_run_replaces_old_snapshots(done):
    """Defect 2: the folder held an older run's frame (cycle 99); only this run's remain."""
    frames = read_extxyz(done[1] / "snapshots" / "member_00.xyz")
    assert [(f["info"]["cycle"], f["info"]["point"]) for f in frames] == [
        (1, "P_max"), (1, "P_zero")]


def test_header_records_input_hashes(done):
    """Defect 3: sha256 of every packing file and of the effective configuration."""
    root, out, results = done
    inputs = Results.load(out).header["inputs"]
    for entry, name in zip(inputs["files"], ("a.npz", "b.data")):
        assert entry["path"] == str(root / name)
        assert entry["sha256"] == hashlib.sha256((root / name).read_bytes()).hexdigest()
    other = digest.input_digest(Config.from_toml(root / "run.toml").replace(contact={"mu": 0.2}))
    assert other["config_sha256"] != inputs["config_sha256"]
    assert other["files"] == inputs["files"]


def test_overlap_at_p_max_is_measured_and_warned(done):
    """Defect 4: the largest overlap at P_max (from the contact list and the walls) equals
    the all-pairs value of the snapshot, exceeds [relax].overlap = 0.002 and is warned
    about in the header."""
    root, out, results = done
    h = results.header
    for k in range(2):
        frame = read_extxyz(out / "snapshots" / f"member_{k:02d}.xyz")[0]
        x, r = frame["position"], frame["radius"]
        gap = r[:, None] + r[None, :] - np.linalg.norm(x[:, None] - x[None, :], axis=-1)
        gap[np.diag_indices(N)] = -np.inf
        walls = np.concatenate([r[:, None] - (x - frame["lo"]), r[:, None] - (frame["hi"] - x)])
        expected = max(gap.max(), walls.max())
        assert h["max_overlap_at_p_max"][k] == [pytest.approx(expected, abs=2e-9)]
        assert 0.002 < expected < checks.MAX_OVERLAP
    assert any("[relax].overlap = 0.002" in w for w in h["warnings"])


def _turn(overlap):
    radius = np.array([0.5, 0.5])
    x = np.array([[1.0, 1.0], [2.0 - overlap, 1.0]])
    return [(0, 1, 0, np.array([1]), x, np.zeros(2), np.array([4.0, 4.0]))], radius


@pytest.mark.parametrize("overlap, warned, refused", [
    (0.001, False, False), (0.01, True, False), (0.08, True, True)])
def test_overlap_watch_warns_and_refuses(overlap, warned, refused):
    turns, radius = _turn(overlap)
    packings = [jg.Packing(position=turns[0][4], radius=radius, mass=np.ones(2),
                           lo=np.zeros(2), hi=np.full(2, 4.0))]
    config = Config()  # [relax].overlap = 0.005
    header = {}
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        error = checks.watch_overlaps(config, header, turns, packings)
    assert header["max_overlap_at_p_max"] == [[pytest.approx(overlap, abs=1e-9)]]
    assert bool(seen) == warned and bool(header.get("warnings")) == warned
    assert (error is not None) == refused
    if refused:
        assert "[relax].allow_large_overlaps" in str(error) and "in cycle 1," in str(error)
        allowed = config.replace(relax={"allow_large_overlaps": True})
        assert checks.watch_overlaps(allowed, {}, turns, packings) is None


def test_a_hooke_overlap_past_the_sizing_overlap_does_not_warn_but_is_still_refused():
    """A Hooke contact's time-step bound does not depend on the overlap, so an overlap
    past [relax].overlap is no reason to shrink the step; past MAX_OVERLAP it is refused."""
    hooke = Config().replace(contact={"normal": "hooke", "k_n": 2000.0})
    for overlap, refused in ((0.01, False), (0.08, True)):
        turns, radius = _turn(overlap)
        packings = [jg.Packing(position=turns[0][4], radius=radius, mass=np.ones(2),
                               lo=np.zeros(2), hi=np.full(2, 4.0))]
        header = {}
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            error = checks.watch_overlaps(hooke, header, turns, packings)
        assert not seen and not header.get("warnings")
        assert header["max_overlap_at_p_max"] == [[pytest.approx(overlap, abs=1e-9)]]
        assert (error is not None) == refused


def test_strain_step_bound_and_accuracy_warning():
    """Defect 6: the wall move per step is bounded against the small diameter; steps past
    docs/accuracy.md's range warn."""
    lengths = np.array([[12.0, 21.0]])
    assert checks.check_strain_step(Config().replace(protocol={"strain_step": 1e-3}),
                                    lengths) is None
    note = checks.check_strain_step(Config().replace(protocol={"strain_step": 0.01}), lengths)
    assert "docs/accuracy.md" in note and "[protocol].strain_step" in note
    limit = 2 * checks.MAX_WALL_STEP / 12.0
    with pytest.raises(ConfigError, match=r"\[protocol\]\.strain_step"):
        checks.check_strain_step(Config().replace(protocol={"strain_step": 1.01 * limit}),
                                 lengths)
    assert checks.check_strain_step(Config().replace(protocol={"strain_step": 0.99 * limit}),
                                    lengths) is not None
