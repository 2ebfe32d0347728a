"""LAMMPS data files of 2D disks (``atom_style sphere``, ``dimension 2``): write and read
them, with numpy and the standard library only (no LAMMPS needed).

Floats are written as the shortest decimal that round-trips a float64, so a written and
read packing is bit-identical. :mod:`jaxgran.io.lammps` runs LAMMPS on such files.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["write_data", "read_data", "sphere_volume", "Z_HALF_WIDTH"]

#: Half thickness of the (periodic) z slab of the 2D box. LAMMPS requires z periodic in 2D
#: with every atom at z = 0 inside it; the value does not enter any force.
Z_HALF_WIDTH = 0.5


def sphere_volume(radius) -> np.ndarray:
    """Volume ``4/3 pi r^3`` that LAMMPS multiplies a data-file density by (also in 2D).

    Args:
      radius: radii (any shape).

    Returns:
      The sphere volumes, float64, same shape.
    """
    r = np.asarray(radius, dtype=np.float64)
    return 4.0 * math.pi / 3.0 * r * r * r


def format_float(value) -> str:
    """Shortest decimal that round-trips a float64 exactly (Python's repr)."""
    return repr(float(value))


def vec2(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (2,):
        raise ValueError(f"{name} must be a 2-vector, got shape {np.shape(value)}")
    return arr


def per_particle(value, n: int, name: str, width: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    expected = (n,) if width is None else (n, width)
    if arr.shape != expected:
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


def write_data(path, positions, radii, box_lo, box_hi, masses=None, *, velocities=None,
               angular_velocities=None) -> None:
    """Write a LAMMPS data file for ``atom_style sphere`` in 2D (one atom type).

    The Atoms columns are ``id type diameter density x y z``. LAMMPS turns the density into
    a mass with the *sphere* volume, ``m = density * 4/3 pi (d/2)^3``, also in a 2D
    simulation (``AtomVecSphere::data_atom_post``; checked with LAMMPS 22 Jul 2025), so the
    density written here is ``m / (4/3 pi r^3)``. The product can differ from the requested
    mass by one ulp; :func:`run_granular` therefore overwrites the masses in memory after
    reading the file. Every float is written with ``repr`` (shortest exact round trip).

    Args:
      path: output file name.
      positions: (N, 2) disk centres, strictly inside the box.
      radii: (N,) radii (> 0).
      box_lo, box_hi: 2-vectors, the box corners; z spans ``[-0.5, 0.5]``.
      masses: (N,) masses; ``None`` means unit masses.
      velocities: optional (N, 2) velocities, written in a Velocities section together
        with ``angular_velocities``.
      angular_velocities: optional (N,) z angular velocities.

    Returns:
      None.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions must have shape (N, 2), got {positions.shape}")
    n = positions.shape[0]
    radii = per_particle(radii, n, "radii")
    if np.any(radii <= 0):
        raise ValueError("radii must be > 0")
    masses = np.ones(n) if masses is None else per_particle(masses, n, "masses")
    if np.any(masses <= 0):
        raise ValueError("masses must be > 0")
    lo, hi = vec2(box_lo, "box_lo"), vec2(box_hi, "box_hi")
    if np.any(hi <= lo):
        raise ValueError("box_hi must exceed box_lo")
    density = masses / sphere_volume(radii)
    has_vel = velocities is not None or angular_velocities is not None
    if has_vel:
        vel = (np.zeros((n, 2)) if velocities is None
               else per_particle(velocities, n, "velocities", 2))
        ang = (np.zeros(n) if angular_velocities is None
               else per_particle(angular_velocities, n, "angular_velocities"))

    lines = [
        "LAMMPS data file written by jaxgran.io.lammps (atom_style sphere, dimension 2)",
        "",
        f"{n} atoms",
        "1 atom types",
        "",
        f"{format_float(lo[0])} {format_float(hi[0])} xlo xhi",
        f"{format_float(lo[1])} {format_float(hi[1])} ylo yhi",
        f"{format_float(-Z_HALF_WIDTH)} {format_float(Z_HALF_WIDTH)} zlo zhi",
        "",
        "Atoms # sphere",
        "",
    ]
    for i in range(n):
        lines.append(f"{i + 1} 1 {format_float(2.0 * radii[i])} {format_float(density[i])} "
                     f"{format_float(positions[i, 0])} {format_float(positions[i, 1])} 0.0")
    if has_vel:
        lines += ["", "Velocities", ""]
        for i in range(n):
            lines.append(f"{i + 1} {format_float(vel[i, 0])} {format_float(vel[i, 1])} 0.0 0.0 0.0 "
                         f"{format_float(ang[i])}")
    with open(path, "w", encoding="ascii") as handle:
        handle.write("\n".join(lines) + "\n")


def read_data(path) -> dict:
    """Read a LAMMPS ``atom_style sphere`` data file (e.g. from ``write_data``) into numpy.

    Atoms lines are ``id type diameter density x y z [ix iy iz]``; masses are returned as
    LAMMPS computes them, ``density * 4/3 pi r^3`` for ``r = diameter / 2 > 0`` (sphere
    volume even in 2D) and ``density`` itself for a point particle (diameter 0). Rows are
    sorted by atom id. Sections other than Atoms and Velocities are skipped.

    Args:
      path: data file name.

    Returns:
      dict with ``positions`` (N, 2), ``radii`` (N,), ``box_lo`` (2,), ``box_hi`` (2,),
      ``masses`` (N,), ``ids`` (N,) int, ``types`` (N,) int, and, if the file has a
      Velocities section, ``velocities`` (N, 2) and ``angular_velocities`` (N,) (z).
    """
    with open(path, encoding="ascii") as handle:
        raw_lines = handle.read().splitlines()

    lo = np.zeros(2)
    hi = np.zeros(2)
    n_atoms = None
    sections: dict[str, list[list[str]]] = {}
    current = None
    for raw in raw_lines[1:]:  # the first line is a free title
        text, _, comment = raw.partition("#")
        words = text.split()
        if not words:
            continue
        if words[0][0].isalpha():  # section keyword ("Atoms", "Velocities", ...)
            current = " ".join(words)
            if current == "Atoms" and comment.strip() and comment.split()[0] != "sphere":
                raise ValueError(f"Atoms section is atom_style {comment.split()[0]!r}, "
                                 "expected sphere")
            sections[current] = []
            continue
        if current is None:  # header
            if words[-2:] == ["xlo", "xhi"]:
                lo[0], hi[0] = float(words[0]), float(words[1])
            elif words[-2:] == ["ylo", "yhi"]:
                lo[1], hi[1] = float(words[0]), float(words[1])
            elif words[-1] == "atoms":
                n_atoms = int(words[0])
            continue
        sections[current].append(words)

    if "Atoms" not in sections:
        raise ValueError(f"{path}: no Atoms section")
    rows = sections["Atoms"]
    if n_atoms is not None and len(rows) != n_atoms:
        raise ValueError(f"{path}: header says {n_atoms} atoms, Atoms section has {len(rows)}")
    short = [k for k, r in enumerate(rows) if len(r) < 7]
    if short:
        raise ValueError(f"{path}: Atoms line {short[0] + 1} has {len(rows[short[0]])} "
                         "values; atom_style sphere needs id type diameter density x y z")
    ids = np.array([int(r[0]) for r in rows], dtype=np.int64)
    if np.unique(ids).size != ids.size:
        raise ValueError(f"{path}: atom ids repeat in the Atoms section")
    order = np.argsort(ids, kind="stable")
    types = np.array([int(r[1]) for r in rows], dtype=np.int64)[order]
    table = np.array([[float(v) for v in r[2:6]] for r in rows], dtype=np.float64)[order]
    radii = 0.5 * table[:, 0]
    density = table[:, 1]
    masses = np.where(radii > 0, density * sphere_volume(radii), density)
    out = {
        "positions": table[:, 2:4].copy(),
        "radii": radii,
        "box_lo": lo,
        "box_hi": hi,
        "masses": masses,
        "ids": ids[order],
        "types": types,
    }
    if "Velocities" in sections:
        vrows = sections["Velocities"]
        vid = np.array([int(r[0]) for r in vrows], dtype=np.int64)
        vtab = np.array([[float(v) for v in r[1:7]] for r in vrows], dtype=np.float64)
        vtab = vtab[np.argsort(vid, kind="stable")]
        if not np.array_equal(np.sort(vid), out["ids"]):
            raise ValueError(f"{path}: Velocities ids do not match Atoms ids")
        out["velocities"] = vtab[:, 0:2].copy()
        out["angular_velocities"] = vtab[:, 5].copy()
    return out
