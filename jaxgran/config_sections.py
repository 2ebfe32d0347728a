"""The TOML sections of a training run: ``[run]``, ``[packing]``, ``[contact]``,
``[protocol]``, ``[relax]`` and ``[output]``.

Each is a frozen dataclass whose defaults are the one source of truth for its keys,
validated once in ``validate`` (a :class:`jaxgran.errors.ConfigError` naming the key and
what to change); :mod:`jaxgran.config` assembles them, with the memory protocols' sections
of :mod:`jaxgran.config_memory`, into a :class:`jaxgran.config.Config`. Every key is
documented in ``docs/config.md``.

Reduced units throughout: length = small-disk diameter, mass = disk mass, time =
sqrt(mass / k_n') for the Hooke law. Pressures are the 2D mean normal stress
(sigma_xx + sigma_yy) / 2, a force per length.
"""

from __future__ import annotations

import dataclasses

from jaxgran.errors import check, is_int, is_real


@dataclasses.dataclass(frozen=True)
class RunSection:
    """``[run]``: the ensemble as a whole.

    Attributes:
      name: a label written into the results file and the figures.
      members: number of configurations trained together (``vmap``ped).
      seed: random seed of member 0; member k uses ``seed + k``.
      precision: ``"float64"`` (default) or ``"float32"``.
      devices: devices to spread the members over (``jax.sharding``): 0 (default) uses as
        many of ``jax.devices()`` as divide ``members`` (the ``jaxgran`` command makes one
        XLA:CPU device per core), 1 keeps them on one device, k uses at most the first k.
        A resumed run keeps the count it started with.
      skin: neighbour-list skin in small diameters: pairs whose centres are closer than
        R_i + R_j + ``skin`` are listed, and the list is rebuilt before any disk has moved
        ``skin / 2``. It changes the cost, not the physics (no contact is ever missed); see
        ``docs/accuracy.md`` and ``docs/performance.md`` (0.1: 14 % fewer pair slots than
        0.3 for a rebuild every ~700 FIRE iterations in quasi-static training).
    """

    name: str = "jaxgran"
    members: int = 4
    seed: int = 0
    precision: str = "float64"
    devices: int = 0
    skin: float = 0.1

    def validate(self):
        check(isinstance(self.name, str), "[run].name", self.name, "must be a string")
        check(is_int(self.members) and self.members >= 1, "[run].members", self.members,
              "must be an integer >= 1")
        check(is_int(self.seed) and self.seed >= 0, "[run].seed", self.seed,
              "must be an integer >= 0")
        check(self.precision in ("float64", "float32"), "[run].precision", self.precision,
              'must be "float64" or "float32"')
        check(is_int(self.devices) and self.devices >= 0, "[run].devices", self.devices,
              "must be an integer >= 0 (0: all devices that divide the members)")
        check(is_real(self.skin) and 0 < self.skin <= 2, "[run].skin", self.skin,
              "must lie in (0, 2] small diameters")


@dataclasses.dataclass(frozen=True)
class PackingSection:
    """``[packing]``: the starting configurations.

    Attributes:
      n: disks per configuration (ignored when ``files`` is given).
      phi: packing fraction of the loose random start (overlaps are removed first).
      aspect: box aspect L_x / L_y (the seed's 57 / 102); compression is along x.
      dispersity: ``"bidisperse"`` (equal numbers of diameters 1 and ``size_ratio``) or
        ``"polydisperse"`` (equal numbers of each of ``diameters``).
      size_ratio: large / small diameter of the bidisperse mixture.
      diameters: the polydisperse diameters (the seed's universality check: 1, 1.1, 1.2, 1.4).
      files: start from these configurations instead (one per member, ``.npz`` with
        ``position, radius, lo, hi`` (``mass`` optional) or LAMMPS data files); relative
        paths are taken from the TOML file's folder.
    """

    n: int = 256
    phi: float = 0.78
    aspect: float = 57.0 / 102.0
    dispersity: str = "bidisperse"
    size_ratio: float = 1.4
    diameters: tuple = (1.0, 1.1, 1.2, 1.4)
    files: tuple = ()

    def validate(self):
        check(is_int(self.n) and self.n >= 4, "[packing].n", self.n,
              "must be an integer >= 4")
        check(is_real(self.phi) and 0.3 <= self.phi <= 0.82, "[packing].phi", self.phi,
              "must lie in [0.3, 0.82]: the start must be loose (below jamming, ~0.84)")
        check(is_real(self.aspect) and self.aspect > 0, "[packing].aspect", self.aspect,
              "must be > 0")
        check(self.dispersity in ("bidisperse", "polydisperse"), "[packing].dispersity",
              self.dispersity, 'must be "bidisperse" or "polydisperse"')
        check(is_real(self.size_ratio) and 1 <= self.size_ratio <= 10,
              "[packing].size_ratio", self.size_ratio, "must lie in [1, 10]")
        check(len(self.diameters) >= 1 and all(is_real(d) and d >= 1
                                               for d in self.diameters),
              "[packing].diameters", list(self.diameters),
              "must be a non-empty list of diameters >= 1 (1 = the small disk)")
        check(all(isinstance(f, str) and f for f in self.files), "[packing].files",
              list(self.files), "must be a list of file paths")


