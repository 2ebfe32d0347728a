"""Snapshots that ASE reads: chemical symbols by radius class, the size class and radius
columns, the cell from Lattice and the walls from Origin."""

import numpy as np
import pytest

from jaxgran.io.configuration import write_extxyz

ase_io = pytest.importorskip("ase.io")  # in the test extra; a guard for bare installs


def _disks(radius):
    n = len(radius)
    position = np.stack([np.arange(n) * 1.5 + 1.0, np.full(n, 1.25)], axis=1)
    return position, np.asarray(radius, float)


def test_ase_reads_a_bidisperse_trajectory(tmp_path):
    position, radius = _disks([0.5, 0.7] * 4)
    lo, hi = np.array([-0.25, 0.5]), np.array([13.0, 2.5])
    rng = np.random.default_rng(0)
    velocity, force = rng.normal(size=(8, 2)), rng.normal(size=(8, 2))
    path = tmp_path / "member_00.xyz"
    write_extxyz(path, position, radius, lo, hi, append=False,
                 comment_fields={"cycle": 1, "point": "P_max", "P": 2.0})
    write_extxyz(path, position + 0.01, radius, lo, hi, comment_fields={"cycle": 1},
                 velocity=velocity, force=force)

    first, second = ase_io.read(path, index=":", format="extxyz")
    assert first.get_chemical_symbols() == ["H", "He"] * 4
    np.testing.assert_array_equal(first.arrays["size_class"], [1, 2] * 4)
    np.testing.assert_array_equal(first.arrays["radius"], radius)
    np.testing.assert_array_equal(first.positions[:, :2], position)
    np.testing.assert_array_equal(first.positions[:, 2], 0.0)
    np.testing.assert_allclose(first.cell.array, np.diag([*(hi - lo), 1.0]))
    np.testing.assert_array_equal(first.pbc, [False, False, True])
    # the walls: Origin is the low corner (ASE keeps it in info, OVITO places the cell)
    np.testing.assert_array_equal(first.info["Origin"][:2], lo)
    assert first.info["cycle"] == 1 and first.info["point"] == "P_max"
    assert first.info["P"] == 2.0
    np.testing.assert_array_equal(second.positions[:, :2], position + 0.01)
    np.testing.assert_array_equal(second.arrays["velo"][:, :2], velocity)  # QUIP/OVITO name
    np.testing.assert_array_equal(second.arrays["force"][:, :2], force)


def test_ase_reads_polydisperse_and_monodisperse_species(tmp_path):
    position, radius = _disks([0.7, 0.5, 0.6, 0.55, 0.5])
    path = tmp_path / "poly.xyz"
    write_extxyz(path, position, radius, [0, 0], [9, 2.5], append=False)
    atoms = ase_io.read(path, format="extxyz")
    # increasing radius -> increasing atomic number
    assert atoms.get_chemical_symbols() == ["Be", "H", "Li", "He", "H"]
    np.testing.assert_array_equal(atoms.arrays["size_class"], [4, 1, 3, 2, 1])
    write_extxyz(path, position, np.full(5, 0.5), [0, 0], [9, 2.5], append=False)
    assert set(ase_io.read(path, format="extxyz").get_chemical_symbols()) == {"H"}
