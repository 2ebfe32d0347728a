"""Half pair lists over jax-md neighbour lists, with contact history that belongs to a pair.

jax-md's ``OrderedSparse`` list stores each pair once (i < j) in a fixed-capacity buffer.
When it is rebuilt, slots are reordered; the tangential history of a contact lives in the
slot, so after every rebuild it is *remapped by pair key* ``i * N + j`` (sort the old keys,
binary-search the new ones). A contact that survives a rebuild keeps its history exactly.
No contact can leave the list while touching: the list holds every pair whose centres lie
within ``R_i + R_j + skin`` (LAMMPS's per-species cutoff) and is rebuilt before any disk
moves more than ``skin / 2``, so a pair left out needs both disks to close a gap of more
than ``skin`` before it can touch.

Two buffers: jax-md's list finds the candidates within one cutoff ``2 R_max + skin`` (cost
paid at a rebuild only); the pairs within their own cutoff are then compacted, in key
order, into the slots the force kernel loops over at every evaluation. Those slots carry
less head-room (``pair_headroom``) than jax-md's buffer: every slot costs a full contact
evaluation, used or not.

Each rebuild also writes the *fan-in table* (N, W): for every disk, the slots of the pair
ends it is an end of, in the order a segment sum visits them (first the slots where it is
the first disk, then those where it is the second, each in slot order). The force kernel
sums a disk's contacts by gathering along its row instead of scattering the pair forces
(:func:`jaxgran.forces.compute_forces`): the same terms in the same order, so the same bits.

Each rebuild also rebuilds the disk–wall list (:mod:`jaxgran.wall_list`), and a list is
rebuilt when a wall plane moved more than skin / 2 as well, so the force kernel visits the
disk–wall entries within reach instead of all N x 4 (``walls`` given at allocation).

Overflow of jax-md's fixed buffers (neighbour or cell list), of the pair slots, of the
disk–wall slots or of the fan-in table's width sets a sticky flag inside ``jit``; the host then reallocates with more
room and redoes the work (:func:`jaxgran.engine` does this), so a contact is never dropped
silently.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition

from jaxgran.compiler import jit
from jaxgran.pair_ops import (canonical_pairs, compact_pairs, fan_in_table, fan_in_width,
                              most_ends, remap_history, within_reach)
from jaxgran.pytrees import pytree_dataclass, stack
from jaxgran.jax_md_lists import lists_at_one_capacity, neighbor_fns
from jaxgran.wall_list import (WallList, allocate_wall_lists, build_wall_list, walls_at,
                               walls_moved)
from jaxgran.walls import Walls

ListMode = Literal["skin", "always", "all_pairs"]


@pytree_dataclass
class PairList:
    """Candidate pairs and their contact history. Capacity C is static.

    Fields:
      idx: (2, C) int pair indices, first < second; empty slots hold N.
      history: (C,) elastic tangential displacement of each slot's pair.
      reference_position: (N, 2) positions at the last rebuild.
      overflow: () bool, sticky: a buffer overflowed since allocation.
      rebuilds: () int, number of rebuilds since allocation.
      radius: (N,) disk radii: a pair is listed within ``R_i + R_j + skin``.
      needed: () int, the most pairs within reach at any rebuild since allocation (what a
        reallocation after an overflow of the slots must hold).
      fan_in: (N, W) int, the fan-in table (:func:`fan_in_table`) of ``idx``: row i holds
        the positions, in the 2C pair ends (first ends, then second ends), of disk i's
        ends; unused entries hold 2C.
      wall_list: the disk–wall entries within reach (:class:`~jaxgran.wall_list.WallList`;
        of capacity 0 when the force kernel evaluates every disk against every wall).
      neighbors: the jax-md ``NeighborList`` (None for the all-pairs reference).
    """

    idx: jnp.ndarray
    history: jnp.ndarray
    reference_position: jnp.ndarray
    overflow: jnp.ndarray
    rebuilds: jnp.ndarray
    radius: jnp.ndarray
    needed: jnp.ndarray
    fan_in: jnp.ndarray
    wall_list: WallList
    neighbors: object = None

    @property
    def capacity(self) -> int:
        return self.idx.shape[-1]


@dataclasses.dataclass(frozen=True)
class Capacity:
    """The static buffer sizes of a pair list (one shape for every member of a batch).

    Attributes:
      pairs: slots of the pair list, what the force kernel loops over.
      candidates: jax-md's neighbour buffer (pairs within ``2 R_max + skin``); 0 if none.
      cells: jax-md's cell-list capacity; 0 if none.
      fan_in: width W of the fan-in table (the most pair ends one disk may have).
      walls: slots of the disk–wall list (0: no list, every disk–wall entry evaluated).
    """

    pairs: int = 0
    candidates: int = 0
    cells: int = 0
    fan_in: int = 0
    walls: int = 0

    def union(self, other: "Capacity") -> "Capacity":
        """The larger of each size."""
        return Capacity(*(max(a, b) for a, b in zip(dataclasses.astuple(self),
                                                    dataclasses.astuple(other))))


@dataclasses.dataclass(frozen=True)
class PairListFns:
    """Factory for pair lists: ``allocate`` on the host, ``update`` inside ``jit``.

    Attributes:
      box: (2,) extent of the cell-list box.
      offset: (2,) added to positions before they reach jax-md, so that the region disks
        can occupy, from ``-offset`` to ``box - offset``, lies inside the cell-list box.
      max_diameter: largest disk diameter: pairs interact within it.
      skin: extra list radius; the list is rebuilt when a disk moved more than skin / 2.
      mode: ``"skin"`` (rebuild when needed), ``"always"`` (rebuild every update) or
        ``"all_pairs"`` (a fixed list of all N(N-1)/2 pairs: the O(N^2) reference for tests).
      capacity_multiplier: head-room of the jax-md buffers at allocation.
      pair_headroom: head-room of the pair slots (and of the disk–wall slots) over the
        pairs (entries) within reach at allocation (or at the overflow that a reallocation
        answers).
      wall_list: build a disk–wall list where the walls are given at allocation (False:
        every disk–wall entry is evaluated, the reference).
    """

    box: tuple
    max_diameter: float
    offset: tuple = (0.0, 0.0)
    skin: float = 0.1
    mode: ListMode = "skin"
    capacity_multiplier: float = 1.5
    pair_headroom: float = 1.2
    wall_list: bool = True

    def __post_init__(self):
        if self.mode not in ("skin", "always", "all_pairs"):
            raise ValueError(f"pair-list mode {self.mode!r}: use 'skin', 'always' or 'all_pairs'")
        if not self.skin > 0:
            raise ValueError(f"neighbour skin {self.skin!r} must be > 0")
        if not self.pair_headroom >= 1:
            raise ValueError(f"pair_headroom {self.pair_headroom!r} must be >= 1")

    def _jax_md_fns(self):
        return neighbor_fns(tuple(float(x) for x in self.box),
                                    float(self.max_diameter + self.skin),
                                    float(self.capacity_multiplier))

    def allocate(self, position, *, walls: Walls | None = None, radius=None,
                 previous: PairList | None = None, room: Capacity = Capacity(),
                 history_dtype=None) -> PairList:
        """Build a list for ``position`` on the host (not inside ``jit``).

        Args:
          position: (N, 2) positions.
          walls: the walls now, for the disk–wall list. Without them the list has none
            (every disk–wall entry is evaluated), unless ``previous`` has one: it is then
            rebuilt at ``position`` against the planes ``previous`` was built against, which
            stay its reference, so the next :meth:`update` (every driver's step begins with
            one) rebuilds it if the walls have moved since.
          radius: (N,) radii (default: those of ``previous``, else ``max_diameter / 2`` for
            every disk, one cutoff for all pairs).
          previous: a list whose history is carried over by pair key (reallocation).
          room: buffer sizes at least this large (to share one shape in a batch, or to
            answer an overflow).
          history_dtype: dtype of the history (default: that of ``position``).

        Returns:
          A new :class:`PairList` that has not overflowed.
        """
        (one,) = self._allocate_members([position], [radius], [previous], room, history_dtype,
                                        [walls])
        return one

    def allocate_batch(self, positions, *, walls: Walls | None = None, radius=None,
                       previous=None, room: Capacity = Capacity(),
                       history_dtype=None) -> PairList:
        """:meth:`allocate` for B configurations at one capacity, stacked for ``vmap``.

        Every member's buffers are sized first and each member is then allocated once at
        the largest of them, so every allocation program compiles for one shape. Member k
        equals ``allocate(positions[k], ..., room=capacity(result))``.

        Args:
          positions: (B, N, 2) positions, or a sequence of B (N, 2) arrays.
          walls: stacked walls (leading axis B), or None (see :meth:`allocate`).
          radius: (B, N) radii (default: those of ``previous``, else ``max_diameter / 2``).
          previous: stacked lists (leading axis B) or a sequence of B lists whose histories
            are carried over by pair key.
          room, history_dtype: as for :meth:`allocate`.
        """
        size = len(positions)
        if previous is None:
            previous = [None] * size
        elif isinstance(previous, PairList):
            previous = [jax.tree_util.tree_map(lambda a, k=k: a[k], previous)
                        for k in range(size)]
        radii = [None] * size if radius is None else [radius[k] for k in range(size)]
        member_walls = ([None] * size if walls is None else
                        [jax.tree_util.tree_map(lambda a, k=k: a[k], walls) for k in range(size)])
        lists = self._allocate_members([positions[k] for k in range(size)], radii,
                                       list(previous), room, history_dtype, member_walls)
        return stack(lists)

    def _allocate_members(self, positions, radii, previous, room, history_dtype, walls):
        positions = [jnp.asarray(x) for x in positions]
        n = positions[0].shape[0]
        if n * (n + 1) >= np.iinfo(np.int32).max and not jax.config.jax_enable_x64:
            raise ValueError(f"N={n} disks need 64-bit pair keys: enable jax_enable_x64")
        radii = [jnp.asarray(r if r is not None else p.radius if p is not None
                             else jnp.full(n, 0.5 * self.max_diameter, x.dtype), x.dtype)
                 for x, r, p in zip(positions, radii, previous)]
        if self.mode == "all_pairs":
            i, j = np.triu_indices(n, k=1)
            idx = np.stack([i, j]).astype(np.int32)
            if idx.shape[1] < room.pairs:
                pad = np.full((2, room.pairs - idx.shape[1]), n, np.int32)
                idx = np.concatenate([idx, pad], axis=1)
            idxs = [jnp.asarray(idx)] * len(positions)
            needed = [jnp.asarray(n * (n - 1) // 2, jnp.int32)] * len(positions)
            lists = [None] * len(positions)
            width = max(n - 1, room.fan_in, 1)
        else:
            lists = self._jax_md_lists(positions, room)
            candidates = [_canonical_compiled(nbrs.idx, n) for nbrs in lists]
            kept = [_within_reach_compiled(c, x, r, self.skin)
                    for c, x, r in zip(candidates, positions, radii)]
            needed = [count for _, count in kept]
            slots = max([room.pairs, 1] + [int(np.ceil(int(count) * self.pair_headroom))
                                           for count in needed])
            idxs = [_compact_compiled(c, keep, n, slots)
                    for c, (keep, _) in zip(candidates, kept)]
            width = max(fan_in_width(most_ends(jnp.stack(idxs), n)), room.fan_in)
        wall_lists = self._wall_lists(positions, radii, previous, room, walls)
        out = []
        for x, r, p, idx, count, nbrs, wl in zip(positions, radii, previous, idxs, needed,
                                                  lists, wall_lists):
            dtype = history_dtype or x.dtype
            history = jnp.zeros(idx.shape[1], dtype)
            if p is not None:
                history = _remap_compiled(p.idx, p.history, idx, n).astype(dtype)
            fan_in, _ = _fan_in_compiled(idx, n, width)
            out.append(PairList(idx=idx, history=history, reference_position=x,
                                overflow=jnp.zeros((), bool), rebuilds=jnp.zeros((), jnp.int32),
                                radius=r, needed=count, fan_in=fan_in, wall_list=wl,
                                neighbors=nbrs))
        return out

    def _wall_lists(self, positions, radii, previous, room, walls) -> list:
        """Each member's disk–wall list, all of one capacity (see :meth:`allocate`)."""
        against = [w if w is not None
                   else walls_at(p.wall_list.planes) if p is not None and p.wall_list.capacity
                   else None for w, p in zip(walls, previous)]
        if self.mode == "all_pairs" or not self.wall_list:
            against = [None] * len(against)
        return allocate_wall_lists(positions, radii, against, self.skin, self.pair_headroom,
                                   room.walls)

    def _jax_md_lists(self, positions, room: Capacity) -> list:
        """jax-md lists of ``positions``, all with one buffer size that none overflows."""
        return lists_at_one_capacity(self._jax_md_fns(), [self._shift(x) for x in positions],
                                     self.box, self.capacity_multiplier, room.candidates,
                                     room.cells)

    @staticmethod
    def capacity(pairs: PairList) -> Capacity:
        """The buffer sizes of a list (one member or a stacked batch: they are static)."""
        nbrs = pairs.neighbors
        width = int(pairs.fan_in.shape[-1])
        walls = int(pairs.wall_list.capacity)
        if nbrs is None:
            return Capacity(pairs=pairs.capacity, fan_in=width, walls=walls)
        return Capacity(pairs=pairs.capacity, candidates=int(nbrs.max_occupancy),
                        cells=int(nbrs.cell_list_capacity or 0), fan_in=width, walls=walls)

    def grown(self, *overflowed: PairList) -> Capacity:
        """Buffer sizes that answer the overflow the lists (members or stacked batches)
        reported: the pair slots sized from the pairs found within reach (and at least
        1.25 times what they had), the disk–wall slots likewise, jax-md's buffers doubled where they overflowed, the
        fan-in table widened past the most ends a disk had (at least 1.25 times)."""
        room = Capacity()
        for pairs in overflowed:
            have = self.capacity(pairs)
            flags = np.asarray(pairs.overflow).ravel()
            needed = int(np.max(np.asarray(pairs.needed)))
            slots = have.pairs
            if needed > have.pairs:
                # at least a quarter more: a list that keeps growing (a compression)
                # reallocates a bounded number of times, whatever the head-room
                slots = max(int(np.ceil(needed * self.pair_headroom)),
                            int(np.ceil(1.25 * have.pairs)))
            walls = have.walls
            wall_needed = int(np.max(np.asarray(pairs.wall_list.needed)))
            if walls and wall_needed > walls:
                walls = max(int(np.ceil(wall_needed * self.pair_headroom)),
                            int(np.ceil(1.25 * walls)))
            fan_in = have.fan_in
            most = most_ends(pairs.idx, pairs.fan_in.shape[-2])
            if most > have.fan_in:
                fan_in = max(fan_in_width(most), int(np.ceil(1.25 * have.fan_in)))
            candidates, cells = have.candidates, have.cells
            if pairs.neighbors is not None:
                codes = np.asarray(pairs.neighbors.error.code).ravel()
                hit = flags & (codes != 0)
                # a buffer allocated empty (no pair within reach yet) gets room: 2 x 0 = 0
                if np.any(hit & ((codes & partition.PEC.NEIGHBOR_LIST_OVERFLOW) != 0)):
                    candidates = max(2 * candidates, 16)
                if np.any(hit & ((codes & partition.PEC.CELL_LIST_OVERFLOW) != 0)):
                    cells = max(2 * cells, 2)
            room = room.union(Capacity(slots, candidates, cells, fan_in, walls))
        return room

    def grow(self, position, overflowed: PairList, *, previous: PairList) -> PairList:
        """Reallocate after an overflow (see :meth:`grown`).

        Args:
          position: (N, 2) positions the work restarts from.
          overflowed: the list that reported the overflow.
          previous: the list at ``position``, whose history is carried over by pair key.
        """
        if overflowed.neighbors is None:
            raise RuntimeError("the all-pairs list cannot overflow")
        return self.allocate(position, previous=previous, room=self.grown(overflowed),
                             history_dtype=previous.history.dtype)

    def _shift(self, position):
        return position + jnp.asarray(self.offset, position.dtype)

    def needs_rebuild(self, position, pairs: PairList, walls: Walls | None) -> jnp.ndarray:
        """True when some disk moved more than skin / 2 since the last rebuild, or (with a
        disk–wall list) a wall plane stands more than skin / 2 from its list's."""
        if self.mode == "all_pairs":
            return jnp.zeros((), bool)
        if self.mode == "always":
            return jnp.ones((), bool)
        moved_sq = jnp.sum((position - pairs.reference_position) ** 2, axis=-1)
        needs = jnp.max(moved_sq) > (0.5 * self.skin) ** 2
        if pairs.wall_list.capacity:
            needs = needs | walls_moved(pairs.wall_list, _given(walls), self.skin)
        return needs

    def rebuild(self, position, pairs: PairList, walls: Walls | None, *,
                friction: bool = True) -> PairList:
        """Rebuild now (inside ``jit``), carrying the history over by pair key; ``walls``
        (the walls now) rebuild the disk–wall list, if the list has one."""
        if self.mode == "all_pairs":
            return pairs
        n = position.shape[0]
        nbrs = pairs.neighbors.update(self._shift(position))
        candidates = canonical_pairs(nbrs.idx, n)
        keep, count = within_reach(candidates, position, pairs.radius, self.skin)
        idx = compact_pairs(candidates, keep, n, pairs.capacity)
        history = (remap_history(pairs.idx, pairs.history, idx, n) if friction
                   else pairs.history)
        fan_in, most = fan_in_table(idx, n, pairs.fan_in.shape[-1])
        overflow = (pairs.overflow | (nbrs.did_buffer_overflow != 0) | (count > pairs.capacity)
                    | (most > pairs.fan_in.shape[-1]))
        wall_list = pairs.wall_list
        if wall_list.capacity:
            wall_list, cut = build_wall_list(position, pairs.radius, _given(walls), self.skin,
                                             wall_list.capacity, wall_list.needed)
            overflow = overflow | cut
        return PairList(idx=idx, history=history, reference_position=position,
                        overflow=overflow, rebuilds=pairs.rebuilds + 1, radius=pairs.radius,
                        needed=jnp.maximum(pairs.needed, count), fan_in=fan_in,
                        wall_list=wall_list, neighbors=nbrs)

    def update_batch(self, position, pairs: PairList, walls: Walls | None, *,
                     friction: bool = True) -> PairList:
        """:meth:`update` for a stacked batch, with one rebuild decision for all members.

        Under plain ``vmap`` the rebuild ``lax.cond`` becomes a select that rebuilds every
        member at every call; here the cond stays a branch: the whole batch rebuilds when
        any member needs it, and otherwise nothing is rebuilt.
        """
        if self.mode == "all_pairs":
            return pairs
        needs = jnp.any(jax.vmap(self.needs_rebuild)(position, pairs, walls))
        rebuild = jax.vmap(lambda x, p, w: self.rebuild(x, p, w, friction=friction))
        return jax.lax.cond(needs, lambda p: rebuild(position, p, walls), lambda p: p, pairs)

    def update(self, position, pairs: PairList, walls: Walls | None, *,
               friction: bool = True) -> PairList:
        """Rebuild if needed (``lax.cond``), else return ``pairs`` unchanged.

        Args:
          position: (N, 2) positions now.
          pairs: the list.
          walls: the walls now (None only for a list without a disk–wall list).
          friction: carry the tangential histories over at a rebuild.
        """
        if self.mode == "all_pairs":
            return pairs
        return jax.lax.cond(
            self.needs_rebuild(position, pairs, walls),
            lambda p: self.rebuild(position, p, walls, friction=friction),
            lambda p: p,
            pairs,
        )


# ``allocate`` runs on the host, outside ``jit``: these programs (sorts, gathers, and the
# reach test that the rebuild inside ``jit`` also compiles) run compiled, one program per
# shape, instead of op by op, where every op compiles on its own for each shape (a cold
# ensemble of 10 x 256 disks spent about 16 s of 26 s so). ``allocate_batch`` sizes the
# members first, so that each program sees one shape.
_canonical_compiled = jit(canonical_pairs, static_argnums=(1,))
_compact_compiled = jit(compact_pairs, static_argnums=(2, 3))
_within_reach_compiled = jit(within_reach)
_remap_compiled = jit(remap_history, static_argnums=(3,))
_fan_in_compiled = jit(fan_in_table, static_argnums=(1, 2))


def _given(walls):
    """``walls``, which a list with a disk–wall list needs at every update."""
    if walls is None:
        raise ValueError("this pair list has a disk-wall list: pass the walls now to its "
                         "update (PairListFns.update(position, pairs, walls))")
    return walls
