"""The host loop of the in-flight driver: compile, run a chunk, reallocate and replay,
read the members' buffers, turn errors into exceptions.

Everything on the device is :mod:`jaxgran.protocol.inflight`; this module only moves
chunks along. A chunk whose pair list overflowed is redone from its input with larger
lists (:func:`jaxgran.engine.with_room`), which gives the same numbers as a run with ample
buffers. After each chunk the caller's ``on_chunk`` sees the members and what they
recorded (the place to checkpoint: the members are the complete state of the run, so a
run resumed from them continues bit for bit).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from jaxgran.compiler import jit
from jaxgran import status as st
from jaxgran.pytrees import replace
from jaxgran.engine import with_room
from jaxgran.neighbors import PairList, PairListFns
from jaxgran.protocol import ahead
from jaxgran.protocol.inflight import Chunk, run_chunk, run_chunk_each
from jaxgran.protocol.member import IDLE, Member, init_member
from jaxgran.protocol.seam import NO_ERROR, NON_FINITE
from jaxgran.relax import method

ROW_CAPACITY = 256
TURN_CAPACITY = 4
CHUNK_ITERATIONS = 4000


#: Platforms whose ensembles run their members in turn through each chunk
#: (:func:`~jaxgran.protocol.inflight.run_chunk_each`) rather than as one batch. On a CPU a
#: member alone keeps its arrays in the core's cache and no member is evaluated idle: 10 x
#: 256 disks on two cores, damped regime, a cold cycle 1 in 15.0 and 20.9 s in turn
#: against 24.2 and 30.0 s as a batch, and 10 x 1024 87 s against 99 s (docs/performance.md,
#: section 2b). An accelerator wants the batch: one member is too small to fill it.
IN_TURN_PLATFORMS = ("cpu",)


def in_turn(members: Member | None = None) -> bool:
    """Whether ``members`` (None: members on the default backend) run in turn through a
    chunk (their devices' platform is one of :data:`IN_TURN_PLATFORMS`); otherwise as one
    batch, which shrinks as members finish."""
    devices = getattr(getattr(members, "phase", None), "sharding", None)
    platforms = {d.platform for d in devices.device_set} if devices is not None else \
        {jax.default_backend()}
    return platforms <= set(IN_TURN_PLATFORMS)


def _chunk(model, pair_fns, relax_config, protocol, each: bool, shrinks: bool):
    """The chunk function: the members in turn (``each``), or as one batch whose chunks
    end when a member finishes if the batch ``shrinks`` (and run on otherwise)."""
    relaxer = method(model, relax_config)
    if each:
        return functools.partial(run_chunk_each, model, pair_fns, relaxer, protocol)
    return functools.partial(run_chunk, model, pair_fns, relaxer, protocol,
                             end_at_finish=shrinks)


@functools.lru_cache(maxsize=None)
def _compiled_chunk(model, pair_fns, relax_config, protocol, each=False,
                    shrinks=True) -> ahead.ChunkPrograms:
    run = _chunk(model, pair_fns, relax_config, protocol, each, shrinks)
    return ahead.ChunkPrograms(jit(run), jit(_on_rows(run)) if shrinks else None)


@functools.lru_cache(maxsize=None)
def _sharded_chunk(model, pair_fns, relax_config, protocol, mesh, each=False,
                   shrinks=True) -> ahead.ChunkPrograms:
    """The chunk of an ensemble spread over ``mesh``: every device runs its own
    ``while_loop`` (or its own members in turn) over its own members (``shard_map``), so
    the loop's batch-wide tests (whether to rebuild, whether any member needs the
    protocol's rarer work, whether the chunk goes on) are each device's own, with no
    cross-device reduction per iteration. None of them changes what a member computes
    (:mod:`jaxgran.protocol.inflight`); a device whose members stop early waits at the
    chunk's end."""
    run = _chunk(model, pair_fns, relax_config, protocol, each, shrinks)
    spec = PartitionSpec(mesh.axis_names)
    local = jax.shard_map(lambda p, m, steps: run(p, m, steps).members, mesh=mesh,
                          in_specs=(spec, spec, PartitionSpec()), out_specs=spec,
                          check_vma=False)

    def whole(p, m, steps):  # each device counts its own iterations; the host reads only
        return Chunk(members=local(p, m, steps), iteration=jnp.zeros((), jnp.int32))

    sharding = NamedSharding(mesh, spec)
    return ahead.ChunkPrograms(jit(whole), jit(_on_rows(whole, sharding)) if shrinks else None,
                               sharding)


def _on_rows(run, sharding=None):
    """``run`` on rows ``keep`` of the params and members only (in one program with the
    chunk: no gather or scatter of the member trees of its own); the other members come
    back as they went in, their row and turn buffers emptied (they recorded nothing), and
    split over the devices of ``sharding`` as they came if given."""
    def on_rows(params, members, keep, steps):
        chunk = run(_take_rows(params, keep), _take_rows(members, keep), steps)
        out = _put_rows(members, keep, chunk.members)
        if sharding is not None:
            out = jax.lax.with_sharding_constraint(out, sharding)
        return replace(chunk, members=out)
    return on_rows


def _take_rows(tree, keep):
    return jax.tree_util.tree_map(lambda a: a[keep], tree)


def _put_rows(members, keep, sub):
    merged = jax.tree_util.tree_map(lambda a, b: a.at[keep].set(b), members, sub)
    out = jnp.ones(members.phase.shape[0], bool).at[keep].set(False)
    return replace(merged, row_count=jnp.where(out, 0, merged.row_count),
                   turn_count=jnp.where(out, 0, merged.turn_count))


@functools.lru_cache(maxsize=None)
def _compiled_start(model, relax_config, protocol, rows, turns):
    relaxer = method(model, relax_config)
    return jit(jax.vmap(lambda p, sy, s, c: init_member(
    model, relaxer, protocol, p, sy, s, c, rows=rows, turns=turns)))


def start_members(model, relax_config, protocol, params, system, state, first_cycle, *,
                  rows: int = ROW_CAPACITY, turns: int = TURN_CAPACITY) -> Member:
    """Stacked members ready to run from ``system, state`` (see ``init_member``)."""
    size = state.position.shape[0]
    cycles = jnp.broadcast_to(jnp.asarray(first_cycle, jnp.int32), (size,))
    return _compiled_start(model, relax_config, protocol, int(rows), int(turns))(
        params, system, state, cycles)


@dataclasses.dataclass
class ChunkRecord:
    """What the members recorded in one chunk (host arrays).

    Attributes:
      rows: dict of arrays with a leading row axis (the :class:`~jaxgran.protocol.member.Row`
        fields plus ``member``), each member's rows in order; ``cycle`` is the cycle n
        counted from 1, as the seed's A_n (the protocol clock's 0-based cycle + 1).
      turns: list of ``(member, cycle, leg, contact_keys, position, lo, hi)``, ``cycle``
        from 1 as in the rows.
    """

    rows: dict
    turns: list


def read_chunk(members: Member, radius) -> ChunkRecord:
    """The rows and turning points the members wrote in their last chunk."""
    counts = np.asarray(members.row_count)
    fields = {f.name: np.asarray(getattr(members.rows, f.name))
              for f in dataclasses.fields(members.rows)}
    rows = {name: np.concatenate([v[k, :counts[k]] for k in range(counts.size)])
            for name, v in fields.items()}
    rows["member"] = np.repeat(np.arange(counts.size), counts)
    rows["cycle"] = rows["cycle"] + 1  # from here on, n = 1, 2, ... (the results file's)
    turns = []
    t = members.turns
    cycle, leg, pos, lo, hi, idx = (np.asarray(a) for a in (t.cycle, t.leg, t.position, t.lo,
                                                          t.hi, t.idx))
    for k, count in enumerate(np.asarray(members.turn_count)):
        for i in range(int(count)):
            turns.append((k, int(cycle[k, i]) + 1, int(leg[k, i]),
                          contact_keys(pos[k, i], radius[k], idx[k, i]), pos[k, i], lo[k, i],
                          hi[k, i]))
    return ChunkRecord(rows=rows, turns=turns)


def contact_keys(position, radius, idx) -> np.ndarray:
    """Sorted pair keys i * N + j of the disk–disk contacts of one configuration."""
    n = position.shape[0]
    i, j = idx
    valid = i < n
    i, j = i[valid], j[valid]
    gap = np.linalg.norm(position[i] - position[j], axis=1) - radius[i] - radius[j]
    touching = gap < 0
    return np.sort(i[touching].astype(np.int64) * n + j[touching])


def _overflowed(chunk) -> bool:
    m = chunk.members
    return bool(np.any(np.asarray(m.loop.state.pairs.overflow))
                or np.any(np.asarray(m.base_state.pairs.overflow)))


def regrow_members(pair_fns: PairListFns, members: Member, overflowed: Member) -> Member:
    """``members`` with lists doubled in whichever buffer overflowed in ``overflowed``
    (histories carried over by pair key); both of a member's lists share one capacity. A
    sharded ensemble stays split over its devices as it was."""
    room = pair_fns.grown(overflowed.loop.state.pairs, overflowed.base_state.pairs)
    size = members.phase.shape[0]
    states = [members.loop.state, members.base_state]
    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), *states)
    stacked = pair_fns.allocate_batch(both.position, previous=both.pairs, room=room,
                                      history_dtype=both.pairs.history.dtype)
    loop_pairs = jax.tree_util.tree_map(lambda a: a[:size], stacked)
    base_pairs = jax.tree_util.tree_map(lambda a: a[size:], stacked)
    n = members.loop.state.position.shape[1]
    turns = members.turns
    idx = jnp.full(turns.idx.shape[:-1] + (loop_pairs.idx.shape[-1],), n, turns.idx.dtype)
    grown = replace(members,
                    loop=replace(members.loop, state=replace(members.loop.state,
                                                             pairs=loop_pairs)),
                    base_state=replace(members.base_state, pairs=base_pairs),
                    turns=replace(turns, idx=idx))
    return jax.device_put(grown, members.phase.sharding) if _spread(members) else grown


