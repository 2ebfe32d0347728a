"""Compiling the in-flight chunk ahead of need, for the batch sizes a run shrinks to.

The driver (:func:`jaxgran.protocol.drive.drive`) runs each chunk on the members still
going, padded to a power of two, so an ensemble of 10 runs batches of 10, 8, 4, 2 and 1
member as its members finish, and each size is its own program (which takes the running
members' rows, runs the chunk on them and puts them back). :class:`ChunkPrograms`
compiles the smaller sizes in one background thread while the chunks run, on whatever
share of the cores the chunks leave. A chunk then uses the program compiled for its
arguments' shapes if there is one (waiting for it if it is still being compiled), and
otherwise calls the ``jit`` function as before. The program is the same lowering with the
same compiler options, so the bits are the same either way.

Members of fewer than :data:`SHRINK_MIN_DISKS` disks keep the batch whole instead. Their
chunks are short, so the tail begins while the smaller sizes still compile, starved by
the chunks, and the run then waits for them one after the other (at 10 x 256 disks on the
2 cores, a cold cycle 1 took 64 s shrinking against 37 s whole: docs/performance.md,
section 2b).
"""

from __future__ import annotations

import concurrent.futures
import os
import threading

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec


class ChunkPrograms:
    """The chunk of a run, on all of its members or on some of them, compiled ahead.

    ``programs(params, members, keep, steps)`` runs the chunk on every member for ``keep``
    None (``whole``), else on rows ``keep`` only (``subset``: the others are carried
    through). :meth:`compile_ahead` schedules ``subset`` for every batch size the run may
    shrink to (:func:`batch_sizes`) in one background thread, for the same shapes
    otherwise; a later call at one of those sizes runs that program (waiting for it if it
    is still being compiled), and a call no program was scheduled for (say, after a
    regrown pair list) runs the ``jit`` function and schedules the sizes below it. The
    thread runs at the lowest CPU priority (where the OS allows). On one device the first
    whole-batch call schedules them: its chunk leaves the other cores to the compiler. An
    ensemble spread over one device per core keeps every core busy, so there the driver
    schedules them when its first member finishes (the tail begins), and a run whose
    members finish together compiles nothing more. A program is the same lowering with
    the same compiler options either way, so the bits are the same.

    Args:
      whole: ``jit`` function ``whole(params, members, steps)``; the first two arguments
        with a leading member axis.
      subset: ``jit`` function ``subset(params, members, keep, steps)``, ``keep`` a vector
        of member indices; None for a run that never shrinks (nothing compiles ahead).
      sharding: for an ensemble spread over several devices, the sharding of its member
        axis (a ``NamedSharding``): the sizes are then the device count times a power of
        two, and the programs are compiled for arguments placed that way.
    """

    def __init__(self, whole, subset, sharding=None):
        self._whole, self._subset = whole, subset
        self._sharding = sharding
        self._blocks = 1 if sharding is None else len(sharding.device_set)
        self._keep_sharding = None if sharding is None else \
            NamedSharding(sharding.mesh, PartitionSpec())
        self._lock = threading.Lock()
        self._programs: dict = {}
        self._by_jit: set = set()
        self._ahead_of: set = set()  # whole-batch shapes whose smaller sizes are scheduled
        self._pool = None
        self.ahead_calls = 0  # chunks that ran a program compiled ahead (for tests)

    def __call__(self, params, members, keep, steps):
        if keep is None:
            if self._sharding is None:
                self.compile_ahead(params, members, steps)
            return self._whole(params, members, steps)
        keep = jnp.asarray(keep, jnp.int32)
        if self._sharding is not None:  # a program compiled ahead takes exactly these
            # placements (a regrown list, say, may come back otherwise); a no-op where
            # they are already so
            params, members = jax.device_put((params, members), self._sharding)
            keep = jax.device_put(keep, self._keep_sharding)
        key = _signature(params, members, keep)
        with self._lock:
            future = self._programs.get(key)
            if future is not None and future.cancelled():
                del self._programs[key]
                future = None
        if future is not None:
            self.ahead_calls += 1
            return future.result()(params, members, keep, steps)
        self._schedule(params, members, steps, keep.shape[0])
        with self._lock:
            self._by_jit.add(key)
        return self._subset(params, members, keep, steps)

    @property
    def scheduled(self) -> int:
        """How many programs were compiled ahead or are being compiled."""
        with self._lock:
            return len(self._programs)

    def compile_ahead(self, params, members, steps):
        """Schedule the smaller batch sizes of these arguments' shapes (once each; a
        later call with the same shapes returns at once)."""
        key = _signature(params, members)
        with self._lock:
            if key in self._ahead_of:
                return
            self._ahead_of.add(key)
        self._schedule(params, members, steps, _size(members))

    def _schedule(self, params, members, steps, below: int):
        if self._subset is None:
            return
        spec_params = _specs(params, self._sharding)
        spec_members = _specs(members, self._sharding)
        for k in batch_sizes(_size(members), self._blocks, disks(members)):
            if k >= below:
                continue
            spec_keep = jax.ShapeDtypeStruct((k,), jnp.int32, sharding=self._keep_sharding)
            key = _signature(spec_params, spec_members, spec_keep)
            with self._lock:
                if key in self._programs or key in self._by_jit:
                    continue
                if self._pool is None:
                    self._pool = concurrent.futures.ThreadPoolExecutor(
                        max_workers=1, thread_name_prefix="jaxgran-compile",
                        initializer=_lowest_priority)
                self._programs[key] = self._pool.submit(
                    lambda p=spec_params, m=spec_members, q=spec_keep:
                    self._subset.lower(p, m, q, steps).compile())

    def cancel_pending(self):
        """Drop what is not started yet (a run that has ended: nothing waits at exit)."""
        with self._lock:
            for key, future in list(self._programs.items()):
                if future.cancel():
                    del self._programs[key]


