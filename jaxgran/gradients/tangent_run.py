"""Tangents of a recorded run: replay its path keeping the relaxed states, then the
quasi-static tangent (:mod:`jaxgran.gradients.quasistatic`) of every member and cycle.

:func:`record_anchors` replays a path (:func:`jaxgran.gradients.forward.run_replay`) and
returns its relaxed states as :class:`~jaxgran.gradients.quasistatic.StepAnchors`;
:func:`loop_tangents` turns them into d A_n and d Phi_n(P_max), the counterpart of
:func:`jaxgran.gradients.forward.loop_sensitivities` with one linear solve per step in
place of the FIRE dynamics. Reduced units: length = small-disk diameter, mass = disk mass.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxgran.compiler import jit
from jaxgran.pytrees import replace
from jaxgran.gradients.quasistatic import Tangent, anchors_from_states, quasi_static_tangent


def as_numpy(tree):
    """A pytree of device arrays as numpy (host side)."""
    return jax.tree_util.tree_map(np.asarray, tree)


def record_anchors(model, pair_fns, config, system, state, displacement, *, axis: int = 0,
                   affine: bool = True, pressure_definition: str = "pairs"):
    """Replay a path (:func:`~jaxgran.gradients.forward.run_replay`) and keep its states.

    Returns:
      ``(output, anchors, start)``: the :class:`~jaxgran.gradients.forward.ReplayOutput`,
      the :class:`StepAnchors` (for an ensemble, stacked with members on axis 1, as the
      replay's outputs) and the start state actually used (its pair list may have been
      regrown for the path).
    """
    from jaxgran.gradients.forward import run_replay

    start = state
    for _ in range(4):
        _, _, (out, (states, walls)) = run_replay(model, pair_fns, config, system, start,
                                                  displacement, axis=axis, affine=affine,
                                                  keep_states=True,
                                                  pressure_definition=pressure_definition)
        if states.pairs.idx.shape[-1] == start.pairs.idx.shape[-1]:
            break
        start = _with_capacity(pair_fns, start, states.pairs.idx.shape[-1])
    if state.position.ndim == 3:
        make = jax.vmap(lambda s, w, w0: anchors_from_states(s, w, w0, axis=axis,
                                                             affine=affine),
                        in_axes=(1, 1, 0), out_axes=1)
    else:
        make = lambda s, w, w0: anchors_from_states(s, w, w0, axis=axis,  # noqa: E731
                                                    affine=affine)
    return out, make(states, walls, system.walls), start


def _with_capacity(pair_fns, state, capacity):
    """``state`` whose pair list has ``capacity`` slots (as a regrown replay used)."""
    from jaxgran.gradients.forward import doubled_room

    while state.pairs.idx.shape[-1] < capacity:
        state = doubled_room(pair_fns, state)
    return state


def loop_tangents(model, pair_fns, config, system, state, rows: dict, p_max: float, *,
                  direction: dict, cycles=None, axis: int = 0, affine: bool = True,
                  newton: int = 2, settings: Tangent = Tangent(),
                  pressure_definition: str = "pairs"):
    """d A_n and d Phi_n(P_max) by the quasi-static tangent, every member and cycle of a run.

    The counterpart of :func:`~jaxgran.gradients.forward.loop_sensitivities` (same
    arguments and result keys), with the FIRE dynamics replaced by one linear solve per
    step (``newton``: as for :func:`quasi_static_tangent`). Extra keys: ``sliding`` (mean
    contacts held sliding per step, per cycle), ``largest_du`` (the largest |du| over the
    cycle's steps: a value far above the other cycles' marks a nearly unstable step, where
    the tangent explodes) and ``solve_residual`` (the largest relative residual of any
    step's solve, per member).
    """
    from jaxgran.gradients.directions import check_direction, system_tangent
    from jaxgran.gradients.forward import (
        Path,
        cycle_observables,
        member_output,
        padded_displacements,
        path_events,
    )

    members = np.unique(np.asarray(rows["member"]))
    paths = [Path.from_rows(rows, int(k)) for k in members]
    cycles = (np.unique(np.asarray(rows["cycle"])) if cycles is None
              else np.asarray(cycles))
    out, anchors, start = record_anchors(model, pair_fns, config, system, state,
                                         padded_displacements(paths), axis=axis,
                                         affine=affine, pressure_definition=pressure_definition)
    d_params = system_tangent(system, **direction).params
    check_direction(model, d_params)
    tangent = jit(jax.vmap(
    lambda sy, s, a, dp: quasi_static_tangent(
        model, sy, s, a, dp, axis=axis, newton=newton, settings=settings,
        pressure_definition=pressure_definition),
    in_axes=(0, 0, 1, 0), out_axes=1))
    d_out = tangent(system, start, anchors, d_params)
    n = state.position.shape[-2]
    shape = (len(paths), cycles.size)
    result = {k: np.full(shape, np.nan) for k in (
        "area", "d_area", "phi_max", "d_phi_max", "contact_changes", "slip_steps", "sliding")}
    result["largest_du"] = np.full(shape, np.nan)
    result["replay_error"] = np.zeros(len(paths))
    result["solve_residual"] = np.zeros(len(paths))
    for m, path in enumerate(paths):
        steps = path.displacement.size
        o = member_output(out, m, steps)
        d = jax.tree_util.tree_map(lambda a: a[:steps, m], d_out)
        result["replay_error"][m] = float(np.max(np.abs(np.asarray(o.pressure)
                                                        - path.pressure))) / p_max
        result["solve_residual"][m] = float(np.max(np.asarray(d.residual)))
        # the path is held: Phi per step does not move, only P does
        obs, d_obs = jax.jvp(lambda p: cycle_observables(path, replace(o, pressure=p), cycles,
                                                         p_max), (o.pressure,), (d.pressure,))
        result["area"][m], result["d_area"][m] = np.asarray(obs["area"]), np.asarray(d_obs["area"])
        result["phi_max"][m] = np.asarray(obs["phi_max"])
        result["d_phi_max"][m] = np.asarray(d_obs["phi_max"])
        events = path_events(path, o, n)
        sliding = np.asarray(d.sliding)
        du = np.max(np.abs(np.asarray(d.displacement)), axis=(1, 2))
        for c_index, c in enumerate(cycles):
            sel = path.cycle == c
            result["largest_du"][m, c_index] = du[sel].max()
            result["contact_changes"][m, c_index] = events["contact_changes"][sel].sum()
            result["slip_steps"][m, c_index] = events["slip_steps"][sel].sum()
            result["sliding"][m, c_index] = sliding[sel].mean()
    return result
