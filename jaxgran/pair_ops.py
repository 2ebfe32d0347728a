"""Pure functions over half pair lists: pair keys, the canonical order, the reach test,
compaction into slots, the fan-in table and the history remap by key.

They work inside ``jit`` (the rebuild of :class:`jaxgran.neighbors.PairListFns`) and,
compiled, in its host-side allocation. See :mod:`jaxgran.neighbors` for the design.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def pair_keys(idx: jnp.ndarray, num_particles: int) -> jnp.ndarray:
    """Key ``i * N + j`` of each slot; empty slots get the largest key of their dtype."""
    i, j = idx[0], idx[1]
    valid = i < num_particles
    dtype = jnp.int64 if idx.dtype == jnp.int64 else jnp.int32
    key = i.astype(dtype) * num_particles + j.astype(dtype)
    return jnp.where(valid, key, jnp.iinfo(dtype).max)


def fan_in_table(idx: jnp.ndarray, num_particles: int, width: int):
    """The fan-in table of a pair list and the most ends any disk has.

    The 2C pair ends are the first ends (slot s, the first disk) followed by the second
    ends (slot C + s). Row i of the table lists the ends of disk i in that order, which is
    the order a segment sum over ``concatenate([first, second])`` adds them in; entries past
    the disk's count hold 2C (a zero row the kernel appends). A disk with more than
    ``width`` ends is cut: the caller flags the overflow from the returned count.

    Returns:
      ``(table, most)``: (N, width) int32 and () int32.
    """
    n, c = num_particles, idx.shape[1]
    valid = idx[0] < n
    segment = jnp.concatenate([jnp.where(valid, idx[0], n), jnp.where(valid, idx[1], n)])
    order = jnp.argsort(segment, stable=True)
    sorted_segment = segment[order]
    disks = jnp.arange(n, dtype=segment.dtype)
    start = jnp.searchsorted(sorted_segment, disks, side="left")
    count = jnp.searchsorted(sorted_segment, disks, side="right") - start
    k = jnp.arange(width)
    position = jnp.clip(start[:, None] + k[None, :], 0, 2 * c - 1)
    table = jnp.where(k[None, :] < count[:, None], order[position], 2 * c)
    return table.astype(jnp.int32), jnp.max(count, initial=0).astype(jnp.int32)


def fan_in_width(most: int) -> int:
    """Width of a fan-in table allocated for disks with up to ``most`` ends: a fifth more,
    at least two more (each column costs every evaluation a gather)."""
    return max(int(np.ceil(1.2 * most)), most + 2)


def most_ends(idx, num_particles: int) -> int:
    """The most pair ends any disk has in ``idx`` (host side; a stacked batch: over all)."""
    idx = np.asarray(idx).reshape(-1, 2, np.asarray(idx).shape[-1])
    most = 0
    for one in idx:
        ends = one[one < num_particles]
        if ends.size:
            most = max(most, int(np.bincount(ends, minlength=num_particles).max()))
    return most


def remap_history(old_idx, old_history, new_idx, num_particles: int) -> jnp.ndarray:
    """History of each pair of ``new_idx`` looked up by pair key in ``(old_idx, old_history)``.

    Pairs absent from the old list start at zero (a new contact has no history).
    Capacities of the old and new list may differ (a reallocation).
    """
    old_key = pair_keys(old_idx, num_particles)
    new_key = pair_keys(new_idx, num_particles)
    order = jnp.argsort(old_key)
    sorted_key = old_key[order]
    pos = jnp.clip(jnp.searchsorted(sorted_key, new_key), 0, old_key.shape[0] - 1)
    found = (sorted_key[pos] == new_key) & (new_idx[0] < num_particles)
    return jnp.where(found, old_history[order[pos]], jnp.zeros((), old_history.dtype))


def canonical_pairs(idx: jnp.ndarray, num_particles: int) -> jnp.ndarray:
    """Order each pair (min, max), mark empty slots with N and sort slots by pair key.

    Sorting makes the order in which contacts are summed independent of the rebuild
    schedule: a list built now, one built earlier with extra non-touching pairs (which add
    exact zeros) and the all-pairs list sum the same contacts in the same order, so their
    trajectories agree to the last bit, not only to round-off.
    """
    i = jnp.minimum(idx[0], idx[1])
    j = jnp.maximum(idx[0], idx[1])
    valid = (idx[0] < num_particles) & (idx[1] < num_particles)
    pairs = jnp.stack([jnp.where(valid, i, num_particles), jnp.where(valid, j, num_particles)])
    return pairs[:, jnp.argsort(pair_keys(pairs, num_particles))]


def within_reach(candidates, position, radius, skin):
    """Mask of the candidate slots whose centres lie within ``R_i + R_j + skin``, and
    how many."""
    n = position.shape[0]
    valid = candidates[0] < n
    i = jnp.where(valid, candidates[0], 0)
    j = jnp.where(valid, candidates[1], 0)
    r = position[i] - position[j]
    reach = radius[i] + radius[j] + skin
    keep = valid & (jnp.sum(r * r, axis=-1) < reach * reach)
    return keep, jnp.sum(keep).astype(jnp.int32)


def compact_pairs(candidates, keep, num_particles: int, slots: int):
    """The candidates marked ``keep``, in key order, in ``slots`` slots (empties hold N);
    those past ``slots`` are cut (the caller flags the overflow)."""
    order = jnp.argsort(~keep, stable=True)  # kept slots first, each group in key order
    idx = jnp.where(keep[None, :], candidates, num_particles)[:, order]
    if idx.shape[1] < slots:
        pad = jnp.full((2, slots - idx.shape[1]), num_particles, idx.dtype)
        idx = jnp.concatenate([idx, pad], axis=1)
    return idx[:, :slots]
