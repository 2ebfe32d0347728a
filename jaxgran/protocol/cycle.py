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


@functools.lru_cache(maxsize=None)
def _compiled_step(model, pair_fns, config, axis, affine):
    return jax.jit(functools.partial(quasi_static_step_batch, model, pair_fns, config,
                                     axis=axis, affine=affine))


def run_cycles(model, pair_fns, config, protocol: LoadingProtocol, system, state, *,
               progress=None, overlap: float = 1e-2):
    """Train a stacked ensemble for ``protocol.n_cycles`` cycles.

    Args:
      model, pair_fns, config: contact model, pair-list factory, relaxation config.
      protocol: the loading.
      system, state: the ensemble, stacked along a leading axis, each member relaxed.
      progress: optional ``callable(dict)`` called after every quasi-static step with the
        step count and the members' cycle, leg, P and Φ (host values).
      overlap: largest overlap the relaxation time step must be stable at.

    Returns:
      ``(system, state, rows)``: the final ensemble and a dict of numpy arrays, one entry per
      accepted (member, step): ``member, cycle, leg, phi, pressure, stress (2, 2),
      wall_force (4, 2), contacts, wall_contacts, sliding, normal_energy,
      tangential_energy, slip, contact_damping, global_damping, iterations, status,
      landed`` (True on the row that reached P_max) plus ``contact_keys``: per member a
      list of (cycle, leg, int64 array of pair keys in contact) at each turning point. The
      first row of each member is its starting packing relaxed in place (step 0).

    Raises:
      ValueError: a starting packing is already at or above ``p_max``.
    """
    check_relax_config(model, config, system, overlap)
    size = state.position.shape[0]
    length0 = np.asarray(system.walls.lengths)[:, protocol.axis]
    full = 0.5 * protocol.strain_step * length0
    leg = np.zeros(size, int)
    cycle = np.zeros(size, int)
    step_size = full.copy()
    refinements = np.zeros(size, int)
    leg_steps = np.zeros(size, int)
    done = np.zeros(size, bool)
    rows = {k: [] for k in _ROW_KEYS}
    turning = [[] for _ in range(size)]
    fn = _compiled_step(model, pair_fns, config, protocol.axis, protocol.affine)
    radius = np.asarray(system.particles.radius)
    # Step 0: relax the starting packings in place; their row opens the first loop.
    system, result = _step_with_room(fn, pair_fns, system, state,
                                     jnp.zeros(size, state.position.dtype))
    state = result.state
    p = np.asarray(pressure(result.forces.stress))
    if np.any(p >= protocol.p_max):
        k = int(np.argmax(p))
        raise ValueError(
            f"member {k} starts at P = {p[k]:.4g} >= p_max = {protocol.p_max:.4g}: the starting "
            f"packing is already compressed past the turning point; generate it looser "
            f"(lower phi) or raise p_max")
    _record(rows, result, system, radius, np.ones(size, bool), cycle, leg,
            np.zeros(size, bool), p)
    count = 0
    while not done.all():
        displacement = np.where(done, 0.0, np.where(leg == COMPRESS, 1.0, -1.0) * step_size)
        new_system, result = _step_with_room(fn, pair_fns, system, state,
                                             jnp.asarray(displacement, state.position.dtype))
        codes = np.asarray(result.status)
        if np.any(codes == st.NON_FINITE):
            k = int(np.flatnonzero(codes == st.NON_FINITE)[0])
            raise st.NonFiniteError(st.non_finite_message(
                f"state of member {k} in cycle {cycle[k]}, leg {leg[k]}",
                int(np.asarray(result.iterations)[k]),
                float(np.asarray(result.max_overlap)[k]), float(getattr(
                    config, "dt_max", getattr(config, "dt", np.nan)))))
        p = np.asarray(pressure(result.forces.stress))
        overshoot = (~done & (leg == COMPRESS) & (p > protocol.p_max * (1 + protocol.p_tolerance))
                     & (refinements < protocol.max_refinements))
        accept = ~done & ~overshoot
        step_size = np.where(overshoot, 0.5 * step_size, step_size)
        refinements = refinements + overshoot
        mask = jnp.asarray(accept)
        system = _select(mask, new_system, system)
        state = _select(mask, result.state, state)
        landed = accept & (leg == COMPRESS) & (p >= protocol.p_max)
        unloaded = accept & (leg == DECOMPRESS) & (p <= protocol.p_zero * protocol.p_max)
        _record(rows, result, new_system, radius, accept, cycle, leg, landed, p)
        for k in np.flatnonzero(landed | unloaded):
            turning[k].append((int(cycle[k]), int(leg[k]), _contact_keys(
                np.asarray(result.state.position[k]), radius[k],
                np.asarray(result.state.pairs.idx[k]))))
        leg_steps = np.where(accept, leg_steps + 1, leg_steps)
        stuck = accept & (leg_steps >= protocol.max_steps_per_leg) & ~landed & ~unloaded
        if np.any(stuck):
            k = int(np.flatnonzero(stuck)[0])
            raise st.RelaxationError(
                f"member {k} took {protocol.max_steps_per_leg} quasi-static steps in cycle "
                f"{cycle[k]} without reaching its turning point (P = {p[k]:.4g}, "
                f"p_max = {protocol.p_max:.4g}): raise strain_step or max_steps_per_leg, "
                f"or lower p_max")
        turn = landed | unloaded
        cycle = np.where(unloaded, cycle + 1, cycle)
        leg = np.where(landed, DECOMPRESS, np.where(unloaded, COMPRESS, leg))
        step_size = np.where(turn, full, step_size)
        refinements = np.where(turn, 0, refinements)
        leg_steps = np.where(turn, 0, leg_steps)
        done = done | (cycle >= protocol.n_cycles)
        count += 1
        if progress is not None:
            phi = np.pi * np.sum(radius**2, axis=-1) / np.asarray(system.walls.area)
            progress(dict(step=count, cycle=cycle.copy(), leg=leg.copy(), pressure=p, phi=phi,
                          done=done.copy()))
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["contact_keys"] = turning
    missed = out["landed"] & (out["pressure"] > protocol.p_max * (1 + protocol.p_tolerance))
    if np.any(missed):
        warnings.warn(f"{int(missed.sum())} turning points landed above p_max * (1 + "
                      f"p_tolerance) after {protocol.max_refinements} step halvings (a "
                      f"discontinuous jump in P); see rows['pressure'][rows['landed']]",
                      RuntimeWarning, stacklevel=2)
    flagged = int(np.sum(out["status"] != st.CONVERGED))
    if flagged:
        warnings.warn(f"{flagged} of {out['status'].size} quasi-static relaxations did not "
                      f"converge; their rows carry status != converged", RuntimeWarning,
                      stacklevel=2)
    return system, state, out


_ROW_KEYS = ("member", "cycle", "leg", "phi", "pressure", "stress", "wall_force", "contacts",
             "wall_contacts", "sliding", "normal_energy", "tangential_energy", "slip",
             "contact_damping", "global_damping", "iterations", "status", "landed")


def _step_with_room(fn, pair_fns, system, state, displacement):
    for _ in range(MAX_REALLOCATIONS):
        new_system, result = fn(system, state, displacement)
        if not np.any(np.asarray(result.status) == st.OVERFLOW):
            return new_system, result
        state = dataclasses.replace(state, pairs=regrow(pair_fns, state, result.state.pairs))
    raise st.RelaxationError("neighbour list still overflows after reallocation")


def _record(rows, result, system, radius, accept, cycle, leg, landed, p):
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
                  iterations=np.asarray(result.iterations), status=np.asarray(result.status))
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
