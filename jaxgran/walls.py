"""Four flat walls: the box the disks live in, and the disk–wall contacts.

Walls are ordered ``(x_lo, x_hi, y_lo, y_hi)``. Each has an inward normal and a velocity
along that normal (zero during a relaxation; the protocol moves walls between relaxations).
A disk–wall contact uses the disk–disk law with the wall's radius and mass infinite
(``R_eff = R_i``, ``m_eff = m_i``) and the wall's own friction coefficient ``mu_wall``.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass

WALL_NAMES = ("x_lo", "x_hi", "y_lo", "y_hi")
NUM_WALLS = 4


@pytree_dataclass
class Walls:
    """Positions and normal velocities of the four walls.

    Fields:
      lo: (2,) positions of the x_lo and y_lo walls.
      hi: (2,) positions of the x_hi and y_hi walls.
      velocity_lo: (2,) velocities of the x_lo and y_lo walls along +x / +y.
      velocity_hi: (2,) velocities of the x_hi and y_hi walls along +x / +y.
    """

    lo: jnp.ndarray
    hi: jnp.ndarray
    velocity_lo: jnp.ndarray
    velocity_hi: jnp.ndarray

    @property
    def lengths(self) -> jnp.ndarray:
        """(2,) box lengths L_x, L_y between the walls."""
        return self.hi - self.lo

    @property
    def area(self) -> jnp.ndarray:
        """Area between the four walls (the 2D volume V); batch-safe."""
        lengths = self.lengths
        return lengths[..., 0] * lengths[..., 1]


def make_walls(lo, hi, dtype=None) -> Walls:
    """Stationary walls at ``lo`` = (x_lo, y_lo) and ``hi`` = (x_hi, y_hi)."""
    lo = jnp.asarray(lo, dtype)
    hi = jnp.asarray(hi, dtype)
    return Walls(lo=lo, hi=hi, velocity_lo=jnp.zeros_like(lo), velocity_hi=jnp.zeros_like(hi))


def displace_walls(walls: Walls, axis: int, displacement) -> Walls:
    """Move the two walls normal to ``axis`` symmetrically, each by ``displacement``
    inward (negative: outward). The other two walls stay fixed."""
    unit = jnp.zeros_like(walls.lo).at[axis].set(1.0)
    return Walls(
        lo=walls.lo + displacement * unit,
        hi=walls.hi - displacement * unit,
        velocity_lo=walls.velocity_lo,
        velocity_hi=walls.velocity_hi,
    )


def wall_normals(dtype) -> jnp.ndarray:
    """(4, 2) inward unit normals of (x_lo, x_hi, y_lo, y_hi)."""
    return jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype)


def wall_gaps(walls: Walls, position: jnp.ndarray) -> jnp.ndarray:
    """(N, 4) distances from each disk centre to each wall plane (positive inside)."""
    x, y = position[:, 0], position[:, 1]
    return jnp.stack(
        [x - walls.lo[0], walls.hi[0] - x, y - walls.lo[1], walls.hi[1] - y], axis=-1)


def wall_velocities(walls: Walls) -> jnp.ndarray:
    """(4, 2) velocity vectors of the four walls."""
    zero = jnp.zeros_like(walls.lo[0])
    return jnp.stack([
        jnp.stack([walls.velocity_lo[0], zero]),
        jnp.stack([walls.velocity_hi[0], zero]),
        jnp.stack([zero, walls.velocity_lo[1]]),
        jnp.stack([zero, walls.velocity_hi[1]]),
    ])
