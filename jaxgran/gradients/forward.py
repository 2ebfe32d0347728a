"""Forward mode through relaxations, quasi-static steps, legs and whole cycles.

A training run is a host loop: it decides per step whether to accept, halve the step to
land on P_max, or turn. Those decisions are taken on primal values, so the derivative of
a run is the derivative of its *path*: the sequence of accepted wall displacements,
recorded in ``rows["displacement"]``. :func:`replay` runs that sequence again as one pure
JAX function (``lax.scan`` over :func:`~jaxgran.protocol.quasi_static_step`, FIRE inside
``lax.while_loop``), which ``jax.jvp`` and ``jax.jacfwd`` differentiate through every
iteration, tangential histories and slips included. The FIRE iterations *are*
differentiated here (unlike :mod:`jaxgran.gradients.implicit`): with friction the state a
relaxation reaches depends on its path, and this is the derivative of that path.

What the derivative means: the change of the observables when a parameter changes and
the path is held (same steps, same turning steps). It is the ordinary derivative wherever
the path is smooth in the parameter: no contact opening or closing and no slip starting
or stopping within the perturbation. Where a relaxation crosses such an event, the map
has a kink or a jump there, the derivative is the one-sided slope of the branch the
primal took, and finite differences at finite step disagree with it. :func:`path_events`
counts the events along the path so that no-one is misled (``docs/gradients.md``).

Observables of the replayed loop: the pressure per step, the loop area A_n (shoelace, as
:func:`~jaxgran.protocol.loop_area`) and Phi_n(P_max) (interpolated on the landing
segment, as :func:`~jaxgran.protocol.cycle_table`), as JAX functions.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import jit
from jaxgran import status as st
from jaxgran.pytrees import pytree_dataclass, replace
from jaxgran.neighbors import Capacity, PairListFns
from jaxgran import engine
from jaxgran.protocol.step import quasi_static_step, quasi_static_step_batch
from jaxgran.gradients.directions import check_direction, system_tangent
from jaxgran.stress import observed_pressure



@pytree_dataclass
class ReplayOutput:
    """Per replayed step (leading axis: steps).

    Fields:
      pressure: P after the step.
      phi: packing fraction after the step.
      slip: cumulative slip dissipation.
      contacts: disk–disk contacts.
      status, iterations: the relaxation's status code and FIRE iterations.
      touching: (steps, C) which pair slots touch; ``idx``: (steps, 2, C) the slots' pairs.
      wall_touching: (steps, N, 4) which disk–wall contacts touch.
    """

    pressure: jnp.ndarray
    phi: jnp.ndarray
    slip: jnp.ndarray
    contacts: jnp.ndarray
    status: jnp.ndarray
    iterations: jnp.ndarray
    touching: jnp.ndarray
    idx: jnp.ndarray
    wall_touching: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class Path:
    """The accepted steps of one member, read from a run's rows (host side).

    Attributes:
      displacement: (S,) inward wall displacement of each accepted step.
      cycle, leg: (S,) cycle (from 1, as the rows) and leg (``COMPRESS`` / ``DECOMPRESS``) of each.
      landed: (S,) True on the step that reached P_max.
      pressure, phi: (S,) the primal run's values (a replay must reproduce them).
    """

    displacement: np.ndarray
    cycle: np.ndarray
    leg: np.ndarray
    landed: np.ndarray
    pressure: np.ndarray
    phi: np.ndarray

    @classmethod
    def from_rows(cls, rows: dict, member: int = 0) -> "Path":
        if "displacement" not in rows:
            raise ValueError("these rows carry no 'displacement' field (written by jaxgran "
                             "before 0.1.0's gradients); rerun the cycles to replay them")
        sel = np.asarray(rows["member"]) == member
        if not sel.any():
            raise ValueError(f"no rows for member {member}")
        pick = lambda k: np.asarray(rows[k])[sel]  # noqa: E731
        return cls(displacement=pick("displacement"), cycle=pick("cycle"), leg=pick("leg"),
                   landed=pick("landed"), pressure=pick("pressure"), phi=pick("phi"))

    def steps_of(self, cycle: int) -> np.ndarray:
        """Indices of the steps of ``cycle`` (from 1, as the rows); for the first cycle of a run the
        in-place relaxation of the start (step 0) comes first."""
        return np.flatnonzero(self.cycle == cycle)


def replay(model, pair_fns, config, system, state, displacement, *, axis: int = 0,
           affine: bool = True, keep_states: bool = False, pressure_definition: str = "pairs"):
    """Quasi-static steps with the given wall displacements, as one pure function.

    Args:
      model, pair_fns, config: as for :func:`~jaxgran.protocol.quasi_static_step`.
      system, state: one configuration, or a stacked ensemble (leading axis B): then the
        steps run as :func:`~jaxgran.protocol.quasi_static_step_batch`, the same program
        as the training run, so the replay reproduces its numbers bit for bit.
      displacement: (S,) or (S, B) wall displacements (0: relax in place, which a relaxed
        state does in zero iterations: pad the shorter paths of an ensemble with 0).
      axis, affine: the protocol's compression axis and affine pre-displacement.
      keep_states: also return every relaxed state and its walls (for
        :mod:`~jaxgran.gradients.quasistatic`).
      pressure_definition: the run's ``[protocol].pressure`` (``"pairs"`` or
        ``"pairs+walls"``), the stress ``output.pressure`` is of.

    Returns:
      ``(system, state, ReplayOutput)`` after the last step (outputs (S, ...) or
      (S, B, ...)); with ``keep_states`` the output is ``(ReplayOutput, (states, walls))``. Check ``output.status`` (:func:`run_replay` does): a step that
      overflowed its pair list is invalid.
    """
    batched = state.position.ndim == 3
    step = quasi_static_step_batch if batched else quasi_static_step
    observe = lambda sy, r: _observe(sy, r, pressure_definition)  # noqa: E731
    observe = jax.vmap(observe) if batched else observe

    def body(carry, d):
        sy, s = carry
        sy, result = step(model, pair_fns, config, sy, s, d, axis=axis, affine=affine)
        out = observe(sy, result)
        if keep_states:
            out = (out, (result.state, sy.walls))
        return (sy, result.state), out

    (system, state), out = jax.lax.scan(body, (system, state), jnp.asarray(displacement))
    return system, state, out


def _observe(system, result, pressure_definition) -> ReplayOutput:
    s = result.state
    radius = system.particles.radius
    idx = s.pairs.idx
    n = s.position.shape[0]
    valid = idx[0] < n
    i, j = jnp.where(valid, idx[0], 0), jnp.where(valid, idx[1], 0)
    dist = jnp.linalg.norm(s.position[i] - s.position[j], axis=-1)
    walls = system.walls
    x, y = s.position[:, 0], s.position[:, 1]
    gaps = jnp.stack([x - walls.lo[0], walls.hi[0] - x, y - walls.lo[1], walls.hi[1] - y],
                     axis=-1)
    return ReplayOutput(pressure=observed_pressure(result.forces, pressure_definition),
                        phi=jnp.pi * jnp.sum(radius**2) / walls.area, slip=s.dissipation.slip,
                        contacts=result.forces.num_contacts, status=result.status,
                        iterations=result.iterations,
                        touching=valid & (radius[i] + radius[j] - dist > 0), idx=idx,
                        wall_touching=gaps < radius[:, None])


def padded_displacements(paths) -> np.ndarray:
    """(S_max, B) displacements of several members' paths, padded with 0 at the end."""
    steps = max(p.displacement.size for p in paths)
    out = np.zeros((steps, len(paths)))
    for k, p in enumerate(paths):
        out[:p.displacement.size, k] = p.displacement
    return out


