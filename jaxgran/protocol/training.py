"""The seed's cyclic training on the protocol seam: compress to P_max, decompress to ~0.

Each member runs its own clock: its leg, cycle, step size and halving count live in its
:class:`TrainingState`. Landing on P_max: a compression step that overshoots
``p_max (1 + p_tolerance)`` is undone and retried with half the step until the pressure
lands in ``[p_max, p_max (1 + p_tolerance)]`` (or ``max_refinements`` halvings, flagged by
the landed row's pressure). Below jamming (``P < p_zero p_max``) compression steps grow by
``loose_growth`` up to ``loose_max_factor`` requested steps, and an enlarged step landing
above ``loose_ceiling p_max`` is undone and halved, so the loaded part of every leg is
traced at the requested resolution while the loose start costs a handful of steps.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxgran.pytrees import pytree_dataclass
from jaxgran.config_sections import ProtocolSection
from jaxgran.protocol.seam import NO_ERROR, NON_FINITE, Observation, ProtocolMove
from jaxgran.protocol.step import move_walls
from jaxgran import status as st

COMPRESS, DECOMPRESS = 0, 1
STARTS_ABOVE_P_MAX, STUCK = 2, 3

#: The loading's description is the ``[protocol]`` section itself: one source of truth
#: for the CLI and for Python users (same keys, defaults and validation).
LoadingProtocol = ProtocolSection


@pytree_dataclass
class TrainingParams:
    """The loading's numbers as array leaves (per member under ``vmap``).

    Fields: ``p_max, full`` (the requested wall displacement per step, ``strain_step L0 /
    2``), ``n_cycles, p_tolerance, p_zero, max_refinements, max_steps_per_leg,
    loose_growth, loose_max_factor, loose_ceiling``, as in ``[protocol]``.
    """

    p_max: jnp.ndarray
    full: jnp.ndarray
    n_cycles: jnp.ndarray
    p_tolerance: jnp.ndarray
    p_zero: jnp.ndarray
    max_refinements: jnp.ndarray
    max_steps_per_leg: jnp.ndarray
    loose_growth: jnp.ndarray
    loose_max_factor: jnp.ndarray
    loose_ceiling: jnp.ndarray


@pytree_dataclass
class TrainingState:
    """One member's protocol clock (all () scalars).

    Fields:
      first: True until the starting packing has been observed (step 0).
      cycle, leg: the current cycle (from 0) and leg.
      step_size: the size of the next step (halved to land on P_max, grown while loose).
      refinements: halvings spent in the current landing.
      leg_steps: accepted steps in the current leg.
    """

    first: jnp.ndarray
    cycle: jnp.ndarray
    leg: jnp.ndarray
    step_size: jnp.ndarray
    refinements: jnp.ndarray
    leg_steps: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class CyclicTraining:
    """Uniaxial compression–decompression cycles along ``axis`` (static).

    Build its params with :meth:`params` from a :data:`LoadingProtocol` (the
    ``[protocol]`` section) and the starting box lengths. ``pressure`` is the stress the
    driver observes (:func:`~jaxgran.stress.observed_pressure`).
    """

    axis: int = 0
    affine: bool = True
    pressure: str = "pairs"

    @staticmethod
    def from_loading(loading: LoadingProtocol) -> "CyclicTraining":
        return CyclicTraining(axis=loading.axis, affine=loading.affine,
                              pressure=loading.pressure)

    @staticmethod
    def params(loading: LoadingProtocol, length0, dtype=jnp.float64) -> TrainingParams:
        """Stacked params for members whose box lengths along the axis are ``length0``."""
        length0 = np.atleast_1d(np.asarray(length0, float))
        size = length0.shape[0]

        def leaf(value, kind=dtype):
            return jnp.full(size, value, kind)

        return TrainingParams(
            p_max=leaf(loading.p_max), full=jnp.asarray(0.5 * loading.strain_step * length0,
                                                        dtype),
            n_cycles=leaf(loading.n_cycles, jnp.int32),
            p_tolerance=leaf(loading.p_tolerance), p_zero=leaf(loading.p_zero),
            max_refinements=leaf(loading.max_refinements, jnp.int32),
            max_steps_per_leg=leaf(loading.max_steps_per_leg, jnp.int32),
            loose_growth=leaf(loading.loose_growth),
            loose_max_factor=leaf(loading.loose_max_factor),
            loose_ceiling=leaf(loading.loose_ceiling))

    def init(self, params: TrainingParams, first_cycle):
        """The clock at the start of cycle ``first_cycle + 1`` and the first move: step 0
        (relax in place) for a fresh start, else a full compression step."""
        first_cycle = jnp.asarray(first_cycle, jnp.int32)
        pstate = TrainingState(first=first_cycle == 0, cycle=first_cycle,
                               leg=jnp.zeros((), jnp.int32), step_size=params.full,
                               refinements=jnp.zeros((), jnp.int32),
                               leg_steps=jnp.zeros((), jnp.int32))
        return pstate, jnp.where(first_cycle == 0, jnp.zeros_like(params.full), params.full)

    def active(self, params: TrainingParams, pstate: TrainingState):
        return pstate.cycle < params.n_cycles

    def apply(self, params, pstate, system, state, displacement):
        return move_walls(system, state, displacement, axis=self.axis, affine=self.affine)

    def next_move(self, params: TrainingParams, pstate: TrainingState,
                  obs: Observation) -> tuple[ProtocolMove, TrainingState]:
        p, full, s = obs.pressure, params.full, pstate
        compressing = (s.leg == COMPRESS) & ~s.first
        enlarged = compressing & (s.step_size > full * (1 + 1e-9))
        too_far = (compressing & ~enlarged & (p > params.p_max * (1 + params.p_tolerance))
                   & (s.refinements < params.max_refinements))
        too_coarse = enlarged & (p > params.loose_ceiling * params.p_max)
        accept = ~(too_far | too_coarse)
        step = jnp.where(too_far, 0.5 * s.step_size,
                         jnp.where(too_coarse, jnp.maximum(0.5 * s.step_size, full),
                                   s.step_size))
        refinements = s.refinements + too_far
        # Below jamming nothing is loaded: grow the step until the packing carries load.
        loose = accept & compressing & (p < params.p_zero * params.p_max)
        step = jnp.where(loose, jnp.minimum(step * params.loose_growth,
                                            full * params.loose_max_factor),
                         jnp.where(accept & enlarged, full, step))
        landed = accept & compressing & (p >= params.p_max)
        unloaded = accept & ~s.first & (s.leg == DECOMPRESS) & (p <= params.p_zero * params.p_max)
        leg_steps = jnp.where(accept & ~s.first, s.leg_steps + 1, s.leg_steps)
        stuck = accept & (leg_steps >= params.max_steps_per_leg) & ~landed & ~unloaded
        above = s.first & (p >= params.p_max)
        turn = landed | unloaded
        cycle = jnp.where(unloaded, s.cycle + 1, s.cycle)
        leg = jnp.where(landed, DECOMPRESS, jnp.where(unloaded, COMPRESS, s.leg))
        step = jnp.where(turn, full, step)
        error = jnp.where(obs.status == st.NON_FINITE, NON_FINITE,
                          jnp.where(above, STARTS_ABOVE_P_MAX,
                                    jnp.where(stuck, STUCK, NO_ERROR)))
        new = TrainingState(first=jnp.zeros((), bool), cycle=cycle, leg=leg, step_size=step,
                            refinements=jnp.where(turn, 0, refinements),
                            leg_steps=jnp.where(turn, 0, leg_steps))
        move = ProtocolMove(accept=accept, record=accept, turn=turn, landed=landed,
                            cycle=s.cycle, leg=s.leg,
                            displacement=jnp.where(leg == COMPRESS, 1.0, -1.0) * step,
                            stop=cycle >= params.n_cycles, error=error)
        return move, new

    def error(self, code: int, member: int, params, pstate, obs) -> Exception:
        """The host's exception for an error code of :meth:`next_move` (host values)."""
        p, p_max = float(obs.pressure), float(params.p_max)
        if code == STARTS_ABOVE_P_MAX:
            return ValueError(
                f"member {member} starts at P = {p:.4g} >= p_max = {p_max:.4g}: the starting "
                f"packing is already compressed past the turning point; generate it looser "
                f"(lower [packing].phi) or raise [protocol].p_max")
        if code == STUCK:
            return st.RelaxationError(
                f"member {member} took {int(params.max_steps_per_leg)} quasi-static steps in "
                f"cycle {int(pstate.cycle) + 1} without reaching its turning point (P = "
                f"{p:.4g}, p_max = {p_max:.4g}): raise [protocol].strain_step or "
                f"max_steps_per_leg, or lower p_max")
        return st.RelaxationError(f"member {member}: protocol error {code} in cycle "
                                  f"{int(pstate.cycle) + 1}")