def _lowest_priority():
    """Give the calling thread the lowest CPU priority (Linux: a thread's own nice)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):  # not Linux, or not allowed: normal priority
        pass


#: Members of fewer disks than this keep the batch whole to the end: below it, compiling a
#: smaller batch costs a run more than the finished members' force evaluations it saves.
#: Measured on the 2-core machine, 10 members on two devices, damped regime, a cold
#: process (docs/performance.md, section 2b): at 256 disks the shrinking batch took cycle 1
#: 64.3 s against 36.7 s whole (its trained cycles 14.9 s against 17.2 s); at 1024 it is
#: even on cycle 1 and 13 % faster on a trained cycle.
SHRINK_MIN_DISKS = 1024


def batch_sizes(size: int, blocks: int = 1, disks: int | None = None) -> list[int]:
    """The batches a run of ``size`` members spread over ``blocks`` devices may shrink to
    (:func:`jaxgran.protocol.drive.running_batch`), largest first: ``blocks`` times each
    power of two below ``size / blocks``; none for members of fewer than
    :data:`SHRINK_MIN_DISKS` ``disks`` (None: any size)."""
    if disks is not None and disks < SHRINK_MIN_DISKS:
        return []
    per = size // blocks
    return [blocks << j for j in reversed(range(max(per - 1, 0).bit_length())) if 1 << j < per]


def disks(members) -> int | None:
    """The disks of each member of a batch of in-flight members (None for another pytree,
    as the tests' stand-in chunks)."""
    system = getattr(members, "system", None)
    return None if system is None else int(system.particles.radius.shape[-1])


def _size(tree) -> int:
    return jax.tree_util.tree_leaves(tree)[0].shape[0]


def _specs(tree, sharding=None):
    """Abstract arguments of ``tree``: its leaves' shapes and types, placed with
    ``sharding`` if given."""
    return jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding,
                                       weak_type=getattr(a, "weak_type", False)), tree)


def _signature(*trees):
    leaves, treedef = jax.tree_util.tree_flatten(trees)
    return treedef, tuple((tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False)))
                          for a in leaves)
