"""The TOML sections of the memory protocols (issue 14): ``[perturbation]``, ``[readout]``.

Each is a frozen dataclass validated once, as the sections of :mod:`jaxgran.config`, which
registers them in its ``_SECTIONS`` (add a new section there too). Reduced units: length
= small-disk diameter, mass = disk mass.
"""

from __future__ import annotations

import dataclasses

from jaxgran.errors import check, is_int, is_real


@dataclasses.dataclass(frozen=True)
class PerturbationSection:
    """``[perturbation]``: the acoustic perturbation that erases memory (the seed's A_∞).

    After every quasi-static move of a perturbed cycle, before its relaxation, the packing
    runs ``duration`` of velocity-Verlet MD (contact damping only) in which every disk gets
    an independent random kick at every MD step: a force ``amplitude * p_max * d`` (d = 1,
    the small-disk diameter: ``p_max * d`` is the scale of a contact force at P_max) per
    Cartesian component, Gaussian, held over the step, and with ``rotation`` a random
    torque ``amplitude * p_max * d * R_i``. The net kick is removed (the centre of mass
    stays put). Then the usual relaxation to the usual tolerance.

    Attributes:
      from_cycle: the first perturbed cycle (1-based): 0 none, 1 every cycle (the A_∞
        curve), m: cycles m, m + 1, ... (memory destruction after m - 1 regular cycles).
      amplitude: kick strength as a fraction of ``p_max * d`` (see above).
      duration: MD time of each perturbation (reduced time units), rounded up to whole
        steps of the relaxation's time step.
      rotation: kick the rotations too (ignored without friction, where nothing would
        ever stop a disk's spin).
      seed: seed of the kicks' random stream (member k uses the stream (seed, k)).
    """

    from_cycle: int = 0
    amplitude: float = 0.1
    duration: float = 1.0
    rotation: bool = True
    seed: int = 0

    def validate(self):
        check(is_int(self.from_cycle) and self.from_cycle >= 0, "[perturbation].from_cycle",
              self.from_cycle, "must be an integer >= 0 (0: no perturbation, 1: all cycles)")
        check(is_real(self.amplitude) and self.amplitude > 0, "[perturbation].amplitude",
              self.amplitude, "must be > 0 (a fraction of p_max x the small diameter)")
        check(is_real(self.duration) and self.duration > 0, "[perturbation].duration",
              self.duration, "must be > 0 (reduced time)")
        check(isinstance(self.rotation, bool), "[perturbation].rotation", self.rotation,
              "must be true or false")
        check(is_int(self.seed) and self.seed >= 0, "[perturbation].seed", self.seed,
              "must be an integer >= 0")

    @property
    def enabled(self) -> bool:
        return self.from_cycle > 0


@dataclasses.dataclass(frozen=True)
class ReadoutSection:
    """``[readout]``: reading a memory back (issue 14, part 2; ``jaxgran run`` with this
    section runs :func:`jaxgran.protocol.readout_run.run_readout`).

    Attributes:
      after_cycles: the training cycles n at ``[protocol].p_max`` = P_1 before the readout,
        one member per packing and n; 0 is the untrained control (the packing's first
        loading goes straight to P_2). ``[protocol].n_cycles`` is not used. Empty (the
        default): no readout, an ordinary training run.
      p_ratio: the readout leg compresses to P_2 = ``p_ratio * p_max``.
      step_ratio: the readout's wall step over ``[protocol].strain_step``'s (below 1: a
        finer readout, to resolve the change at P_1).
    """

    after_cycles: tuple = ()
    p_ratio: float = 2.0
    step_ratio: float = 1.0

    def validate(self):
        check(all(is_int(n) and n >= 0 for n in self.after_cycles), "[readout].after_cycles",
              list(self.after_cycles), "must be a list of integers >= 0 (0: the control)")
        check(len(set(self.after_cycles)) == len(self.after_cycles),
              "[readout].after_cycles", list(self.after_cycles), "must not repeat a value")
        check(is_real(self.p_ratio) and self.p_ratio > 1, "[readout].p_ratio", self.p_ratio,
              "must be > 1 (the readout compresses beyond the training pressure)")
        check(is_real(self.step_ratio) and 0 < self.step_ratio <= 1, "[readout].step_ratio",
              self.step_ratio, "must lie in (0, 1]")

    @property
    def enabled(self) -> bool:
        return bool(self.after_cycles)


#: The sections of this module, for :data:`jaxgran.config._SECTIONS`.
MEMORY_SECTIONS = {"perturbation": PerturbationSection, "readout": ReadoutSection}
