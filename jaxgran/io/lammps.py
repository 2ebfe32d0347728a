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
import os
import sys
import tempfile

import numpy as np

from jaxgran.io.lammps_data import (format_float, per_particle, read_data, sphere_volume,
                                    vec2, write_data)

__all__ = [
    "granular_input_script",
    "run_granular",
    "write_data",
    "read_data",
    "sphere_volume",
]


_INSTALL_HINT = (
    'The LAMMPS Python module could not be loaded. Install it with `pip install "lammps[mpi]"` '
    "(the PyPI wheel, which pulls in the `mpich` wheel) and make sure the MPI runtime is "
    "found, e.g. `export LD_LIBRARY_PATH=$VIRTUAL_ENV/lib:$LD_LIBRARY_PATH` so that "
    "`libmpi.so.12` can be opened."
)

# LAMMPS library-interface constants (library.h): per-atom style, array type.
LMP_STYLE_ATOM = 1
LMP_TYPE_ARRAY = 2


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------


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


def granular_model_args(k_n, k_t, gamma_n, gamma_t, mu) -> str:
    """The granular model specification shared by ``pair_coeff`` and ``fix wall/gran``."""
    if k_n <= 0:
        raise ValueError("k_n must be > 0")
    if k_t <= 0:
        # k_t = 0 divides by zero in LAMMPS's slip reset (history = -(F_t - F_damp) / k_t a).
        raise ValueError("k_t must be > 0 (use mu = 0 for a frictionless contact)")
    if mu < 0:
        raise ValueError("mu must be >= 0")
    x_gammat = _tangential_damping_ratio(gamma_n, gamma_t)
    return (f"hertz {format_float(k_n)} {format_float(gamma_n)} "
            f"tangential mindlin {format_float(k_t)} {format_float(x_gammat)} {format_float(mu)} "
            f"damping viscoelastic limit_damping")


def _dump_commands(record_every: int, dump_file: str) -> list[str]:
    """Snapshot dump at the end of every ``record_every``-th step, 17 significant digits."""
    return [
        f"dump snap all custom {int(record_every)} {dump_file} id x y vx vy omegaz",
        'dump_modify snap sort id format float "%.17g"',
    ]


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
    model = granular_model_args(k_n, k_t, gamma_n, gamma_t, mu)
    lines = [
        "# jaxgran reference run: 2D Hertz-Mindlin frictional disks (LAMMPS GRANULAR)",
        *SETUP_COMMANDS,
        f"read_data {data_file}",
        f"neighbor {format_float(skin)} bin",
        "neigh_modify every 1 delay 0 check yes",
        "pair_style granular",
        f"pair_coeff * * {model}",
    ]
    if walls:
        if box_lo is None or box_hi is None:
            raise ValueError("walls=True needs box_lo and box_hi")
        lo, hi = vec2(box_lo, "box_lo"), vec2(box_hi, "box_hi")
        lines += [
            f"fix wallx all wall/gran granular {model} xplane {format_float(lo[0])} {format_float(hi[0])} "
            "contacts",
            f"fix wally all wall/gran granular {model} yplane {format_float(lo[1])} {format_float(hi[1])} "
            "contacts",
        ]
    lines += [
        "fix integrate all nve/sphere disc",
        "fix planar all enforce2d",
        f"timestep {format_float(dt)}",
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


def open_lammps():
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


def gather_sorted(lmp, name: str, nlocal: int, order: np.ndarray) -> np.ndarray:
    """Copy of a per-atom array (local atoms only), rows in ascending atom-id order."""
    arr = np.array(lmp.numpy.extract_atom(name), dtype=np.float64, copy=True)
    return arr[:nlocal][order]


def local_order(lmp, n: int) -> tuple[int, np.ndarray]:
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
        arr = np.array(lmp.numpy.extract_fix(fix_id, LMP_STYLE_ATOM, LMP_TYPE_ARRAY),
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
    nlocal, order = local_order(lmp, n)
    return (gather_sorted(lmp, "x", nlocal, order)[:, :2],
            gather_sorted(lmp, "v", nlocal, order)[:, :2],
            gather_sorted(lmp, "omega", nlocal, order)[:, 2])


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
    radii = per_particle(radii, n, "radii")
    velocities = per_particle(velocities, n, "velocities", 2)
    angular_velocities = per_particle(angular_velocities, n, "angular_velocities")
    masses = np.ones(n) if masses is None else per_particle(masses, n, "masses")
    lo, hi = vec2(box_lo, "box_lo"), vec2(box_hi, "box_hi")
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

        lmp = open_lammps()
        try:
            try:
                lmp.commands_string(script)
                nlocal, _ = local_order(lmp, n)
                # exact masses (density * volume may be off by an ulp)
                ids = np.array(lmp.numpy.extract_atom("id"), dtype=np.int64)[:nlocal]
                rmass = lmp.numpy.extract_atom("rmass")  # a view of LAMMPS's array
                rmass[:nlocal] = masses[ids - 1]
                out = {}
                lmp.command("run 0")
                nlocal, order = local_order(lmp, n)
                out["force0"] = gather_sorted(lmp, "f", nlocal, order)[:, :2]
                out["torque0"] = gather_sorted(lmp, "torque", nlocal, order)[:, 2]
                if walls:
                    x0 = gather_sorted(lmp, "x", nlocal, order)[:, :2]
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
                nlocal, order = local_order(lmp, n)
                x = gather_sorted(lmp, "x", nlocal, order)[:, :2]
                out["position"] = x
                out["velocity"] = gather_sorted(lmp, "v", nlocal, order)[:, :2]
                out["angular_velocity"] = gather_sorted(lmp, "omega", nlocal, order)[:, 2]
                out["force"] = gather_sorted(lmp, "f", nlocal, order)[:, :2]
                out["torque"] = gather_sorted(lmp, "torque", nlocal, order)[:, 2]
                if walls:
                    out["wall_force"], out["wall_torque"] = _wall_contributions(
                        lmp, nlocal, order, x, radii)
            except Exception as exc:  # LAMMPS errors arrive as plain Exception
                raise RuntimeError(f"LAMMPS run failed: {exc}") from exc
        finally:
            lmp.close()

    return out