@dataclasses.dataclass(frozen=True)
class ContactSection:
    """``[contact]``: the contact law (the seed's SI, eqs. S1–S3).

    Attributes:
      normal: ``"hertz"`` (k_n = k_n' sqrt(delta R_eff)) or ``"hooke"`` (constant k_n').
      friction: Mindlin tangential force with Coulomb cap (false: frictionless).
      k_n, k_t: k_n' and k_t' (force / length^(3/2) for Hertz).
      gamma_n, gamma_t: gamma_n' and gamma_t' of the contact dashpots.
      mu: disk–disk friction coefficient.
      mu_wall: disk–wall friction coefficient.
      reset_ratio: after a slip the tangential force is reset to ``reset_ratio * mu F_n``
        (the seed: 0.8; LAMMPS: 1).
      convention: the contact geometry. ``"seed"``: the SI verbatim (lever arms |r_ij|/2 to
        the midpoint, history advanced at the step's midpoint: second order, energy
        conserving); ``"lammps"``: LAMMPS GRANULAR's (arms R_i, R_j for the velocity and
        R - delta/2 for the torque, history at the step's end), to compare with LAMMPS.
        See :class:`jaxgran.contact.ContactModel`.
    """

    normal: str = "hertz"
    friction: bool = True
    k_n: float = 1e5
    k_t: float = 1e5 * 2.0 / 7.0
    gamma_n: float = 50.0
    gamma_t: float = 25.0
    mu: float = 0.1
    mu_wall: float = 0.0
    reset_ratio: float = 0.8
    convention: str = "seed"

    def validate(self):
        check(self.normal in ("hertz", "hooke"), "[contact].normal", self.normal,
              'must be "hertz" or "hooke"')
        check(self.convention in ("seed", "lammps"), "[contact].convention",
              self.convention, 'must be "seed" (the SI\'s) or "lammps" (LAMMPS GRANULAR\'s)')
        check(isinstance(self.friction, bool), "[contact].friction", self.friction,
              "must be true or false")
        for name in ("k_n", "k_t", "gamma_n", "gamma_t", "mu", "mu_wall"):
            value = getattr(self, name)  # the type first: "0.1" > 0 would be a TypeError
            check(is_real(value) and (value > 0 if name == "k_n" else value >= 0),
                  f"[contact].{name}", value,
                  "must be a number > 0" if name == "k_n" else "must be a number >= 0")
        check(is_real(self.reset_ratio) and 0 < self.reset_ratio <= 1,
              "[contact].reset_ratio", self.reset_ratio, "must lie in (0, 1]")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProtocolSection:
    """``[protocol]``: the cyclic uniaxial loading.

    Attributes:
      p_max: turning pressure (force / length).
      strain_step: wall strain per quasi-static step, relative to the starting box length
        along x (each wall moves ``strain_step * L_x / 2``).
      n_cycles: compression–decompression cycles.
      p_tolerance: Φ_n(P_max) is measured at a P in ``[p_max, p_max (1 + p_tolerance)]``;
        the last compression step is halved until it lands there.
      p_zero: decompression ends at ``P <= p_zero * p_max``.
      affine: displace the disks affinely with the walls before each relaxation.
      loose_growth, loose_max_factor, loose_ceiling: below jamming (``P < p_zero p_max``)
        the compression step grows by ``loose_growth`` per step up to
        ``loose_max_factor * strain_step``; an enlarged step landing above
        ``loose_ceiling * p_max`` is halved and redone.
      max_refinements: step halvings allowed to land on P_max.
      max_steps_per_leg: guard against a leg that never turns.
      axis: the compression axis: 0 (x, the seed's short side) or 1 (y).
      pressure: which stress P is: ``"pairs"`` (the seed's: disk–disk contacts) or
        ``"pairs+walls"`` (with the disk–wall contacts: the wall loads at equilibrium).
    """

    p_max: float = 2.0
    strain_step: float = 2e-4
    n_cycles: int = 5
    p_tolerance: float = 0.02
    p_zero: float = 1e-3
    affine: bool = True
    loose_growth: float = 2.0
    loose_max_factor: float = 16.0
    loose_ceiling: float = 0.02
    max_refinements: int = 16
    max_steps_per_leg: int = 5000
    axis: int = 0
    pressure: str = "pairs"

    def __post_init__(self):
        self.validate()  # also built directly, as LoadingProtocol, from Python

    def validate(self):
        check(is_real(self.p_max) and self.p_max > 0, "[protocol].p_max", self.p_max,
              "must be > 0")
        check(is_real(self.strain_step) and 0 < self.strain_step < 0.1,
              "[protocol].strain_step", self.strain_step, "must lie in (0, 0.1)")
        check(is_int(self.n_cycles) and self.n_cycles >= 1, "[protocol].n_cycles",
              self.n_cycles, "must be an integer >= 1")
        check(is_real(self.p_tolerance) and 0 < self.p_tolerance < 1,
              "[protocol].p_tolerance", self.p_tolerance, "must lie in (0, 1)")
        check(is_real(self.p_zero) and 0 < self.p_zero < 1, "[protocol].p_zero",
              self.p_zero, "must lie in (0, 1)")
        check(isinstance(self.affine, bool), "[protocol].affine", self.affine,
              "must be true or false")
        check(is_real(self.loose_growth) and self.loose_growth >= 1,
              "[protocol].loose_growth", self.loose_growth, "must be >= 1")
        check(is_real(self.loose_max_factor) and self.loose_max_factor >= 1,
              "[protocol].loose_max_factor", self.loose_max_factor, "must be >= 1")
        check(is_real(self.loose_ceiling) and self.p_zero < self.loose_ceiling < 1,
              "[protocol].loose_ceiling", self.loose_ceiling, "must lie in (p_zero, 1)")
        for name in ("max_refinements", "max_steps_per_leg"):
            value = getattr(self, name)
            check(is_int(value) and value >= 1, f"[protocol].{name}", value,
                  "must be an integer >= 1")
        check(self.axis in (0, 1) and is_int(self.axis), "[protocol].axis", self.axis,
              "must be 0 (x) or 1 (y)")
        check(self.pressure in ("pairs", "pairs+walls"), "[protocol].pressure",
              self.pressure, 'must be "pairs" (the seed\'s) or "pairs+walls"')


