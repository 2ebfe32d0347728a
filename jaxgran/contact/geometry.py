"""Contact geometry, computed once per contact before any force law runs (LAMMPS order).

Conventions (2D, rotation about z):
  * ``r_ij = r_i - r_j`` and ``n = r_ij / |r_ij|`` points from the partner j to disk i.
  * ``t = z x n = (-n_y, n_x)`` is the tangent; in 2D the tangent plane is this one line, so
    the elastic tangential displacement is stored as a signed scalar along ``t``. It turns
    with the pair by construction, which is exactly LAMMPS's projection-and-rescale of the
    history vector onto the new tangent plane (magnitude kept, in-plane by construction).
  * ``v_n = (v_i - v_j) . n`` (negative when approaching) and
    ``v_t = (v_i - v_j) . t - (l_i w_i + l_j w_j)`` is the slip velocity of the contact point,
    with lever arms ``l`` set by :class:`~jaxgran.contact.model.ContactModel.contact_point`.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass
from jaxgran.contact.model import ContactModel


@pytree_dataclass
class ContactGeometry:
    """Geometry of a batch of contacts; every field has the batch shape ``S`` unless noted.

    Fields:
      overlap: delta = R_i + R_j - |r_ij| (positive in contact).
      normal: unit normal n, shape ``S + (2,)``.
      r_eff: effective radius R_eff (R_i for a wall).
      m_eff: effective mass m_i m_j / (m_i + m_j) (m_i for a wall).
      normal_velocity: v_n.
      tangential_velocity: v_t along ``t = z x n`` at the contact point.
      slip_velocity: the v_t that advances the history (``t += dt * slip_velocity``): v_t
        at the midpoint configuration of the step, or ``tangential_velocity`` itself (see
        ``ContactModel.history_update``).
      arm_i, arm_j: torque lever arms of disk i and of the partner (0 for a wall).
      branch: vector from the partner's centre (or the contact point on a wall) to the centre
        of disk i, shape ``S + (2,)``; it is the Love–Weber branch vector.
      touching: boolean mask, ``overlap > 0`` on a valid slot.
    """

    overlap: jnp.ndarray
    normal: jnp.ndarray
    r_eff: jnp.ndarray
    m_eff: jnp.ndarray
    normal_velocity: jnp.ndarray
    tangential_velocity: jnp.ndarray
    slip_velocity: jnp.ndarray
    arm_i: jnp.ndarray
    arm_j: jnp.ndarray
    branch: jnp.ndarray
    touching: jnp.ndarray


def tangent(normal: jnp.ndarray) -> jnp.ndarray:
    """``z x n`` for a 2D unit normal, shape-preserving."""
    return jnp.stack([-normal[..., 1], normal[..., 0]], axis=-1)


def _normalize(r):
    """(|r|, r / |r|) with the double-``where`` guard at r = 0 (normal (1, 0) there)."""
    dist_sq = jnp.sum(r * r, axis=-1)
    nonzero = dist_sq > 0
    dist = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, dist_sq, 1.0)), 0.0)
    safe = jnp.where(nonzero, dist, 1.0)
    normal = jnp.where(nonzero[..., None], r / safe[..., None], jnp.array([1.0, 0.0], r.dtype))
    return dist, normal


def pair_geometry(
    model: ContactModel,
    r_ij: jnp.ndarray,
    v_ij: jnp.ndarray,
    angular_velocity_i: jnp.ndarray,
    angular_velocity_j: jnp.ndarray,
    radius_i: jnp.ndarray,
    radius_j: jnp.ndarray,
    mass_i: jnp.ndarray,
    mass_j: jnp.ndarray,
    valid: jnp.ndarray,
    dt=0.0,
) -> ContactGeometry:
    """Geometry of disk–disk contacts from the separation ``r_ij = r_i - r_j``.

    ``dt`` is the step that just moved the pair with relative velocity ``v_ij``; it places
    the midpoint configuration used by ``history_update="midpoint"``. A coincident pair
    (|r_ij| = 0) is guarded with the double-``where`` so that neither the value nor its
    gradient is NaN; such a pair is reported with normal (1, 0).
    """
    dist, normal = _normalize(r_ij)
    overlap = radius_i + radius_j - dist
    touching = valid & (overlap > 0)
    if model.contact_point == "midpoint":
        arm_i = arm_j = 0.5 * dist
        vel_arm_i = vel_arm_j = arm_i
    else:  # LAMMPS: velocity with the undeformed radii, torque at the overlap's midpoint
        vel_arm_i, vel_arm_j = radius_i, radius_j
        arm_i = radius_i - 0.5 * overlap
        arm_j = radius_j - 0.5 * overlap
    t = tangent(normal)
    rolling = vel_arm_i * angular_velocity_i + vel_arm_j * angular_velocity_j
    tangential_velocity = jnp.sum(v_ij * t, axis=-1) - rolling
    slip_velocity = tangential_velocity
    if model.friction and model.history_update == "midpoint":
        mid_dist, mid_normal = _normalize(r_ij - 0.5 * dt * v_ij)
        if model.contact_point == "midpoint":
            vel_arm_i = vel_arm_j = 0.5 * mid_dist
        slip_velocity = (jnp.sum(v_ij * tangent(mid_normal), axis=-1)
                         - (vel_arm_i * angular_velocity_i + vel_arm_j * angular_velocity_j))
    return ContactGeometry(
        overlap=overlap,
        normal=normal,
        r_eff=radius_i * radius_j / (radius_i + radius_j),
        m_eff=mass_i * mass_j / (mass_i + mass_j),
        normal_velocity=jnp.sum(v_ij * normal, axis=-1),
        tangential_velocity=tangential_velocity,
        slip_velocity=slip_velocity,
        arm_i=arm_i,
        arm_j=arm_j,
        branch=r_ij,
        touching=touching,
    )


def wall_geometry(
    model: ContactModel,
    gap: jnp.ndarray,
    normal: jnp.ndarray,
    v_rel: jnp.ndarray,
    angular_velocity: jnp.ndarray,
    radius: jnp.ndarray,
    mass: jnp.ndarray,
    dt=0.0,
) -> ContactGeometry:
    """Geometry of disk–wall contacts. The wall has infinite radius and mass.

    Args:
      gap: distance from the disk centre to the wall plane (positive inside the box).
      normal: the wall's inward unit normal (points from the wall to the disk).
      v_rel: disk velocity minus wall velocity.
      angular_velocity, radius, mass: of the disk.
      dt: the step that just moved the disk (for ``history_update="midpoint"``).
    """
    overlap = radius - gap
    touching = overlap > 0
    if model.contact_point == "midpoint":
        # The SI's half branch vector, with the wall as the disk's mirror image: the contact
        # point lies on the wall plane, a distance ``gap`` from the centre.
        arm_i = vel_arm = gap
    else:  # LAMMPS fix wall/gran: both arms are the undeformed radius
        vel_arm = arm_i = radius
    t = tangent(normal)
    normal_velocity = jnp.sum(v_rel * normal, axis=-1)
    sliding = jnp.sum(v_rel * t, axis=-1)
    tangential_velocity = sliding - vel_arm * angular_velocity
    slip_velocity = tangential_velocity
    if (model.friction and model.history_update == "midpoint"
            and model.contact_point == "midpoint"):
        # the wall's tangent is fixed; only the lever arm (the gap) changes over the step
        slip_velocity = sliding - (gap - 0.5 * dt * normal_velocity) * angular_velocity
    return ContactGeometry(
        overlap=overlap,
        normal=normal,
        r_eff=radius,
        m_eff=mass,
        normal_velocity=normal_velocity,
        tangential_velocity=tangential_velocity,
        slip_velocity=slip_velocity,
        arm_i=arm_i,
        arm_j=jnp.zeros_like(arm_i),
        branch=gap[..., None] * normal,
        touching=touching,
    )
