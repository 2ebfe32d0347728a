"""Many velocity-Verlet steps in one compiled loop, with the pair list's rebuild outside
the step.

A scan of :func:`~jaxgran.integrate.verlet_step` asks at every step whether the list
needs a rebuild, in a ``lax.cond`` that carries the whole pair list through both of its
branches. On XLA:CPU that costs more than the question: the list's buffers are copied
through the branch, and the gathers' index arrays, which change only at a rebuild, are
prepared again at every step. Here two nested ``lax.while_loop``\\ s do the same steps:

* the inner loop steps with the list as it is for as long as no disk (no member, for a
  batch) would leave the list's skin in the next step's drift, which it checks at the end
  of each step (the drift is a function of the state, so the check sees the very
  positions the next step's :meth:`~jaxgran.neighbors.PairListFns.update` would see);
  in that loop the list's indices pass through unchanged, and XLA hoists what depends on
  them alone;
* the outer loop takes the step that needs the rebuild as a full ``verlet_step`` (which
  rebuilds and carries the histories over) and enters the inner loop again.

Each step is therefore the very step of ``verlet_step`` (or ``verlet_step_batch``), the
same operations on the same list, and the trajectories are the same bit for bit
(``tests/test_steps.py``). Measured (docs/performance.md section 3a, 10 x 1000 disks, one
core, in-process A/B): 1.60 -> 1.41 ms per step. The loop is a ``while_loop``, so it is
not reverse-differentiable; :mod:`jaxgran.gradients.dynamics` keeps its scan.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxgran.integrate import drift, evaluate, kick, verlet_step, verlet_step_batch
from jaxgran.pytrees import pytree_dataclass, replace
from jaxgran.state import State, System

__all__ = ["verlet_steps", "verlet_steps_batch", "verlet_steps_each"]


@pytree_dataclass
class Stepping:
    """The loops' carry.

    Fields:
      done: () int32, steps taken.
      state: the state after them.
      needs: () bool, whether the next step's drift needs a rebuild of the list.
      recorded: {ForceResult field: (steps, ...) buffer}, the fields kept at every step.
    """

    done: jnp.ndarray
    state: State
    needs: jnp.ndarray
    recorded: dict


def verlet_steps(model, pair_fns, system: System, state: State, steps: int, dt,
                 global_damping=0.0, record=()):
    """``steps`` steps of :func:`~jaxgran.integrate.verlet_step` (jit-able; ``steps``
    static): ``(state, recorded)``, where ``recorded[name]`` stacks the
    :class:`~jaxgran.forces.ForceResult` field ``name`` of every step (leading axis), as
    a ``lax.scan`` of ``verlet_step`` would."""
    def full(s):
        return verlet_step(model, pair_fns, system, s, dt, global_damping)

    def kept(s):
        drifted = drift(model, system, s, dt)
        half = replace(s, position=drifted[0], velocity=drifted[1],
                       angular_velocity=drifted[2])
        result = evaluate(model, system, half, s.pairs, dt)
        return kick(model, system, s, s.pairs, drifted, dt, global_damping, result), result

    def needs(s):
        return pair_fns.needs_rebuild(drift(model, system, s, dt)[0], s.pairs, system.walls)

    return _nested(full, kept, needs, state, steps, tuple(record))


def verlet_steps_batch(model, pair_fns, system: System, state: State, steps: int, dt,
                       global_damping=0.0, record=()):
    """:func:`verlet_steps` for a stacked ensemble: ``steps`` steps of
    :func:`~jaxgran.integrate.verlet_step_batch`, one rebuild decision for all members."""
    def full(s):
        return verlet_step_batch(model, pair_fns, system, s, dt, global_damping)

    def kept(s):
        drifted = jax.vmap(lambda sy, st: drift(model, sy, st, dt))(system, s)

        def one(sy, st, d):
            half = replace(st, position=d[0], velocity=d[1], angular_velocity=d[2])
            result = evaluate(model, sy, half, st.pairs, dt)
            return kick(model, sy, st, st.pairs, d, dt, global_damping, result), result
        return jax.vmap(one)(system, s, drifted)

    def needs(s):
        position = jax.vmap(lambda sy, st: drift(model, sy, st, dt)[0])(system, s)
        return jnp.any(jax.vmap(pair_fns.needs_rebuild)(position, s.pairs, system.walls))

    return _nested(full, kept, needs, state, steps, tuple(record))


def verlet_steps_each(model, pair_fns, system: System, state: State, steps: int, dt,
                      global_damping=0.0) -> State:
    """``steps`` steps of every member of a stacked ensemble, one member after another
    (``lax.map`` of :func:`verlet_steps`): the final states.

    For MD of independent members on a CPU, where a member's arrays stay in the core's
    cache for all its steps, and a batch's do not: 10 x 1000 disks on two cores, one
    process per core, 9.2e6 and 11.4e6 particle-steps/s as batches of five against 13.5e6
    and 15.0e6 member by member (docs/performance.md section 3a). Each member rebuilds its
    own list, which changes nothing it computes."""
    def one(member):
        sy, st = member
        return verlet_steps(model, pair_fns, sy, st, steps, dt, global_damping)[0]
    return jax.lax.map(one, (system, state))


def _nested(full, kept, needs, state, steps: int, record: tuple):
    """The two loops over the step functions ``full`` (may rebuild) and ``kept`` (keeps
    the list; valid while ``needs`` is False)."""
    shapes = jax.eval_shape(full, state)[1]
    recorded = {name: jnp.zeros((steps,) + getattr(shapes, name).shape,
                                getattr(shapes, name).dtype) for name in record}

    def write(c: Stepping, s, result) -> Stepping:
        buffers = {name: c.recorded[name].at[c.done].set(getattr(result, name))
                   for name in record}
        return Stepping(done=c.done + 1, state=s, needs=needs(s), recorded=buffers)

    def inner_going(c: Stepping):
        return (c.done < steps) & ~c.needs

    def inner(c: Stepping):
        return write(c, *kept(c.state))

    def outer(c: Stepping):
        c = jax.lax.cond(c.needs, lambda q: write(q, *full(q.state)), lambda q: q, c)
        return jax.lax.while_loop(inner_going, inner, c)

    start = Stepping(done=jnp.zeros((), jnp.int32), state=state, needs=needs(state),
                     recorded=recorded)
    out = jax.lax.while_loop(lambda c: c.done < steps, outer, start)
    return out.state, out.recorded
