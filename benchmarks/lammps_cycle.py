"""One quasi-static training cycle of 2D frictional disks in LAMMPS, relaxed by damped MD.

The reference paper's own protocol: after every quasi-static wall step the packing is relaxed
with velocity Verlet plus a global viscous damping until it is in mechanical equilibrium. It
runs here in LAMMPS (GRANULAR package, serial), so that its wall time can be set against
jaxgran's FIRE-based protocol (``jaxgran.protocol.cycle``) at the same equilibrium
tolerance. ::

    python benchmarks/lammps_cycle.py PACKING.npz [PACKING.npz ...] [--processes 2]
        [--p-max 2] [--strain-step 2e-4] [--gamma G] [--check-every 500] [--json out.json]

    from lammps_cycle import run_lammps_cycle, run_lammps_cycles
    result = run_lammps_cycle(jaxgran.io.load_packing("p.npz"), p_max=2.0)
    results, wall = run_lammps_cycles([p1, p2, p3], processes=2)

Reduced units (length = small-disk diameter, mass = disk mass). Compression is along x.

Model
-----
The jaxgran contact law exactly as :func:`jaxgran.io.lammps.granular_input_script` maps it
(``docs/lammps.md``): Hertz normal force with viscoelastic dashpot, Mindlin tangential
spring with dashpot and Coulomb cap, ``limit_damping``; frictionless flat walls
(``mu_wall = 0``) at the packing's box ``[lo, hi]``; ``fix nve/sphere disc``.

The LAMMPS input, line by line (floats are written with ``repr``: exact round trip;
``<model>`` is ``granular_model_args(k_n, k_t, gamma_n, gamma_t, mu)``, i.e.
``hertz k_n gamma_n tangential mindlin k_t gamma_t/gamma_n mu damping viscoelastic
limit_damping``, and ``<wall model>`` the same with ``mu = 0``):

``units lj`` / ``dimension 2`` / ``boundary f f p`` / ``atom_style sphere``
    As in ``granular_input_script``. The LAMMPS box is *fixed* and larger than the walls:
    x spans ``[lo_x - m_x, hi_x + m_x]`` with ``m_x = box_margin`` (default
    ``max(0.25 L0_x, 4 R_max)``; the walls must stay inside it), y spans
    ``[lo_y - 4 R_max, hi_y + 4 R_max]``. The walls, not the box, confine the disks.
``atom_modify map array sort 0 0.0`` / ``comm_modify vel yes``
    Id map, no spatial sorting; ghosts carry velocities (``pair granular`` needs them).
``read_data <file> extra/atom/types K-1``
    ``jaxgran.io.lammps.write_data`` (id, type 1, diameter, density, x, y, 0). Then, through
    the numpy views, every disk gets the atom type of its (radius, mass) class (K classes:
    2 for a bidisperse packing) and its exact mass in ``rmass``. The types only serve the
    per-type ``scale`` of the damping fixes below; every type has the same contact law.
``neighbor <skin> bin`` / ``neigh_modify every 1 delay 0 check yes``
    Skin ``min(R) / 2`` (default); list rebuilt as soon as a disk moved half the skin.
``pair_style granular`` / ``pair_coeff * * <model>``
    The disk--disk law. Its tangential history lives in LAMMPS's internal
    ``fix NEIGH_HISTORY``, keyed by atom tags: it survives ``run`` commands, wall moves and
    the direct position writes of the affine step (checked: a no-op wall move + position
    write + ``run 0`` on an unrelaxed frictional packing reproduces every torque exactly).
``fix integrate all nve/sphere disc``
    Velocity Verlet for x, v, omega with I = m R^2 / 2.
``fix damp all viscous <gamma> scale 1 m_1 ... scale K m_K``
    Global translational damping ``F = -gamma m v`` (LAMMPS: ``-gamma * scale_type * v``).
    ``gamma`` is a damping *rate* (1/time), the same definition as jaxgran's
    ``global_damping`` (``DampedConfig``).
``fix spin all viscous/sphere <gamma> scale 1 I_1 ... scale K I_K``
    Rotational damping ``T = -gamma I omega``, ``I = m R^2 / 2`` per type, so rotation is
    damped at the same rate as translation (as in jaxgran's damped MD).
``fix planar all enforce2d``
    Zeroes z forces/velocities and x, y torques.
``timestep <dt>`` / ``thermo_style custom step`` / ``thermo 0``
    ``dt = dt_fraction * jaxgran.critical_time_step(ContactModel(), params, particles,
    dt_overlap)`` (default 0.1 of the Verlet bound at overlap 0.01). Minimal thermo output.
``fix wxlo all wall/gran granular <wall model> xplane <x_lo> NULL contacts``
``fix wxhi all wall/gran granular <wall model> xplane NULL <x_hi> contacts``
``fix wylo all wall/gran granular <wall model> yplane <y_lo> NULL contacts``
``fix wyhi all wall/gran granular <wall model> yplane NULL <y_hi> contacts``
    Four separate frictionless walls (R_eff = R_i, m_eff = m_i), so each wall's load is
    read on its own from its ``contacts`` per-atom array (flag, force on the disk, contact
    point). A quasi-static step moves an x wall by ``unfix wxlo`` + ``fix wxlo ...`` at the
    new plane: with ``mu_wall = 0`` the wall's tangential force is capped at exactly 0, so
    the wall history that is lost has no effect.

Protocol (as ``jaxgran.protocol.cycle.LoadingProtocol`` / ``run_cycles``, one member)
--------------------------------------------------------------------------------------
* Step 0: relax the starting packing in place; its row opens the loop. A packing already at
  ``P >= p_max`` is refused.
* A quasi-static step moves both x walls inward (compression) or outward (decompression)
  by ``s`` each, ``s = strain_step * L0_x / 2`` by default. With ``affine`` the disk x
  coordinates are first mapped affinely from the old to the new wall interval (written
  into LAMMPS's ``x`` through the numpy view). Then damped MD until converged.
* Compression ends at the first accepted step with ``P >= p_max``. A step (of the
  requested size or already refined) that lands above ``p_max (1 + p_tolerance)`` is
  undone and retried at half the size, at most ``max_refinements`` times.
* Below jamming (``P < p_zero p_max`` on an accepted compression step) the next step is
  ``loose_growth`` times larger, up to ``loose_max_factor * s``; an enlarged step that lands
  above ``loose_ceiling * p_max`` is undone and retried at half the size (not below ``s``);
  an accepted enlarged step that carries load returns the step to ``s``.
* Decompression steps of ``s`` until ``P <= p_zero p_max``.
* Undo = restore the full LAMMPS state: before every compression step the state is written
  with ``write_restart`` (binary, exact: positions, velocities, omegas, masses, types and
  the per-atom pair tangential history of ``fix NEIGH_HISTORY``); an undo does ``clear``,
  ``atom_modify map array sort 0 0.0``, ``read_restart``, re-issues ``pair_style
  granular`` + ``pair_coeff`` (restored from the file as well, but pair granular's cutoff
  then came back as garbage in about half the runs: "Cannot use neighbor bins - box size
  << cutoff"; re-issuing the same pair style keeps the restored history) and every line
  from ``neighbor`` on. Tested (``tests/test_lammps_cycle.py``): continuing from the
  restored state reproduces the uninterrupted trajectory bit for bit, while the same
  positions and velocities without the history deviate by ~1e-2 after 1000 steps.
  ``restore=False`` turns the undo off (turn at the first ``P >= p_max`` and report the
  overshoot; stop enlarging once the packing carries load).

Relaxation and the equilibrium criterion
----------------------------------------
After a wall move: ``run 0 post no`` (setup: forces at the current state), check; then
chunks ``run <check_every> pre no post no`` (one continuous Verlet trajectory), checking
after each, until converged or ``max_md_steps`` MD steps. The criterion is jaxgran's in
absolute form (``jaxgran.jgbuild.build_relaxation``'s ``absolute_force`` and
``energy_floor``):

* ``max_i max(|F_i|, |T_i| / R_i) <= force_tol`` (default ``1e-4 p_max``) with ``F_i``,
  ``T_i`` the *contact* forces and torques (pair + walls, their dashpots included). LAMMPS's
  ``f`` also holds the viscous force ``-gamma m v(n+1/2)`` added in ``post_force`` with the
  half-step velocity; it is removed exactly: ``v(n+1/2) = v(n+1) - dt f / (2 m)`` and
  ``F_contact = f + gamma m v(n+1/2)`` (torques likewise with I). After ``run 0`` the setup
  used the full-step velocity itself.
* kinetic energy per disk ``(sum m v^2 / 2 + I omega^2 / 2) / N <= energy_tol`` (default
  ``1e-6 p_max 0.005``), full-step velocities.

jaxgran accepts a state when the absolute *or* the relative criterion holds (force over the
mean contact force, kinetic over the elastic energy per contact); at ``p_max`` both are of
the same size for these defaults and near P = 0 the absolute one decides, so LAMMPS is
judged at least as strictly as jaxgran.

MD steps are counted in whole chunks (what LAMMPS ran), so a relaxation costs a multiple of
``check_every`` steps (0 if the moved state is already in equilibrium).

Choice of the damping rate ``gamma``
------------------------------------
Default ``gamma = 1.0`` (``DEFAULT_GLOBAL_DAMPING``; jaxgran's ``[relax].global_damping``
default too), chosen by measurement, not by the single-contact estimate. Critical damping
of one disk on one typical contact at ``p_max`` (:func:`critical_damping_rate`: mean
contact force ``4 pi <R^2> p_max / (phi z 2<R>)``, Hertz stiffness ``1.5 k_n sqrt(R_eff
delta)``, ``gamma_c = 2 sqrt(k / m)``) is 107 for the defaults, but that overdamps the
soft collective modes, which then relax at the rate ~ omega_soft^2 / gamma. Measured MD
steps (wall time) of one default cycle (p_max 2, strain_step 2e-4, dt 1.26e-3, LAMMPS
22 Jul 2025 serial on one core, ``random_packing(n, phi=0.78, seed=0)``):

=========  ===================  ===================
gamma      N = 64               N = 128
=========  ===================  ===================
0.3        707 500 (7.7 s)
0.5        538 500 (6.1 s)      1 026 500 (29.4 s)
1          289 000 (3.6 s)        298 500 (7.6 s)
2          505 500 (6.1 s)        298 000 (7.6 s)
3          741 500 (10.4 s)
72.8       not done in 178 s
=========  ===================  ===================

(72.8 is ``gamma_c`` at p_max = 0.2; there, with strain_step 2e-3, N = 64 took 4 864 500
MD steps, 67 s, against 215 000, 2.5 s, at gamma = 1.)

(Each relaxation is judged by the same criterion, so these are costs at equal accuracy;
the path a frictional packing takes, hence Phi(P_max) and A_1, does depend on gamma by
a few 1e-3 in Phi.) Pass ``global_damping`` to choose another rate.

Pressure
--------
From the boundary: ``sigma_xx = (load_xlo + load_xhi) / (2 L_y)``, ``sigma_yy = (load_ylo +
load_yhi) / (2 L_x)`` with the normal loads the disks exert on each wall (sums of the
``contacts`` arrays of the last force evaluation), ``P = (sigma_xx + sigma_yy) / 2``
(compression positive), ``Phi = sum pi R^2 / (L_x L_y)``. At equilibrium it equals jaxgran's
Love--Weber pressure (:func:`love_weber_pressure`), which the test checks.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
import types
import warnings

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from jaxgran.io.lammps_data import format_float  # noqa: E402
from jaxgran.io.lammps import (  # noqa: E402  (numpy + stdlib; lammps imported lazily)
    SETUP_COMMANDS,
    LMP_STYLE_ATOM,
    LMP_TYPE_ARRAY,
    gather_sorted,
    granular_model_args,
    local_order,
    open_lammps,
    write_data,
)

__all__ = ["run_lammps_cycle", "run_lammps_cycles", "love_weber_pressure",
           "critical_damping_rate", "time_step",
           "DEFAULT_GLOBAL_DAMPING"]

COMPRESS, DECOMPRESS = 0, 1
WALL_FIXES = ("wxlo", "wxhi", "wylo", "wyhi")
_MAX_TYPES = 256
#: Default global damping rate (1/time); see "Choice of the damping rate" in the docstring.
DEFAULT_GLOBAL_DAMPING = 1.0


# --------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------


def _arrays(packing) -> dict:
    """Plain float64 arrays of a ``jaxgran.Packing`` (or any object / dict with position,
    radius, mass, lo, hi)."""
    get = packing.get if isinstance(packing, dict) else lambda k: getattr(packing, k, None)
    position = np.asarray(get("position"), np.float64)
    radius = np.asarray(get("radius"), np.float64)
    mass = get("mass")
    mass = np.ones_like(radius) if mass is None else np.asarray(mass, np.float64)
    return dict(position=position, radius=radius, mass=mass,
                lo=np.asarray(get("lo"), np.float64), hi=np.asarray(get("hi"), np.float64))


def time_step(radius, mass, *, k_n, k_t, dt_fraction=0.1, overlap=0.01) -> float:
    """``dt_fraction`` times jaxgran's Verlet bound ``critical_time_step`` at ``overlap``.

    The undamped bound (``dashpots=False``: LAMMPS's step has always been sized so; at
    dt_fraction 0.1 it is stable under any dashpot of the regimes here) reads only ``k_n,
    k_t`` and ``radius, mass``; they are handed over as float64 numpy values, so ``dt``
    does not depend on whether jax runs in float32 or float64.
    """
    import jaxgran as jg

    params = types.SimpleNamespace(k_n=float(k_n), k_t=float(k_t))
    particles = types.SimpleNamespace(radius=np.asarray(radius, np.float64),
                                      mass=np.asarray(mass, np.float64))
    bound = jg.critical_time_step(jg.ContactModel(), params, particles, overlap, dashpots=False)
    return float(dt_fraction * bound)


def critical_damping_rate(radius, mass, *, k_n, p_max, phi=0.84, z=4.0) -> float:
    """``2 omega_c``: critical damping rate of one disk on one typical contact at ``p_max``.

    Mean contact force ``F = 4 pi <R^2> p / (phi z l)``, ``l = 2 <R>``; Hertz overlap
    ``delta = (F / (k_n sqrt(R_eff)))^(2/3)`` with ``R_eff = <R> / 2``; stiffness
    ``1.5 k_n sqrt(R_eff delta)``; ``omega_c = sqrt(k / <m>)``.
    """
    radius = np.asarray(radius, float)
    r_mean, r2_mean = float(radius.mean()), float(np.mean(radius**2))
    force = 4.0 * math.pi * r2_mean * p_max / (phi * z * 2.0 * r_mean)
    r_eff = 0.5 * r_mean
    delta = (force / (k_n * math.sqrt(r_eff))) ** (2.0 / 3.0)
    stiffness = 1.5 * k_n * math.sqrt(r_eff * delta)
    return 2.0 * math.sqrt(stiffness / float(np.mean(mass)))


# --------------------------------------------------------------------------------------
# the LAMMPS simulation
# --------------------------------------------------------------------------------------


class _Sim:
    """A serial LAMMPS instance holding one packing between four walls."""

    def __init__(self, arrays, *, k_n, k_t, gamma_n, gamma_t, mu, dt, gamma, skin,
                 box_margin, workdir, mu_wall=0.0):
        self.n = arrays["radius"].size
        self.radius = arrays["radius"]
        self.mass = arrays["mass"]
        self.lo = arrays["lo"].copy()
        self.hi = arrays["hi"].copy()
        self.dt = float(dt)
        self.gamma = float(gamma)
        self.skin = float(skin)
        self.model = granular_model_args(k_n, k_t, gamma_n, gamma_t, mu)
        self.wall_model = granular_model_args(k_n, k_t, gamma_n, gamma_t, mu_wall)
        classes, self.type_of = np.unique(np.stack([self.radius, self.mass], axis=1),
                                          axis=0, return_inverse=True)
        self.type_of = np.asarray(self.type_of).reshape(-1) + 1  # LAMMPS types from 1
        if classes.shape[0] > _MAX_TYPES:
            raise ValueError(f"{classes.shape[0]} distinct (radius, mass) classes: more than "
                             f"{_MAX_TYPES} atom types for the per-type damping scale")
        self.type_mass = classes[:, 1]
        self.type_inertia = 0.5 * classes[:, 1] * classes[:, 0] ** 2
        self.box_lo = np.array([self.lo[0] - box_margin, self.lo[1] - 4 * self.radius.max()])
        self.box_hi = np.array([self.hi[0] + box_margin, self.hi[1] + 4 * self.radius.max()])
        self.workdir = workdir
        self.restart_file = os.path.join(workdir, "state.restart")
        self.saved_walls = None
        data_file = os.path.join(workdir, "init.data")
        write_data(data_file, arrays["position"], self.radius, self.box_lo, self.box_hi,
                   self.mass)
        self.lmp = open_lammps()
        self.command_log = []
        ntypes = classes.shape[0]
        extra = f" extra/atom/types {ntypes - 1}" if ntypes > 1 else ""
        self._commands([*SETUP_COMMANDS, f"read_data {data_file}{extra}"])
        nlocal, _ = local_order(self.lmp, self.n)
        ids = np.array(self.lmp.numpy.extract_atom("id"), dtype=np.int64)[:nlocal]
        self.lmp.numpy.extract_atom("type")[:nlocal] = self.type_of[ids - 1]
        self.lmp.numpy.extract_atom("rmass")[:nlocal] = self.mass[ids - 1]
        self._commands(["pair_style granular", f"pair_coeff * * {self.model}"])
        self._settings()

    # -- commands ----------------------------------------------------------------------

    def _commands(self, lines):
        for line in lines:
            self.command_log.append(line)
            self.lmp.command(line)

    def _scale(self, values):
        return " ".join(f"scale {t + 1} {format_float(v)}" for t, v in enumerate(values))

    def _settings(self):
        """Everything after the atoms and the pair style (also after ``read_restart``)."""
        self._commands([
            "atom_modify sort 0 0.0",
            "comm_modify vel yes",
            f"neighbor {format_float(self.skin)} bin",
            "neigh_modify every 1 delay 0 check yes",
            "fix integrate all nve/sphere disc",
            f"fix damp all viscous {format_float(self.gamma)} {self._scale(self.type_mass)}",
            f"fix spin all viscous/sphere {format_float(self.gamma)} {self._scale(self.type_inertia)}",
            "fix planar all enforce2d",
            f"timestep {format_float(self.dt)}",
            "thermo_style custom step",
            "thermo 0",
        ])
        for fix_id in WALL_FIXES:
            self._wall(fix_id)

    def _wall(self, fix_id):
        axis = 0 if fix_id[1] == "x" else 1
        plane = ("xplane" if axis == 0 else "yplane")
        if fix_id.endswith("lo"):
            where = f"{format_float(self.lo[axis])} NULL"
        else:
            where = f"NULL {format_float(self.hi[axis])}"
        self._commands([f"fix {fix_id} all wall/gran granular {self.wall_model} "
                        f"{plane} {where} contacts"])

    # -- state -------------------------------------------------------------------------

    def close(self):
        self.lmp.close()

    def save(self):
        self._commands([f"write_restart {self.restart_file}"])
        self.saved_walls = (self.lo.copy(), self.hi.copy())

    def restore(self):
        """Back to the last :meth:`save` (atoms, velocities, pair history, walls)."""
        self.lo, self.hi = (a.copy() for a in self.saved_walls)
        # The pair style and coefficients are in the restart file, but the cutoff that
        # pair granular derives from them was seen to come back as garbage now and then
        # ("Cannot use neighbor bins - box size << cutoff"): re-issue both. The same
        # pair_style only re-applies its settings; the per-atom history restored from the
        # file is picked up when the pair's NEIGH_HISTORY fix is created at the next run.
        self._commands(["clear", "atom_modify map array sort 0 0.0",
                        f"read_restart {self.restart_file}",
                        "pair_style granular", f"pair_coeff * * {self.model}"])
        self._settings()

    def move_walls(self, displacement, affine):
        """Both x walls inward by ``displacement`` (negative: outward); affine disks."""
        new_lo, new_hi = self.lo[0] + displacement, self.hi[0] - displacement
        if new_lo <= self.box_lo[0] + self.radius.max() or \
                new_hi >= self.box_hi[0] - self.radius.max():
            raise RuntimeError(f"x walls at [{new_lo:.6g}, {new_hi:.6g}] would leave the "
                               f"LAMMPS box [{self.box_lo[0]:.6g}, {self.box_hi[0]:.6g}]: "
                               "raise box_margin")
        if affine:
            nlocal = int(self.lmp.extract_global("nlocal"))
            x = self.lmp.numpy.extract_atom("x")  # a view of LAMMPS's positions
            scale = (new_hi - new_lo) / (self.hi[0] - self.lo[0])
            x[:nlocal, 0] = new_lo + (x[:nlocal, 0] - self.lo[0]) * scale
        self.lo[0], self.hi[0] = new_lo, new_hi
        self._commands(["unfix wxlo", "unfix wxhi"])
        self._wall("wxlo")
        self._wall("wxhi")

    def residual(self, after_setup):
        """(max contact force or torque / R, kinetic energy per disk)."""
        lmp = self.lmp
        nlocal = int(lmp.extract_global("nlocal"))
        f = np.array(lmp.numpy.extract_atom("f"))[:nlocal, :2]
        v = np.array(lmp.numpy.extract_atom("v"))[:nlocal, :2]
        t = np.array(lmp.numpy.extract_atom("torque"))[:nlocal, 2]
        w = np.array(lmp.numpy.extract_atom("omega"))[:nlocal, 2]
        m = np.array(lmp.numpy.extract_atom("rmass"))[:nlocal]
        r = np.array(lmp.numpy.extract_atom("radius"))[:nlocal]
        inertia = 0.5 * m * r * r
        if after_setup:  # setup: the viscous fixes used the full-step velocities
            v_half, w_half = v, w
        else:  # post_force used v(n+1/2); final_integrate then added dt f / 2m
            v_half = v - 0.5 * self.dt * f / m[:, None]
            w_half = w - 0.5 * self.dt * t / inertia
        fc = f + self.gamma * m[:, None] * v_half
        tc = t + self.gamma * inertia * w_half
        largest = max(float(np.max(np.hypot(fc[:, 0], fc[:, 1]))),
                      float(np.max(np.abs(tc) / r)))
        kinetic = 0.5 * float(np.sum(m[:, None] * v * v) + np.sum(inertia * w * w))
        return largest, kinetic / self.n

    def relax(self, force_tol, energy_tol, check_every, max_md_steps):
        """Damped MD to equilibrium: ``(converged, md_steps, max_force, kinetic)``."""
        self.lmp.command("run 0 post no")
        largest, kinetic = self.residual(after_setup=True)
        steps = 0
        while not (largest <= force_tol and kinetic <= energy_tol) and steps < max_md_steps:
            chunk = min(int(check_every), int(max_md_steps) - steps)
            self.lmp.command(f"run {chunk} pre no post no")
            steps += chunk
            largest, kinetic = self.residual(after_setup=False)
        return largest <= force_tol and kinetic <= energy_tol, steps, largest, kinetic

    def wall_loads(self):
        """(4,) normal loads the disks exert on (x_lo, x_hi, y_lo, y_hi), >= 0 in contact."""
        nlocal = int(self.lmp.extract_global("nlocal"))
        loads = []
        for k, fix_id in enumerate(WALL_FIXES):
            arr = np.array(self.lmp.numpy.extract_fix(fix_id, LMP_STYLE_ATOM,
                                                      LMP_TYPE_ARRAY))[:nlocal]
            on_disks = np.sum(arr[arr[:, 0] > 0, 1:3], axis=0)  # force of the wall on disks
            axis, sign = k // 2, (1.0 if k % 2 == 0 else -1.0)
            loads.append(sign * float(on_disks[axis]))
        return np.array(loads)

    def pressure(self):
        loads = self.wall_loads()
        lengths = self.hi - self.lo
        sxx = 0.5 * (loads[0] + loads[1]) / lengths[1]
        syy = 0.5 * (loads[2] + loads[3]) / lengths[0]
        return 0.5 * (sxx + syy), sxx, syy, loads

    def positions(self):
        nlocal, order = local_order(self.lmp, self.n)
        return gather_sorted(self.lmp, "x", nlocal, order)[:, :2]

    def phi(self):
        lengths = self.hi - self.lo
        return math.pi * float(np.sum(self.radius**2)) / float(lengths[0] * lengths[1])


# --------------------------------------------------------------------------------------
# the cycle
# --------------------------------------------------------------------------------------


def run_lammps_cycle(packing, *, k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0,
                     mu=0.1, p_max=2.0, strain_step=2e-4, p_zero=1e-3, p_tolerance=0.02,
                     max_refinements=16, loose_growth=2.0, loose_max_factor=16.0,
                     loose_ceiling=0.02, affine=True, max_steps_per_leg=5000,
                     global_damping=None, dt_fraction=0.1, dt_overlap=0.01, dt=None,
                     check_every=500, force_tol=None, energy_tol=None,
                     max_md_steps=2_000_000, restore=True, skin=None, box_margin=None,
                     workdir=None, n_cycles=1, mu_wall=0.0) -> dict:
    """``n_cycles`` compression--decompression cycles of ``packing`` in LAMMPS (damped MD).

    Args:
      packing: a ``jaxgran.Packing`` (or anything with ``position, radius, mass, lo, hi``).
      k_n, k_t, gamma_n, gamma_t, mu: the contact law (``pair_coeff``); walls use mu = 0.
      p_max, strain_step, p_zero, p_tolerance, max_refinements, loose_growth,
        loose_max_factor, loose_ceiling, affine, max_steps_per_leg: the loading, as
        ``jaxgran.protocol.cycle.LoadingProtocol`` (compression along x).
      global_damping: damping rate gamma (1/time) of ``fix viscous`` and
        ``fix viscous/sphere``; None: ``DEFAULT_GLOBAL_DAMPING`` (1.0).
      dt_fraction, dt_overlap: ``dt = dt_fraction * critical_time_step(.., dt_overlap)``.
      dt: explicit time step (instead of the bound; ``run_lammps_cycles`` passes it).
      check_every: MD steps between convergence checks.
      force_tol, energy_tol: the equilibrium criterion (defaults ``1e-4 p_max`` and
        ``1e-6 p_max 0.005``).
      max_md_steps: MD budget of one relaxation; reaching it flags the row unconverged.
      restore: undo rejected steps by restoring a ``write_restart`` snapshot.
      skin: neighbour skin (default ``min(R) / 2``).
      box_margin: LAMMPS box margin beyond the initial x walls.
      workdir: folder for the data/restart files (default: a temporary folder).
      n_cycles: cycles to run; ``mu_wall``: the walls' friction coefficient.

    Returns:
      dict with per accepted step (row 0: the starting packing relaxed in place) numpy
      arrays ``phi, pressure, sigma_xx, sigma_yy, leg, md_steps, converged, max_force,
      kinetic, step_size, wall_lo, wall_hi, relax_time_s``; scalars ``loop_area``
      (``jaxgran.protocol.observables.loop_area`` of all rows, = cycle_table's A_1),
      ``phi_at_pmax`` (Phi at P = p_max, interpolated as cycle_table's phi_max),
      ``phi_landed``, ``p_landed``, ``overshoot`` (p_landed / p_max - 1),
      ``accepted_steps``, ``rejected_steps``, ``total_md_steps`` (rejected steps
      included), ``rejected_md_steps``, ``converged_relaxations``, ``relaxations``,
      ``completed``, ``wall_time_s`` (whole cycle, LAMMPS start-up and the data file
      included; the dt bound and the summary below excluded),
      ``restart_time_s`` (write_restart + restores), ``n``, ``lammps_version``;
      ``landed_position`` (N, 2), ``landed_lo``, ``landed_hi`` (the state at the turning
      point, for :func:`love_weber_pressure`); and every parameter used.
    """
    arrays = _arrays(packing)
    radius, mass = arrays["radius"], arrays["mass"]
    n = radius.size
    if dt is None:
        dt = time_step(radius, mass, k_n=k_n, k_t=k_t, dt_fraction=dt_fraction,
                       overlap=dt_overlap)
    global_damping = DEFAULT_GLOBAL_DAMPING if global_damping is None else global_damping
    force_tol = 1e-4 * p_max if force_tol is None else float(force_tol)
    energy_tol = 1e-6 * p_max * 0.005 if energy_tol is None else float(energy_tol)
    skin = 0.5 * float(radius.min()) if skin is None else float(skin)
    length0 = float(arrays["hi"][0] - arrays["lo"][0])
    if box_margin is None:
        box_margin = max(0.25 * length0, 4.0 * float(radius.max()))
    params = dict(k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu, mu_wall=mu_wall,
                  p_max=p_max, strain_step=strain_step, p_zero=p_zero,
                  p_tolerance=p_tolerance, max_refinements=max_refinements,
                  loose_growth=loose_growth, loose_max_factor=loose_max_factor,
                  loose_ceiling=loose_ceiling, affine=affine,
                  max_steps_per_leg=max_steps_per_leg, global_damping=float(global_damping),
                  dt_fraction=dt_fraction, dt_overlap=dt_overlap, dt=float(dt),
                  check_every=int(check_every), force_tol=force_tol, energy_tol=energy_tol,
                  max_md_steps=int(max_md_steps), restore=restore, skin=skin,
                  box_margin=float(box_margin))

    own_dir = workdir is None
    workdir = tempfile.mkdtemp(prefix="lammps_cycle_") if own_dir else workdir
    rows = {k: [] for k in ("phi", "pressure", "sigma_xx", "sigma_yy", "leg", "md_steps",
                            "converged", "max_force", "kinetic", "step_size", "wall_lo",
                            "wall_hi", "relax_time_s", "cycle")}
    start = time.perf_counter()
    restart_time = 0.0
    sim = _Sim(arrays, k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu, dt=dt,
               gamma=global_damping, skin=skin, box_margin=box_margin, workdir=workdir,
               mu_wall=mu_wall)
    cycle = 0
    cycle_ends = []
    version = int(sim.lmp.version())
    relax_args = (force_tol, energy_tol, check_every, max_md_steps)
    total_md = rejected_md = rejected = 0
    landed_state = None
    completed = False
    try:
        def record(leg, step_size, outcome, seconds):
            ok, steps, largest, kinetic = outcome
            p, sxx, syy, _ = sim.pressure()
            for key, value in (("phi", sim.phi()), ("pressure", p), ("sigma_xx", sxx),
                               ("sigma_yy", syy), ("leg", leg), ("md_steps", steps),
                               ("converged", ok), ("max_force", largest),
                               ("kinetic", kinetic), ("step_size", step_size),
                               ("wall_lo", sim.lo[0]), ("wall_hi", sim.hi[0]),
                               ("relax_time_s", seconds), ("cycle", cycle)):
                rows[key].append(value)
            return p

        t0 = time.perf_counter()
        outcome = sim.relax(*relax_args)
        total_md += outcome[1]
        p = record(COMPRESS, 0.0, outcome, time.perf_counter() - t0)
        if p >= p_max:
            raise ValueError(f"the starting packing is at P = {p:.4g} >= p_max = {p_max:.4g}")

        full = 0.5 * strain_step * length0
        leg, step_size, refinements, leg_steps = COMPRESS, full, 0, 0
        saved = False  # the restart file holds the current state (just restored)
        while True:
            compressing = leg == COMPRESS
            if compressing and restore and not saved:
                t0 = time.perf_counter()
                sim.save()
                restart_time += time.perf_counter() - t0
            saved = False
            t0 = time.perf_counter()
            sim.move_walls(step_size if compressing else -step_size, affine)
            outcome = sim.relax(*relax_args)
            seconds = time.perf_counter() - t0
            total_md += outcome[1]
            p = sim.pressure()[0]
            enlarged = compressing and step_size > full * (1 + 1e-9)
            too_far = (restore and compressing and not enlarged
                       and p > p_max * (1 + p_tolerance) and refinements < max_refinements)
            too_coarse = restore and enlarged and p > loose_ceiling * p_max
            if too_far or too_coarse:
                rejected += 1
                rejected_md += outcome[1]
                if too_far:
                    step_size, refinements = 0.5 * step_size, refinements + 1
                else:
                    step_size = max(0.5 * step_size, full)
                t0 = time.perf_counter()
                sim.restore()
                restart_time += time.perf_counter() - t0
                saved = True
                continue
            used = step_size
            if compressing and p < p_zero * p_max:  # loose: grow the step
                step_size = min(step_size * loose_growth, full * loose_max_factor)
            elif enlarged:
                step_size = full
            record(leg, used, outcome, seconds)
            leg_steps += 1
            if compressing and p >= p_max:
                landed_state = (sim.positions(), sim.lo.copy(), sim.hi.copy())
                leg, step_size, refinements, leg_steps = DECOMPRESS, full, 0, 0
                continue
            if not compressing and p <= p_zero * p_max:
                cycle_ends.append(time.perf_counter() - start)
                cycle += 1
                if cycle == n_cycles:
                    completed = True
                    break
                leg, step_size, refinements, leg_steps = COMPRESS, full, 0, 0
                continue
            if leg_steps >= max_steps_per_leg:
                warnings.warn(f"{max_steps_per_leg} quasi-static steps in leg {leg} without "
                              f"reaching its turning point (P = {p:.4g})", RuntimeWarning)
                break
    finally:
        sim.close()
        wall_time = time.perf_counter() - start
        if own_dir:
            shutil.rmtree(workdir, ignore_errors=True)

    out = {k: np.asarray(v) for k, v in rows.items()}
    out["converged"] = out["converged"].astype(bool)
    first = {k: v[out["cycle"] == 0] for k, v in out.items()}
    out.update(_summary(first, p_max))
    out["cycle_end_s"] = np.asarray(cycle_ends)
    per_cycle = [_summary(_cycle_rows(out, c), p_max) for c in range(len(cycle_ends))]
    out["cycle_area"] = np.asarray([c["loop_area"] for c in per_cycle])
    out["cycle_phi_at_pmax"] = np.asarray([c["phi_at_pmax"] for c in per_cycle])
    out.update(dict(
        n=n, completed=completed, accepted_steps=int(out["phi"].size - 1),
        rejected_steps=rejected, total_md_steps=int(total_md), rejected_md_steps=int(rejected_md),
        relaxations=int(out["phi"].size), converged_relaxations=int(out["converged"].sum()),
        wall_time_s=wall_time, restart_time_s=restart_time, lammps_version=version,
        landed_position=None if landed_state is None else landed_state[0],
        landed_lo=None if landed_state is None else landed_state[1],
        landed_hi=None if landed_state is None else landed_state[2],
        input_commands=list(sim.command_log[:40]),
    ))
    out.update(params)
    if not out["converged"].all():
        warnings.warn(f"{int((~out['converged']).sum())} of {out['converged'].size} "
                      "relaxations did not converge within max_md_steps", RuntimeWarning)
    return out


def _cycle_rows(out, c) -> dict:
    """Rows of cycle ``c``, opened by the last row of the cycle before (as cycle_table)."""
    idx = np.flatnonzero(out["cycle"] == c)
    if c > 0:
        idx = np.concatenate([[idx[0] - 1], idx])
    keys = ("phi", "pressure", "leg")
    rows = {k: out[k][idx] for k in keys}
    rows["leg"] = rows["leg"].copy()
    rows["leg"][0] = COMPRESS
    return rows


def _summary(rows, p_max) -> dict:
    """Loop area and Phi(P_max) of the cycle's rows, as jaxgran's ``cycle_table``."""
    from jaxgran.protocol.observables import loop_area

    phi, p, leg = rows["phi"], rows["pressure"], rows["leg"]
    area = loop_area(phi, p) if phi.size else float("nan")
    hit = np.flatnonzero((leg == COMPRESS) & (p >= p_max))
    if hit.size == 0:
        return dict(loop_area=area, phi_at_pmax=float("nan"), phi_landed=float("nan"),
                    p_landed=float("nan"), overshoot=float("nan"))
    k = int(hit[0])
    # cycle_table's phi_max: linear between the row before landing and the landed row
    if k >= 1 and p[k - 1] < p_max <= p[k]:
        phi_at = phi[k - 1] + (phi[k] - phi[k - 1]) * (p_max - p[k - 1]) / (p[k] - p[k - 1])
    else:
        phi_at = phi[k]
    return dict(loop_area=area, phi_at_pmax=float(phi_at), phi_landed=float(phi[k]),
                p_landed=float(p[k]), overshoot=float(p[k] / p_max - 1.0))


def _worker(job):
    arrays, kwargs = job
    return run_lammps_cycle(arrays, **kwargs)


def run_lammps_cycles(packings, *, processes=2, **kwargs):
    """:func:`run_lammps_cycle` for each packing over ``processes`` worker processes.

    Each worker (``spawn``) runs its own serial LAMMPS instance, one packing at a time.
    The time step is computed here once per packing (unless ``dt`` is given). With
    ``processes <= 1`` (or one packing) everything runs in this process.

    Returns:
      ``(results, wall_time_s)``: the result dicts in the order of ``packings`` and the
      total wall time (pool start-up included).
    """
    start = time.perf_counter()
    jobs = []
    for packing in packings:
        arrays = _arrays(packing)
        kw = dict(kwargs)
        if kw.get("dt") is None:
            kw["dt"] = time_step(arrays["radius"], arrays["mass"], k_n=kw.get("k_n", 1e5),
                                 k_t=kw.get("k_t", 1e5 * 2 / 7),
                                 dt_fraction=kw.get("dt_fraction", 0.1),
                                 overlap=kw.get("dt_overlap", 0.01))
        jobs.append((arrays, kw))
    if int(processes) <= 1 or len(jobs) <= 1:
        results = [_worker(job) for job in jobs]
    else:
        # spawn children import this module by name: make its folder importable there
        here = os.path.dirname(os.path.abspath(__file__))
        if here not in sys.path:
            sys.path.append(here)
        worker = _worker
        if __name__ != "__main__" and sys.modules.get(__name__) is None:
            # loaded from its file without registering (importlib.util): pickle needs the
            # worker by an importable name
            import importlib

            worker = importlib.import_module(__name__)._worker
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(int(processes), len(jobs))) as pool:
            results = pool.map(worker, jobs, chunksize=1)
    return results, time.perf_counter() - start


# --------------------------------------------------------------------------------------
# cross-check with jaxgran
# --------------------------------------------------------------------------------------


def love_weber_pressure(position, radius, mass, lo, hi, *, k_n=1e5, k_t=1e5 * 2 / 7,
                        gamma_n=50.0, gamma_t=25.0, mu=0.1) -> float:
    """jaxgran's Love--Weber pressure ``pressure(compute_forces(...).stress)`` at rest.

    Velocities and tangential histories are zero: the pressure (the trace) of disk--disk
    contacts depends on the normal forces only (``l . F_t = 0``) and the walls are
    frictionless, so the history does not enter. Enable jax float64 first for a
    round-off-level comparison.
    """
    import jax.numpy as jnp

    import jaxgran as jg

    position = np.asarray(position, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dtype = jnp.result_type(float)
    model = jg.ContactModel(contact_point="lammps", history_update="endpoint")
    params = jg.contact_params(k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu,
                               mu_wall=0.0, reset_ratio=1.0, dtype=dtype)
    particles = jg.make_particles(radius, mass, dtype)
    lengths = hi - lo
    walls = jg.make_walls(np.zeros(2), lengths, dtype)
    pos = jnp.asarray(position - lo, dtype)  # the pair-list box starts at the lower walls
    pairs = jg.pair_list_fns(lengths, radius).allocate(pos)
    zeros = jnp.zeros_like(pos)
    result = jg.compute_forces(model, params, particles, walls, pos, zeros, zeros[:, 0],
                               pairs.idx, pairs.history, jnp.zeros((pos.shape[0], 4), dtype),
                               0.0)
    return float(jg.pressure(result.stress))


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("packings", nargs="+", help="packing .npz files (jaxgran.io)")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--p-max", type=float, default=2.0)
    parser.add_argument("--strain-step", type=float, default=2e-4)
    parser.add_argument("--p-zero", type=float, default=1e-3)
    parser.add_argument("--p-tolerance", type=float, default=0.02)
    parser.add_argument("--loose-max-factor", type=float, default=16.0)
    parser.add_argument("--loose-ceiling", type=float, default=0.02)
    parser.add_argument("--mu", type=float, default=0.1)
    parser.add_argument("--k-n", type=float, default=1e5)
    parser.add_argument("--k-t", type=float, default=1e5 * 2 / 7)
    parser.add_argument("--gamma-n", type=float, default=50.0)
    parser.add_argument("--gamma-t", type=float, default=25.0)
    parser.add_argument("--gamma", type=float, default=None,
                        help="global damping rate (default 1.0, see the docstring)")
    parser.add_argument("--dt-fraction", type=float, default=0.1)
    parser.add_argument("--check-every", type=int, default=500)
    parser.add_argument("--max-md-steps", type=int, default=2_000_000)
    parser.add_argument("--no-affine", action="store_true")
    parser.add_argument("--no-restore", action="store_true")
    parser.add_argument("--validate", action="store_true",
                        help="compare P at the turning point with jaxgran's Love-Weber P")
    parser.add_argument("--json", help="write the per-packing summaries to this file")
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxgran.io import load_packing

    packings = [load_packing(path) for path in args.packings]
    kwargs = dict(k_n=args.k_n, k_t=args.k_t, gamma_n=args.gamma_n, gamma_t=args.gamma_t,
                  mu=args.mu, p_max=args.p_max, strain_step=args.strain_step,
                  p_zero=args.p_zero, p_tolerance=args.p_tolerance,
                  loose_max_factor=args.loose_max_factor, loose_ceiling=args.loose_ceiling,
                  affine=not args.no_affine, global_damping=args.gamma,
                  dt_fraction=args.dt_fraction, check_every=args.check_every,
                  max_md_steps=args.max_md_steps, restore=not args.no_restore)
    results, wall = run_lammps_cycles(packings, processes=args.processes, **kwargs)
    print("| packing | N | A_1 | Phi_1(P_max) | P landed | accepted (rejected) steps | "
          "MD steps | converged | wall [s] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    summaries = []
    for path, packing, r in zip(args.packings, packings, results):
        print(f"| {os.path.basename(path)} | {r['n']} | {r['loop_area']:.6g} | "
              f"{r['phi_at_pmax']:.6f} | {r['p_landed']:.5g} | {r['accepted_steps']} "
              f"({r['rejected_steps']}) | {r['total_md_steps']} | "
              f"{r['converged_relaxations']}/{r['relaxations']} | {r['wall_time_s']:.2f} |")
        s = {k: v for k, v in r.items() if np.isscalar(v) or v is None}
        s["packing"] = path
        if args.validate and r["landed_position"] is not None:
            s["love_weber_p_landed"] = love_weber_pressure(
                r["landed_position"], packing.radius, packing.mass, r["landed_lo"],
                r["landed_hi"],
                k_n=args.k_n, k_t=args.k_t, gamma_n=args.gamma_n, gamma_t=args.gamma_t,
                mu=args.mu)
            print(f"  P landed: LAMMPS boundary {r['p_landed']:.10g}, jaxgran Love-Weber "
                  f"{s['love_weber_p_landed']:.10g}")
        summaries.append(s)
    print(f"total wall time {wall:.2f} s over {args.processes} process(es); "
          f"dt = {results[0]['dt']:.4g}, gamma = {results[0]['global_damping']:.4g}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(summaries, handle, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
