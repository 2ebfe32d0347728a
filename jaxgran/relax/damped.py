"""Damped molecular dynamics: the seed's own relaxation (velocity Verlet + global damping).

Velocity Verlet with a global viscous damping rate, run until the same criteria as FIRE
hold (:mod:`jaxgran.relax.convergence`), so the two can be compared on the same state.
Written as the three functions of :mod:`jaxgran.relax.base` (start, move, land), so it runs
batched with one rebuild decision per iteration and in the in-flight training driver.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass
from jaxgran.integrate import drift, kick
from jaxgran.relax.base import RelaxMove, relax_status
from jaxgran.relax.convergence import Tolerance, residual
from jaxgran.state import State


@dataclasses.dataclass(frozen=True)
class DampedConfig:
    """Damped-MD constants (static).

    Attributes:
      dt: the MD time step (check it against the stability bound on the host).
      global_damping: damping rate gamma_g (force -gamma_g m v, torque -gamma_g I w).
      tolerance: convergence criteria and ``max_steps``.
    """

    dt: float
    global_damping: float
    tolerance: Tolerance = Tolerance()

    def __post_init__(self):
        if not self.dt > 0:
            raise ValueError(f"damped MD needs dt > 0, got {self.dt!r}")
        if not self.global_damping > 0:
            raise ValueError(f"damped MD needs global_damping > 0, got {self.global_damping!r}")


@pytree_dataclass
class DampedLoop:
    """Loop state of one damped-MD relaxation.

    Fields:
      state: the current state (its ``force`` includes the global damping force, as
        velocity Verlet needs for the next half kick).
      iteration: () int, MD steps so far.
      status: () int code (:mod:`jaxgran.status`), ``RUNNING`` while relaxing.
    """

    state: State
    iteration: jnp.ndarray
    status: jnp.ndarray


def damped_start(model, config: DampedConfig, system, state, forces) -> DampedLoop:
    """The loop state from ``state`` and its ``dt = 0`` evaluation ``forces``."""
    res0 = residual(forces, state, system.particles, config.tolerance)
    code0 = relax_status(state, forces, state.pairs.overflow, res0, config.tolerance,
                         jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    return DampedLoop(state=state, iteration=jnp.zeros((), jnp.int32),
                      status=code0)


def damped_move(model, config: DampedConfig, system, loop: DampedLoop) -> RelaxMove:
    """Half kick and drift (the forces are evaluated at the half-step velocities)."""
    dt = jnp.asarray(config.dt, loop.state.position.dtype)
    position, velocity, angular_velocity = drift(model, system, loop.state, dt)
    return RelaxMove(loop=loop, position=position, velocity=velocity,
                     angular_velocity=angular_velocity, move_velocity=velocity,
                     move_angular_velocity=angular_velocity, dt=dt)


def damped_land(model, config: DampedConfig, system, move: RelaxMove, pairs,
                forces) -> DampedLoop:
    """The second half kick with the evaluation ``forces``; convergence and status."""
    loop = move.loop
    drifted = (move.position, move.velocity, move.angular_velocity)
    new = kick(model, system, loop.state, pairs, drifted, move.dt, config.global_damping,
               forces)
    iteration = loop.iteration + 1
    res = residual(forces, new, system.particles, config.tolerance)
    code = relax_status(new, forces, new.pairs.overflow, res, config.tolerance, iteration,
                        jnp.zeros((), bool))
    return DampedLoop(state=new, iteration=iteration, status=code)
