"""Reverse mode through short dynamics: ``grad`` through a fixed number of Verlet steps.

Plain reverse mode through ``lax.scan`` stores every step's residuals: memory grows as the
step count S. :func:`rollout` nests two scans, an outer one over S / k segments whose
bodies are ``jax.checkpoint``-ed inner scans of k steps. The backward pass stores the
S / k segment boundaries and recomputes one segment at a time, so with k ~ sqrt(S) memory
grows as sqrt(S), for one extra forward pass. The neighbour list is updated inside (its
rebuild is a ``lax.cond``; integer indices carry no derivative), and the tangential
histories are differentiated like every other carry.

Differentiable: anything the state or the force evaluation gives (positions, velocities,
energies, stress, dissipation) with respect to the contact parameters, the walls, the time
step and the initial positions and velocities. A contact that closes or opens inside the
window is a smooth event for Hertz (the force grows as delta^1.5); a slip starting is a
kink, where the derivative is the one-sided one (see ``docs/gradients.md``).

Pair-list capacity: the list's buffers are static inside the differentiated program, so
they cannot be regrown there. Size them first on the host with :func:`with_room` (it runs
the rollout forward, regrows the list wherever it overflowed and runs it again, until the
whole rollout fits). A rollout that still overflows raises instead of dropping contacts.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from jaxgran.compiler import jit
from jaxgran import engine
from jaxgran.pytrees import replace
from jaxgran.integrate import verlet_step

OVERFLOW_MESSAGE = ("rollout: the pair list overflowed during the rollout, so contacts were "
                    "lost; size it first with jaxgran.gradients.dynamics.with_room(model, "
                    "pair_fns, system, state, dt, steps) and pass the state it returns")


def segment_length(steps: int) -> int:
    """The inner segment length k ~ sqrt(steps) that divides ``steps``."""
    k = max(1, int(math.isqrt(steps)))
    while steps % k:
        k -= 1
    return k


def rollout(model, pair_fns, system, state, dt, steps: int, *, global_damping=0.0,
            checkpoint: bool = True, segment: int | None = None, observe=None,
            check: bool = True):
    """``steps`` Verlet steps as nested, checkpointed scans (differentiable both ways).

    Args:
      model, pair_fns: contact switches and pair-list factory.
      system, state: one configuration.
      dt: time step (a differentiable leaf; check it against the Verlet bound first).
      steps: number of steps (static).
      global_damping: viscous damping rate.
      checkpoint: ``jax.checkpoint`` the segments (False: plain scan, memory ~ steps).
      segment: inner segment length (default :func:`segment_length`; must divide steps).
      observe: optional ``callable(state, forces) -> pytree`` recorded after every step.
      check: raise when the pair list overflowed (a host callback, also under ``jit``
        and ``grad``, where it surfaces as a runtime error carrying the message). Start
        from a state sized by :func:`with_room`.

    Returns:
      ``(state, observed)`` with ``observed`` stacked over steps (None without
      ``observe``).

    Raises:
      RuntimeError: the pair list overflowed (``check``).
    """
    k = segment or segment_length(steps)
    if steps % k:
        raise ValueError(f"segment={k} must divide steps={steps}")

    def one(s, _):
        s, forces = verlet_step(model, pair_fns, system, s, dt, global_damping)
        return s, (observe(s, forces) if observe is not None else None)

    def inner(s, _):
        return jax.lax.scan(one, s, None, length=k)

    if checkpoint:
        inner = jax.checkpoint(inner, prevent_cse=False)
    state, observed = jax.lax.scan(inner, state, None, length=steps // k)
    if check:
        jax.debug.callback(_refuse_overflow, state.pairs.overflow)
    if observed is not None:
        observed = jax.tree_util.tree_map(
            lambda a: a.reshape((steps,) + a.shape[2:]), observed)
    return state, observed


def _refuse_overflow(overflow):
    if np.any(np.asarray(overflow)):
        raise RuntimeError(OVERFLOW_MESSAGE)


def with_room(model, pair_fns, system, state, dt, steps: int, *, global_damping=0.0,
              reallocations: int = engine.MAX_REALLOCATIONS):
    """``state`` with a pair list that lasts the whole rollout (host side, not traced).

    Runs the rollout forward; where the list overflowed, regrows it from the start
    (histories carried over by pair key) and runs it again (``engine.with_room``). Call it
    before the differentiated function, with the same arguments as :func:`rollout`; the
    rollout from the returned state is that of an ample list.

    Raises:
      RelaxationError: still overflowing after ``reallocations`` regrowths.
    """
    if state.position.ndim != 2:
        raise ValueError("with_room takes one configuration (rollout is vmapped outside)")
    fn = jit(lambda s: rollout(model, pair_fns, system, s, dt, steps,
                               global_damping=global_damping, checkpoint=False,
                               check=False)[0].pairs)
    ran = engine.with_room(
        lambda s: (s, fn(s)), state,
        overflowed=lambda out: bool(np.any(np.asarray(out[1].overflow))),
        regrow=lambda s, out: replace(s, pairs=pair_fns.grow(s.position, out[1],
                                                             previous=s.pairs)),
        what="rollout", reallocations=reallocations)
    return ran[0]

