"""Reading a memory back: train at P_1 for ``n`` cycles, then one compression to P_2.

A member of :class:`MemoryReadout` runs a :class:`~jaxgran.protocol.training.CyclicTraining`
for its own ``n`` (a leaf, so one ensemble holds n = 0, 1, 3, 10, ... on the same packing)
and then compresses monotonically from where the training left it (the end of cycle n's
decompression, P ~ 0) to ``p_readout`` (the readout leg), and stops. The readout leg *is*
the training's compression leg, run by the same ``next_move`` with ``p_max`` replaced by
``p_readout`` and the loose-start thresholds ``p_zero``, ``loose_ceiling`` rescaled so that
they stay at the same absolute pressures as in training. n = 0 is the untrained control:
the packing's first loading, straight to P_2.

Rows of the readout leg carry ``leg = READOUT`` and ``cycle = n``; every accepted readout
step (and the state the leg starts from) is also a turning point, so the host can count
the contacts made and broken at every step. The row at ``p_readout`` is ``landed``.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxgran.pytrees import pytree_dataclass, replace, select
from jaxgran.errors import ConfigError
from jaxgran.protocol.seam import NO_ERROR, Observation, ProtocolMove
from jaxgran.protocol.training import CyclicTraining, TrainingParams, TrainingState

READOUT = 2  # the rows' leg code of the readout compression


@pytree_dataclass
class ReadoutParams:
    """Fields: ``training`` (:class:`TrainingParams`, whose ``n_cycles`` is this member's
    n, possibly 0), ``p_readout`` () the pressure the readout leg ends at, and
    ``step_ratio`` () the readout's step over the training's."""

    training: TrainingParams
    p_readout: jnp.ndarray
    step_ratio: jnp.ndarray


@pytree_dataclass
class ReadoutState:
    """Fields: ``training`` (:class:`TrainingState`: the clock of both phases),
    ``reading`` () in the readout leg, ``done`` () the readout has landed."""

    training: TrainingState
    reading: jnp.ndarray
    done: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class MemoryReadout:
    """``n`` training cycles, then the readout leg to ``p_readout`` (static)."""

    training: CyclicTraining = CyclicTraining()

    @property
    def pressure(self) -> str:
        """The stress the driver observes: the training's."""
        return self.training.pressure

    @staticmethod
    def params(training: TrainingParams, n_train, p_readout, step_ratio=1.0) -> ReadoutParams:
        """Stacked params: the training's, with per-member ``n_train`` cycles (B,)."""
        size = training.p_max.shape[0]
        leaf = lambda x, kind=training.p_max.dtype: jnp.broadcast_to(  # noqa: E731
            jnp.asarray(x, kind), (size,))
        return ReadoutParams(training=replace(training, n_cycles=leaf(n_train, jnp.int32)),
                             p_readout=leaf(p_readout), step_ratio=leaf(step_ratio))

    @staticmethod
    def leg_params(params: ReadoutParams) -> TrainingParams:
        """The training's params that make its compression leg the readout leg."""
        t, ratio = params.training, params.p_readout / params.training.p_max
        return replace(t, p_max=params.p_readout, p_zero=t.p_zero / ratio,
                       loose_ceiling=t.loose_ceiling / ratio, full=t.full * params.step_ratio)

    @staticmethod
    def build(config, training, params: TrainingParams):
        """``(protocol, params)`` of ``config``'s ``[readout]`` around the cyclic
        ``training`` and its ``params``, for the members of :func:`readout_members`."""
        r = config.readout
        if config.perturbation.enabled:
            raise ConfigError("[readout] and [perturbation] are both on: a readout run has "
                              "no perturbation; remove [perturbation].from_cycle or [readout]")
        size = params.p_max.shape[0]
        n = np.tile(np.asarray(r.after_cycles, np.int32), size // len(r.after_cycles))
        if n.size != size:
            raise ValueError(f"{size} members are not packings x {len(r.after_cycles)} "
                             f"readout members: build them with readout_members")
        return MemoryReadout(training), MemoryReadout.params(
            params, n, r.p_ratio * config.protocol.p_max, r.step_ratio)

    def init(self, params: ReadoutParams, first_cycle):
        pstate, displacement = self.training.init(params.training, first_cycle)
        false = jnp.zeros((), bool)
        return ReadoutState(training=pstate, reading=false, done=false), displacement

    def active(self, params: ReadoutParams, pstate: ReadoutState):
        return ~pstate.done

    def apply(self, params, pstate, system, state, displacement):
        return self.training.apply(params.training, pstate.training, system, state,
                                   displacement)

    def next_move(self, params: ReadoutParams, pstate: ReadoutState,
                  obs: Observation) -> tuple[ProtocolMove, ReadoutState]:
        train, train_state = self.training.next_move(params.training, pstate.training, obs)
        leg, leg_state = self.training.next_move(self.leg_params(params), pstate.training, obs)
        reading = pstate.reading
        # The training's last move (stop) is a compression step from the unloaded state
        # (or from the relaxed start, n = 0): the readout's first step, at its own size.
        switch = ~reading & train.stop & (train.error == NO_ERROR)
        finished = reading & leg.landed & (leg.error == NO_ERROR)
        full = params.training.full * params.step_ratio
        move = select(reading, leg, train)
        move = replace(move, leg=jnp.where(reading, READOUT, move.leg),
                       turn=jnp.where(reading, leg.accept, train.turn | switch),
                       displacement=jnp.where(switch, full, move.displacement),
                       stop=finished)
        clock = select(reading, leg_state, train_state)
        clock = replace(clock, step_size=jnp.where(switch, full, clock.step_size))
        new = ReadoutState(training=clock, reading=reading | switch, done=finished)
        return move, new

    def error(self, code: int, member: int, params, pstate, obs) -> Exception:
        """The training's message; in the readout leg with ``p_max`` = ``p_readout``."""
        training = self.leg_params(params) if bool(pstate.reading) else params.training
        return self.training.error(code, member, training, pstate.training, obs)


def readout_members(section, packings: list) -> list:
    """The members of a readout run: member ``k * len(after_cycles) + j`` is packing k,
    to be trained for ``after_cycles[j]`` cycles (``section``: ``[readout]``)."""
    return [p for p in packings for _ in section.after_cycles]


__all__ = ["MemoryReadout", "READOUT", "ReadoutParams", "ReadoutState", "readout_members"]
