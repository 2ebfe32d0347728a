"""Configurations on disk: packings as ``.npz`` or LAMMPS data, frames as extended XYZ.

Host-side numpy and stdlib only; nothing here runs inside ``jit``. Reduced units
throughout: length = small-disk diameter, mass = disk mass; files store those numbers as
they are.

Formats:

* ``.npz`` (:func:`save_packing`, :func:`load_packing`): float64 arrays ``position``
  (N, 2), ``radius`` (N,), ``mass`` (N,), ``lo`` (2,), ``hi`` (2,) (the wall positions
  ``(x_lo, y_lo)``, ``(x_hi, y_hi)``) and, when known, the int64 scalar ``seed``. Written
  atomically: a reader never sees a half-written file, and a crash leaves the old one.
* LAMMPS data file, ``atom_style sphere`` (:func:`load_packing` for any suffix other than
  ``.npz``, through :func:`jaxgran.io.lammps.read_data`): diameter -> radius, the masses
  LAMMPS would compute from the density, box ``xlo xhi`` / ``ylo yhi`` -> walls.
* Extended XYZ (:func:`write_extxyz`, :func:`read_extxyz`), readable by OVITO and ASE; one
  frame is (the comment line, the second, is broken here to fit)::

      N
      Lattice="Lx 0 0 0 Ly 0 0 0 1" Origin="x_lo y_lo -0.5"
          Properties=species:S:1:pos:R:3:radius:R:1:size_class:I:1 pbc="F F T" cycle=3
      H x y 0.0 r 1
      ...

  with ``:velo:R:3`` and ``:force:R:3`` appended to ``Properties`` when given. The cell
  (``Lattice``, rows are cell vectors, and ``Origin``, the corner at the low walls) spans
  the walls in x and y and a dummy unit periodic slab in z (as in the LAMMPS data files);
  every disk sits at z = 0. ``species`` are chemical symbols by increasing radius, so that
  ASE and OVITO accept them: ``H`` for the smallest disks, ``He`` for the next (the large
  disks of a bidisperse set), ``Li``, ``Be``, ... for more radius classes (``X``, ASE's
  dummy species, for all of them past 118 classes). ``size_class`` is the same rank as an
  integer from 1, and ``radius`` the disk radius, which OVITO draws. (Not a ``type``
  column: OVITO reads ``type`` and ``species`` both as the particle type.) Floats are
  written with ``repr`` (shortest exact round trip).

Example:
  >>> packing = load_packing("start.data")          # doctest: +SKIP
  >>> save_packing("start.npz", packing)             # doctest: +SKIP
  >>> write_extxyz("run.xyz", packing.position, packing.radius, packing.lo, packing.hi,
  ...              comment_fields={"cycle": 0, "units": "reduced"})  # doctest: +SKIP
"""

from __future__ import annotations

import os
import re
import tempfile
import zipfile

import numpy as np

from jaxgran.errors import InputError
from jaxgran.io.lammps_data import format_float, read_data
from jaxgran.packing import Packing

__all__ = ["save_packing", "load_packing", "write_extxyz", "read_extxyz"]

#: How far (in small-disk diameters) a disk edge may poke past a wall and still load by
#: default. Packings relaxed with soft contacts keep residual wall overlaps (about 1e-3 for
#: ``random_packing``, more for a squeezed one); the first relaxation of a run pushes those
#: disks in. A disk further out than this is a broken file, not a residual.
WALL_SLACK = 0.05

_REQUIRED = ("position", "radius", "lo", "hi")
_RESERVED = {"lattice", "origin", "properties", "pbc"}
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*\Z")
_TOKEN = re.compile(r'(\w[\w.\-]*)=("[^"]*"|\S+)')
_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\Z|[-+]?(inf|nan)\Z", re.I)


# --------------------------------------------------------------------------------------
# packings
# --------------------------------------------------------------------------------------


