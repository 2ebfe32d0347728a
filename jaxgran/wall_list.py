"""The disk–wall list: which of the N x 4 disk–wall entries a force evaluation visits.

A disk touches a wall only while its centre lies within its radius of the wall plane, and
at N = 1000 about one disk in ten lies near a wall. The list holds the flat entries
``e = 4 i + w`` (disk i, wall w in the order x_lo, x_hi, y_lo, y_hi) whose gap (centre to
plane, minus R_i) is below the skin, in ascending order, in a fixed number of slots (empty
slots hold 4N). It is rebuilt with the pair list (:mod:`jaxgran.neighbors`), which rebuilds
when a disk moved more than skin / 2 since the last rebuild and also when a wall plane
stands more than skin / 2 from the plane the list was built against (its ``planes``).
Between rebuilds the gap of an unlisted entry therefore shrinks by at most skin / 2 +
skin / 2 = skin, from at least skin: it cannot touch. Nothing is dropped: more entries
within reach than slots sets the pair list's overflow flag, which the host answers by
reallocating (``needed`` records how many it must hold).

A list of no slots means no list: the force kernel then evaluates all N x 4 entries, as
the packing code and the references do (:func:`no_wall_list`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import jit
from jaxgran.pytrees import pytree_dataclass
from jaxgran.walls import NUM_WALLS, Walls, wall_gaps


@pytree_dataclass
class WallList:
    """The disk–wall entries within reach. Capacity K is static (0: every entry).

    Fields:
      slots: (K,) int flat entries ``4 i + w`` in ascending order; empty slots hold 4N.
      planes: (4,) the wall planes (x_lo, x_hi, y_lo, y_hi) the list was built against.
      needed: () int, the most entries within reach at any build since allocation.
    """

    slots: jnp.ndarray
    planes: jnp.ndarray
    needed: jnp.ndarray

    @property
    def capacity(self) -> int:
        return self.slots.shape[-1]


def wall_planes(walls: Walls) -> jnp.ndarray:
    """(..., 4) positions of the planes x_lo, x_hi, y_lo, y_hi."""
    return jnp.stack([walls.lo[..., 0], walls.hi[..., 0], walls.lo[..., 1], walls.hi[..., 1]],
                     axis=-1)


def walls_at(planes) -> Walls:
    """Stationary walls at the planes (x_lo, x_hi, y_lo, y_hi)."""
    lo = jnp.stack([planes[0], planes[2]])
    hi = jnp.stack([planes[1], planes[3]])
    return Walls(lo=lo, hi=hi, velocity_lo=jnp.zeros_like(lo), velocity_hi=jnp.zeros_like(hi))


def no_wall_list(dtype) -> WallList:
    """The empty list: the force kernel evaluates every disk against every wall."""
    return WallList(slots=jnp.zeros((0,), jnp.int32), planes=jnp.zeros(NUM_WALLS, dtype),
                    needed=jnp.zeros((), jnp.int32))


def within_wall_reach(position, radius, walls: Walls, skin):
    """(4N,) mask of the entries whose gap is below ``skin``, and how many."""
    keep = (wall_gaps(walls, position) - radius[:, None] < skin).reshape(-1)
    return keep, jnp.sum(keep).astype(jnp.int32)


def build_wall_list(position, radius, walls: Walls, skin, capacity: int, needed=0):
    """The list of ``capacity`` slots at ``position`` against ``walls``.

    Returns:
      ``(wall_list, overflow)``: ``overflow`` is True when more entries are within reach
      than there are slots (those past the capacity are cut; the caller flags it).
    """
    keep, count = within_wall_reach(position, radius, walls, skin)
    (slots,) = jnp.nonzero(keep, size=capacity, fill_value=keep.shape[0])
    wall_list = WallList(slots=slots.astype(jnp.int32), planes=wall_planes(walls),
                         needed=jnp.maximum(jnp.asarray(needed, jnp.int32), count))
    return wall_list, count > capacity


def allocate_wall_lists(positions, radii, against, skin, headroom: float,
                        room: int = 0) -> list:
    """Host side: each member's list at ``positions`` against its walls ``against`` (a
    list of :class:`~jaxgran.walls.Walls`, or of None for no list), all of one capacity:
    ``headroom`` times the most entries within reach, at least ``room``."""
    if not any(w is not None for w in against):
        if room:
            raise ValueError(f"room for {room} disk-wall slots, but no walls to build the "
                             "disk-wall list against: pass walls=")
        return [no_wall_list(x.dtype) for x in positions]
    if not all(w is not None for w in against):
        raise ValueError("pass walls for every member or for none: a batch shares one "
                         "disk-wall list layout")
    counts = [int(_reach_compiled(x, r, w, skin)[1]) for x, r, w in zip(positions, radii,
                                                                        against)]
    slots = max([room, 1] + [int(np.ceil(c * headroom)) for c in counts])
    return [_build_compiled(x, r, w, skin, slots)[0]
            for x, r, w in zip(positions, radii, against)]


def walls_moved(wall_list: WallList, walls: Walls, skin) -> jnp.ndarray:
    """True when a wall plane stands more than skin / 2 from where the list was built."""
    return jnp.max(jnp.abs(wall_planes(walls) - wall_list.planes)) > 0.5 * skin


# host-side allocation runs these compiled, one program per shape (not op by op)
_reach_compiled = jit(within_wall_reach)
_build_compiled = jit(build_wall_list, static_argnums=(4,))

__all__ = ["WallList", "allocate_wall_lists", "build_wall_list", "no_wall_list", "wall_planes", "walls_at", "walls_moved",
           "within_wall_reach"]
