"""What every relaxation method shares: its move, its status and its result.

A method is three pure functions of one configuration (``vmap`` outside), so that the
relaxation loops (:mod:`jaxgran.relax.loop`) and the in-flight training driver
(:mod:`jaxgran.protocol.inflight`) run any method with one force evaluation per iteration:

* ``start(model, config, system, state, forces) -> loop``: the loop state, given the
  evaluation of ``state`` at ``dt = 0``;
* ``move(model, config, system, loop) -> RelaxMove``: the new positions (cheap, no forces);
* ``land(model, config, system, move, pairs, forces) -> loop``: take the evaluation at the
  moved positions (with the updated list) and judge convergence.

Each loop state has the fields ``state``, ``forces``, ``iteration`` and ``status``.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass, replace
from jaxgran.forces import ForceResult
from jaxgran.integrate import evaluate
from jaxgran.relax.convergence import Residual, is_converged, residual
from jaxgran.state import State
from jaxgran import status as st


@pytree_dataclass
class RelaxResult:
    """Outcome of a relaxation.

    Fields:
      state: the final state (its velocities are the last ones of the relaxation).
      forces: force evaluation at the final state without history update.
      status: () int code (:mod:`jaxgran.status`).
      iterations: () int, iterations (force evaluations) used.
      residual: the :class:`Residual` at the end.
      max_overlap: () largest overlap seen at the last evaluation.
    """

    state: State
    forces: ForceResult
    status: jnp.ndarray
    iterations: jnp.ndarray
    residual: Residual
    max_overlap: jnp.ndarray


@pytree_dataclass
class RelaxMove:
    """The move of one relaxation iteration, before the pair list is updated.

    Fields:
      loop: the loop state with its counters advanced (FIRE) or as it was (damped MD).
      position: (N, 2) the new positions, where the forces are evaluated next.
      velocity, angular_velocity: the velocities the state carries after the move.
      move_velocity, move_angular_velocity: the velocities the evaluation sees (the
        history advances by ``dt`` times their relative tangential velocity; the dashpots
        see them).
      dt: () the time over which the history advances in the evaluation.
    """

    loop: object
    position: jnp.ndarray
    velocity: jnp.ndarray
    angular_velocity: jnp.ndarray
    move_velocity: jnp.ndarray
    move_angular_velocity: jnp.ndarray
    dt: jnp.ndarray


def relax_status(state, forces, pairs_overflow, res, tolerance, iteration, give_up):
    """The status code of a relaxation after an evaluation (RUNNING while it goes on)."""
    finite = (jnp.all(jnp.isfinite(state.position)) & jnp.all(jnp.isfinite(forces.force))
              & jnp.all(jnp.isfinite(state.velocity)) & jnp.all(jnp.isfinite(forces.torque)))
    code = jnp.where(is_converged(res, tolerance), st.CONVERGED, st.RUNNING)
    code = jnp.where((iteration >= tolerance.max_steps) | give_up, jnp.where(
        code == st.CONVERGED, code, st.MAX_STEPS), code)
    code = jnp.where(pairs_overflow, st.OVERFLOW, code)
    return jnp.where(finite, code, st.NON_FINITE).astype(jnp.int32)


def moved_state(move: RelaxMove) -> State:
    """The state the evaluation after ``move`` sees (positions moved, move velocities)."""
    return replace(move.loop.state, position=move.position, velocity=move.move_velocity,
                   angular_velocity=move.move_angular_velocity)


def finish(model, system, state, code, iterations, tolerance) -> RelaxResult:
    """Evaluate the final state once more (dt = 0: history untouched) and package it."""
    forces = evaluate(model, system, state, state.pairs, 0.0)
    return relax_result(system, state, forces, code, iterations, tolerance)


def relax_result(system, state, forces, code, iterations, tolerance) -> RelaxResult:
    """Package a final state with its ``dt = 0`` evaluation ``forces``."""
    res = residual(forces, state, system.particles, tolerance)
    return RelaxResult(state=state, forces=forces, status=code, iterations=iterations,
                       residual=res, max_overlap=forces.max_overlap)
