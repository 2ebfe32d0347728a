"""The LAMMPS side of jaxgran's quasi-static training cycle: a serial LAMMPS instance
holding one packing between four walls, relaxed by damped MD (:class:`WalledSim`);
:mod:`jaxgran.io.lammps_cycle` runs the cycle with it, ``benchmarks/lammps_cycle.py``
from the command line.

The reference paper's own protocol: after every quasi-static wall step the packing is relaxed
with velocity Verlet plus a global viscous damping until it is in mechanical equilibrium. It
runs here in LAMMPS (GRANULAR package, serial), so that its wall time can be set against
jaxgran's FIRE-based protocol at the same equilibrium tolerance.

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

import math
import os
import types

import numpy as np

from jaxgran.io.lammps import (SETUP_COMMANDS, LMP_STYLE_ATOM, LMP_TYPE_ARRAY, gather_sorted,
                               granular_model_args, local_order, open_lammps)
from jaxgran.io.lammps_data import format_float, write_data

__all__ = ["WalledSim", "packing_arrays", "time_step", "critical_damping_rate", "COMPRESS",
           "DECOMPRESS", "DEFAULT_GLOBAL_DAMPING"]

COMPRESS, DECOMPRESS = 0, 1
WALL_FIXES = ("wxlo", "wxhi", "wylo", "wyhi")
MAX_TYPES = 256
#: Default global damping rate (1/time); see "Choice of the damping rate" in the docstring.
DEFAULT_GLOBAL_DAMPING = 1.0




# --------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------


def packing_arrays(packing) -> dict:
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


class WalledSim:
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
        if classes.shape[0] > MAX_TYPES:
            raise ValueError(f"{classes.shape[0]} distinct (radius, mass) classes: more than "
                             f"{MAX_TYPES} atom types for the per-type damping scale")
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
