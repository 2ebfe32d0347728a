"""Per-kernel times of a compiled program on XLA:CPU, from the JAX profiler.

``jax.profiler.trace(..., create_perfetto_trace=True)`` records every XLA:CPU thunk (one per
fusion, scatter, copy, while loop ...) with its duration. :func:`fusion_times` runs a
compiled function under it and sums the durations by thunk name, so a kernel lever can be
judged by what the full step spends, not by a stage timed on its own (docs/performance.md
section 3a). Durations include some of the profiler's overhead, which varies between
traces (two traces of a 10 x 1000 Verlet step gave 5.6 and 3.56 ms per step, against 3.48
ms timed without the profiler): compare kernels within one trace.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import tempfile

import jax

__all__ = ["FusionTime", "fusion_times"]

# thunks that hold other thunks (their time is their children's)
_CONTAINERS = re.compile(r"^(while|cond|conditional|call)(\.\d+)*$")


def _instructions(fn, args) -> set:
    """Names of the instructions of ``fn``'s compiled program (a jitted function is
    lowered and compiled again: the compilation cache answers)."""
    compiled = fn if hasattr(fn, "as_text") else fn.lower(*args).compile()
    names = set(re.findall(r"%([\w.\-]+) = ", compiled.as_text()))
    return {name for name in names if not _CONTAINERS.match(name)}


@dataclasses.dataclass(frozen=True)
class FusionTime:
    """One kernel's share: ``name`` as in the compiled HLO, ``seconds`` and ``count`` per
    call of the profiled function."""

    name: str
    seconds: float
    count: float


def fusion_times(fn, *args, calls: int = 1) -> list[FusionTime]:
    """The kernels of ``fn(*args)`` (a jitted or compiled function, already warm), longest
    first, from ``calls`` profiled calls: the trace's events named like an instruction of
    the compiled program, loops and branches left out (their time is their kernels')."""
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(fn(*args))
        found = glob.glob(os.path.join(folder, "**", "*.trace.json.gz"), recursive=True)
        if not found:
            raise RuntimeError(f"the profiler wrote no perfetto trace under {folder}")
        with gzip.open(found[0]) as f:
            trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    kernels = _instructions(fn, args)
    total, count = collections.Counter(), collections.Counter()
    for event in events:
        name = event.get("name", "")
        if event.get("ph") != "X" or name not in kernels:
            continue
        total[name] += event.get("dur", 0) * 1e-6
        count[name] += 1
    return [FusionTime(name, seconds / calls, count[name] / calls)
            for name, seconds in total.most_common()]