def member(tree, k: int):
    """Member ``k`` of a stacked pytree (outputs of a batched replay: axis 1 is members)."""
    return jax.tree_util.tree_map(lambda a: a[k], tree)


def member_output(output: ReplayOutput, k: int, steps: int | None = None) -> ReplayOutput:
    """Member ``k``'s steps of a batched replay's output (its first ``steps``)."""
    return jax.tree_util.tree_map(lambda a: a[:steps, k], output)


def run_replay(model, pair_fns, config, system, state, displacement, *, axis: int = 0,
               affine: bool = True, tangent=None, reallocations: int = 4,
               keep_states: bool = False, pressure_definition: str = "pairs"):
    """:func:`replay` on the host: regrow the pair list on overflow, raise on NaN.

    Args:
      tangent: optional ``d_system`` (a pytree like ``system``, e.g. from
        :func:`system_tangent`); then the replay runs under ``jax.jvp`` with the state's
        tangent zero, and the tangents of the outputs are returned too.
      keep_states, pressure_definition: as for :func:`replay` (not ``keep_states`` with
        ``tangent``).

    Returns:
      ``(system, state, output)``, or with ``tangent``
      ``((system, state, output), (d_system, d_state, d_output))``.
    """
    if tangent is not None:
        check_direction(model, tangent.params)

    def call(s):
        fn = jit(lambda sy: replay(model, pair_fns, config, sy, s, displacement, axis=axis,
                                   affine=affine, keep_states=keep_states,
                                   pressure_definition=pressure_definition))
        if tangent is None:
            out = fn(system)
            return out, out
        primal, d = jax.jvp(fn, (system,), (tangent,))
        return primal, (primal, d)

    def codes(out):
        observed = out[0][2][0] if keep_states else out[0][2]
        found = np.asarray(observed.status)
        if np.any(found == st.NON_FINITE):
            k = int(np.flatnonzero(found == st.NON_FINITE)[0])
            raise st.NonFiniteError(f"replayed step {k} produced a non-finite state: "
                                    f"{st.ADVICE[st.NON_FINITE]}")
        return found

    return engine.with_room(call, state, overflowed=lambda out: bool(np.any(codes(out) == st.OVERFLOW)),
                     regrow=lambda s, out: doubled_room(pair_fns, s), what="replay",
                     reallocations=reallocations)[1]


