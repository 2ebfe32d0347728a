"""Velocity Verlet for translation and rotation, and the critical time step.

Forces are evaluated after the drift, with the half-step velocities (the LAMMPS cycle), so
the tangential history advances as ``t += dt v_t(n + 1/2)``: a midpoint rule, second order,
the same rule the positions follow. Global viscous damping, when on, adds
``-gamma_g m v`` and ``-gamma_g I w`` (a damping *rate*; LAMMPS ``fix viscous`` multiplies
by the mass-independent gamma, identical for the seed's unit masses).
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import jit
from jaxgran.pytrees import replace as _replace
from jaxgran.contact import ContactModel, ContactParams
from jaxgran.forces import ForceResult, compute_forces
from jaxgran.neighbors import PairList, PairListFns
from jaxgran.particles import Particles
from jaxgran.state import Dissipation, State, System


class Integrator(NamedTuple):
    """``init_fn(system, position, ...) -> State`` and ``step_fn(system, state) -> (State,
    ForceResult)``."""

    init_fn: Callable
    step_fn: Callable


def evaluate(model: ContactModel, system: System, state: State, pairs: PairList, dt):
    """Contact forces at ``state``'s positions and velocities with ``pairs``."""
    return compute_forces(model, system.params, system.particles, system.walls,
                          state.position, state.velocity, state.angular_velocity,
                          pairs.idx, pairs.history, state.wall_history, dt,
                          fan_in=pairs.fan_in, wall_slots=pairs.wall_list.slots)


def initial_state(model: ContactModel, system: System, position, pairs: PairList,
                  velocity=None, angular_velocity=None, wall_history=None) -> State:
    """A state at ``position`` with forces evaluated (no history update), as LAMMPS setup."""
    position = jnp.asarray(position)
    n = position.shape[0]
    zeros2 = jnp.zeros_like(position)
    state = State(
        position=position,
        velocity=zeros2 if velocity is None else jnp.asarray(velocity, position.dtype),
        angular_velocity=(jnp.zeros(n, position.dtype) if angular_velocity is None
                          else jnp.asarray(angular_velocity, position.dtype)),
        force=zeros2,
        torque=jnp.zeros(n, position.dtype),
        pairs=pairs,
        wall_history=(jnp.zeros((n, 4), position.dtype) if wall_history is None
                      else jnp.asarray(wall_history, position.dtype)),
        dissipation=Dissipation.zeros(position.dtype),
    )
    if not model.friction:
        state = _replace(state, angular_velocity=jnp.zeros(n, position.dtype))
    result = evaluate(model, system, state, pairs, 0.0)
    return _replace(state, force=result.force, torque=result.torque)


def initial_state_batch(model: ContactModel, system: System, position, pairs: PairList,
                        velocity=None, angular_velocity=None, wall_history=None) -> State:
    """:func:`initial_state` for a stacked batch (every argument has a leading member
    axis), as one compiled program (op by op, the first member of a cold ensemble spent
    about 2.6 s of a 6 s ``prepare_ensemble`` compiling each op)."""
    return _initial_state_compiled(model)(system, position, pairs, velocity,
                                          angular_velocity, wall_history)


@functools.lru_cache(maxsize=None)
def _initial_state_compiled(model: ContactModel):
    return jit(jax.vmap(functools.partial(initial_state, model)))


def velocity_verlet(model: ContactModel, pair_fns: PairListFns, dt, *,
                    global_damping=0.0) -> Integrator:
    """Velocity Verlet with neighbour-list updates and history remapping.

    Args:
      model: static contact switches.
      pair_fns: pair-list factory (decides when to rebuild).
      dt: time step (a leaf; check it with :func:`check_time_step` on the host first).
      global_damping: viscous damping rate gamma_g (0: none).

    Returns:
      An :class:`Integrator`. ``step_fn`` also returns the step's :class:`ForceResult`.

    Example:
      >>> init_fn, step_fn = velocity_verlet(ContactModel(), pair_fns, 1e-4)
      >>> state = init_fn(system, position, pairs)
      >>> state, result = step_fn(system, state)
    """

    def init_fn(system, position, pairs, velocity=None, angular_velocity=None):
        return initial_state(model, system, position, pairs, velocity, angular_velocity)

    def step_fn(system: System, state: State):
        return verlet_step(model, pair_fns, system, state, dt, global_damping)

    return Integrator(init_fn, step_fn)