def drive(model, pair_fns, relax_config, protocol, params, members: Member, *,
          chunk_iterations: int = CHUNK_ITERATIONS, on_chunk=None) -> Member:
    """Run the members until every one is idle.

    On a CPU (:data:`IN_TURN_PLATFORMS`) each device runs its members in turn through
    every chunk (:func:`~jaxgran.protocol.inflight.run_chunk_each`): a finished member
    costs nothing, and there is no batch to shrink. Elsewhere the members run as one
    batch, and members that have finished (idle, and their protocol will not wake them)
    leave it: each chunk runs on the members still going, padded with finished ones to the
    next power of two (at most the ensemble's size), so a long run does not pay full-batch
    force evaluations for its slowest member's tail and compiles at most a few batch
    sizes (the smaller ones ahead, in a background thread: :mod:`jaxgran.protocol.ahead`).
    An ensemble spread over several devices shrinks the same way, the same power of two
    on every device, with the going members shared out evenly (:func:`running_batch`).
    Which members run is a function of the members alone, so a run resumed from a
    checkpoint (always of every member) takes the same batches.

    Args:
      model, pair_fns, relax_config: contact law, pair lists, relaxation method.
      protocol: a protocol of :mod:`jaxgran.protocol.seam`; ``params`` its stacked leaves.
      members: from :func:`start_members` (or a checkpoint of them).
      chunk_iterations: iterations per compiled chunk (progress and checkpoints happen
        between chunks; the physics does not depend on it).
      on_chunk: ``on_chunk(members, record)`` after every chunk (:class:`ChunkRecord`),
        with every member (those that sat out the chunk recorded nothing in it).

    Returns:
      The members at the end.

    Raises:
      NonFiniteError: a relaxation produced a NaN or infinity (after ``on_chunk`` has
        seen the chunk, so the finished work can be saved).
      Exception: a protocol's own error (``protocol.error``).
    """
    each = in_turn(members)
    # a batch that never shrinks need not end its chunks when a member finishes
    shrinks = not each and bool(ahead.batch_sizes(members.phase.shape[0],
                                                  _device_count(members), ahead.disks(members)))
    if _spread(members):
        fn = _sharded_chunk(model, pair_fns, relax_config, protocol,
                            members.phase.sharding.mesh, each, shrinks)
    else:
        fn = _compiled_chunk(model, pair_fns, relax_config, protocol, each, shrinks)
    try:
        return _drive(fn, protocol, pair_fns, relax_config, params, members,
                      jnp.asarray(chunk_iterations, jnp.int32), on_chunk, shrinks)
    finally:
        fn.cancel_pending()


