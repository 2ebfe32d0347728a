"""FIRE relaxation of translations and rotations together: start, move and land.

Bitzek et al., PRL 97, 170201 (2006), with the FIRE 2.0 refinements of Guénolé et al.,
Comput. Mater. Sci. 175, 109584 (2020): a delay before the step grows, a floor on the step,
and a half step back when the power turns negative.

Friction makes the energy landscape path dependent, so FIRE here is a dissipative dynamics,
not a minimiser of a potential: every move updates the tangential histories with the
relative tangential displacement it actually produces (``t += dt * v_t`` with the velocity
that moved the disks, mixed or not). Contact damping sees the same velocities.

The velocity mixing ``v <- (1 - alpha) v + alpha |v| F^`` is done in mass-weighted
coordinates (``sqrt(m) v`` with ``F / sqrt(m)``, ``sqrt(I) w`` with ``tau / sqrt(I)``), which
puts translations and rotations on the same footing without an arbitrary length scale.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass, replace
from jaxgran.relax.base import RelaxMove, relax_status
from jaxgran.relax.convergence import Tolerance, residual
from jaxgran.state import State


@dataclasses.dataclass(frozen=True)
class FireConfig:
    """FIRE constants (static). Time steps are absolute, in reduced time units.

    Attributes:
      dt_start, dt_max, dt_min: initial, largest and smallest step. ``dt_max`` must respect
        the Verlet bound (:func:`jaxgran.integrate.critical_time_step`); the engine checks.
      n_delay: steps with positive power before the step may grow (20, FIRE 2.0's, for
        a direct construction and the packings' overlap removal; a training run takes
        ``[relax].fire_delay``, default 5, through :func:`jaxgran.build.build`).
      f_inc, f_dec: growth and shrink factors of the step.
      alpha_start, f_alpha: initial mixing and its decay factor.
      n_negative_max: consecutive negative-power steps tolerated before giving up.
      tolerance: convergence criteria and ``max_steps``.
      dashpots: whether FIRE's dynamics includes the contact dashpots. ``False`` relaxes
        with the elastic and Coulomb forces only (FIRE's own velocity control is the
        dissipation): under heavy damping (gamma' ~ 2000) a dashpot that opposes every
        relative velocity keeps turning the power negative, and the damped Verlet bound is
        a third of the undamped one. The relaxed states are equilibria of the same forces
        (a dashpot force vanishes at rest); the path, and so the tangential histories,
        differ. ``dt_max`` is then sized from the undamped bound.
    """

    dt_start: float
    dt_max: float
    dt_min: float = 0.0
    n_delay: int = 20
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha_start: float = 0.25
    f_alpha: float = 0.99
    n_negative_max: int = 2000
    tolerance: Tolerance = Tolerance()
    dashpots: bool = True

    def __post_init__(self):
        if not 0 < self.dt_start <= self.dt_max:
            raise ValueError(f"FIRE needs 0 < dt_start <= dt_max, got dt_start="
                             f"{self.dt_start!r}, dt_max={self.dt_max!r}")
        if not 0 <= self.dt_min <= self.dt_start:
            raise ValueError(f"FIRE needs 0 <= dt_min <= dt_start, got dt_min={self.dt_min!r}")
        if not (self.f_inc > 1 and 0 < self.f_dec < 1 and 0 < self.f_alpha <= 1
                and 0 < self.alpha_start < 1):
            raise ValueError("FIRE needs f_inc > 1, 0 < f_dec < 1, 0 < f_alpha <= 1 and "
                             "0 < alpha_start < 1")


@pytree_dataclass
class FireLoop:
    """Loop state of one FIRE relaxation.

    Fields:
      state: the current state (forces current).
      dt, alpha: FIRE's current step and mixing.
      n_positive, n_negative: consecutive iterations of positive / negative power.
      iteration: () int, iterations (force evaluations) so far.
      status: () int code (:mod:`jaxgran.status`), ``RUNNING`` while relaxing.
    """

    state: State
    dt: jnp.ndarray
    alpha: jnp.ndarray
    n_positive: jnp.ndarray
    n_negative: jnp.ndarray
    iteration: jnp.ndarray
    status: jnp.ndarray


def _power(model, s):
    p = jnp.sum(s.force * s.velocity)
    return p + jnp.sum(s.torque * s.angular_velocity) if model.friction else p


def fire_start(model, config, system, state, forces) -> FireLoop:
    """The loop state of a relaxation from ``state``, given its evaluation ``forces``
    (at ``dt = 0``: the history untouched)."""
    res0 = residual(forces, state, system.particles, config.tolerance)
    code0 = relax_status(state, forces, state.pairs.overflow, res0, config.tolerance,
                    jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    dtype = state.position.dtype
    return FireLoop(state=state, dt=jnp.asarray(config.dt_start, dtype),
                    alpha=jnp.asarray(config.alpha_start, dtype),
                    n_positive=jnp.zeros((), jnp.int32), n_negative=jnp.zeros((), jnp.int32),
                    iteration=jnp.zeros((), jnp.int32), status=code0)


def fire_move(model, config, system, loop: FireLoop) -> RelaxMove:
    """Step-size control, velocity mixing and the new positions (no list update yet)."""
    particles = system.particles
    mass = particles.mass[:, None]
    inertia = particles.inertia
    sqrt_m, sqrt_i = jnp.sqrt(mass), jnp.sqrt(inertia)
    s = loop.state
    positive = _power(model, s) > 0
    n_positive = jnp.where(positive, loop.n_positive + 1, 0)
    n_negative = jnp.where(positive, 0, loop.n_negative + 1)
    grow = positive & (n_positive > config.n_delay)
    dt = jnp.where(grow, jnp.minimum(loop.dt * config.f_inc, config.dt_max), loop.dt)
    alpha = jnp.where(grow, loop.alpha * config.f_alpha, loop.alpha)
    # FIRE 2.0: no shrinking during the initial delay.
    shrink = (~positive) & (loop.iteration >= config.n_delay)
    dt = jnp.where(shrink, jnp.maximum(dt * config.f_dec, config.dt_min), dt)
    alpha = jnp.where(positive, alpha, config.alpha_start)
    # On negative power: half step back, then restart from rest.
    back = jnp.where(positive, 0.0, -0.5)
    velocity = jnp.where(positive, s.velocity, 0.0)
    omega = jnp.where(positive, s.angular_velocity, 0.0)
    velocity = velocity + dt * s.force / mass
    if model.friction:
        omega = omega + dt * s.torque / inertia
    u_norm = jnp.sqrt(jnp.sum((sqrt_m * velocity) ** 2) + jnp.sum((sqrt_i * omega) ** 2))
    f_norm = jnp.sqrt(jnp.sum((s.force / sqrt_m) ** 2) + jnp.sum((s.torque / sqrt_i) ** 2))
    scale = jnp.where(f_norm > 0, u_norm / jnp.where(f_norm > 0, f_norm, 1.0), 0.0)
    velocity = (1 - alpha) * velocity + alpha * scale * s.force / mass
    if model.friction:
        omega = (1 - alpha) * omega + alpha * scale * s.torque / inertia
    # The move of this iteration, as one velocity over dt: the history and the dashpots
    # see the displacement that actually happens, including the half step back.
    move_v = velocity + back * s.velocity
    move_w = omega + back * s.angular_velocity if model.friction else omega
    counters = replace(loop, dt=dt, alpha=alpha, n_positive=n_positive, n_negative=n_negative)
    return RelaxMove(loop=counters, position=s.position + dt * move_v, velocity=velocity,
                     angular_velocity=omega, move_velocity=move_v, move_angular_velocity=move_w,
                     dt=dt)


def fire_land(model, config, system, move: RelaxMove, pairs, forces) -> FireLoop:
    """Take the evaluation ``forces`` at the moved positions (with the updated ``pairs``):
    the new state, convergence and status."""
    loop, s, dt = move.loop, move.loop.state, move.dt
    new = State(
        position=move.position,
        velocity=move.velocity,
        angular_velocity=move.angular_velocity,
        force=forces.force,
        torque=forces.torque,
        pairs=replace(pairs, history=forces.pair_history),
        wall_history=forces.wall_history,
        dissipation=s.dissipation.add(forces.slip_energy, dt * forces.damping_power, 0.0),
    )
    iteration = loop.iteration + 1
    res = residual(forces, new, system.particles, config.tolerance)
    code = relax_status(new, forces, pairs.overflow, res, config.tolerance, iteration,
                   loop.n_negative > config.n_negative_max)
    return replace(loop, state=new, iteration=iteration, status=code)


