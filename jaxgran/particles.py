"""Disk properties: radii and masses. Disks are uniform, so I = m R^2 / 2."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxgran.pytrees import pytree_dataclass


@pytree_dataclass
class Particles:
    """Per-disk constants.

    Fields:
      radius: (N,) disk radii (reduced units: the small disk has radius 0.5).
      mass: (N,) disk masses (reduced units: 1).
    """

    radius: jnp.ndarray
    mass: jnp.ndarray

    @property
    def inertia(self) -> jnp.ndarray:
        """(N,) moments of inertia of uniform disks, m R^2 / 2."""
        return 0.5 * self.mass * self.radius**2

    @property
    def num(self) -> int:
        return self.radius.shape[-1]


def make_particles(radius, mass=None, dtype=None) -> Particles:
    """Validate radii and masses on the host and build :class:`Particles`.

    Args:
      radius: (N,) positive radii.
      mass: (N,) positive masses; default 1 for every disk (the seed's unit mass).
    """
    radius_np = np.asarray(radius, dtype=float)
    if radius_np.ndim != 1 or radius_np.size == 0:
        raise ValueError(f"radius must be a non-empty 1-D array, got shape {radius_np.shape}")
    if not np.all(np.isfinite(radius_np)) or np.any(radius_np <= 0):
        raise ValueError("every radius must be finite and > 0")
    mass_np = np.ones_like(radius_np) if mass is None else np.asarray(mass, dtype=float)
    if mass_np.shape != radius_np.shape:
        raise ValueError(f"mass shape {mass_np.shape} differs from radius {radius_np.shape}")
    if not np.all(np.isfinite(mass_np)) or np.any(mass_np <= 0):
        raise ValueError("every mass must be finite and > 0")
    dtype = dtype or jnp.result_type(float)
    return Particles(radius=jnp.asarray(radius_np, dtype), mass=jnp.asarray(mass_np, dtype))
