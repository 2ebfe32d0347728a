"""jax-md's neighbour lists as the pair lists use them: cached closures per geometry (so
lists of one geometry share one tree structure) and allocation at one buffer size for a
batch. Host side, outside ``jit``."""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
from jax_md import partition, space


def lists_at_one_capacity(fns, positions, box, capacity_multiplier: float,
                          candidates: int = 0, cells: int = 0) -> list:
    """jax-md lists of ``positions`` (already shifted into the cell-list box), all with one
    buffer size that none overflows and at least ``candidates`` / ``cells``."""
    lists = [shared_cell_list(fns.allocate(x), box, capacity_multiplier) for x in positions]
    capacity = max([candidates] + [nbrs.max_occupancy for nbrs in lists])
    cell_capacity = None
    if lists[0].cell_list_capacity is not None:
        cell_capacity = max([cells] + [nbrs.cell_list_capacity for nbrs in lists])
    while True:
        lists = [nbrs if (not nbrs.did_buffer_overflow and nbrs.max_occupancy == capacity
                          and nbrs.cell_list_capacity == cell_capacity)
                 else resize(nbrs, capacity, cell_capacity, x)
                 for nbrs, x in zip(lists, positions)]
        code = 0
        for nbrs in lists:
            if nbrs.did_buffer_overflow:
                code |= int(nbrs.error.code)
        if not code:
            return lists
        if code & partition.PEC.NEIGHBOR_LIST_OVERFLOW:
            capacity = 2 * capacity
        if cell_capacity is not None and code & partition.PEC.CELL_LIST_OVERFLOW:
            cell_capacity = 2 * cell_capacity


@functools.lru_cache(maxsize=None)
def neighbor_fns(box: tuple, cutoff: float, capacity_multiplier: float):
    """jax-md list functions, one set per geometry.

    Cached because jax-md's lists carry these closures as static fields: the same closures
    give the same tree structure, so lists of one geometry stack under ``vmap`` and a
    reallocation to an already-seen capacity reuses the compiled program.
    dr_threshold = 0 makes jax-md's update rebuild unconditionally: the rebuild decision is
    ours, so it can be taken once for a whole batch (issue 4).
    """
    return partition.neighbor_list(
        space.free()[0],
        jnp.asarray(box),
        cutoff,
        dr_threshold=0.0,
        capacity_multiplier=capacity_multiplier,
        format=partition.OrderedSparse,
    )


@functools.lru_cache(maxsize=None)
def cell_list_fns(box: tuple, cell_size: float, capacity_multiplier: float):
    return partition.cell_list(jnp.asarray(box), cell_size, capacity_multiplier)


def shared_cell_list(nbrs, box, capacity_multiplier):
    """Swap the cell-list closures jax-md made at allocation for a cached, equal set
    (same reason as :func:`neighbor_fns`)."""
    if nbrs.cell_list_fn is None:
        return nbrs
    fns = cell_list_fns(tuple(float(x) for x in box), float(nbrs.cell_size),
                         float(capacity_multiplier))
    return dataclasses.replace(nbrs, cell_list_fn=fns)


def resize(nbrs, capacity: int, cell_capacity, position):
    """Rebuild a jax-md list with the given static capacities (host side)."""
    grown = dataclasses.replace(nbrs, max_occupancy=capacity, cell_list_capacity=cell_capacity,
                                error=partition.PartitionError(jnp.zeros((), jnp.uint8)))
    return grown.update(position)


__all__ = ["cell_list_fns", "lists_at_one_capacity", "neighbor_fns", "resize",
           "shared_cell_list"]
