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
from jaxgran.protocol.drive import start_members


def checkpoint(members) -> dict:
    """The complete in-flight state as numpy arrays, one per leaf (``leaf000``, ...)."""
    leaves = jax.tree_util.tree_leaves(members)
    return {f"leaf{i:03d}": np.asarray(x) for i, x in enumerate(leaves)}


def restore_members(r, saved: dict, header: dict):
    """The members of a checkpoint, put back onto a template of the same tree structure
    (pair lists of the saved capacities), so the run continues exactly."""
    if not saved:
        raise ConfigError("the results file has no checkpoint to resume from")
    names = sorted(k for k in saved if k.startswith("leaf"))
    if not names:
        raise ConfigError("the results file's checkpoint was written by an older jaxgran "
                          "(per-cycle format); rerun into a new --out folder")
    template = start_members(r.model, r.relaxation, r.protocol, r.protocol_params, r.system,
                             r.state, 0, **header.get("checkpoint", {}))
    leaves, treedef = jax.tree_util.tree_flatten(template)
    tables = _fan_in_leaves(template)
    # A checkpoint written before the pair lists carried their fan-in tables (2026-12-23)
    # lacks those leaves; they are a function of the saved pair indices, rebuilt below.
    without_tables = len(names) == len(leaves) - len(tables)
    if len(leaves) != len(names) and not without_tables:
        raise ConfigError(f"the checkpoint holds {len(names)} arrays, this configuration "
                          f"needs {len(leaves)}: it was written by another jaxgran version")
    saved_of = _saved_names(names, len(leaves), tables if without_tables else ())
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
    return members


def _fan_in_leaves(members) -> tuple:
    """Leaf numbers of the members' fan-in tables (found by field name: two lists may
    share one table object)."""
    paths = jax.tree_util.tree_flatten_with_path(members)[0]
    return tuple(k for k, (path, _) in enumerate(paths)
                 if getattr(path[-1], "name", None) == "fan_in")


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
    stacked = r.pair_fns.allocate_batch(both.position, radius=both.pairs.radius, room=room,
                                        history_dtype=both.pairs.history.dtype)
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