# [relax].dt when unset, by normal law. The Verlet bound is that of one contact at
# [relax].overlap; a disk held by several contacts has a higher top frequency. A Hertz
# contact is stiffest at the largest overlap, and the overlaps of a run sit below
# [relax].overlap, so 0.5 of the bound leaves the network head-room. A Hooke contact is as
# stiff at every overlap: at 0.5 of the bound FIRE kept halving its step in a contact
# network (128 disks, 13x the iterations of cycle 1, 2 relaxations at the cap), and
# 0.3-0.4 held the largest step throughout (docs/results.md, "Hooke time step").
DEFAULT_DT = {"hertz": 0.5, "hooke": 0.35}


@dataclasses.dataclass(frozen=True)
class RelaxSection:
    """``[relax]``: mechanical equilibrium after each quasi-static step.

    A state is in equilibrium when the largest residual force (or torque / radius) is at
    most ``force_tolerance`` times the mean contact force, or at most
    ``absolute_force * p_max`` (so that loose states near P = 0 are judged on the scale of
    the loading), and the kinetic energy per disk is at most ``kinetic_tolerance`` times the
    elastic energy per contact.

    Attributes:
      method: ``"fire"`` (FIRE 2.0, default) or ``"damped"`` (globally damped MD, the
        seed's and LAMMPS's way).
      dt: time step as a fraction of the Verlet bound 2 / omega_max of the stiffest contact
        at ``overlap`` (FIRE: its largest step). Unset, the law's own fraction
        (:data:`DEFAULT_DT`: 0.5 for Hertz, 0.35 for Hooke), filled in by ``Config``.
      overlap: the largest overlap the time step must be stable at.
      force_tolerance, absolute_force, kinetic_tolerance: the criteria above.
      max_steps: iteration budget of one relaxation (reaching it is flagged in the rows).
      global_damping: damping rate of ``method = "damped"`` (1 / time).
      allow_large_overlaps: run on when the largest overlap at P_max exceeds
        ``jaxgran.checks.MAX_OVERLAP`` (0.05 small diameters), where the Hertz law and the
        time step are no longer to be trusted (false: such a run is refused).
      fire_delay: FIRE's N_delay, the iterations of positive power before its step may
        grow (and during which it does not shrink). Default 5 (FIRE 2.0's is 20).
      fire_ramp: FIRE's first step of each relaxation is its largest (``dt``) divided by
        this (default 6, FIRE 2.0's); 1 starts at the largest step, with no ramp, which
        a violent step can drive to a NaN (caught and reported: the loose 2 x 32-disk
        start at a strain step of 5e-3 that tests/test_bad_input.py runs with the
        defaults). A delay of 5 against 20 cuts the iterations per relaxation by 9-24 %
        with the same loops within their errors (docs/performance.md 2b).
      fire_dashpots: whether FIRE's dynamics includes the contact dashpots (true, default).
        False relaxes under the elastic and Coulomb forces only, with ``dt`` a fraction of
        the undamped bound: the same equilibria, a different path. Under heavy damping
        (gamma' ~ 2000) it is many times faster (docs/performance.md 2b).
    """

    method: str = "fire"
    dt: float | None = None
    overlap: float = 0.005
    force_tolerance: float = 1e-4
    absolute_force: float = 1e-4
    kinetic_tolerance: float = 1e-6
    max_steps: int = 100_000
    global_damping: float = 1.0
    allow_large_overlaps: bool = False
    fire_delay: int = 5
    fire_ramp: float = 6.0
    fire_dashpots: bool = True

    def validate(self):
        check(self.method in ("fire", "damped"), "[relax].method", self.method,
              'must be "fire" or "damped"')
        check(is_int(self.fire_delay) and self.fire_delay >= 0, "[relax].fire_delay",
              self.fire_delay, "must be an integer >= 0")
        check(is_real(self.fire_ramp) and self.fire_ramp >= 1, "[relax].fire_ramp",
              self.fire_ramp, "must be a number >= 1 (the largest FIRE step over the first)")
        check(self.dt is None or (is_real(self.dt) and 0 < self.dt <= 1), "[relax].dt",
              self.dt,
              "must lie in (0, 1] (a fraction of the Verlet bound)")
        check(is_real(self.overlap) and 0 < self.overlap < 0.5, "[relax].overlap",
              self.overlap, "must lie in (0, 0.5)")
        for name in ("force_tolerance", "kinetic_tolerance", "global_damping"):
            value = getattr(self, name)
            check(is_real(value) and value > 0, f"[relax].{name}", value, "must be > 0")
        check(is_real(self.absolute_force) and self.absolute_force >= 0,
              "[relax].absolute_force", self.absolute_force, "must be >= 0")
        check(is_int(self.max_steps) and self.max_steps >= 1, "[relax].max_steps",
              self.max_steps, "must be an integer >= 1")
        check(isinstance(self.allow_large_overlaps, bool), "[relax].allow_large_overlaps",
              self.allow_large_overlaps, "must be true or false")
        check(isinstance(self.fire_dashpots, bool), "[relax].fire_dashpots",
              self.fire_dashpots, "must be true or false")
        check(self.fire_dashpots or self.method == "fire", "[relax].fire_dashpots",
              self.fire_dashpots, 'applies to method = "fire" only: remove it')


@dataclasses.dataclass(frozen=True)
class OutputSection:
    """``[output]``: what is written besides the results file.

    Attributes:
      snapshots: write extended-XYZ snapshots at P_max and at P ≈ 0 of every cycle.
      figures: write the figures at the end of ``jaxgran run``.
      dump_every: K > 0 writes a LAMMPS-style trajectory frame of every member every K
        force evaluations (positions, velocities, forces, torques, contact forces) to
        ``DIR/dump/`` (:mod:`jaxgran.io.dump`); 0 (default) writes none. A frame of 1024
        disks is about 0.3 MB: K = 1 is for watching one relaxation, not a study.
    """

    snapshots: bool = True
    figures: bool = True
    dump_every: int = 0

    def validate(self):
        for name in ("snapshots", "figures"):
            value = getattr(self, name)
            check(isinstance(value, bool), f"[output].{name}", value,
                  "must be true or false")
        check(is_int(self.dump_every) and self.dump_every >= 0, "[output].dump_every",
              self.dump_every, "must be an integer >= 0 (force evaluations between frames; "
              "0: no trajectory dump)")