def doubled_room(pair_fns, state):
    """``state`` with twice the room in every pair-list buffer (a replay's capacity is
    static in its scan, so an overflow anywhere on the path, of the pair slots or of
    jax-md's buffers, is met by starting it with more room)."""
    have = PairListFns.capacity(state.pairs)
    room = Capacity(pairs=2 * have.pairs, candidates=2 * have.candidates, cells=2 * have.cells,
                    fan_in=2 * have.fan_in, walls=2 * have.walls)
    if state.position.ndim == 2:
        pairs = pair_fns.allocate(state.position, previous=state.pairs, room=room)
    else:
        pairs = pair_fns.allocate_batch(state.position, previous=state.pairs, room=room)
    return replace(state, pairs=pairs)


def with_room(model, pair_fns, config, system, state, displacement, *, axis: int = 0,
              affine: bool = True, reallocations: int = 4):
    """``state`` with a pair capacity that lasts the whole replayed path (host side)."""
    fn = jit(lambda s: replay(model, pair_fns, config, system, s, displacement,
                              axis=axis, affine=affine)[2].status)
    ran = engine.with_room(lambda s: (s, fn(s)), state,
                    overflowed=lambda out: bool(np.any(np.asarray(out[1]) == st.OVERFLOW)),
                    regrow=lambda s, out: doubled_room(pair_fns, s), what="replay",
                    reallocations=reallocations)
    return ran[0]


def loop_area(phi, p):
    """Shoelace area of the loop through (phi, p), closed along P = 0 (JAX)."""
    x = jnp.concatenate([phi[:1], phi, phi[-1:]])
    y = jnp.concatenate([jnp.zeros(1, p.dtype), p, jnp.zeros(1, p.dtype)])
    return 0.5 * jnp.abs(jnp.sum(x * jnp.roll(y, -1) - jnp.roll(x, -1) * y))


def phi_at_pmax(phi, p, landed_index: int, p_max):
    """Phi at P = p_max on the segment that landed (JAX; as ``cycle_table``)."""
    k = landed_index
    p0, p1, f0, f1 = p[k - 1], p[k], phi[k - 1], phi[k]
    inside = (p0 < p_max) & (p_max <= p1)
    return jnp.where(inside, f0 + (f1 - f0) * (p_max - p0) / jnp.where(inside, p1 - p0, 1.0),
                     f1)


def cycle_observables(path: Path, output: ReplayOutput, cycles, p_max, *,
                      start_index: int | None = None):
    """A_n and Phi_n(P_max) of the replayed ``cycles`` (from 1, as in ``path``).

    The loop of cycle n opens at the last step of cycle n - 1 (or at step 0 of a fresh
    run), exactly as :func:`~jaxgran.protocol.cycle_table`.

    Returns:
      ``{"area": (len(cycles),), "phi_max": (len(cycles),)}`` as JAX arrays.
    """
    areas, phis = [], []
    for n in cycles:
        idx = path.steps_of(n)
        if n == path.cycle[0]:
            opening = idx[0]  # a fresh run's step 0, or the first step replayed
            idx = idx[1:] if path.displacement[opening] == 0 else idx
        else:
            opening = path.steps_of(n - 1)[-1]
        rows = np.concatenate([[opening], idx])
        phi, p = output.phi[rows], output.pressure[rows]
        areas.append(loop_area(phi, p))
        landed = np.flatnonzero(path.landed[rows])
        phis.append(phi_at_pmax(phi, p, int(landed[0]), p_max) if landed.size
                    else jnp.asarray(jnp.nan, phi.dtype))
    return dict(area=jnp.stack(areas), phi_max=jnp.stack(phis))


