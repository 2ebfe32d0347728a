"""Compiling the in-flight chunk ahead of need, for the batch sizes a run shrinks to.

The driver (:func:`jaxgran.protocol.drive.drive`) runs each chunk on the members still
going, padded to a power of two, so an ensemble of 10 runs batches of 10, 8, 4, 2 and 1
member as its members finish, and each size is its own program. Compiled on demand, each
costs the run a pause of 4-5 s at 10 x 256 disks (docs/performance.md, section 2b),
about a quarter of a cold cycle 1. :class:`ChunkPrograms` compiles the smaller sizes in
one background thread while the chunks run, on whatever share of the cores the chunks
leave (measured: docs/performance.md, section 2b). A chunk then uses the program
compiled for its arguments' shapes if there is one (waiting for it if it is still being
compiled), and otherwise calls the ``jit`` function as before. The program is the same
lowering with the same compiler options, so the bits are the same either way.
"""

from __future__ import annotations

import concurrent.futures
import functools
import threading

import jax


class ChunkPrograms:
    """``fn(params, members, steps)`` that also compiles ``fn`` ahead for smaller batches.

    One instance per chunk function (:func:`chunk_programs`), so that what it compiled
    serves every later run of the process, as ``jit``'s own cache does. A call at batch
    size B schedules the sizes below B (:func:`batch_sizes`) for the same shapes
    otherwise, unless ``jit`` has already run them.

    Args:
      fn: the ``jit`` chunk function; its first two arguments have a leading member axis.
      sharding: for a chunk of an ensemble spread over several devices, the sharding of
        its member axis (a ``NamedSharding``): the sizes are then the device count times
        a power of two, and the programs are compiled for arguments placed that way.
    """

    def __init__(self, fn, sharding=None):
        self._fn = fn
        self._sharding = sharding
        self._blocks = 1 if sharding is None else len(sharding.device_set)
        self._lock = threading.Lock()
        self._programs: dict = {}
        self._by_jit: set = set()
        self._pool = None
        self.ahead_calls = 0  # chunks that ran a program compiled ahead (for tests)

    def __call__(self, params, members, steps):
        key = _signature(params, members)
        with self._lock:
            future = self._programs.get(key)
            if future is not None and future.cancelled():
                del self._programs[key]
                future = None
        if future is not None:
            self.ahead_calls += 1
            return future.result()(params, members, steps)
        self._schedule(params, members, steps)  # the smaller sizes compile meanwhile
        with self._lock:
            self._by_jit.add(key)
        return self._fn(params, members, steps)

    def _schedule(self, params, members, steps):
        for k in batch_sizes(_size(members), self._blocks):
            spec_params = _resized(params, k, self._sharding)
            spec_members = _resized(members, k, self._sharding)
            key = _signature(spec_params, spec_members)
            with self._lock:
                if key in self._programs or key in self._by_jit:
                    continue
                if self._pool is None:
                    self._pool = concurrent.futures.ThreadPoolExecutor(
                        max_workers=1, thread_name_prefix="jaxgran-compile")
                self._programs[key] = self._pool.submit(
                    lambda p=spec_params, m=spec_members: self._fn.lower(p, m, steps).compile())

    def cancel_pending(self):
        """Drop what is not started yet (a run that has ended: nothing waits at exit)."""
        with self._lock:
            for key, future in list(self._programs.items()):
                if future.cancel():
                    del self._programs[key]


@functools.lru_cache(maxsize=None)
def chunk_programs(fn, sharding=None) -> ChunkPrograms:
    """The :class:`ChunkPrograms` of a chunk function (one per process and sharding)."""
    return ChunkPrograms(fn, sharding)


def batch_sizes(size: int, blocks: int = 1) -> list[int]:
    """The batches a run of ``size`` members spread over ``blocks`` devices may shrink to
    (:func:`jaxgran.protocol.drive.running_batch`), largest first: ``blocks`` times each
    power of two below ``size / blocks``."""
    per = size // blocks
    return [blocks << j for j in reversed(range(max(per - 1, 0).bit_length())) if 1 << j < per]


def _size(tree) -> int:
    return jax.tree_util.tree_leaves(tree)[0].shape[0]


def _resized(tree, k: int, sharding=None):
    """Abstract arguments of ``tree`` with its leading (member) axis ``k`` long (placed
    with ``sharding`` if given)."""
    return jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((k,) + tuple(a.shape[1:]), a.dtype, sharding=sharding,
                                       weak_type=getattr(a, "weak_type", False)), tree)


def _signature(*trees):
    leaves, treedef = jax.tree_util.tree_flatten(trees)
    return treedef, tuple((tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False)))
                          for a in leaves)
