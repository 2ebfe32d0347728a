"""Normal, damping and tangential sub-models, applied in LAMMPS's fixed order.

One pure function, :func:`contact_law`, maps ``(params, geometry, history)`` to forces, the
new history and the energy dissipated; the pair and the wall code both call it.

Where the Coulomb cap acts
--------------------------
The cap acts on the *total* tangential force (spring plus tangential damping) and compares
it with mu times the *total* normal force (elastic plus damping, clamped at zero). This is
LAMMPS GRANULAR's choice (``gran_sub_mod_tangential.cpp``), so the cross-check is exact, and
it makes the force actually applied obey ``|F_t| <= mu F_n`` at every instant, which is what
the seed's Coulomb law says. At mechanical equilibrium every velocity is zero and the two
readings (spring alone or spring plus damping) coincide.

On a slip the history is reset so that the total tangential force becomes
``reset_ratio * mu * F_n`` along the trial direction:
``t = -(F_t + gamma_t' m_eff a v_t) / (k_t' a)``. The seed resets to 0.8 mu F_n (a choice the
authors base on laboratory slip measurements); ``reset_ratio = 1`` is LAMMPS's.

What a slip dissipates
----------------------
The slip energy is the work of the tangential force across the slip (:func:`slip_work`),
non-negative by construction and zero at mu = 0. It is not the spring energy the reset
removes: the reset sets the spring to ``r mu F_n`` *minus* the dashpot force, so with a
strong dashpot the spring can gain energy at a reset, and that tally went negative. The
difference (the dashpot's share) is booked with the dashpots, so slip plus damping, and the
energy balance, are what they were; forces and histories are LAMMPS's, untouched.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass
from jaxgran.contact.geometry import ContactGeometry
from jaxgran.contact.model import ContactModel, ContactParams


@pytree_dataclass
class ContactForce:
    """Result of the contact law for a batch of contacts (batch shape ``S``).

    Fields:
      normal_force: total normal force F_n along n on disk i (>= 0 with limit_damping).
      tangential_force: total tangential force F_t along t = z x n on disk i.
      history: new elastic tangential displacement (0 where the contact is open).
      sliding: True where the Coulomb cap was active this evaluation.
      normal_energy: elastic normal energy stored in the contact.
      tangential_energy: elastic tangential energy 0.5 k_t' a t^2 after the update.
      slip_energy: work of the tangential force across this evaluation's Coulomb slip (>= 0,
        zero at mu = 0; see :func:`slip_work`).
      damping_power: power dissipated by the contact dashpots, plus (over dt) the spring
        energy given up that is not slip work: the dashpot's share of a slip, and for the
        linear law what an opening contact's spring still holds. Can be negative at a slip;
        ``slip_energy + dt * damping_power`` is what the contact took out.
    """

    normal_force: jnp.ndarray
    tangential_force: jnp.ndarray
    history: jnp.ndarray
    sliding: jnp.ndarray
    normal_energy: jnp.ndarray
    tangential_energy: jnp.ndarray
    slip_energy: jnp.ndarray
    damping_power: jnp.ndarray


def contact_scale(model: ContactModel, geometry: ContactGeometry) -> jnp.ndarray:
    """The factor ``a`` multiplying stiffness and damping: sqrt(delta R_eff) or 1.

    Double-``where`` guard: sqrt has an infinite derivative at delta = 0, so open contacts
    and just-touching ones see a safe argument and give finite gradients.
    """
    if model.normal == "hooke":
        return jnp.where(geometry.touching, 1.0, 0.0).astype(geometry.overlap.dtype)
    arg = geometry.overlap * geometry.r_eff
    positive = geometry.touching & (arg > 0)
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, arg, 1.0)), 0.0)


def hertz_normal_force(model, params, geometry, a):
    """Elastic and damping parts of the normal force: k_n' a delta and -gamma_n' m_eff a v_n."""
    delta = jnp.where(geometry.touching, geometry.overlap, 0.0)
    elastic = params.k_n * a * delta
    damping = -params.gamma_n * geometry.m_eff * a * geometry.normal_velocity
    if model.normal == "hooke":
        energy = 0.5 * params.k_n * delta**2
    else:  # integral of k_n sqrt(R) delta^1.5
        energy = 0.4 * params.k_n * a * delta**2
    return elastic, damping, energy


def mindlin_tangential_force(params, geometry, a, history, dt):
    """Trial Mindlin force ``-k_t' a t - gamma_t' m_eff a v_t`` with ``t += dt v_t``.

    Args:
      history: elastic tangential displacement t before this evaluation.
      dt: time over which ``v_t`` acts (0 for an evaluation that must not advance history).

    Returns:
      ``(trial_history, trial_force, damping_force, k_t' a)``; the cap comes next.
    """
    touching = geometry.touching
    k_t = params.k_t * a
    gamma_t = params.gamma_t * geometry.m_eff * a
    trial = jnp.where(touching, history + dt * geometry.slip_velocity, 0.0)
    damping = -gamma_t * geometry.tangential_velocity
    force_trial = -k_t * trial + damping
    return trial, force_trial, damping, k_t


def coulomb_cap(normal_force, trial, force_trial, damping, k_t, mu, reset_ratio, touching):
    """Cap ``|F_t| <= mu F_n``; on a slip reset the history to ``reset_ratio mu F_n``.

    Returns:
      ``(force, history, sliding, slip_energy, reset_energy)``: ``slip_energy`` is the work
      of the tangential force across the slip (see :func:`slip_work`), ``reset_energy`` the
      tangential spring energy the reset removed, ``0.5 k_t (trial^2 - history^2)``.
    """
    limit = mu * normal_force
    magnitude = jnp.abs(force_trial)
    sliding = touching & (magnitude > limit)
    direction = jnp.sign(force_trial)
    capped = reset_ratio * limit * direction
    stiff = k_t > 0
    safe_k = jnp.where(stiff, k_t, 1.0)
    reset = jnp.where(stiff, -(capped - damping) / safe_k, 0.0)
    force = jnp.where(sliding, capped, force_trial)
    history = jnp.where(sliding, reset, trial)
    history = jnp.where(touching, history, 0.0)
    force = jnp.where(touching, force, 0.0)
    slipped = sliding & stiff
    reset_energy = jnp.where(slipped, 0.5 * k_t * (trial**2 - history**2), 0.0)
    slip_energy = jnp.where(slipped, slip_work(limit, magnitude, reset_ratio, safe_k), 0.0)
    return force, history, sliding, slip_energy, reset_energy


def slip_work(limit, magnitude, reset_ratio, k_t):
    """Work of the tangential force across a slip, ``(1 + r)/2 mu F_n |s|`` (>= 0).

    The slip ``|s| = (|F_trial| - r mu F_n) / k_t'a`` is the part of the step's tangential
    displacement that the spring does not keep (``trial - history``; it does not depend on
    the dashpot). Across it the force falls from the Coulomb limit ``mu F_n``, where sliding
    begins, to the reset force ``r mu F_n``. Non-negative by construction, zero at mu = 0,
    Coulomb's ``mu F_n |s|`` for r = 1. Without a tangential dashpot it is the spring energy
    the reset removes, less the trial force's overshoot past ``mu F_n`` within one step
    (O(dt)); the rest of that spring energy, and with a dashpot the dashpot force's work
    across the slip, is booked with the dashpots (``damping_power``), so the total
    dissipation is unchanged. Why: the reset sets the spring to ``r mu F_n`` *minus* the
    dashpot force, so with a large dashpot the spring gains energy at a reset, and the
    spring's energy change alone (the former tally) went negative.
    """
    return 0.5 * (1.0 + reset_ratio) * limit * (magnitude - reset_ratio * limit) / k_t


def contact_law(
    model: ContactModel,
    params: ContactParams,
    geometry: ContactGeometry,
    history: jnp.ndarray | None,
    dt,
    mu,
) -> ContactForce:
    """Apply normal, damping and (if ``model.friction``) tangential sub-models in order.

    Args:
      model: static switches.
      params: material constants.
      geometry: contact geometry (see :func:`~jaxgran.contact.geometry.pair_geometry`).
      history: elastic tangential displacement per contact (ignored without friction).
      dt: integration time over which the history advances (0: a pure force evaluation).
      mu: Coulomb coefficient for this batch (``params.mu`` or ``params.mu_wall``).

    Returns:
      A :class:`ContactForce`.
    """
    touching = geometry.touching
    a = contact_scale(model, geometry)
    elastic, damping_n, normal_energy = hertz_normal_force(model, params, geometry, a)
    normal_total = elastic + damping_n
    if model.limit_damping:
        normal_total = jnp.maximum(normal_total, 0.0)
    normal_total = jnp.where(touching, normal_total, 0.0)
    # Work done against the normal dashpot (the clamp only ever removes dashpot force).
    damping_power = -(normal_total - elastic) * geometry.normal_velocity
    zeros = jnp.zeros_like(normal_total)
    if not model.friction:
        return ContactForce(
            normal_force=normal_total,
            tangential_force=zeros,
            history=zeros,
            sliding=jnp.zeros_like(touching),
            normal_energy=jnp.where(touching, normal_energy, 0.0),
            tangential_energy=zeros,
            slip_energy=zeros,
            damping_power=jnp.where(touching, damping_power, 0.0),
        )
    trial, force_trial, damping_t, k_t = mindlin_tangential_force(
        params, geometry, a, history, dt)
    tangential, new_history, sliding, slip_energy, reset_energy = coulomb_cap(
        normal_total, trial, force_trial, damping_t, k_t, mu, params.reset_ratio, touching)
    # After the cap the spring carries F_t minus the dashpot force, so the dashpot's power
    # is the same with and without a slip.
    damping_power = jnp.where(touching, damping_power - damping_t * geometry.tangential_velocity,
                              0.0)
    # The spring energy the contact gives up that is not slip work is booked with the
    # dashpots, as a power over this evaluation's dt (none at dt = 0), so slip + damping is
    # what the contact took out: at a reset, the dashpot's share of the slip; for the linear
    # law, the spring energy an opening contact still holds (its force is at most mu F_n,
    # which vanishes at opening, so this is the dashpot's compensation and O(dt)).
    released = reset_energy - slip_energy
    if model.normal == "hooke":
        released = released + jnp.where(touching, 0.0, 0.5 * params.k_t * history**2)
    moving = dt > 0
    damping_power = damping_power + jnp.where(moving, released / jnp.where(moving, dt, 1.0),
                                              0.0)
    return ContactForce(
        normal_force=normal_total,
        tangential_force=tangential,
        history=new_history,
        sliding=sliding,
        normal_energy=jnp.where(touching, normal_energy, 0.0),
        tangential_energy=0.5 * k_t * new_history**2,
        slip_energy=slip_energy,
        damping_power=damping_power,
    )