def save_packing(path, packing: Packing) -> None:
    """Write ``packing`` to ``path`` (must end in ``.npz``) atomically.

    The arrays go to a temporary file in the same folder, which is flushed, fsynced and
    then renamed over ``path`` (``os.replace``, atomic on POSIX and Windows).

    Args:
      path: output file name, ending in ``.npz`` (:func:`load_packing` picks the format
        from the suffix).
      packing: the configuration; ``seed`` is stored only when it is not None.
    """
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise ValueError(f"{path}: a packing is saved as .npz; give a path ending in .npz")
    arrays = {name: np.asarray(getattr(packing, name), dtype=np.float64)
              for name in ("position", "radius", "mass", "lo", "hi")}
    if packing.seed is not None:
        arrays["seed"] = np.int64(packing.seed)
    folder = os.path.dirname(os.path.abspath(path))
    handle = tempfile.NamedTemporaryFile(dir=folder, prefix=".tmp-", suffix=".npz",
                                         delete=False)
    try:
        with handle:
            np.savez(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(handle.name, path)
    except BaseException:
        if os.path.exists(handle.name):
            os.remove(handle.name)
        raise


def load_packing(path, *, wall_slack: float = WALL_SLACK) -> Packing:
    """Read a packing from ``.npz`` (see :func:`save_packing`) or a LAMMPS data file.

    ``.npz`` files need ``position``, ``radius``, ``lo`` and ``hi``; ``mass`` defaults to
    ones and ``seed`` to None. Any other suffix is read as a LAMMPS ``atom_style sphere``
    data file (seed None).

    Args:
      path: file name.
      wall_slack: how far a disk may overlap a wall (centre +- radius past ``lo``/``hi``).

    Returns:
      A :class:`~jaxgran.packing.Packing` of float64 arrays.

    Raises:
      InputError: (a ``ValueError``) naming the file and what is wrong: no such file, not
        a readable ``.npz`` or data file, missing arrays, wrong shapes, fewer than 2
        disks, non-finite values, radius or mass <= 0, ``hi <= lo``, or a disk not between
        the walls (by more than ``wall_slack``).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such packing file" if not os.path.exists(path) else
                         f"{path}: is not a file; a packing is a .npz or LAMMPS data file")
    if path.endswith(".npz"):
        fields, seed = _read_npz(path)
    else:
        try:
            data = read_data(path)
        except (ValueError, IndexError) as exc:  # UnicodeDecodeError is a ValueError
            raise InputError(f"{path}: not a readable LAMMPS data file ({_first_line(exc)}); "
                             "packings are read from .npz or atom_style sphere data "
                             "files") from exc
        fields = {"position": data["positions"], "radius": data["radii"],
                  "lo": data["box_lo"], "hi": data["box_hi"], "mass": data["masses"]}
        seed = None
    position = fields["position"]
    if position.ndim != 2 or position.shape[1] != 2:
        raise InputError(f"{path}: position must have shape (N, 2), got {position.shape}")
    n = position.shape[0]
    if n < 2:
        raise InputError(f"{path}: holds {n} disk(s); a packing needs at least 2")
    if fields["mass"] is None:
        fields["mass"] = np.ones(n)
    for key, shape in (("radius", (n,)), ("mass", (n,)), ("lo", (2,)), ("hi", (2,))):
        if fields[key].shape != shape:
            raise InputError(f"{path}: {key} must have shape {shape} to match {n} disks, "
                             f"got {fields[key].shape}")
    for key, value in fields.items():
        if not np.all(np.isfinite(value)):
            bad = np.flatnonzero(~np.isfinite(value.reshape(value.shape[0], -1)).all(-1))
            raise InputError(f"{path}: {key} has non-finite values (nan or inf), e.g. entry "
                             f"{bad[0]}; every value must be a finite number")
    _check_geometry(path, wall_slack, **fields)
    return Packing(seed=seed, **fields)


def _read_npz(path):
    """``(fields, seed)`` of a packing ``.npz``; :class:`InputError` for anything else."""
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [key for key in _REQUIRED if key not in data.files]
            if missing:
                raise InputError(f"{path}: missing array(s) {', '.join(missing)}; a packing "
                                 f"file needs {', '.join(_REQUIRED)} (mass, seed optional)")
            fields = {key: np.asarray(data[key], dtype=np.float64) for key in _REQUIRED}
            fields["mass"] = (np.asarray(data["mass"], dtype=np.float64)
                              if "mass" in data.files else None)
            seed = int(data["seed"]) if "seed" in data.files else None
    except InputError:
        raise
    except (OSError, EOFError, ValueError, TypeError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: not a readable packing .npz ({_first_line(exc)}); write "
                         "it with jaxgran.io.save_packing or numpy.savez") from exc
    return fields, seed


def _first_line(exc) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _check_geometry(path, wall_slack, position, radius, mass, lo, hi) -> None:
    for key, value in (("radius", radius), ("mass", mass)):
        bad = np.flatnonzero(value <= 0)
        if bad.size:
            raise InputError(f"{path}: {key} must be > 0, but disk {bad[0]} has {key} "
                             f"{value[bad[0]]!r} ({bad.size} disk(s) in all)")
    if np.any(hi <= lo):
        raise InputError(f"{path}: walls hi={hi.tolist()} must exceed lo={lo.tolist()} in "
                         "both x and y; swap or fix the box bounds")
    outside = np.flatnonzero(np.any((position - radius[:, None] < lo - wall_slack)
                                    | (position + radius[:, None] > hi + wall_slack), axis=1))
    if outside.size:
        i = outside[0]
        raise InputError(
            f"{path}: {outside.size} disk(s) not inside the walls [{lo.tolist()}, "
            f"{hi.tolist()}], e.g. disk {i} at {position[i].tolist()} with radius "
            f"{radius[i]!r}; move the disks inside or widen the walls so that "
            f"lo <= position - radius and position + radius <= hi (up to wall_slack="
            f"{wall_slack!r}; raise it for the residual overlaps of a relaxed packing)")


# --------------------------------------------------------------------------------------
# extended XYZ
# --------------------------------------------------------------------------------------


_ELEMENTS = (
    "H He Li Be B C N O F Ne Na Mg Al Si P S Cl Ar K Ca Sc Ti V Cr Mn Fe Co Ni Cu Zn Ga "
    "Ge As Se Br Kr Rb Sr Y Zr Nb Mo Tc Ru Rh Pd Ag Cd In Sn Sb Te I Xe Cs Ba La Ce Pr Nd "
    "Pm Sm Eu Gd Tb Dy Ho Er Tm Yb Lu Hf Ta W Re Os Ir Pt Au Hg Tl Pb Bi Po At Rn Fr Ra "
    "Ac Th Pa U Np Pu Am Cm Bk Cf Es Fm Md No Lr Rf Db Sg Bh Hs Mt Ds Rg Cn Nh Fl Mc Lv "
    "Ts Og"
).split()


def _species(radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chemical symbols and size classes (from 1) by increasing radius."""
    classes, rank = np.unique(radius, return_inverse=True)
    names = _ELEMENTS[:classes.size] if classes.size <= len(_ELEMENTS) else ["X"] * classes.size
    return np.asarray(names)[rank], rank + 1


def _format_value(key: str, value) -> str:
    if not _KEY.match(key) or key.lower() in _RESERVED:
        raise ValueError(f"comment field name {key!r} must be a plain identifier and not "
                         f"one of Lattice, Origin, Properties, pbc")
    if isinstance(value, (bool, np.bool_)):
        return "T" if value else "F"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return format_float(value)
    if not isinstance(value, str):
        raise TypeError(f"comment field {key}={value!r}: values must be str, int, float or "
                        "bool")
    if '"' in value or "\n" in value:
        raise ValueError(f"comment field {key}={value!r} may not contain quotes or newlines")
    # Bare only where the reader cannot mistake it for a number or a bool.
    bare = (re.fullmatch(r"[^\s=\"]+", value) and not _NUMBER.match(value)
            and value not in ("T", "F"))
    return value if bare else f'"{value}"'


def _parse_value(text: str):
    if text.startswith('"'):
        return text[1:-1]
    if text in ("T", "F"):
        return text == "T"
    if _NUMBER.match(text):
        return int(text) if re.fullmatch(r"[-+]?\d+", text) else float(text)
    return text


def write_extxyz(path, position, radius, lo, hi, *, append=True, comment_fields=None,
                 velocity=None, force=None) -> None:
    """Write one extended-XYZ frame of 2D disks (format in the module docstring).

    Args:
      path: output file; with ``append`` (the default) the frame is added to its end,
        otherwise the file is overwritten.
      position: (N, 2) disk centres.
      radius: (N,) radii.
      lo, hi: (2,) wall positions, the cell origin and far corner.
      append: add to an existing file instead of replacing it.
      comment_fields: optional mapping of extra comment-line items, e.g.
        ``{"cycle": 3, "leg": "compression", "P": 2.0, "phi": 0.84, "units": "reduced"}``;
        values are str, int, float or bool (written ``T``/``F``).
      velocity, force: optional (N, 2) per-disk columns (``velo``, ``force``, z = 0).
    """
    position = np.asarray(position, dtype=np.float64)
    if position.ndim != 2 or position.shape[1] != 2:
        raise ValueError(f"position must have shape (N, 2), got {position.shape}")
    n = position.shape[0]
    radius = _column(radius, (n,), "radius")
    species, size_class = _species(radius)
    columns = [position, np.zeros((n, 1)), radius[:, None]]
    properties = "species:S:1:pos:R:3:radius:R:1:size_class:I:1"
    for name, value in (("velo", velocity), ("force", force)):
        if value is not None:
            columns += [_column(value, (n, 2), name), np.zeros((n, 1))]
            properties += f":{name}:R:3"
    lo, hi = _column(lo, (2,), "lo"), _column(hi, (2,), "hi")
    if np.any(hi <= lo):
        raise ValueError(f"hi={hi.tolist()} must exceed lo={lo.tolist()}")
    length = hi - lo
    header = (f'Lattice="{format_float(length[0])} 0 0 0 {format_float(length[1])} 0 0 0 1" '
              f'Origin="{format_float(lo[0])} {format_float(lo[1])} -0.5" Properties={properties} '
              'pbc="F F T"')
    for key, value in (comment_fields or {}).items():
        header += f" {key}={_format_value(key, value)}"
    table = np.hstack(columns)
    lines = [str(n), header]
    lines += [" ".join([name, *map(format_float, row[:4]), str(k), *map(format_float, row[4:])])
              for name, k, row in zip(species, size_class, table)]
    with open(path, "a" if append else "w", encoding="ascii") as handle:
        handle.write("\n".join(lines) + "\n")


def _column(value, shape, name) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def read_extxyz(path) -> list[dict]:
    """Read the frames of an extended-XYZ file as written by :func:`write_extxyz`.

    A small parser of that format only: ``Lattice`` (orthogonal), ``Origin``,
    ``Properties`` with S/R/I/L columns, and ``key=value`` items (quoted values stay
    strings; bare ones become int, float, bool for ``T``/``F``, or str, as ASE does).

    Args:
      path: file name.

    Returns:
      One dict per frame: ``species`` (N,) str, ``position`` (N, 2), ``radius`` (N,),
      ``lattice`` (3, 3) (rows are cell vectors), ``origin`` (3,), ``lo``, ``hi`` (2,)
      (walls), ``pbc`` (3,) bool, ``info`` (the other comment items), and ``size_class``
      (N,) int, ``velocity`` / ``force`` (N, 2) when the file has them.
    """
    with open(path, encoding="ascii") as handle:
        lines = handle.read().splitlines()
    frames, at = [], 0
    while at < len(lines) and lines[at].strip():
        n = int(lines[at])
        info = {key: _parse_value(value) for key, value in _TOKEN.findall(lines[at + 1])}
        rows = [line.split() for line in lines[at + 2:at + 2 + n]]
        if len(rows) != n:
            raise ValueError(f"{path}: frame {len(frames)} announces {n} atoms, file ends "
                             f"after {len(rows)}")
        at += 2 + n
        spec = info.pop("Properties").split(":")
        columns, start = {}, 0
        for name, kind, count in zip(spec[::3], spec[1::3], map(int, spec[2::3])):
            block = [row[start:start + count] for row in rows]
            dtype = {"S": str, "R": np.float64, "I": np.int64, "L": bool}[kind]
            columns[name] = (np.array(block) == "T" if kind == "L"
                             else np.array(block, dtype=dtype).reshape(n, count))
            start += count
        lattice = np.array(info.pop("Lattice").split(), dtype=np.float64).reshape(3, 3)
        origin = np.array(info.pop("Origin", "0 0 0").split(), dtype=np.float64)
        frame = {"species": columns.pop("species")[:, 0],
                 "position": columns.pop("pos")[:, :2], "radius": columns.pop("radius")[:, 0],
                 "lattice": lattice, "origin": origin, "lo": origin[:2],
                 "hi": origin[:2] + np.diag(lattice)[:2],
                 "pbc": np.array([v == "T" for v in info.pop("pbc", "F F F").split()])}
        if "size_class" in columns:
            frame["size_class"] = columns.pop("size_class")[:, 0]
        for name, key in (("velo", "velocity"), ("force", "force")):
            if name in columns:
                frame[key] = columns.pop(name)[:, :2]
        frame["info"] = info
        frames.append(frame)
    return frames