def _drive(fn, protocol, pair_fns, relax_config, params, members, steps, on_chunk, shrinks):
    radius = np.asarray(members.system.particles.radius)
    while True:
        keep = None
        if shrinks:
            going = going_members(protocol, params, members)
            if not going.all():  # the tail has begun: the smaller batches compile from now on
                fn.compile_ahead(params, members, steps)
            keep = running_batch(protocol, params, members, going)
        # an overflow regrows every member's lists (one capacity for the batch)
        chunk = with_room(lambda m: fn(params, m, keep, steps), members,
                          overflowed=_overflowed,
                          regrow=lambda m, c: regrow_members(pair_fns, m, c.members),
                          what="the training run")
        members = chunk.members
        record = read_chunk(members, radius)  # the members left out recorded nothing
        if on_chunk is not None:
            on_chunk(members, record)
        _raise_errors(protocol, params, members, relax_config)
        if not np.any(np.asarray(members.phase) != IDLE):
            return members


def going_members(protocol, params, members: Member) -> np.ndarray:
    """(B,) whether each member is still going: not idle, or idle with a protocol that
    wakes it (and no error)."""
    wakes = np.asarray(jax.vmap(protocol.active)(params, members.pstate))
    return (np.asarray(members.phase) != IDLE) | (wakes & (np.asarray(members.error)
                                                           == NO_ERROR))


