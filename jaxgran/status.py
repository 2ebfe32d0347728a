"""Status codes of relaxations and runs, and the errors the host raises from them.

Inside ``jit`` a failure is a value (``status``); the host turns it into a flag in the
results or an exception whose message says what to change (the diffrax habit).
"""

from __future__ import annotations

RUNNING = -1
CONVERGED = 0
MAX_STEPS = 1
OVERFLOW = 2
NON_FINITE = 3

NAMES = {RUNNING: "running", CONVERGED: "converged", MAX_STEPS: "max_steps",
         OVERFLOW: "overflow", NON_FINITE: "non_finite"}

ADVICE = {
    CONVERGED: "",
    MAX_STEPS: "the relaxation reached max_steps before the tolerances: raise max_steps, "
               "or use a larger dt_max (FIRE) / stronger global damping (damped MD)",
    OVERFLOW: "a neighbour or cell list buffer overflowed; the engine reallocates and "
              "redoes the work (seeing this means reallocation was disabled or failed)",
    NON_FINITE: "a force, position or velocity became NaN or infinite",
}


def status_name(code: int) -> str:
    return NAMES.get(int(code), f"unknown({int(code)})")


class RelaxationError(RuntimeError):
    """A relaxation or run ended in a state that cannot be used."""


class NonFiniteError(RelaxationError):
    """A NaN or infinity appeared; the message names where and the likely cause."""


class NotConvergedError(RelaxationError):
    """A relaxation did not reach its tolerance and the caller asked to throw."""


def non_finite_message(where: str, iteration: int, max_overlap: float, dt: float) -> str:
    """Explain a NaN: which quantity, when, and what to change."""
    return (f"non-finite {where} at iteration {iteration} (largest overlap before it: "
            f"{max_overlap:.3g}, time step {dt:.3g}). Usual causes: a time step above the "
            f"stability bound (lower dt or dt_max; see jaxgran.integrate.critical_time_step) "
            f"or disks overlapping by more than their radius (check the initial "
            f"configuration and the wall displacement per step)")