def drift(model, system: System, state: State, dt):
    """Half kick and drift: (position, velocity, angular_velocity) at the half step."""
    particles = system.particles
    velocity = state.velocity + 0.5 * dt * state.force / particles.mass[:, None]
    position = state.position + dt * velocity
    if model.friction:
        angular_velocity = state.angular_velocity + 0.5 * dt * state.torque / particles.inertia
    else:
        angular_velocity = state.angular_velocity
    return position, velocity, angular_velocity


def _kick(model, system: System, state: State, pairs: PairList, drifted, dt, global_damping):
    """Forces at the drifted positions, then the second half kick."""
    position, velocity, angular_velocity = drifted
    half = _replace(state, position=position, velocity=velocity,
                    angular_velocity=angular_velocity)
    result = evaluate(model, system, half, pairs, dt)
    return kick(model, system, state, pairs, drifted, dt, global_damping, result), result


def kick(model, system: System, state: State, pairs: PairList, drifted, dt, global_damping,
         result: ForceResult) -> State:
    """The second half kick of velocity Verlet, given the evaluation ``result`` at the
    drifted positions (``drifted`` from :func:`drift`)."""
    particles = system.particles
    mass = particles.mass[:, None]
    inertia = particles.inertia
    position, velocity, angular_velocity = drifted
    force = result.force - global_damping * mass * velocity
    torque = result.torque - global_damping * inertia * angular_velocity
    # The damping force -gamma m u acts in this half kick and the next step's first one,
    # which takes u to u' = u + dt F / m: its work there is exactly gamma m u . (u + u') dt/2
    # (leapfrog), booked now. Booking gamma m u^2 dt instead is first order in dt.
    global_power = global_damping * (
        jnp.sum(mass * velocity**2) + 0.5 * dt * jnp.sum(velocity * force)
        + jnp.sum(inertia * angular_velocity**2)
        + (0.5 * dt * jnp.sum(angular_velocity * torque) if model.friction else 0.0))
    velocity = velocity + 0.5 * dt * force / mass
    if model.friction:
        angular_velocity = angular_velocity + 0.5 * dt * torque / inertia
    return State(
        position=position,
        velocity=velocity,
        angular_velocity=angular_velocity,
        force=force,
        torque=torque,
        pairs=_replace(pairs, history=result.pair_history),
        wall_history=result.wall_history,
        dissipation=state.dissipation.add(result.slip_energy, dt * result.damping_power,
                                          dt * global_power),
    )


def verlet_step(model, pair_fns, system: System, state: State, dt, global_damping=0.0):
    """One velocity-Verlet step; returns ``(new_state, force_result)``."""
    drifted = drift(model, system, state, dt)
    pairs = pair_fns.update(drifted[0], state.pairs, system.walls, friction=model.friction)
    return _kick(model, system, state, pairs, drifted, dt, global_damping)


def verlet_step_batch(model, pair_fns, system: System, state: State, dt, global_damping=0.0):
    """:func:`verlet_step` for a stacked ensemble, with one rebuild decision for all.

    Under plain ``jax.vmap(verlet_step)`` the rebuild ``lax.cond`` becomes a select that
    rebuilds every member at every step (3-8x slower). Here the members drift under
    ``vmap``, the list is checked once for the batch (:meth:`PairListFns.update_batch`),
    and the forces and kicks run under ``vmap`` again. Rebuilding a member earlier than it
    needs changes nothing (slots are sorted by pair key), so each member's trajectory is
    the one it has alone, bit for bit.
    """
    drifted = jax.vmap(lambda sy, st: drift(model, sy, st, dt))(system, state)
    pairs = pair_fns.update_batch(drifted[0], state.pairs, system.walls,
                                  friction=model.friction)
    return jax.vmap(lambda sy, st, p, d: _kick(model, sy, st, p, d, dt, global_damping))(
        system, state, pairs, drifted)


