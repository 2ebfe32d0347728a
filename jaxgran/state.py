"""The dynamic state of one configuration, and the constants it evolves under."""

from __future__ import annotations

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass
from jaxgran.contact import ContactParams
from jaxgran.neighbors import PairList
from jaxgran.particles import Particles
from jaxgran.walls import Walls


@pytree_dataclass
class System:
    """What a configuration evolves under: every field is a pytree of array leaves.

    Fields:
      params: contact-law constants (differentiable leaves).
      particles: radii and masses.
      walls: wall positions and velocities.
    """

    params: ContactParams
    particles: Particles
    walls: Walls


@pytree_dataclass
class Dissipation:
    """Energy dissipated since the state was created (reduced units), each a () scalar.

    Fields:
      slip: tangential elastic energy removed by Coulomb slips (the seed's Delta E_f).
      contact_damping: work done against the contact dashpots.
      global_damping: work done against the global viscous damping.
    """

    slip: jnp.ndarray
    contact_damping: jnp.ndarray
    global_damping: jnp.ndarray

    @staticmethod
    def zeros(dtype) -> "Dissipation":
        z = jnp.zeros((), dtype)
        return Dissipation(slip=z, contact_damping=z, global_damping=z)

    def add(self, slip, contact_damping, global_damping) -> "Dissipation":
        return Dissipation(slip=self.slip + slip,
                           contact_damping=self.contact_damping + contact_damping,
                           global_damping=self.global_damping + global_damping)


@pytree_dataclass
class State:
    """Positions, velocities, the forces acting now and the contact histories.

    Fields:
      position: (N, 2).
      velocity: (N, 2).
      angular_velocity: (N,) about z (stays 0 without friction).
      force: (N, 2) contact force at ``position`` (no global damping).
      torque: (N,) contact torque at ``position``.
      pairs: the half pair list with its per-pair tangential history.
      wall_history: (N, 4) tangential history of each disk–wall contact.
      dissipation: cumulative dissipated energies.
    """

    position: jnp.ndarray
    velocity: jnp.ndarray
    angular_velocity: jnp.ndarray
    force: jnp.ndarray
    torque: jnp.ndarray
    pairs: PairList
    wall_history: jnp.ndarray
    dissipation: Dissipation

    def kinetic_energy(self, particles: Particles) -> jnp.ndarray:
        """Translational plus rotational kinetic energy."""
        translational = 0.5 * jnp.sum(particles.mass[:, None] * self.velocity**2)
        rotational = 0.5 * jnp.sum(particles.inertia * self.angular_velocity**2)
        return translational + rotational
