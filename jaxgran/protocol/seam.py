"""The protocol seam: what a loading protocol is to the in-flight driver.

A protocol is a small static object of pure functions over one member (``vmap`` outside),
with its numbers in a pytree of array leaves (``params``), so that they can differ between
members and change without recompiling:

* ``init(params, first_cycle) -> (pstate, displacement)``: the member's protocol state
  before its first observation and its first move (0 for the relaxation of the starting
  packing in place, "step 0");
* ``apply(params, pstate, system, state, displacement) -> (system, position)``: carry out
  a move on the member's last accepted configuration (e.g. move two walls, map the disks
  affinely); the driver then relaxes it;
* ``next_move(params, pstate, observation) -> (ProtocolMove, pstate)``: judge a relaxed
  state and choose the next move;
* ``active(params, pstate) -> bool``: whether the member still has work to do;

and a static attribute ``pressure``, the stress the driver observes and records
(``"pairs"`` or ``"pairs+walls"``, :func:`~jaxgran.stress.observed_pressure`).

The driver (:mod:`jaxgran.protocol.inflight`) owns everything else: relaxing, recording
rows and turning points, undoing a rejected step, overflow and status. The cyclic training
of the seed is one implementation (:mod:`jaxgran.protocol.training`).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass

# Errors a protocol can report in ``ProtocolMove.error`` (0: none). The host turns them
# into exceptions with :meth:`error_message` of the protocol.
NO_ERROR = 0
NON_FINITE = 1  # set by the driver: the relaxation produced a NaN or an infinity


@pytree_dataclass
class Observation:
    """What the protocol sees of a relaxed state (all () scalars).

    Fields:
      pressure: mean normal stress (sigma_xx + sigma_yy) / 2 of the relaxed state, of the
        protocol's ``pressure`` definition.
      phi: packing fraction between the walls.
      status: the relaxation's status code (:mod:`jaxgran.status`).
      iterations: the relaxation's iterations.
    """

    pressure: jnp.ndarray
    phi: jnp.ndarray
    status: jnp.ndarray
    iterations: jnp.ndarray


@pytree_dataclass
class ProtocolMove:
    """A protocol's verdict on a relaxed state and its next move (all () scalars).

    Fields:
      accept: keep the relaxed state (False: undo it; the next move starts from the last
        accepted state).
      record: write a row for this relaxed state.
      turn: a turning point: save the configuration and its contacts.
      landed: the row's ``landed`` flag (the state at P_max).
      cycle, leg: the row's labels (cycle from 0).
      displacement: the next move's size, passed to ``apply``.
      stop: the member has finished (it idles until the run ends).
      error: a code of the protocol's (0: none); the member stops and the host raises.
    """

    accept: jnp.ndarray
    record: jnp.ndarray
    turn: jnp.ndarray
    landed: jnp.ndarray
    cycle: jnp.ndarray
    leg: jnp.ndarray
    displacement: jnp.ndarray
    stop: jnp.ndarray
    error: jnp.ndarray
