"""Cyclic uniaxial training of an ensemble: the host entry point of the in-flight driver.

:func:`run_cycles` trains a stacked ensemble with :class:`~jaxgran.protocol.training.
CyclicTraining` on the in-flight driver (:mod:`jaxgran.protocol.inflight`): every member
runs its own protocol clock on the device and no member waits for another. The rows are
the same as those of a member run alone (up to the FMA contraction of the CPU, see
``docs/design.md``).
"""

from __future__ import annotations

import warnings

import jax
import numpy as np

from jaxgran import status as st
from jaxgran.checks import pair_list_overlap
from jaxgran.engine import check_relax_config, relax_time_step, time_step_bound
from jaxgran.errors import ConfigError
from jaxgran.protocol.drive import CHUNK_ITERATIONS, drive, member_states, start_members
from jaxgran.protocol.seam import NO_ERROR, NON_FINITE
from jaxgran.relax import uses_dashpots
from jaxgran.protocol.training import COMPRESS, DECOMPRESS, STARTS_ABOVE_P_MAX, STUCK
from jaxgran.protocol.training import CyclicTraining, LoadingProtocol

ROW_KEYS = ("member", "cycle", "leg", "phi", "pressure", "stress", "pair_stress",
            "wall_force", "contacts", "wall_contacts", "sliding", "normal_energy",
            "tangential_energy", "slip", "contact_damping", "global_damping", "iterations",
            "status", "landed", "displacement", "moved_energy", "kick_energy")


class Recorder:
    """Collects the chunks' rows and turning points of ``size`` members (host side)."""

    def __init__(self, size: int):
        self.parts: list[dict] = []
        self.contact_keys = [[] for _ in range(size)]
        self.turning_positions = [[] for _ in range(size)]

    def add(self, record) -> None:
        if record.rows["member"].size:
            self.parts.append({k: record.rows[k] for k in ROW_KEYS})
        for k, cycle, leg, keys, x, lo, hi in record.turns:
            self.contact_keys[k].append((cycle, leg, keys))
            self.turning_positions[k].append((cycle, leg, x, lo, hi))

    def rows(self) -> dict:
        """The rows so far, each member's in order (plus the turning-point lists)."""
        if self.parts:
            out = {k: np.concatenate([p[k] for p in self.parts]) for k in ROW_KEYS}
        else:
            out = {k: np.zeros(0) for k in ROW_KEYS}
        out["contact_keys"] = self.contact_keys
        out["turning_positions"] = self.turning_positions
        return out


def build_training(loading: LoadingProtocol, lengths, dtype):
    """``(protocol, params)`` of the cyclic training for members of box ``lengths``
    (B, 2) (the starting ones: ``strain_step`` refers to them)."""
    lengths = np.asarray(lengths, float).reshape(-1, 2)
    protocol = CyclicTraining.from_loading(loading)
    return protocol, CyclicTraining.params(loading, lengths[:, loading.axis], dtype)


def run_cycles(model, pair_fns, config, protocol: LoadingProtocol, system, state, *,
               progress=None, on_chunk=None, first_cycle: int = 0, initial_length=None,
               overlap: float = 1e-2, chunk_iterations: int = CHUNK_ITERATIONS):
    """Train a stacked ensemble for cycles ``first_cycle + 1 .. protocol.n_cycles``.

    Args:
      model, pair_fns, config: contact model, pair-list factory, relaxation config
        (``FireConfig`` or ``DampedConfig``).
      protocol: the loading (``[protocol]`` of the TOML configuration).
      system, state: the ensemble, stacked along a leading axis. With ``first_cycle = 0``
        these are the starting packings (relaxed in place first: step 0); otherwise the
        state at the end of cycle ``first_cycle``.
      progress: optional ``callable(dict)`` after every chunk, with the members' cycle,
        leg, P, Φ, iterations and whether they are done (host values).
      on_chunk: optional ``callable(members, record)`` after every chunk
        (:func:`~jaxgran.protocol.drive.drive`).
      first_cycle: cycles already done.
      initial_length: (B,) box lengths along the axis that ``strain_step`` refers to
        (default: the current ones).
      overlap: largest overlap the relaxation time step must be stable at.
      chunk_iterations: iterations per compiled chunk.

    Returns:
      ``(system, state, rows)``: the final ensemble and a dict of numpy arrays, one entry
      per accepted (member, step): ``member, cycle, leg, phi, pressure, stress (2, 2),
      wall_force (4, 2), contacts, wall_contacts, sliding, normal_energy,
      tangential_energy, slip, contact_damping, global_damping, iterations, status,
      landed`` (True on the row that reached P_max), ``displacement`` (the inward wall
      displacement of the step; 0 on step 0) plus ``contact_keys``: per member a list of
      (cycle, leg, int64 pair keys in contact) at each turning point, and
      ``turning_positions``: per member a list of (cycle, leg, (N, 2) positions, wall lo,
      wall hi) there. Each member's rows are in order; with ``first_cycle = 0`` its first
      row is its starting packing relaxed in place (step 0).

    Raises:
      ConfigError: a starting packing is already at or above ``p_max`` (a ValueError).
      StuckError: a leg took ``max_steps_per_leg`` steps without its turning point.
      NonFiniteError: a relaxation went NaN (the message gives the overlap reached and
        the time step's bound there).
    """
    check_relax_config(model, config, system, overlap)
    size = state.position.shape[0]
    lengths = np.asarray(system.walls.lengths).reshape(size, 2).copy()
    if initial_length is not None:
        lengths[:, protocol.axis] = np.broadcast_to(np.asarray(initial_length, float), (size,))
    training, params = build_training(protocol, lengths, state.position.dtype)
    members = start_members(model, config, training, params, system, state, first_cycle)
    recorder = Recorder(size)

    def chunk_done(m, record):
        recorder.add(record)
        if on_chunk is not None:
            on_chunk(m, record)
        if progress is not None:
            progress(progress_info(m, protocol.n_cycles))
        error = member_error(model, config, training, params, m)
        if error is not None:
            raise error

    members = drive(model, pair_fns, config, training, params, members,
                    chunk_iterations=chunk_iterations, on_chunk=chunk_done)
    out = recorder.rows()
    warn_flags(out, protocol)
    system, state = member_states(members)
    return system, state, out