def path_events(path: Path, output: ReplayOutput, n: int) -> dict:
    """Events along a replayed path that make its derivative one-sided (host side).

    Returns:
      ``contact_changes``: (S,) disk–disk and disk–wall contacts made or broken in each
      step (against the state before it); ``slip_steps``: (S,) True where the
      relaxation dissipated energy by Coulomb slip (a slip started or continued inside);
      and their totals.
    """
    touching, idx = np.asarray(output.touching), np.asarray(output.idx)
    walls = np.asarray(output.wall_touching)
    changes = np.zeros(touching.shape[0], int)
    before_keys, before_walls = None, None
    for s in range(touching.shape[0]):
        keys = np.sort(idx[s, 0, touching[s]].astype(np.int64) * n + idx[s, 1, touching[s]])
        if before_keys is not None:
            changes[s] = (np.setxor1d(keys, before_keys, assume_unique=True).size
                          + int(np.sum(walls[s] != before_walls)))
        before_keys, before_walls = keys, walls[s]
    slip = np.asarray(output.slip)
    slip_steps = np.diff(np.concatenate([slip[:1], slip])) > 0
    return dict(contact_changes=changes, slip_steps=slip_steps,
                total_contact_changes=int(changes.sum()), total_slip_steps=int(slip_steps.sum()))


def loop_sensitivities(model, pair_fns, config, system, state, rows: dict, p_max: float, *,
                       direction: dict, cycles=None, axis: int = 0, affine: bool = True,
                       pressure_definition: str = "pairs"):
    """d A_n and d Phi_n(P_max) along ``direction`` for every member and cycle of a run.

    Replays the recorded paths of all members from the run's start (``system``, ``state``:
    the stacked ensemble as the run began) under one ``jax.jvp``.

    Args:
      rows: the run's rows (with ``displacement``).
      p_max: the run's turning pressure.
      direction: contact-parameter tangent, e.g. ``{"mu": 1.0}`` for d/d mu.
      cycles: cycles to report, n from 1 as ``rows["cycle"]`` (default: all in the rows).
      axis, affine, pressure_definition: the run's ``[protocol]`` axis, affine and
        pressure.

    Returns:
      dict of (members, cycles) numpy arrays: ``area``, ``d_area``, ``phi_max``,
      ``d_phi_max`` (replayed values and their derivatives), ``contact_changes`` and
      ``slip_steps`` (events crossed in each cycle), and ``replay_error``: the largest
      |P_replay - P_run| / p_max of each member (round-off, amplified where the path is
      unstable).
    """
    members = np.unique(np.asarray(rows["member"]))
    paths = [Path.from_rows(rows, int(k)) for k in members]
    cycles = (np.unique(np.asarray(rows["cycle"])) if cycles is None
              else np.asarray(cycles))
    (_, _, out), (_, _, d_out) = run_replay(
        model, pair_fns, config, system, state, padded_displacements(paths), axis=axis,
        affine=affine, tangent=system_tangent(system, **direction),
        pressure_definition=pressure_definition)
    n = state.position.shape[-2]
    shape = (len(paths), cycles.size)
    result = {k: np.full(shape, np.nan) for k in (
        "area", "d_area", "phi_max", "d_phi_max", "contact_changes", "slip_steps")}
    result["replay_error"] = np.zeros(len(paths))
    for m, path in enumerate(paths):
        steps = path.displacement.size
        o, d = member_output(out, m, steps), member_output(d_out, m, steps)
        result["replay_error"][m] = float(np.max(np.abs(np.asarray(o.pressure)
                                                        - path.pressure))) / p_max
        obs, d_obs = jax.jvp(lambda x: cycle_observables(path, x, cycles, p_max), (o,), (d,))
        result["area"][m], result["d_area"][m] = np.asarray(obs["area"]), np.asarray(d_obs["area"])
        result["phi_max"][m] = np.asarray(obs["phi_max"])
        result["d_phi_max"][m] = np.asarray(d_obs["phi_max"])
        events = path_events(path, o, n)
        for c_index, c in enumerate(cycles):
            sel = path.cycle == c
            result["contact_changes"][m, c_index] = events["contact_changes"][sel].sum()
            result["slip_steps"][m, c_index] = events["slip_steps"][sel].sum()
    return result
