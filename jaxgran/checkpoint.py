"""The in-flight checkpoint of a training run: every leaf of the members as a numpy array
(written into the results file), and the members put back from it, with pair lists of the
saved buffers, so that a resumed run continues bit for bit."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.pytrees import replace
from jaxgran.errors import ConfigError
from jaxgran.neighbors import Capacity, PairListFns
from jaxgran.pair_ops import fan_in_table, fan_in_width, most_ends
from jaxgran.wall_list import build_wall_list
from jaxgran.protocol.drive import start_members


def checkpoint(members) -> dict:
    """The complete in-flight state as numpy arrays, one per leaf (``leaf000``, ...)."""
    leaves = jax.tree_util.tree_leaves(members)
    return {f"leaf{i:03d}": np.asarray(x) for i, x in enumerate(leaves)}


def restore_members(r, saved: dict, header: dict):
    """The members of a checkpoint, put back onto a template of the same tree structure
    (pair lists of the saved capacities), so the run continues exactly."""
    if not saved:
        if header.get("compacted"):
            raise ConfigError("the results file is a compacted copy (`jaxgran compact`), "
                              "which holds no checkpoint: resume from the file it was made "
                              "from, or run into a new --out folder")
        raise ConfigError("the results file has no checkpoint to resume from")
    names = sorted(k for k in saved if k.startswith("leaf"))
    if not names:
        raise ConfigError("the results file's checkpoint was written by an older jaxgran "
                          "(per-cycle format); rerun into a new --out folder")
    template = start_members(r.model, r.relaxation, r.protocol, r.protocol_params, r.system,
                             r.state, 0, **header.get("checkpoint", {}))
    leaves, treedef = jax.tree_util.tree_flatten(template)
    tables, wall_lists = _field_leaves(template, "fan_in"), _field_leaves(template, "wall_list")
    # A checkpoint written before the pair lists carried their fan-in tables (2026-12-23)
    # or their disk-wall lists (2026-12-24) lacks those leaves; both are rebuilt below, the
    # tables from the saved pair indices, the disk-wall lists at the saved positions of the
    # last rebuild.
    missing = {len(leaves): (), len(leaves) - len(wall_lists): wall_lists,
               len(leaves) - len(wall_lists) - len(tables): tables + wall_lists}
    if len(names) not in missing:
        raise ConfigError(f"the checkpoint holds {len(names)} arrays, this configuration "
                          f"needs {len(leaves)}: it was written by another jaxgran version")
    without_tables = bool(set(tables) & set(missing[len(names)]))
    without_walls = bool(set(wall_lists) & set(missing[len(names)]))
    saved_of = _saved_names(names, len(leaves), missing[len(names)])
    pairs = template.loop.state.pairs
    n = pairs.fan_in.shape[-2]
    if without_tables:
        width = fan_in_width(max(most_ends(saved[saved_of[_leaf_of(template, p.idx)]], n)
                                 for p in (pairs, template.base_state.pairs)))
    else:
        width = saved[saved_of[_leaf_of(template, pairs.fan_in)]].shape[-1]
    room = dataclasses.replace(
        PairListFns.capacity(pairs),
        pairs=saved[saved_of[_leaf_of(template, pairs.idx)]].shape[-1],
        candidates=saved[saved_of[_leaf_of(template, pairs.neighbors.idx)]].shape[-1],
        fan_in=width)
    if not without_walls and pairs.wall_list.capacity:
        room = dataclasses.replace(room, walls=saved[saved_of[_leaf_of(
            template, pairs.wall_list.slots)]].shape[-1])
    template = _with_capacity(r, template, room)
    leaves, treedef = jax.tree_util.tree_flatten(template)
    restored = []
    for number, leaf in enumerate(leaves):
        name = saved_of.get(number)
        if name is None:  # a fan-in table, filled in from its indices below
            restored.append(leaf)
            continue
        value = saved[name]
        if value.shape != leaf.shape:
            raise ConfigError(f"checkpoint array {name} has shape {value.shape}, this "
                              f"configuration gives {leaf.shape}: not the same run")
        restored.append(jnp.asarray(value, leaf.dtype))
    members = jax.tree_util.tree_unflatten(treedef, restored)
    if without_tables:
        members = replace(members, loop=replace(members.loop, state=replace(
            members.loop.state, pairs=_with_tables(members.loop.state.pairs, width))),
            base_state=replace(members.base_state,
                               pairs=_with_tables(members.base_state.pairs, width)))
    if without_walls and pairs.wall_list.capacity:
        skin = r.pair_fns.skin
        members = replace(members, loop=replace(members.loop, state=replace(
            members.loop.state, pairs=_with_wall_lists(members.loop.state.pairs,
                                                       members.system.walls, skin))),
            base_state=replace(members.base_state, pairs=_with_wall_lists(
                members.base_state.pairs, members.base_system.walls, skin)))
    return members


def _field_leaves(members, field: str) -> tuple:
    """Leaf numbers of the members' leaves at or under the field ``field`` (found by name:
    two lists may share one table object)."""
    paths = jax.tree_util.tree_flatten_with_path(members)[0]
    return tuple(k for k, (path, _) in enumerate(paths)
                 if field in (getattr(key, "name", None) for key in path[-2:]))


def _with_wall_lists(pairs, walls, skin):
    """A stacked list with its disk-wall lists built at the positions of its last rebuild
    against the walls now: an entry off such a list has a gap of at least the skin there,
    and until the next rebuild its disk moves at most skin / 2 from there and the walls
    at most skin / 2 from now, so it cannot touch. More entries than slots sets the
    overflow flag, which the driver answers by regrowing."""
    capacity = pairs.wall_list.capacity
    built, cut = jax.vmap(lambda x, r, w: build_wall_list(x, r, w, skin, capacity))(
        pairs.reference_position, pairs.radius, walls)
    return replace(pairs, wall_list=built, overflow=pairs.overflow | cut)


def _saved_names(names, count: int, missing) -> dict:
    """Leaf number -> saved array name, the leaves ``missing`` skipped."""
    skipped = set(missing)
    numbers = [k for k in range(count) if k not in skipped]
    return dict(zip(numbers, names))


def _with_tables(pairs, width: int):
    """A stacked list with its fan-in tables computed from its indices."""
    n = pairs.fan_in.shape[-2]
    tables, _ = jax.vmap(lambda idx: fan_in_table(idx, n, width))(pairs.idx)
    return replace(pairs, fan_in=tables)


def _leaf_of(members, target) -> int:
    """Index of the leaf ``target`` among the members' leaves (a buffer whose size the
    checkpoint fixes)."""
    for i, leaf in enumerate(jax.tree_util.tree_leaves(members)):
        if leaf is target:
            return i
    raise RuntimeError("pair-list buffer not found among the members' leaves")


def _with_capacity(r, members, room: Capacity):
    """``members`` whose pair lists (both of them) have exactly the buffers ``room``."""
    size = members.phase.shape[0]
    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]),
                                  members.loop.state, members.base_state)
    walls = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]),
                                   members.system.walls, members.base_system.walls)
    stacked = r.pair_fns.allocate_batch(
        both.position, walls=walls if room.walls else None, radius=both.pairs.radius,
        room=room, history_dtype=both.pairs.history.dtype)
    if PairListFns.capacity(stacked) != room:
        raise ConfigError(f"cannot rebuild pair lists with the checkpoint's buffers {room} "
                          f"(got {PairListFns.capacity(stacked)})")
    capacity = room.pairs
    n = members.loop.state.position.shape[1]
    turns = members.turns
    return replace(
        members,
        loop=replace(members.loop, state=replace(
            members.loop.state, pairs=jax.tree_util.tree_map(lambda a: a[:size], stacked))),
        base_state=replace(members.base_state, pairs=jax.tree_util.tree_map(
            lambda a: a[size:], stacked)),
        turns=replace(turns, idx=jnp.full(turns.idx.shape[:-1] + (capacity,), n,
                                          turns.idx.dtype)))


__all__ = ["checkpoint", "restore_members"]