def running_batch(protocol, params, members: Member, going=None):
    """The members the next chunk runs (indices), or None for all of them.

    Those still going (:func:`going_members`, or ``going`` if given) and, to make a
    power of two (capped at the ensemble's size), the first finished ones; sorted.
    Members of fewer than :data:`jaxgran.protocol.ahead.SHRINK_MIN_DISKS` disks run whole. An
    ensemble spread over D devices runs D blocks of a power of two each (capped at its
    members per device): the going members dealt round the blocks in turn, so no device
    holds more than one more of them than another, each block padded with finished ones.
    None when that is every member."""
    if going is None:
        going = going_members(protocol, params, members)
    size = going.shape[0]
    blocks = _device_count(members)
    count = int(going.sum())
    per_block = -(-count // blocks)
    # the narrowest block width a batch size of ``batch_sizes`` offers (or every member)
    sizes = ahead.batch_sizes(size, blocks, ahead.disks(members))
    width = min([k // blocks for k in sizes if k // blocks >= per_block] + [size // blocks])
    if count == 0 or width * blocks == size:
        return None
    on, done = np.flatnonzero(going), list(np.flatnonzero(~going))
    keep = []
    for b in range(blocks):
        block = list(on[b::blocks])
        keep += block + [done.pop(0) for _ in range(width - len(block))]
    return np.asarray(keep) if blocks > 1 else np.sort(keep)


def _spread(members: Member) -> bool:
    """Whether the members lie on several devices."""
    return _device_count(members) > 1


def _device_count(members: Member) -> int:
    sharding = getattr(members.phase, "sharding", None)
    return 1 if sharding is None else len(sharding.device_set)


def _raise_errors(protocol, params, members: Member, relax_config):
    errors = np.asarray(members.error)
    bad = np.flatnonzero(errors != NO_ERROR)
    if not bad.size:
        return
    k = int(bad[0])
    pick = lambda tree: jax.tree_util.tree_map(lambda a: np.asarray(a)[k], tree)  # noqa: E731
    pstate, last = pick(members.pstate), pick(members.last)
    if errors[k] == NON_FINITE:
        dt = getattr(relax_config, "dt_max", getattr(relax_config, "dt", np.nan))
        where = (f"state of member {k} in cycle {int(getattr(pstate, 'cycle', -1)) + 1}, "
                 f"leg {int(getattr(pstate, 'leg', -1))}")
        raise st.NonFiniteError(st.non_finite_message(where, int(last.iterations),
                                                      float("nan"), float(dt)))
    raise protocol.error(int(errors[k]), k, pick(params), pstate, last)


def member_states(members: Member):
    """The last accepted ``(system, state)`` of every member (stacked)."""
    return members.base_system, members.base_state


__all__ = ["ChunkRecord", "PairList", "contact_keys", "drive", "member_states", "read_chunk",
           "regrow_members", "running_batch", "start_members"]
