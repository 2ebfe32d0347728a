"""Host-side drivers: compile once, run, reallocate on overflow, turn status into errors.

Everything inside is pure JAX; this module is the only place that looks at a status on the
host, grows a buffer, warns or raises. A relaxation or an MD chunk that overflowed is redone
from its input with larger buffers, so no contact is ever dropped.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import jit
from jaxgran.pytrees import replace
from jaxgran.checks import pair_list_overlap
from jaxgran.contact import ContactModel
from jaxgran.forces import ForceResult
from jaxgran.integrate import check_time_step, critical_time_step
from jaxgran.neighbors import Capacity, PairList, PairListFns
from jaxgran.relax import FireConfig, RelaxResult, relax_batch, relax_one, uses_dashpots
from jaxgran.state import State, System
from jaxgran.steps import verlet_steps
from jaxgran import status as st

MAX_REALLOCATIONS = 8


def with_room(call, inputs, *, overflowed, regrow, what: str = "the work",
              reallocations: int = MAX_REALLOCATIONS):
    """The one overflow loop of every host driver: run, reallocate, redo.

    Args:
      call: ``call(inputs) -> out``, a compiled function.
      inputs: its inputs.
      overflowed: ``overflowed(out) -> bool``: a fixed buffer overflowed during ``call``.
      regrow: ``regrow(inputs, out) -> inputs`` with larger buffers (histories carried
        over by pair key); ``call`` is then redone from them, so nothing is dropped and the
        result equals a run with ample buffers.
      what: named in the error.

    Returns:
      ``out`` of the first call that did not overflow.

    Raises:
      RelaxationError: still overflowing after ``reallocations`` regrowths.
    """
    for _ in range(reallocations):
        out = call(inputs)
        if not overflowed(out):
            return out
        inputs = regrow(inputs, out)
    raise st.RelaxationError(f"{what}: the neighbour list still overflows after "
                             f"{reallocations} reallocations")


@functools.lru_cache(maxsize=None)
def _compiled_relax(model, pair_fns, config, batched: bool):
    fn = relax_batch if batched else relax_one
    return jit(functools.partial(fn, model, pair_fns, config))


def check_relax_config(model, config, system: System, overlap: float) -> None:
    """Refuse, before any work, a time step above the stability bound at ``overlap``.

    For a batch the bound is taken over its stiffest parameters and extreme disks.
    """
    _check_dt(model, system, relax_time_step(config), overlap,
              dashpots=uses_dashpots(config))


def relax_time_step(config) -> float:
    """The largest time step of a relaxation config (FIRE's ``dt_max``, damped MD's ``dt``)."""
    return config.dt_max if isinstance(config, FireConfig) else config.dt


def time_step_bound(model, system: System, overlap: float, *, dashpots: bool = True) -> float:
    """The Verlet bound at ``overlap`` of the stiffest parameters and extreme disks of
    ``system`` (one configuration or a stacked batch), host side; ``dashpots``: whether
    the dynamics includes the contact dashpots."""
    return critical_time_step(model, *_stiffest(system), overlap, dashpots=dashpots)


def _check_dt(model, system: System, dt: float, overlap: float, *, dashpots=True) -> None:
    check_time_step(dt, model, *_stiffest(system), overlap, dashpots=dashpots)


def _stiffest(system: System):
    """``(params, particles)``: the largest of every parameter, every disk flattened."""
    params = jax.tree_util.tree_map(lambda x: np.max(np.asarray(x)), system.params)
    particles = jax.tree_util.tree_map(lambda x: np.asarray(x).reshape(-1), system.particles)
    return params, particles


def relax(model: ContactModel, pair_fns: PairListFns, config, system: System, state: State,
          *, throw: bool = False, overlap: float = 1e-2) -> RelaxResult:
    """Relax one configuration (or a batch, when ``state.position`` has a leading axis).

    Args:
      model, pair_fns, config: static description (``FireConfig`` or ``DampedConfig``).
      system, state: the configuration; a batch is stacked along a leading axis.
      throw: raise :class:`~jaxgran.status.NotConvergedError` if not converged; otherwise
        warn and return the flagged result.
      overlap: the largest overlap the time step must stay stable at.

    Returns:
      The :class:`~jaxgran.relax.RelaxResult` (check ``status`` per member).

    Raises:
      NonFiniteError: a NaN or infinity appeared; the message names it and what to change.
      ValueError: the configuration is invalid (e.g. time step above the bound).
    """
    batched = state.position.ndim == 3
    check_relax_config(model, config, system, overlap)
    fn = _compiled_relax(model, pair_fns, config, batched)
    result = with_room(
        lambda s: fn(system, s), state,
        overflowed=lambda r: bool(np.any(np.asarray(r.status) == st.OVERFLOW)),
        regrow=lambda s, r: replace(s, pairs=regrow(pair_fns, s, r.state.pairs)),
        what="relax")
    codes = np.atleast_1d(np.asarray(result.status))
    _raise_on_status(codes, result, config, model, system, state)
    if np.any(codes == st.MAX_STEPS):
        message = (f"{int(np.sum(codes == st.MAX_STEPS))} of {codes.size} relaxations did not "
                   f"converge: {st.ADVICE[st.MAX_STEPS]}")
        if throw:
            raise st.NotConvergedError(message)
        warnings.warn(message, RuntimeWarning, stacklevel=2)
    return result


def _raise_on_status(codes, result, config, model, system, start):
    bad = np.flatnonzero(codes == st.NON_FINITE)
    if bad.size:
        k = int(bad[0])
        iterations = np.atleast_1d(np.asarray(result.iterations))[k]
        one = (lambda a: np.asarray(a)[k]) if start.position.ndim == 3 else np.asarray
        # the blown-up state's overlaps say nothing: those of the start do
        overlap = pair_list_overlap(one(start.position), one(system.particles.radius),
                                    one(system.walls.lo), one(system.walls.hi),
                                    one(start.pairs.idx))
        dt = relax_time_step(config)
        where = "force, position or velocity" + (f" in member {k}" if codes.size > 1 else "")
        raise st.NonFiniteError(st.non_finite_message(
            where, int(iterations), overlap, dt,
            bound=time_step_bound(model, jax.tree_util.tree_map(one, system), overlap,
                                  dashpots=uses_dashpots(config))))


def regrow(pair_fns: PairListFns, state_in: State, overflowed: PairList) -> PairList:
    """Lists for ``state_in`` (one configuration or a stacked batch) with room past the
    overflow that ``overflowed`` reported; histories carried over by pair key."""
    if state_in.position.ndim == 2:
        return pair_fns.grow(state_in.position, overflowed, previous=state_in.pairs)
    if overflowed.neighbors is None:
        raise RuntimeError("the all-pairs list cannot overflow")
    return pair_fns.allocate_batch(state_in.position, previous=state_in.pairs,
                                   room=pair_fns.grown(overflowed),
                                   history_dtype=state_in.pairs.history.dtype)


@functools.lru_cache(maxsize=None)
def _compiled_chunk(model, pair_fns, steps: int, record: tuple):
    def chunk(system, state, dt, global_damping):
        return verlet_steps(model, pair_fns, system, state, steps, dt, global_damping, record)
    return jit(chunk)


def simulate(model: ContactModel, pair_fns: PairListFns, system: System, state: State,
             n_steps: int, *, dt: float, global_damping: float = 0.0,
             record_every: int | None = None, overlap: float = 1e-2, record=()):
    """Run ``n_steps`` of velocity Verlet, recording a snapshot every ``record_every``.

    Each chunk of ``record_every`` steps is one compiled loop
    (:func:`jaxgran.steps.verlet_steps`); a chunk whose list overflowed is redone from its
    start with a larger list.

    Args:
      record: names of :class:`~jaxgran.forces.ForceResult` fields to keep at every step
        (e.g. ``("num_contacts", "num_sliding", "slip_energy", "wall_force")``), from the
        force evaluation that ends the step.

    Returns:
      ``(final_state, snapshots)`` where snapshots is a list of states (host copies), the
      first being the input state; with ``record``, ``(final_state, snapshots, recorded)``
      where ``recorded[name]`` (numpy) stacks that field over the ``n_steps`` steps
      (leading axis). ``pair_history`` is per slot of the list in use at that step; chunks
      whose lists differ in capacity are padded with zeros to the largest.
    """
    _check_dt(model, system, dt, overlap)
    record_every = record_every or n_steps
    if n_steps % record_every:
        raise ValueError(f"n_steps={n_steps} must be a multiple of record_every={record_every}")
    record = tuple(record)
    fields = [f.name for f in dataclasses.fields(ForceResult)]
    unknown = [name for name in record if name not in fields]
    if unknown:
        raise ValueError(f"simulate(record=...): {unknown} are not ForceResult fields; "
                         f"choose from {fields}")
    fn = _compiled_chunk(model, pair_fns, int(record_every), record)
    dt_leaf = jnp.asarray(dt, state.position.dtype)
    damping_leaf = jnp.asarray(global_damping, state.position.dtype)
    snapshots, recorded = [state], {name: [] for name in record}
    for _ in range(n_steps // record_every):
        new, steps = with_room(
            lambda s: fn(system, s, dt_leaf, damping_leaf), state,
            overflowed=lambda out: bool(out[0].pairs.overflow),
            regrow=lambda s, out: replace(s, pairs=pair_fns.grow(s.position, out[0].pairs,
                                                                 previous=s.pairs)),
            what="simulate")
        if not bool(jnp.all(jnp.isfinite(new.position)) & jnp.all(jnp.isfinite(new.force))):
            raise st.NonFiniteError(st.non_finite_message(
                "position or force", len(snapshots) * record_every, float("nan"), dt))
        state = new
        snapshots.append(state)
        for name in record:
            recorded[name].append(np.asarray(steps[name]))
    if not record:
        return state, snapshots
    return state, snapshots, {name: _stack_chunks(parts) for name, parts in recorded.items()}


def _stack_chunks(parts):
    """Chunks of one recorded field stacked along steps; pair fields of chunks whose lists
    differ in capacity are padded with zeros to the largest."""
    width = max(p.shape[1:] for p in parts)
    padded = [np.pad(p, [(0, 0)] + [(0, w - n) for n, w in zip(p.shape[1:], width)])
              for p in parts]
    return np.concatenate(padded, axis=0)
