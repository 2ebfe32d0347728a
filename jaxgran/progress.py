"""A host-side progress display for long training runs (no dependency; stderr, or a line
redrawn in place in a Jupyter notebook)."""

from __future__ import annotations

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


class Progress:
    """One status line per quasi-static step: cycle, legs, P, Φ, iterations, time left.

    On a terminal the line is redrawn in place; in a Jupyter notebook it is one output
    line updated in place (IPython's display handle); otherwise (a log file, CI) a line is
    printed every ``every`` seconds. The per-cycle summaries are always printed. The time
    left is the median time of the last :data:`RECENT` finished cycles times the cycles
    left: a median, so that one slow cycle (the first, which includes compilation and the
    compaction from a loose start, or an avalanche) does not set it; a resumed run
    counts the cycle times its results file recorded (``past_cycle_times``), so the
    estimate shows from its first line.

    Args:
      display: an object with ``update(text)`` to redraw the line on (default: a notebook's
        display handle when running in a Jupyter kernel and ``stream`` is the default).
    """

    def __init__(self, n_cycles: int, p_max: float, *, first_cycle: int = 0, stream=None,
                 every: float = 10.0, enabled: bool = True, display=None,
                 past_cycle_times=()):
        self.n_cycles, self.p_max = n_cycles, p_max
        self.first_cycle = first_cycle
        self.display = display if display is not None else (
            _notebook_line() if stream is None and enabled else None)
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every, self.enabled = every, enabled
        self.start = self.cycle_start = time.time()
        self.cycle_times: list[float] = [float(t) for t in past_cycle_times]
        self._last = 0.0

    def time_left(self, target: int) -> float | None:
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
