"""A host-side progress display for long training runs (no dependency; stderr, or a line
redrawn in place in a Jupyter notebook)."""

from __future__ import annotations

import collections
import sys
import time

import numpy as np

LEGS = ("compress", "decompress")


def _clock(seconds: float) -> str:
    seconds = int(round(max(seconds, 0.0)))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


#: how many of the last finished cycles the time-left estimate takes the median of
RECENT = 10
#: seconds of recent chunks over which the evaluation rate is measured
RATE_WINDOW_S = 600.0


class Progress:
    """One status line per quasi-static step: cycle, legs, P, Φ, iterations, time left.

    On a terminal the line is redrawn in place; in a Jupyter notebook it is one output
    line updated in place (IPython's display handle); otherwise (a log file, CI) a line is
    printed every ``every`` seconds. The per-cycle summaries are always printed.

    The time left is counted in force evaluations, member by member, because members
    train at different paces (one that avalanches needs several times the evaluations of
    a cycle of another) and the slowest sets the end. Each member's cost of a cycle is the
    median of its last :data:`RECENT` cycles (its evaluation counter at each of its cycle
    ends, :attr:`cycle_ends`; a median, so that the first cycle, which includes the
    compaction from a loose start, or one avalanche does not set it); what it has left is
    that cost times its cycles left, less what it has spent in its current cycle. The
    evaluations are turned into seconds by the rate of the last :data:`RATE_WINDOW_S`
    seconds of chunks: for members run ``in_turn`` (a CPU, where a finished member costs
    nothing) the sum over each device's block of members at one busy device's rate (the
    ensemble is spread over ``devices`` in equal blocks, and the last block to finish sets
    the end), for a batch (where every member going takes each iteration together) the
    slowest member's alone at one member's rate. A member
    with no cycle end recorded before its current cycle (a run resumed from a file that
    kept none) is costed at its mean so far, its evaluations over its finished cycles and
    half the current one, and a member in its first cycle at the others' median. Until a
    rate is measured (the first two chunks) or before any member has finished a cycle, the
    estimate is the median time of the last :data:`RECENT` ensemble cycles times the
    cycles left. A resumed run counts what its results file recorded
    (``past_cycle_times``, ``past_cycle_ends``), so the estimate shows from its first
    line.

    Args:
      display: an object with ``update(text)`` to redraw the line on (default: a notebook's
        display handle when running in a Jupyter kernel and ``stream`` is the default).
      in_turn: whether the members run in turn through each chunk (see above).
      devices: how many devices the members are spread over, in equal blocks.
      past_cycle_ends: per member, ``[cycle, evaluations]`` pairs: the member's
        evaluation counter when it had finished that many cycles (:attr:`cycle_ends` of
        the run resumed).
    """

    def __init__(self, n_cycles: int, p_max: float, *, first_cycle: int = 0, stream=None,
                 every: float = 10.0, enabled: bool = True, display=None,
                 past_cycle_times=(), in_turn: bool = True, devices: int = 1,
                 past_cycle_ends=None):
        self.n_cycles, self.p_max = n_cycles, p_max
        self.first_cycle = first_cycle
        self.display = display if display is not None else (
            _notebook_line() if stream is None and enabled else None)
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every, self.enabled = every, enabled
        self.start = self.cycle_start = time.time()
        self.cycle_times: list[float] = [float(t) for t in past_cycle_times]
        self.in_turn, self.devices = in_turn, devices
        #: per member, {cycles finished: evaluation counter then} (host ints)
        self.cycle_ends: list[dict[int, int]] | None = None if past_cycle_ends is None else [
            {int(c): int(e) for c, e in pairs} for pairs in past_cycle_ends]
        self._seen: np.ndarray | None = None  # per member, cycles finished at the last chunk
        self._counted: np.ndarray | None = None  # and its evaluations then
        self._info: tuple | None = None
        self._rate_samples: collections.deque = collections.deque()
        self._last = 0.0

    def watch(self, info: dict) -> None:
        """Note each member's cycle ends and the evaluation rate: after every chunk, with
        :func:`~jaxgran.protocol.cycle.progress_info`'s ``cycle``, ``evaluations`` and
        ``done`` (before :meth:`step`, which shows the line)."""
        now = time.time()
        cycle = np.asarray(info["cycle"]).astype(int)
        evaluations = np.asarray(info["evaluations"]).astype(int)
        if self.cycle_ends is None or len(self.cycle_ends) != cycle.size:
            # a fresh run counts from zero; a run resumed from a file without them does not
            self.cycle_ends = [{0: 0} if self.first_cycle == 0 else {} for _ in cycle]
        if self._seen is None:
            self._seen = np.array([max(e) if e else c for e, c in zip(self.cycle_ends, cycle)])
            self._counted = np.array([e[max(e)] if e else n
                                      for e, n in zip(self.cycle_ends, evaluations)])
        for k in np.flatnonzero(cycle > self._seen):
            seen, before, crossed = int(self._seen[k]), int(self._counted[k]), int(cycle[k])
            for c in range(seen + 1, crossed + 1):  # several in one chunk: shared evenly
                self.cycle_ends[k][c] = before + (int(evaluations[k]) - before) * (
                    c - seen) // (crossed - seen)
        self._seen = np.maximum(self._seen, cycle)
        self._counted = evaluations
        going = ~np.asarray(info["done"])
        busy = (sum(bool(b.any()) for b in np.array_split(going, self.devices))
                if self.in_turn else int(going.sum()))
        self._rate_samples.append((now, int(evaluations.sum()), busy))
        while len(self._rate_samples) > 2 and now - self._rate_samples[1][0] > RATE_WINDOW_S:
            self._rate_samples.popleft()
        self._info = (cycle, evaluations)

    def cycle_costs(self) -> np.ndarray:
        """Per member, the median evaluations of its last :data:`RECENT` finished cycles
        (NaN where none is known)."""
        costs = np.full(len(self.cycle_ends or []), np.nan)
        for k, ends in enumerate(self.cycle_ends or []):
            spent = [ends[c] - ends[c - 1] for c in sorted(ends) if c - 1 in ends]
            if spent:
                costs[k] = float(np.median(spent[-RECENT:]))
        return costs

    def _work_left(self) -> float | None:
        if self._info is None or len(self._rate_samples) < 2:
            return None
        samples = np.array(self._rate_samples, float)
        # evaluations per second of one busy device (in turn) or one going member (batch)
        spent = float(np.sum(samples[:-1, 2] * np.diff(samples[:, 0])))
        done = samples[-1, 1] - samples[0, 1]
        if spent <= 0 or done <= 0:
            return None
        cycle, evaluations = self._info
        costs = self.cycle_costs()
        with np.errstate(invalid="ignore", divide="ignore"):  # a member's mean so far
            mean = np.where(cycle >= 1, evaluations / (cycle + 0.5), np.nan)
        costs = np.where(np.isfinite(costs), costs, mean)
        if not np.isfinite(costs).any():
            return None
        costs = np.where(np.isfinite(costs), costs, np.nanmedian(costs))
        into = np.array([evaluations[k] - self.cycle_ends[k].get(int(c), evaluations[k])
                         for k, c in enumerate(cycle)], float)
        left = np.where(cycle < self.n_cycles,
                        np.maximum(costs * (self.n_cycles - cycle) - into, 0.0), 0.0)
        rate = done / spent
        if self.in_turn:  # each device its own block of members, one after another
            return float(max(b.sum() for b in np.array_split(left, self.devices)) / rate)
        return float(left.max() / rate)

    def time_left(self, target: int) -> float | None:
        work = self._work_left()
        if work is not None:
            return work
        if not self.cycle_times:
            return None
        per_cycle = float(np.median(self.cycle_times[-RECENT:]))
        in_cycle = time.time() - self.cycle_start
        return max(per_cycle - in_cycle, 0.0) + per_cycle * (self.n_cycles - target)

    def step(self, info: dict) -> None:
        if not self.enabled:
            return
        now = time.time()
        redrawn = self.tty or self.display is not None
        if now - self._last < (0.5 if redrawn else self.every):
            return
        self._last = now
        target, leg, done = info["target"], info["leg"], info["done"]
        active = ~done
        legs = ", ".join(f"{int(np.sum(active & (leg == k)))} {name}"
                         for k, name in enumerate(LEGS))
        p = info["pressure"][active] if active.any() else info["pressure"]
        phi = info["phi"][active] if active.any() else info["phi"]
        left = self.time_left(target)
        line = (f"cycle {target}/{self.n_cycles} [{legs}] P {p.min():.3g}..{p.max():.3g} "
                f"(P_max {self.p_max:g}) phi {phi.min():.4f}..{phi.max():.4f} "
                f"step {info['step']} its {int(np.max(info['iterations']))} | "
                f"{_clock(now - self.start)} elapsed"
                + (f", ~{_clock(left)} left" if left is not None else ""))
        if self.display is not None:
            self.display.update(line)
            return
        if self.tty:
            self.stream.write("\r\033[K" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def cycle_done(self, n: int, summary: str) -> None:
        now = time.time()
        self.cycle_times.append(now - self.cycle_start)
        self.cycle_start = now
        if self.enabled:
            prefix = "\r\033[K" if self.tty else ""
            self.stream.write(f"{prefix}cycle {n}/{self.n_cycles} done in "
                              f"{_clock(self.cycle_times[-1])}: {summary}\n")
            self.stream.flush()


class _NotebookLine:
    """One output line of a notebook cell, redrawn in place."""

    def __init__(self, display, text_type):
        self._text = text_type
        self._handle = display(text_type(""), display_id=True)

    def update(self, line: str) -> None:
        self._handle.update(self._text(line))


def _notebook_line():
    """A :class:`_NotebookLine` when running in a Jupyter kernel, else None."""
    shell = sys.modules.get("IPython")
    if shell is None:
        return None
    try:
        from IPython import get_ipython
        from IPython.display import Pretty, display
    except ImportError:
        return None
    ip = get_ipython()
    if ip is None or "IPKernelApp" not in getattr(ip, "config", {}):
        return None
    return _NotebookLine(display, Pretty)


def building_message(config, *, given: bool) -> str:
    """The line that says what a run's silent first minute is spent on (``given``: the
    packings were handed in or read from files, not made)."""
    if given:
        made = f"{config.members} packings given"
    else:
        made = (f"making {config.members} random packings of {config.packing.n} disks "
                f"(FIRE overlap removal; the first compiles it)")
    return f"building the run: {made}, then the pair lists and the starting state\n"
