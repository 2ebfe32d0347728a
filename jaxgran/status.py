"""Status codes of relaxations and runs, and the errors the host raises from them.

Inside ``jit`` a failure is a value (``status``); the host turns it into a flag in the
results or an exception whose message says what to change (the diffrax habit).
"""

from __future__ import annotations

from jaxgran.errors import UserError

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


class NonFiniteError(RelaxationError, UserError):
    """A NaN or infinity appeared; the message names where, the likely cause and what to
    change (a :class:`~jaxgran.errors.UserError`: the CLI prints it as one line)."""


class StuckError(RelaxationError, UserError):
    """A protocol leg took its whole step budget without reaching its turning point; the
    message names the keys to change (the CLI prints it as one line)."""


class NotConvergedError(RelaxationError):
    """A relaxation did not reach its tolerance and the caller asked to throw."""


def non_finite_message(where: str, iteration: int, max_overlap: float, dt: float, *,
                       bound: float | None = None, advice: str | None = None) -> str:
    """Explain a NaN: which quantity, when, the overlaps of the last finite state known
    before it (the relaxation's start, or the last accepted state) and what to change.

    ``bound``: the Verlet bound at ``max_overlap``, when known; ``advice`` replaces the
    generic advice (the runner names the ``[relax]`` keys)."""
    at = "" if bound is None else f", where the Verlet bound is {bound:.3g}"
    advice = advice or ("a time step above the stability bound (lower dt or dt_max; see "
                        "jaxgran.integrate.critical_time_step) or disks overlapping by more "
                        "than their radius (check the initial configuration and the wall "
                        "displacement per step)")
    return (f"non-finite {where} at iteration {iteration} (the last finite state before "
            f"it had overlaps up to {max_overlap:.3g}{at}; time step {dt:.3g}). Usual "
            f"causes: {advice}")