def member_overlaps(state, system) -> np.ndarray:
    """(B,) the largest overlap of each stacked member's configuration ``state`` between
    the walls of ``system`` (NaN where it is not finite), measured on the host."""
    x, idx = np.asarray(state.position), np.asarray(state.pairs.idx)
    lo, hi = np.asarray(system.walls.lo), np.asarray(system.walls.hi)
    radius = np.asarray(system.particles.radius)
    return np.array([pair_list_overlap(x[k], radius[k], lo[k], hi[k], idx[k])
                     for k in range(x.shape[0])])


def member_error(model, relax_config, protocol, params, members, *,
                 advice: str | None = None) -> Exception | None:
    """The error of the first member that stopped with an error code, as the project's
    user-facing types (one line in the CLI), or None.

    A start above ``p_max`` is a :class:`~jaxgran.errors.ConfigError`, a leg out of steps
    a :class:`~jaxgran.status.StuckError` (both with the protocol's message, which names
    the keys); a NaN a :class:`~jaxgran.status.NonFiniteError` that gives the overlap of
    the member's last accepted state, the Verlet bound there and ``advice`` (what to
    change; default: the library's). Other codes are left to the driver.
    """
    errors = np.asarray(members.error)
    bad = np.flatnonzero(errors != NO_ERROR)
    if not bad.size:
        return None
    k, code = int(bad[0]), int(errors[bad[0]])
    pick = lambda tree: jax.tree_util.tree_map(lambda a: np.asarray(a)[k], tree)  # noqa: E731
    pstate, last = pick(members.pstate), pick(members.last)
    if code == NON_FINITE:
        overlap = float(member_overlaps(members.base_state, members.base_system)[k])
        bound = time_step_bound(model, pick(members.base_system), overlap,
                                dashpots=uses_dashpots(relax_config))
        clock = getattr(pstate, "training", pstate)  # a wrapper's (readout) holds it
        cycle, leg = int(getattr(clock, "cycle", -1)), int(getattr(clock, "leg", -1))
        where = (f"state of member {k} in cycle {cycle + 1}, "
                 f"{'compression' if leg == COMPRESS else 'decompression'}")
        return st.NonFiniteError(st.non_finite_message(
            where, int(last.iterations), overlap, relax_time_step(relax_config), bound=bound,
            advice=advice))
    kind = {STARTS_ABOVE_P_MAX: ConfigError, STUCK: st.StuckError}.get(code)
    if kind is None:
        return None
    return kind(str(protocol.error(code, k, pick(params), pstate, last)))


def progress_info(members, n_cycles: int) -> dict:
    """What a progress display shows of the members after a chunk (host values)."""
    cycle = np.asarray(members.pstate.cycle)
    done = cycle >= n_cycles
    return dict(cycle=cycle, leg=np.asarray(members.pstate.leg), done=done,
                target=int(min(cycle.min() + 1, n_cycles)),
                pressure=np.asarray(members.last.pressure), phi=np.asarray(members.last.phi),
                iterations=np.asarray(members.last.iterations),
                relaxations=int(np.sum(np.asarray(members.relaxations))),
                evaluations=np.asarray(members.evaluations),
                idle_evaluations=np.asarray(members.idle_evaluations))


def warn_flags(out, protocol):
    """Warn about landings above the window and relaxations that did not converge."""
    if not out["member"].size:
        return
    missed = out["landed"] & (out["pressure"] > protocol.p_max * (1 + protocol.p_tolerance))
    if np.any(missed):
        warnings.warn(f"{int(missed.sum())} turning points landed above p_max * (1 + "
                      f"p_tolerance) after {protocol.max_refinements} step halvings (a "
                      f"discontinuous jump in P); see rows['pressure'][rows['landed']]",
                      RuntimeWarning, stacklevel=3)
    flagged = out["status"] != st.CONVERGED
    if np.any(flagged):
        where = ", ".join(f"member {m} cycle {c} leg {l}" for m, c, l in zip(
            out["member"][flagged][:5], out["cycle"][flagged][:5], out["leg"][flagged][:5]))
        warnings.warn(f"{int(flagged.sum())} of {out['status'].size} quasi-static relaxations "
                      f"did not converge ({where}{', ...' if flagged.sum() > 5 else ''}); "
                      f"their rows carry status != converged", RuntimeWarning, stacklevel=3)


__all__ = ["COMPRESS", "DECOMPRESS", "LoadingProtocol", "Recorder", "ROW_KEYS",
           "build_training", "progress_info", "run_cycles", "warn_flags"]
