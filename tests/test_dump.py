"""[output].dump_every: LAMMPS-style trajectory frames of every member (issue 16)."""

import csv

import numpy as np
import pytest

from jaxgran.config import ConfigError
from jaxgran.io.dump import read_dump
from jaxgran.runner import run

from conftest import TINY_RUN, interrupted_run

EVERY = 250
DUMPED = TINY_RUN.replace(output={"dump_every": EVERY})


@pytest.fixture(scope="module")
def dumped(tmp_path_factory):
    out = tmp_path_factory.mktemp("dumped")
    return out, run(DUMPED, out, progress=False)


def _index(folder):
    with open(folder / "dump" / "frames.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_dumping_changes_no_result(dumped, trained_run):
    """The frames are written at chunk ends; the chunks change nothing (bit for bit)."""
    _, results = dumped
    for key in ("pressure", "phi", "slip", "iterations", "cycle"):
        np.testing.assert_array_equal(results.rows[key], trained_run.results.rows[key])


def test_frames_every_k_force_evaluations_with_their_index(dumped):
    out, results = dumped
    index = _index(out)
    for k in range(2):
        frames = read_dump(out / "dump" / f"member_{k:02d}.lammpstrj")
        contacts = read_dump(out / "dump" / f"member_{k:02d}.contacts")
        mine = [line for line in index if int(line["member"]) == k]
        assert len(frames) == len(contacts) == len(mine) > 10
        steps = np.array([f["timestep"] for f in frames])
        assert np.all(np.diff(steps) > 0) and np.all(np.diff(steps) <= EVERY)
        assert [f["timestep"] for f in contacts] == steps.tolist()
        assert [int(line["timestep"]) for line in mine] == steps.tolist()
        # the last frame is the member's final state: evaluations done, cycle 2 decompressed
        assert steps[-1] == results.header["evaluations"][k]
        assert int(mine[-1]["cycle"]) == 2 and int(mine[0]["cycle"]) == 1
        first = frames[0]
        assert first["id"].tolist() == list(range(1, 41))
        assert set(first["type"].tolist()) == {1.0, 2.0}
        assert np.all(first["z"] == 0) and np.all(first["fz"] == 0)
        assert np.all((first["x"] > first["lo"][0]) & (first["x"] < first["hi"][0]))


def test_contact_forces_add_up_to_the_disk_forces(dumped):
    """Per frame, the contacts' forces summed on their disks (Newton's third law) give the
    atoms' forces wherever a disk touches no wall."""
    out, _ = dumped
    frames = read_dump(out / "dump" / "member_00.lammpstrj")
    contacts = read_dump(out / "dump" / "member_00.contacts")
    checked = 0
    for atoms, local in zip(frames[::5], contacts[::5]):
        n = atoms["id"].size
        total = np.zeros((n, 2))
        i, j = local["id1"].astype(int) - 1, local["id2"].astype(int) - 1
        f = np.column_stack([local["fx"], local["fy"]])
        np.add.at(total, i, f)
        np.add.at(total, j, -f)
        np.testing.assert_allclose(np.hypot(local["fn"], local["ft"]), np.hypot(*f.T),
                                   rtol=1e-12)
        assert np.all(local["overlap"] > 0)
        x, y, r = atoms["x"], atoms["y"], atoms["radius"]
        lo, hi = atoms["lo"], atoms["hi"]
        free = (x - r > lo[0]) & (x + r < hi[0]) & (y - r > lo[1]) & (y + r < hi[1])
        scale = max(np.abs(f).max(initial=0.0), 1e-300)
        np.testing.assert_allclose(total[free], np.column_stack([atoms["fx"], atoms["fy"]])[free],
                                   rtol=0, atol=1e-10 * scale)
        checked += int(local["id1"].size > 0)
    assert checked > 0


def test_ase_reads_the_frames(dumped):
    ase_io = pytest.importorskip("ase.io")
    out, _ = dumped
    path = out / "dump" / "member_01.lammpstrj"
    ours = read_dump(path)
    frames = ase_io.read(path, index=":", format="lammps-dump-text")
    assert len(frames) == len(ours)
    np.testing.assert_allclose(frames[-1].positions[:, 0], ours[-1]["x"], rtol=1e-12)


def test_dump_needs_a_folder():
    with pytest.raises(ConfigError, match=r"\[output\].dump_every"):
        run(DUMPED, None, progress=False)
    with pytest.raises(ConfigError, match=r"\[output\].dump_every"):
        DUMPED.replace(output={"dump_every": -1})
    with pytest.raises(ConfigError, match="a readout run"):  # not silently ignored there
        DUMPED.replace(readout={"after_cycles": [0, 1]})


@pytest.mark.integration  # an interrupted and a resumed run, ~1 min
def test_a_resumed_run_dumps_the_frames_of_an_uninterrupted_one(dumped, tmp_path, monkeypatch):
    out, _ = dumped
    interrupted_run(monkeypatch, DUMPED, tmp_path,
                    lambda results, saves: results.cycles_done == 1 and saves >= 2)
    run(DUMPED, tmp_path, progress=False)
    for name in ("member_00.lammpstrj", "member_01.contacts", "frames.csv"):
        assert (tmp_path / "dump" / name).read_bytes() == (out / "dump" / name).read_bytes()
