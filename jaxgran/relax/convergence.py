"""Mechanical-equilibrium criteria shared by FIRE and damped MD.

A state is converged when

* the largest residual force or torque (torque over the disk radius, a force) is at most
  ``force_tolerance`` times the mean contact normal force (or at most ``absolute_force``),
  and
* the kinetic energy per disk is at most ``kinetic_tolerance`` times the elastic energy per
  contact (or at most ``energy_floor``).

The relative criteria hold the same at P_max and near P = 0; the absolute ones (off by
default) serve overlap removal, where the contact forces themselves vanish.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """Keyword-only tolerances (static: part of the compiled program).

    Attributes:
      force_tolerance: max residual force / mean contact force.
      kinetic_tolerance: kinetic energy per disk / elastic energy per contact.
      absolute_force: max residual force accepted whatever the contact forces (0: off).
      energy_floor: kinetic energy per disk accepted whatever the elastic energy.
      max_steps: iteration budget; reaching it is reported as ``max_steps``.
    """

    force_tolerance: float = 1e-6
    kinetic_tolerance: float = 1e-12
    absolute_force: float = 0.0
    energy_floor: float = 1e-30
    max_steps: int = 200_000

    def __post_init__(self):
        for name in ("force_tolerance", "kinetic_tolerance", "energy_floor"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name}={value!r} must be > 0")
        if not self.absolute_force >= 0:
            raise ValueError(f"absolute_force={self.absolute_force!r} must be >= 0")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps={self.max_steps!r} must be >= 1")


@pytree_dataclass
class Residual:
    """Fields: force_ratio, max_force, kinetic_per_disk, energy_scale; all () scalars."""

    force_ratio: jnp.ndarray
    max_force: jnp.ndarray
    kinetic_per_disk: jnp.ndarray
    energy_scale: jnp.ndarray


def residual(result, state, particles, tolerance: Tolerance) -> Residual:
    """Residual measures of ``state`` given its contact-force evaluation ``result``.

    The residual is the contact force alone: global damping vanishes with the velocities
    and is judged by the kinetic criterion.
    """
    force = jnp.sqrt(jnp.sum(result.force**2, axis=-1))
    torque = jnp.abs(result.torque) / particles.radius
    largest = jnp.maximum(jnp.max(force), jnp.max(torque))
    mean = result.mean_contact_force
    ratio = jnp.where(mean > 0, largest / jnp.where(mean > 0, mean, 1.0),
                      jnp.where(largest > 0, jnp.inf, 0.0))
    contacts = result.num_contacts + result.num_wall_contacts
    elastic = (result.normal_energy + result.tangential_energy) / jnp.maximum(contacts, 1)
    kinetic = state.kinetic_energy(particles) / particles.radius.shape[0]
    return Residual(force_ratio=ratio, max_force=largest, kinetic_per_disk=kinetic,
                    energy_scale=elastic)


def is_converged(res: Residual, tolerance: Tolerance) -> jnp.ndarray:
    forces_ok = ((res.force_ratio <= tolerance.force_tolerance)
                 | (res.max_force <= tolerance.absolute_force))
    kinetic_ok = ((res.kinetic_per_disk <= tolerance.kinetic_tolerance * res.energy_scale)
                  | (res.kinetic_per_disk <= tolerance.energy_floor))
    return forces_ok & kinetic_ok
