"""Host-side reference runner around LAMMPS's GRANULAR package (numpy + stdlib only).

This module drives the ``lammps`` Python module (PyPI wheel ``lammps[mpi]``) to produce
reference forces and trajectories for the 2D frictional-disk model that jaxgran implements:

* normal: ``F_n = k_n' a delta - gamma_n' m_eff a v_n`` clamped to ``>= 0``;
* tangential (Mindlin, with history ``xi``): ``F_t = -k_t' a xi - gamma_t' m_eff a v_t``,
  capped at ``mu F_n`` with the LAMMPS history reset on slip;
* velocity Verlet, disks with ``I = m R^2 / 2``,

with ``a = sqrt(delta R_eff)``. The LAMMPS mapping is::

    pair_style granular
    pair_coeff * * hertz k_n' gamma_n' tangential mindlin k_t' (gamma_t'/gamma_n') mu &
                  damping viscoelastic limit_damping
    fix ID all nve/sphere disc

See ``docs/lammps.md`` for the source-level verification of every convention.

Nothing here imports jax; ``lammps`` is imported lazily inside :func:`run_granular`, so the
rest of jaxgran (and :func:`write_data` / :func:`read_data`) works without it.
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import tempfile

import numpy as np

__all__ = [
    "granular_input_script",
    "run_granular",
    "write_data",
    "read_data",
    "sphere_volume",
]

#: Half thickness of the (periodic) z slab of the 2D box. LAMMPS requires z periodic in 2D
#: with every atom at z = 0 inside it; the value does not enter any force.
Z_HALF_WIDTH = 0.5

_INSTALL_HINT = (
    'The LAMMPS Python module could not be loaded. Install it with `pip install "lammps[mpi]"` '
    "(the PyPI wheel, which pulls in the `mpich` wheel) and make sure the MPI runtime is "
    "found, e.g. `export LD_LIBRARY_PATH=$VIRTUAL_ENV/lib:$LD_LIBRARY_PATH` so that "
    "`libmpi.so.12` can be opened."
)

# LAMMPS library-interface constants (library.h): per-atom style, array type.
_LMP_STYLE_ATOM = 1
_LMP_TYPE_ARRAY = 2


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------


def sphere_volume(radius) -> np.ndarray:
    """Volume ``4/3 pi r^3`` that LAMMPS multiplies a data-file density by (also in 2D).

    Args:
      radius: radii (any shape).

    Returns:
      The sphere volumes, float64, same shape.
    """
    r = np.asarray(radius, dtype=np.float64)
    return 4.0 * math.pi / 3.0 * r * r * r


def _fmt(value) -> str:
    """Shortest decimal that round-trips a float64 exactly (Python's repr)."""
    return repr(float(value))


def _vec2(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (2,):
        raise ValueError(f"{name} must be a 2-vector, got shape {np.shape(value)}")
    return arr


def _per_particle(value, n: int, name: str, width: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    expected = (n,) if width is None else (n, width)
    if arr.shape != expected:
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


def _tangential_damping_ratio(gamma_n: float, gamma_t: float) -> float:
    """``x_gammat`` of ``tangential mindlin``: LAMMPS's tangential dashpot is x * gamma_n."""
    if gamma_n < 0 or gamma_t < 0:
        raise ValueError("gamma_n and gamma_t must be >= 0")
    if gamma_n == 0.0:
        if gamma_t != 0.0:
            raise ValueError(
                "LAMMPS sets the tangential damping as a multiple of the normal one "
                "(gamma_t' = x_gammat * gamma_n'), so gamma_t > 0 needs gamma_n > 0")
        return 0.0
    return float(gamma_t) / float(gamma_n)


def _granular_model_args(k_n, k_t, gamma_n, gamma_t, mu) -> str:
    """The granular model specification shared by ``pair_coeff`` and ``fix wall/gran``."""
    if k_n <= 0:
        raise ValueError("k_n must be > 0")
    if k_t <= 0:
        # k_t = 0 divides by zero in LAMMPS's slip reset (history = -(F_t - F_damp) / k_t a).
        raise ValueError("k_t must be > 0 (use mu = 0 for a frictionless contact)")
    if mu < 0:
        raise ValueError("mu must be >= 0")
    x_gammat = _tangential_damping_ratio(gamma_n, gamma_t)
    return (f"hertz {_fmt(k_n)} {_fmt(gamma_n)} "
            f"tangential mindlin {_fmt(k_t)} {_fmt(x_gammat)} {_fmt(mu)} "
            f"damping viscoelastic limit_damping")


def _dump_commands(record_every: int, dump_file: str) -> list[str]:
    """Snapshot dump at the end of every ``record_every``-th step, 17 significant digits."""
    return [
        f"dump snap all custom {int(record_every)} {dump_file} id x y vx vy omegaz",
        'dump_modify snap sort id format float "%.17g"',
    ]


# --------------------------------------------------------------------------------------
# data files
# --------------------------------------------------------------------------------------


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
    radii = _per_particle(radii, n, "radii")
    if np.any(radii <= 0):
        raise ValueError("radii must be > 0")
    masses = np.ones(n) if masses is None else _per_particle(masses, n, "masses")
    if np.any(masses <= 0):
        raise ValueError("masses must be > 0")
    lo, hi = _vec2(box_lo, "box_lo"), _vec2(box_hi, "box_hi")
    if np.any(hi <= lo):
        raise ValueError("box_hi must exceed box_lo")
    density = masses / sphere_volume(radii)
    has_vel = velocities is not None or angular_velocities is not None
    if has_vel:
        vel = (np.zeros((n, 2)) if velocities is None
               else _per_particle(velocities, n, "velocities", 2))
        ang = (np.zeros(n) if angular_velocities is None
               else _per_particle(angular_velocities, n, "angular_velocities"))

    lines = [
        "LAMMPS data file written by jaxgran.io.lammps (atom_style sphere, dimension 2)",
        "",
        f"{n} atoms",
        "1 atom types",
        "",
        f"{_fmt(lo[0])} {_fmt(hi[0])} xlo xhi",
        f"{_fmt(lo[1])} {_fmt(hi[1])} ylo yhi",
        f"{_fmt(-Z_HALF_WIDTH)} {_fmt(Z_HALF_WIDTH)} zlo zhi",
        "",
        "Atoms # sphere",
        "",
    ]
    for i in range(n):
        lines.append(f"{i + 1} 1 {_fmt(2.0 * radii[i])} {_fmt(density[i])} "
                     f"{_fmt(positions[i, 0])} {_fmt(positions[i, 1])} 0.0")
    if has_vel:
        lines += ["", "Velocities", ""]
        for i in range(n):
            lines.append(f"{i + 1} {_fmt(vel[i, 0])} {_fmt(vel[i, 1])} 0.0 0.0 0.0 "
                         f"{_fmt(ang[i])}")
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


# --------------------------------------------------------------------------------------
# input script
# --------------------------------------------------------------------------------------


# The first commands of every jaxgran LAMMPS input (explained in granular_input_script).
SETUP_COMMANDS = (
    "units lj",
    "dimension 2",
    "boundary f f p",
    "atom_style sphere",
    "atom_modify map array sort 0 0.0",
    "comm_modify vel yes",
)


def granular_input_script(data_file, *, k_n, k_t, gamma_n, gamma_t, mu, dt, skin,
                          walls=False, box_lo=None, box_hi=None, n_steps=None,
                          record_every=None, dump_file=None) -> str:
    """LAMMPS input text for the jaxgran contact law on 2D disks.

    The script, line by line (``x_gammat = gamma_t / gamma_n``; every float is written
    with ``repr`` so it parses back to the identical double):

    ``units lj``
        Reduced units; ``force->nktv2p = ftm2v = 1`` so nothing is rescaled.
    ``dimension 2``
        2D run; required by ``fix nve/sphere disc``; z stays periodic and unused.
    ``boundary f f p``
        Non-periodic x and y from ``box_lo`` to ``box_hi`` (an atom leaving the box is lost
        and LAMMPS stops with "Lost atoms"); periodic z slab ``[-0.5, 0.5]``.
    ``atom_style sphere``
        Per-atom radius, rmass, omega and torque.
    ``atom_modify map array sort 0 0.0``
        Id-to-index map; no spatial sorting, so the summation order is reproducible.
    ``comm_modify vel yes``
        Ghost atoms carry v and omega (``pair granular`` refuses to run otherwise).
    ``read_data <data_file>``
        Box and atoms (``write_data``): id, type 1, diameter, density, x, y, 0 plus a
        Velocities section (vx vy 0 0 0 wz).
    ``neighbor <skin> bin`` / ``neigh_modify every 1 delay 0 check yes``
        Pair cutoff is ``R_i + R_j`` (``REQ_SIZE`` lists); the list is rebuilt as soon as
        any atom moved more than ``skin / 2``, checked every step, so no contact is missed.
    ``pair_style granular``
    ``pair_coeff * * hertz k_n gamma_n tangential mindlin k_t x_gammat mu`` ``damping
    viscoelastic limit_damping`` (one line)
        ``F_n = k_n a delta``; viscoelastic dashpot ``-gamma_n m_eff a v_n``; Mindlin
        stiffness ``k_t a``, dashpot ``x_gammat * gamma_n m_eff a``; ``limit_damping``
        clamps the total normal force at 0.
    ``fix wallx all wall/gran granular <same model> xplane xlo xhi contacts`` (walls only)
    ``fix wally all wall/gran granular <same model> yplane ylo yhi contacts`` (walls only)
        Flat frictional walls on the box edges (R_eff = R_i, m_eff = m_i); ``contacts``
        stores the per-atom wall force for read-back. Each fix acts with the nearer plane.
    ``fix integrate all nve/sphere disc``
        Velocity Verlet for x, v and omega with ``I = 0.5 m r^2``.
    ``fix planar all enforce2d``
        Zeroes z force/velocity and x, y torque/omega (all exactly 0 here already).
    ``timestep <dt>`` / ``thermo 0``
        Time step; thermo output only at the first and last step of a run.

    With ``n_steps`` the script ends with ``run 0`` (setup forces, no history update), the
    optional snapshot dump (``dump ... custom record_every dump_file id x y vx vy omegaz``
    with ``format float %.17g``, sorted by id) and ``run n_steps``; without it the caller
    issues the run commands (as :func:`run_granular` does).

    Args:
      data_file: path of the data file read by ``read_data``.
      k_n, k_t: Hertz and Mindlin stiffness prefactors k_n', k_t' (> 0).
      gamma_n, gamma_t: viscoelastic damping prefactors gamma_n', gamma_t' (>= 0).
      mu: Coulomb friction coefficient.
      dt: time step.
      skin: neighbour skin distance (> 0).
      walls: add the four frictional walls at the box edges.
      box_lo, box_hi: wall planes (2-vectors); required when ``walls`` is True.
      n_steps: if given, append the run commands for a standalone script.
      record_every: snapshot interval (needs ``dump_file`` and ``n_steps``).
      dump_file: snapshot file name.

    Returns:
      The input script as one string (newline-terminated lines).
    """
    if dt <= 0:
        raise ValueError("dt must be > 0")
    if skin <= 0:
        raise ValueError("skin must be > 0")
    model = _granular_model_args(k_n, k_t, gamma_n, gamma_t, mu)
    lines = [
        "# jaxgran reference run: 2D Hertz-Mindlin frictional disks (LAMMPS GRANULAR)",
        *SETUP_COMMANDS,
        f"read_data {data_file}",
        f"neighbor {_fmt(skin)} bin",
        "neigh_modify every 1 delay 0 check yes",
        "pair_style granular",
        f"pair_coeff * * {model}",
    ]
    if walls:
        if box_lo is None or box_hi is None:
            raise ValueError("walls=True needs box_lo and box_hi")
        lo, hi = _vec2(box_lo, "box_lo"), _vec2(box_hi, "box_hi")
        lines += [
            f"fix wallx all wall/gran granular {model} xplane {_fmt(lo[0])} {_fmt(hi[0])} "
            "contacts",
            f"fix wally all wall/gran granular {model} yplane {_fmt(lo[1])} {_fmt(hi[1])} "
            "contacts",
        ]
    lines += [
        "fix integrate all nve/sphere disc",
        "fix planar all enforce2d",
        f"timestep {_fmt(dt)}",
        "thermo 0",
    ]
    if n_steps is not None:
        lines.append("run 0")
        if record_every is not None:
            if dump_file is None:
                raise ValueError("record_every needs dump_file")
            lines += _dump_commands(record_every, dump_file)
        lines.append(f"run {int(n_steps)}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------
# running LAMMPS
# --------------------------------------------------------------------------------------


def _open_lammps():
    """Import ``lammps`` lazily and create an instance with logging and screen off."""
    try:
        import lammps as lammps_module  # noqa: PLC0415 (lazy by design)
    except ImportError as exc:
        raise ImportError(_INSTALL_HINT) from exc
    args = ["-log", "none", "-screen", "none", "-nocite"]
    try:
        return lammps_module.lammps(cmdargs=args)
    except OSError as first_error:
        # liblammps.so links libmpi.so.12, which the mpich wheel installs in <prefix>/lib,
        # a directory the dynamic loader does not search unless LD_LIBRARY_PATH says so.
        # Preload it globally from the interpreter's prefix and try once more.
        for prefix in dict.fromkeys((sys.prefix, os.environ.get("VIRTUAL_ENV", ""))):
            candidate = os.path.join(prefix, "lib", "libmpi.so.12")
            if prefix and os.path.exists(candidate):
                try:
                    ctypes.CDLL(candidate, mode=ctypes.RTLD_GLOBAL)
                    return lammps_module.lammps(cmdargs=args)
                except OSError:
                    pass
        raise ImportError(f"{_INSTALL_HINT} (loader error: {first_error})") from first_error


def _gather_sorted(lmp, name: str, nlocal: int, order: np.ndarray) -> np.ndarray:
    """Copy of a per-atom array (local atoms only), rows in ascending atom-id order."""
    arr = np.array(lmp.numpy.extract_atom(name), dtype=np.float64, copy=True)
    return arr[:nlocal][order]


def _local_order(lmp, n: int) -> tuple[int, np.ndarray]:
    nlocal = int(lmp.extract_global("nlocal"))
    if nlocal != n:
        raise RuntimeError(f"LAMMPS holds {nlocal} local atoms, expected {n} "
                           "(run serially; were atoms lost?)")
    ids = np.array(lmp.numpy.extract_atom("id"), dtype=np.int64)[:nlocal]
    order = np.argsort(ids, kind="stable")
    if not np.array_equal(ids[order], np.arange(1, n + 1)):
        raise RuntimeError("LAMMPS atom ids are not 1..N")
    return nlocal, order


def _wall_contributions(lmp, nlocal: int, order: np.ndarray, x: np.ndarray,
                        radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Summed wall force (N, 2) and torque (N,) from the ``contacts`` arrays of both fixes.

    The torque is rebuilt from the stored force and contact point as LAMMPS applies it,
    ``-R_i (n x F)_z`` with ``n`` from the contact point to the centre (rounding-level
    agreement with the torque LAMMPS added).
    """
    force = np.zeros((x.shape[0], 2))
    torque = np.zeros(x.shape[0])
    for fix_id in ("wallx", "wally"):
        arr = np.array(lmp.numpy.extract_fix(fix_id, _LMP_STYLE_ATOM, _LMP_TYPE_ARRAY),
                       dtype=np.float64, copy=True)[:nlocal][order]
        touching = arr[:, 0] > 0
        f = arr[:, 1:3] * touching[:, None]
        branch = x - arr[:, 4:6]
        dist = np.linalg.norm(branch, axis=1)
        nvec = np.where(touching[:, None], branch / np.where(dist > 0, dist, 1.0)[:, None],
                        0.0)
        force += f
        torque += -radii * (nvec[:, 0] * f[:, 1] - nvec[:, 1] * f[:, 0])
    return force, torque


def _state(lmp, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position (N, 2), velocity (N, 2), angular velocity (N,)) in atom-id order."""
    nlocal, order = _local_order(lmp, n)
    return (_gather_sorted(lmp, "x", nlocal, order)[:, :2],
            _gather_sorted(lmp, "v", nlocal, order)[:, :2],
            _gather_sorted(lmp, "omega", nlocal, order)[:, 2])


def run_granular(positions, radii, velocities, angular_velocities, box_lo, box_hi, *,
                 k_n, k_t, gamma_n, gamma_t, mu, dt, n_steps, masses=None,
                 record_every=None, walls=False, skin=None) -> dict:
    """Run the jaxgran contact law in LAMMPS (serial) and return forces and trajectory.

    The run is ``run 0`` (setup: forces at the initial state with the full-step velocities,
    no history update) followed by ``run n_steps`` of velocity Verlet in the same LAMMPS
    instance (its setup recomputes the identical step-0 forces). Snapshots are taken
    between chunks ``run record_every pre no post no``, which skip the setup and therefore
    continue the one Verlet sequence bit for bit (a chunk *with* setup would recompute the
    forces from the full-step velocities and perturb the trajectory). The initial state
    goes through a data file written with ``repr`` (exact round trip) and the masses are
    then overwritten in memory, so every input double reaches LAMMPS unchanged; all
    outputs are read from LAMMPS's memory (no text round trip).

    Args:
      positions: (N, 2) disk centres, strictly inside ``[box_lo, box_hi)``.
      radii: (N,) radii.
      velocities: (N, 2) translational velocities.
      angular_velocities: (N,) angular velocities about z.
      box_lo, box_hi: 2-vectors of the non-periodic box (``boundary f f p``).
      k_n, k_t: Hertz / Mindlin stiffness prefactors (force = k a delta, k a xi).
      gamma_n, gamma_t: damping prefactors (force = gamma m_eff a v).
      mu: Coulomb friction coefficient.
      dt: time step.
      n_steps: number of Verlet steps after the setup (>= 0).
      masses: (N,) masses; ``None`` gives unit masses.
      record_every: if given, also return snapshots every that many steps, including step
        0 (and step ``n_steps`` when it is a multiple).
      walls: add frictional walls on the four box edges with the same contact law.
      skin: neighbour skin; default half the smallest radius.

    Returns:
      dict of float64 numpy arrays, rows in the input particle order:
        ``force0`` (N, 2), ``torque0`` (N,): after ``run 0``;
        ``position`` (N, 2), ``velocity`` (N, 2), ``angular_velocity`` (N,): full-step
        state after ``n_steps``;
        ``force`` (N, 2), ``torque`` (N,): the last force evaluation (positions of step
        ``n_steps``, half-step velocities), which the last half kick used;
      and, with ``record_every``: ``record_step`` (K,) int64, ``record_position``
      (K, N, 2), ``record_velocity`` (K, N, 2), ``record_angular_velocity`` (K, N);
      with ``walls``: ``wall_force0``, ``wall_torque0``, ``wall_force``, ``wall_torque``
      (the wall part of ``force0`` / ``torque0`` / ``force`` / ``torque``).

    Raises:
      ImportError: the ``lammps`` module or its MPI runtime cannot be loaded.
      ValueError: bad shapes or parameters, or a disk outside the box.
      RuntimeError: LAMMPS stopped with an error (e.g. lost atoms).
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions must have shape (N, 2), got {positions.shape}")
    n = positions.shape[0]
    if n == 0:
        raise ValueError("need at least one disk")
    radii = _per_particle(radii, n, "radii")
    velocities = _per_particle(velocities, n, "velocities", 2)
    angular_velocities = _per_particle(angular_velocities, n, "angular_velocities")
    masses = np.ones(n) if masses is None else _per_particle(masses, n, "masses")
    lo, hi = _vec2(box_lo, "box_lo"), _vec2(box_hi, "box_hi")
    if not np.all((positions >= lo) & (positions < hi)):
        raise ValueError("every disk centre must lie inside [box_lo, box_hi)")
    n_steps = int(n_steps)
    if n_steps < 0:
        raise ValueError("n_steps must be >= 0")
    if record_every is not None:
        record_every = int(record_every)
        if record_every <= 0:
            raise ValueError("record_every must be a positive integer")
    if skin is None:
        skin = 0.5 * float(np.min(radii))

    with tempfile.TemporaryDirectory(prefix="jaxgran_lammps_") as tmp:
        data_file = os.path.join(tmp, "init.data")
        write_data(data_file, positions, radii, lo, hi, masses, velocities=velocities,
                   angular_velocities=angular_velocities)
        script = granular_input_script(
            data_file, k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu, dt=dt,
            skin=skin, walls=walls, box_lo=lo, box_hi=hi)

        lmp = _open_lammps()
        try:
            try:
                lmp.commands_string(script)
                nlocal, _ = _local_order(lmp, n)
                # exact masses (density * volume may be off by an ulp)
                ids = np.array(lmp.numpy.extract_atom("id"), dtype=np.int64)[:nlocal]
                rmass = lmp.numpy.extract_atom("rmass")  # a view of LAMMPS's array
                rmass[:nlocal] = masses[ids - 1]
                out = {}
                lmp.command("run 0")
                nlocal, order = _local_order(lmp, n)
                out["force0"] = _gather_sorted(lmp, "f", nlocal, order)[:, :2]
                out["torque0"] = _gather_sorted(lmp, "torque", nlocal, order)[:, 2]
                if walls:
                    x0 = _gather_sorted(lmp, "x", nlocal, order)[:, :2]
                    out["wall_force0"], out["wall_torque0"] = _wall_contributions(
                        lmp, nlocal, order, x0, radii)
                if record_every is None:
                    lmp.command(f"run {n_steps}")
                else:
                    # Chunks of `run K pre no post no` skip the setup (no force
                    # recomputation), so they continue the one Verlet sequence bit for bit.
                    frames = [_state(lmp, n)]
                    steps = [0]
                    done = 0
                    while done < n_steps:
                        chunk = min(record_every, n_steps - done)
                        lmp.command(f"run {chunk} pre no post no")
                        done += chunk
                        if done % record_every == 0:
                            frames.append(_state(lmp, n))
                            steps.append(done)
                    out["record_step"] = np.array(steps, dtype=np.int64)
                    for k, key in enumerate(("position", "velocity", "angular_velocity")):
                        out[f"record_{key}"] = np.stack([fr[k] for fr in frames])
                nlocal, order = _local_order(lmp, n)
                x = _gather_sorted(lmp, "x", nlocal, order)[:, :2]
                out["position"] = x
                out["velocity"] = _gather_sorted(lmp, "v", nlocal, order)[:, :2]
                out["angular_velocity"] = _gather_sorted(lmp, "omega", nlocal, order)[:, 2]
                out["force"] = _gather_sorted(lmp, "f", nlocal, order)[:, :2]
                out["torque"] = _gather_sorted(lmp, "torque", nlocal, order)[:, 2]
                if walls:
                    out["wall_force"], out["wall_torque"] = _wall_contributions(
                        lmp, nlocal, order, x, radii)
            except Exception as exc:  # LAMMPS errors arrive as plain Exception
                raise RuntimeError(f"LAMMPS run failed: {exc}") from exc
        finally:
            lmp.close()

    return out
