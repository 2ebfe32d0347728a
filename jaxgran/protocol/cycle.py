"""Cyclic uniaxial training of an ensemble: compression legs to P_max, decompression to ~0.

The host drives; every quasi-static step is one compiled call of
:func:`~jaxgran.protocol.step.quasi_static_step_batch` over the whole ensemble. Each member
has its own leg and cycle: a member that reached its turning point turns at once, and one
that finished all its cycles idles (displacement 0, which relaxes in place in zero
iterations). No member is dragged past its own turning point.

Landing on P_max: a compression step that overshoots ``p_max * (1 + p_tolerance)`` is
rejected for that member (its state is restored) and retried with half the step, until the
pressure lands in ``[p_max, p_max (1 + p_tolerance)]`` (or ``max_refinements`` halvings,
which is flagged). Φ_n(P_max) is therefore measured at the same pressure every cycle.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran import status as st
from jaxgran.engine import MAX_REALLOCATIONS, check_relax_config, regrow
from jaxgran._dataclass import select as _select
from jaxgran.protocol.step import quasi_static_step_batch
from jaxgran.stress import pressure

COMPRESS, DECOMPRESS = 0, 1


@dataclasses.dataclass(frozen=True)
class LoadingProtocol:
    """Keyword-only description of the cyclic loading (static, hashable).

    Attributes:
      p_max: turning pressure (mean normal stress, reduced units of force/length).
      strain_step: wall strain per quasi-static step, relative to the initial box length
        along the axis: each of the two walls moves ``strain_step * L0 / 2``.
      n_cycles: number of compression–decompression cycles.
      p_tolerance: relative landing window above ``p_max``.
      p_zero: decompression ends when ``P <= p_zero * p_max``.
      axis: compression axis (0 = x).
      affine: displace disks affinely with the walls before relaxing.
      max_refinements: step halvings allowed to land on ``p_max``.
      max_steps_per_leg: quasi-static steps allowed in one leg (a guard against a leg that
        never turns, e.g. ``p_max`` beyond reach).
      loose_growth: while a compressing member is loose (``P < p_zero * p_max``, below
        jamming) its step grows by this factor per step (1: fixed steps) ...
      loose_max_factor: ... up to this many times ``strain_step``.
      loose_ceiling: an enlarged step that lands above ``loose_ceiling * p_max`` is rejected
        and halved (never below ``strain_step``), so the loaded part of every leg is traced
        at the requested resolution.
    """

    p_max: float
    strain_step: float
    n_cycles: int
    p_tolerance: float = 0.02
    p_zero: float = 1e-3
    axis: int = 0
    affine: bool = False
    max_refinements: int = 16
    max_steps_per_leg: int = 5000
    loose_growth: float = 2.0
    loose_max_factor: float = 64.0
    loose_ceiling: float = 0.02

    def __post_init__(self):
        if not self.p_max > 0:
            raise ValueError(f"p_max={self.p_max!r} must be > 0")
        if not 0 < self.strain_step < 0.1:
            raise ValueError(f"strain_step={self.strain_step!r} must lie in (0, 0.1)")
        if int(self.n_cycles) < 1:
            raise ValueError(f"n_cycles={self.n_cycles!r} must be >= 1")
        if not 0 < self.p_tolerance < 1:
            raise ValueError(f"p_tolerance={self.p_tolerance!r} must lie in (0, 1)")
        if not 0 < self.p_zero < 1:
            raise ValueError(f"p_zero={self.p_zero!r} must lie in (0, 1)")
        if self.axis not in (0, 1):
            raise ValueError(f"axis={self.axis!r} must be 0 (x) or 1 (y)")
        if not self.loose_growth >= 1:
            raise ValueError(f"loose_growth={self.loose_growth!r} must be >= 1")
        if not self.loose_max_factor >= 1:
            raise ValueError(f"loose_max_factor={self.loose_max_factor!r} must be >= 1")
        if not self.p_zero < self.loose_ceiling < 1:
            raise ValueError(f"loose_ceiling={self.loose_ceiling!r} must lie in (p_zero, 1)")


@functools.lru_cache(maxsize=None)
def _compiled_step(model, pair_fns, config, axis, affine):
    return jax.jit(functools.partial(quasi_static_step_batch, model, pair_fns, config,
                                     axis=axis, affine=affine))


def run_cycles(model, pair_fns, config, protocol: LoadingProtocol, system, state, *,
               progress=None, on_cycle=None, first_cycle: int = 0, initial_length=None,
               overlap: float = 1e-2):
    """Train a stacked ensemble for cycles ``first_cycle + 1 .. protocol.n_cycles``.

    The members advance together and stay in step cycle by cycle: a member that finished
    cycle n idles (relaxes in place in zero iterations) until every member has, so that the
    ensemble can be checkpointed between cycles and resumed from there.

    Args:
      model, pair_fns, config: contact model, pair-list factory, relaxation config.
      protocol: the loading.
      system, state: the ensemble, stacked along a leading axis. With ``first_cycle = 0``
        these are the starting packings (relaxed in place first: step 0); otherwise the
        state at the end of cycle ``first_cycle`` (a checkpoint).
      progress: optional ``callable(dict)`` called after every quasi-static step with the
        step count and the members' cycle, leg, P, Φ, iterations (host values).
      on_cycle: optional ``callable(n, system, state, rows, turning)`` called when every
        member has finished cycle n (numbered from 1) with the ensemble and the rows and
        turning points recorded so far (as returned below): the place to checkpoint.
      first_cycle: cycles already done (resume).
      initial_length: (B,) box lengths along the axis that ``strain_step`` refers to (default:
        the current ones, right for a fresh start; a resumed run must pass its starting
        packings' lengths).
      overlap: largest overlap the relaxation time step must be stable at.

    Returns:
      ``(system, state, rows)``: the final ensemble and a dict of numpy arrays, one entry per
      accepted (member, step): ``member, cycle, leg, phi, pressure, stress (2, 2),
      wall_force (4, 2), contacts, wall_contacts, sliding, normal_energy,
      tangential_energy, slip, contact_damping, global_damping, iterations, status,
      landed`` (True on the row that reached P_max), ``displacement`` (the inward wall
      displacement of the step, each x wall; 0 on step 0: replaying these reproduces the
      path, see :mod:`jaxgran.gradients.forward`) plus ``contact_keys``: per member a
      list of (cycle, leg, int64 array of pair keys in contact) at each turning point, and
      ``turning_positions``: per member a list of (cycle, leg, (N, 2) positions, wall lo,
      wall hi) there. With
      ``first_cycle = 0`` the first row of each member is its starting packing relaxed in
      place (step 0).

    Raises:
      ValueError: a starting packing is already at or above ``p_max``.
    """
    check_relax_config(model, config, system, overlap)
    size = state.position.shape[0]
    length0 = (np.asarray(system.walls.lengths)[:, protocol.axis] if initial_length is None
               else np.broadcast_to(np.asarray(initial_length, float), (size,)))
    loop = _Loop(system=system, state=state, full=0.5 * protocol.strain_step * length0,
                 cycle=np.full(size, int(first_cycle)))
    rows = {k: [] for k in _ROW_KEYS}
    turning = [[] for _ in range(size)]
    positions = [[] for _ in range(size)]
    fn = _compiled_step(model, pair_fns, config, protocol.axis, protocol.affine)
    radius = np.asarray(system.particles.radius)
    if first_cycle == 0:
        # Step 0: relax the starting packings in place; their row opens the first loop.
        loop.system, result = _step_with_room(fn, pair_fns, system, state,
                                              jnp.zeros(size, state.position.dtype))
        loop.state = result.state
        p = np.asarray(pressure(result.forces.stress))
        if np.any(p >= protocol.p_max):
            k = int(np.argmax(p))
            raise ValueError(
                f"member {k} starts at P = {p[k]:.4g} >= p_max = {protocol.p_max:.4g}: the "
                f"starting packing is already compressed past the turning point; generate it "
                f"looser (lower phi) or raise p_max")
        _record(rows, result, loop.system, radius, np.ones(size, bool), loop.cycle, loop.leg,
                np.zeros(size, bool), p, np.zeros(size))
    for target in range(int(first_cycle) + 1, protocol.n_cycles + 1):
        _advance(fn, pair_fns, config, protocol, target, loop, rows, turning, positions,
                 radius, progress)
        if on_cycle is not None:
            on_cycle(target, loop.system, loop.state, _finish(rows, turning, positions),
                     turning)
    out = _finish(rows, turning, positions)
    _warn(out, protocol)
    return loop.system, loop.state, out


@dataclasses.dataclass
class _Loop:
    """Host-side loop state of the ensemble driver (per-member numpy arrays).

    Fields:
      system, state: the ensemble at its last accepted step.
      full: (B,) the requested wall displacement per step.
      cycle, leg: (B,) each member's cycle (from 0) and leg.
      step_size: (B,) the displacement of the next step (halved to land on P_max, grown
        while loose).
      refinements: (B,) halvings spent in the current landing.
      leg_steps: (B,) accepted steps in the current leg.
      count: quasi-static step calls so far.
    """

    system: object
    state: object
    full: np.ndarray
    cycle: np.ndarray
    leg: np.ndarray = None
    step_size: np.ndarray = None
    refinements: np.ndarray = None
    leg_steps: np.ndarray = None
    count: int = 0

    def __post_init__(self):
        size = self.full.shape[0]
        self.leg = np.zeros(size, int)
        self.step_size = self.full.copy()
        self.refinements = np.zeros(size, int)
        self.leg_steps = np.zeros(size, int)


def _finish(rows, turning, positions):
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["contact_keys"] = turning
    out["turning_positions"] = positions
    return out


def _advance(fn, pair_fns, config, protocol, target, loop: _Loop, rows, turning, positions,
             radius, progress):
    """Quasi-static steps until every member has finished cycle ``target`` (from 1)."""
    full = loop.full
    done = loop.cycle >= target
    while not done.all():
        cycle, leg, step_size = loop.cycle, loop.leg, loop.step_size
        displacement = np.where(done, 0.0, np.where(leg == COMPRESS, 1.0, -1.0) * step_size)
        new_system, result = _step_with_room(
            fn, pair_fns, loop.system, loop.state,
            jnp.asarray(displacement, loop.state.position.dtype))
        codes = np.asarray(result.status)
        if np.any(codes == st.NON_FINITE):
            k = int(np.flatnonzero(codes == st.NON_FINITE)[0])
            raise st.NonFiniteError(st.non_finite_message(
                f"state of member {k} in cycle {cycle[k] + 1}, leg {leg[k]}",
                int(np.asarray(result.iterations)[k]),
                float(np.asarray(result.max_overlap)[k]), float(getattr(
                    config, "dt_max", getattr(config, "dt", np.nan)))))
        p = np.asarray(pressure(result.forces.stress))
        compressing = ~done & (leg == COMPRESS)
        enlarged = compressing & (step_size > full * (1 + 1e-9))
        too_far = compressing & ~enlarged & (p > protocol.p_max * (1 + protocol.p_tolerance)) & (
            loop.refinements < protocol.max_refinements)
        too_coarse = enlarged & (p > protocol.loose_ceiling * protocol.p_max)
        accept = ~done & ~(too_far | too_coarse)
        step_size = np.where(too_far, 0.5 * step_size,
                             np.where(too_coarse, np.maximum(0.5 * step_size, full), step_size))
        refinements = loop.refinements + too_far
        # Below jamming nothing is loaded: grow the step until the packing carries load.
        loose = accept & (leg == COMPRESS) & (p < protocol.p_zero * protocol.p_max)
        step_size = np.where(loose, np.minimum(step_size * protocol.loose_growth,
                                               full * protocol.loose_max_factor),
                             np.where(accept & enlarged, full, step_size))
        mask = jnp.asarray(accept)
        loop.system = _select(mask, new_system, loop.system)
        loop.state = _select(mask, result.state, loop.state)
        landed = accept & (leg == COMPRESS) & (p >= protocol.p_max)
        unloaded = accept & (leg == DECOMPRESS) & (p <= protocol.p_zero * protocol.p_max)
        _record(rows, result, new_system, radius, accept, cycle, leg, landed, p, displacement)
        for k in np.flatnonzero(landed | unloaded):
            x = np.asarray(result.state.position[k])
            turning[k].append((int(cycle[k]), int(leg[k]), _contact_keys(
                x, radius[k], np.asarray(result.state.pairs.idx[k]))))
            positions[k].append((int(cycle[k]), int(leg[k]), x,
                                 np.asarray(new_system.walls.lo[k]),
                                 np.asarray(new_system.walls.hi[k])))
        leg_steps = np.where(accept, loop.leg_steps + 1, loop.leg_steps)
        stuck = accept & (leg_steps >= protocol.max_steps_per_leg) & ~landed & ~unloaded
        if np.any(stuck):
            k = int(np.flatnonzero(stuck)[0])
            raise st.RelaxationError(
                f"member {k} took {protocol.max_steps_per_leg} quasi-static steps in cycle "
                f"{cycle[k] + 1} without reaching its turning point (P = {p[k]:.4g}, "
                f"p_max = {protocol.p_max:.4g}): raise strain_step or max_steps_per_leg, "
                f"or lower p_max")
        turn = landed | unloaded
        loop.cycle = np.where(unloaded, cycle + 1, cycle)
        loop.leg = np.where(landed, DECOMPRESS, np.where(unloaded, COMPRESS, leg))
        loop.step_size = np.where(turn, full, step_size)
        loop.refinements = np.where(turn, 0, refinements)
        loop.leg_steps = np.where(turn, 0, leg_steps)
        done = done | (loop.cycle >= target)
        loop.count += 1
        if progress is not None:
            phi = np.pi * np.sum(radius**2, axis=-1) / np.asarray(loop.system.walls.area)
            progress(dict(step=loop.count, target=target, cycle=loop.cycle.copy(),
                          leg=loop.leg.copy(), pressure=p, phi=phi, done=done.copy(),
                          accepted=accept.copy(), iterations=np.asarray(result.iterations)))


def _warn(out, protocol):
    missed = out["landed"] & (out["pressure"] > protocol.p_max * (1 + protocol.p_tolerance))
    if np.any(missed):
        warnings.warn(f"{int(missed.sum())} turning points landed above p_max * (1 + "
                      f"p_tolerance) after {protocol.max_refinements} step halvings (a "
                      f"discontinuous jump in P); see rows['pressure'][rows['landed']]",
                      RuntimeWarning, stacklevel=3)
    flagged = int(np.sum(out["status"] != st.CONVERGED))
    if flagged:
        warnings.warn(f"{flagged} of {out['status'].size} quasi-static relaxations did not "
                      f"converge; their rows carry status != converged", RuntimeWarning,
                      stacklevel=3)


_ROW_KEYS = ("member", "cycle", "leg", "phi", "pressure", "stress", "wall_force", "contacts",
             "wall_contacts", "sliding", "normal_energy", "tangential_energy", "slip",
             "contact_damping", "global_damping", "iterations", "status", "landed",
             "displacement")


def _step_with_room(fn, pair_fns, system, state, displacement):
    for _ in range(MAX_REALLOCATIONS):
        new_system, result = fn(system, state, displacement)
        if not np.any(np.asarray(result.status) == st.OVERFLOW):
            return new_system, result
        state = dataclasses.replace(state, pairs=regrow(pair_fns, state, result.state.pairs))
    raise st.RelaxationError("neighbour list still overflows after reallocation")


def _record(rows, result, system, radius, accept, cycle, leg, landed, p, displacement):
    f = result.forces
    d = result.state.dissipation
    phi = np.pi * np.sum(radius**2, axis=-1) / np.asarray(system.walls.area)
    values = dict(phi=phi, pressure=p, stress=np.asarray(f.stress),
                  wall_force=np.asarray(f.wall_force), contacts=np.asarray(f.num_contacts),
                  wall_contacts=np.asarray(f.num_wall_contacts),
                  sliding=np.asarray(f.num_sliding), normal_energy=np.asarray(f.normal_energy),
                  tangential_energy=np.asarray(f.tangential_energy), slip=np.asarray(d.slip),
                  contact_damping=np.asarray(d.contact_damping),
                  global_damping=np.asarray(d.global_damping),
                  iterations=np.asarray(result.iterations), status=np.asarray(result.status),
                  displacement=np.asarray(displacement, float))
    for k in np.flatnonzero(accept):
        rows["member"].append(k)
        rows["cycle"].append(cycle[k])
        rows["leg"].append(leg[k])
        rows["landed"].append(bool(landed[k]))
        for name, value in values.items():
            rows[name].append(value[k])


def _contact_keys(position, radius, idx) -> np.ndarray:
    """Sorted pair keys i * N + j of the disk–disk contacts of one configuration."""
    n = position.shape[0]
    i, j = idx
    valid = i < n
    i, j = i[valid], j[valid]
    gap = np.linalg.norm(position[i] - position[j], axis=1) - radius[i] - radius[j]
    touching = gap < 0
    return np.sort(i[touching].astype(np.int64) * n + j[touching])