def critical_time_step(model: ContactModel, params: ContactParams, particles: Particles,
                       overlap: float, *, dashpots: bool = True) -> float:
    """Stability bound of Verlet for the stiffest single contact (host side).

    Bounded over every disk–disk and disk–wall contact at ``overlap``: normal stiffness dF/d delta = 1.5 k_n' sqrt(R delta) (Hertz) or k_n' (Hooke), over
    m_eff; the tangential mode couples sliding and rolling, 1/m + R^2/I = 3/m per disk, so
    omega_t^2 = 3 k_t' a / m_eff. A dashpot lowers the bound of an explicit step: with the
    damping ratio zeta = gamma' a / (2 omega) (normal) or 3 gamma_t' a / (2 omega_t)
    (tangential), dt < (2 / omega) (sqrt(1 + zeta^2) - zeta) for each mode. At the seed's
    gamma' of 50 this is 1-3 % below 2 / omega; at gamma' = 2000 the tangential mode's bound
    is 0.3 of the undamped one. Disks with many contacts are stiffer than one contact:
    production runs use a fraction (0.05 to 0.5) of this bound.

    Args:
      overlap: the largest overlap the run will see (reduced units).
      dashpots: whether the dynamics includes the contact dashpots (``False``: FIRE with
        ``dashpots=False``, whose bound is the undamped 2 / omega).
    """
    radius = np.asarray(particles.radius, float)
    mass = np.asarray(particles.mass, float)
    k_n, k_t = float(params.k_n), float(params.k_t)
    gamma_n = float(params.gamma_n) if dashpots else 0.0
    gamma_t = float(params.gamma_t) if dashpots else 0.0
    # A bound over all contacts: the largest radius in sqrt(delta R) with the lightest
    # disk-disk effective mass m_min / 2.
    r_max = radius.max()
    m_eff = 0.5 * mass.min()
    if model.normal == "hertz":
        a = np.sqrt(max(overlap, 0.0) * r_max)
        k_normal = 1.5 * k_n * a
    else:
        a = 1.0
        k_normal = k_n
    # (omega^2, 2 zeta omega) of each mode
    modes = [(k_normal / m_eff, gamma_n * a)]
    if model.friction:
        modes.append((3.0 * k_t * a / m_eff, 3.0 * gamma_t * a))
    bounds = [_damped_bound(omega_sq, rate) for omega_sq, rate in modes]
    return float(min(bounds))


def _damped_bound(omega_sq: float, rate: float) -> float:
    """(2 / omega) (sqrt(1 + zeta^2) - zeta) for x'' = -omega^2 x - rate x', zeta =
    rate / (2 omega); written as 2 / (omega (sqrt(1 + zeta^2) + zeta)) to keep its digits."""
    if omega_sq <= 0:
        return float("inf")
    omega = float(np.sqrt(omega_sq))
    zeta = max(rate, 0.0) / (2.0 * omega)
    return 2.0 / (omega * (float(np.sqrt(1.0 + zeta * zeta)) + zeta))


def check_time_step(dt: float, model, params, particles, overlap: float, *,
                    dashpots: bool = True) -> float:
    """Refuse a ``dt`` above the stability bound (:func:`critical_time_step`); returns it.

    Raises:
      ValueError: naming the bound and the overlap it was computed at.
    """
    bound = critical_time_step(model, params, particles, overlap, dashpots=dashpots)
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"time step dt={dt!r} must be finite and > 0")
    if dt > bound:
        raise ValueError(
            f"time step dt={dt:.3g} exceeds the Verlet stability bound {bound:.3g} of the "
            f"stiffest contact at overlap {overlap:.3g} (k_n={float(params.k_n):.3g}, "
            f"k_t={float(params.k_t):.3g}); use dt <= {0.1 * bound:.3g} (0.1 of the bound)")
    return bound

