"""The in-flight state of one member (:mod:`jaxgran.protocol.inflight` advances it): its
phases, its row and turning-point records and how they are written, and its start.

Units: reduced (length = small-disk diameter, mass = disk mass).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass, replace
from jaxgran.integrate import evaluate
from jaxgran.protocol.seam import NO_ERROR, Observation
from jaxgran.relax import relax_result
from jaxgran.state import State, System
from jaxgran.stress import observed_pressure, packing_fraction
from jaxgran import status as st

MOVE, RELAX, FINISH, IDLE, SHAKE = 0, 1, 2, 3, 4
PHASES = ("move", "relax", "finish", "idle", "shake")


@pytree_dataclass
class Row:
    """One accepted quasi-static step of one member (units: reduced).

    Fields: ``cycle, leg`` (from 0), ``landed`` (the row at P_max), ``phi``, ``pressure``
    (the protocol's definition), ``stress`` (2, 2) (all contacts), ``pair_stress`` (2, 2)
    (disk–disk contacts), ``wall_force`` (4, 2), ``contacts, wall_contacts, sliding``,
    ``normal_energy, tangential_energy``, the cumulative dissipation ``slip,
    contact_damping, global_damping``, the relaxation's ``iterations`` and ``status``, the
    step's inward wall ``displacement`` (0 on step 0), ``moved_energy``: the elastic energy
    of the moved configuration before it was perturbed or relaxed (the move's work on the
    packing is this minus the previous row's elastic energy), and ``kick_energy``: the
    cumulative energy a perturbing protocol's kicks injected (0 without).
    """

    cycle: jnp.ndarray
    leg: jnp.ndarray
    landed: jnp.ndarray
    phi: jnp.ndarray
    pressure: jnp.ndarray
    stress: jnp.ndarray
    pair_stress: jnp.ndarray
    wall_force: jnp.ndarray
    contacts: jnp.ndarray
    wall_contacts: jnp.ndarray
    sliding: jnp.ndarray
    normal_energy: jnp.ndarray
    tangential_energy: jnp.ndarray
    slip: jnp.ndarray
    contact_damping: jnp.ndarray
    global_damping: jnp.ndarray
    iterations: jnp.ndarray
    status: jnp.ndarray
    displacement: jnp.ndarray
    moved_energy: jnp.ndarray
    kick_energy: jnp.ndarray


@pytree_dataclass
class Turn:
    """A turning point: ``cycle, leg``, ``position`` (N, 2), walls ``lo, hi`` (2,) and the
    pair list ``idx`` (2, C) there (the contacts are read from it on the host)."""

    cycle: jnp.ndarray
    leg: jnp.ndarray
    position: jnp.ndarray
    lo: jnp.ndarray
    hi: jnp.ndarray
    idx: jnp.ndarray


@pytree_dataclass
class Member:
    """The whole in-flight state of one member.

    Fields:
      system: the walls (and params, particles) of the current step.
      loop: the relaxation's loop state (``loop.state`` is the current configuration).
      base_system, base_state: the last accepted relaxed configuration (a rejected step
        returns here).
      phase: () MOVE, SHAKE, RELAX, FINISH or IDLE.
      displacement: () the current (or pending) step's move.
      pstate: the protocol's state.
      error: () the protocol's error code (0: none).
      last: the :class:`~jaxgran.protocol.seam.Observation` of the last relaxed state.
      rows, row_count: (R, ...) row buffer of this chunk and its fill.
      turns, turn_count: (T, ...) turning-point buffer of this chunk and its fill.
      evaluations, idle_evaluations: () force evaluations so far, and those spent idle.
      relaxations: () relaxations finished so far.
      shake_left: () MD steps of kicks left before the relaxation (SHAKE phase).
      kicks: () kicks drawn so far (the counter of the protocol's random stream).
      kick_energy, base_kick_energy: () cumulative energy the kicks injected, now and at
        the last accepted configuration (an undone step takes its kicks' energy back, as
        its dissipation).
      moved_energy: () elastic energy of the last moved configuration.
    """

    system: System
    loop: object
    base_system: System
    base_state: State
    phase: jnp.ndarray
    displacement: jnp.ndarray
    pstate: object
    error: jnp.ndarray
    last: Observation
    rows: Row
    row_count: jnp.ndarray
    turns: Turn
    turn_count: jnp.ndarray
    evaluations: jnp.ndarray
    idle_evaluations: jnp.ndarray
    relaxations: jnp.ndarray
    shake_left: jnp.ndarray
    kicks: jnp.ndarray
    kick_energy: jnp.ndarray
    base_kick_energy: jnp.ndarray
    moved_energy: jnp.ndarray


def init_member(model, relaxer, protocol, params, system, state, first_cycle, *,
                rows: int, turns: int) -> Member:
    """A member ready to start: step 0 (relax the start in place) when ``first_cycle`` is
    0, else the first compression step from ``state`` (the end of a finished cycle)."""
    forces = evaluate(model, relaxer.dynamics(system), state, state.pairs, 0.0)
    state = replace(state, force=forces.force, torque=forces.torque)
    loop = relaxer.start(system, state, forces)
    pstate, displacement = protocol.init(params, first_cycle)
    dtype = state.position.dtype
    zero = jnp.zeros((), dtype)
    obs = observe(protocol, system, forces, jnp.asarray(st.RUNNING, jnp.int32),
                   jnp.zeros((), jnp.int32))
    row = make_row(system, relax_result(system, state, forces, loop.status, loop.iteration,
                                    relaxer.config.tolerance), obs, pstate_cycle_leg=(
        jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32)), landed=jnp.zeros((), bool),
        displacement=zero, moved_energy=zero, kick_energy=zero)
    turn = make_turn(state, system, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    buffer = lambda x, size: jnp.zeros((size,) + x.shape, x.dtype)  # noqa: E731
    return Member(system=system, loop=loop, base_system=system, base_state=state,
                  phase=jnp.asarray(MOVE, jnp.int32),
                  displacement=jnp.asarray(displacement, dtype),
                  pstate=pstate, error=jnp.asarray(NO_ERROR, jnp.int32), last=obs,
                  rows=jax.tree_util.tree_map(lambda x: buffer(x, rows), row),
                  row_count=jnp.zeros((), jnp.int32),
                  turns=jax.tree_util.tree_map(lambda x: buffer(x, turns), turn),
                  turn_count=jnp.zeros((), jnp.int32),
                  evaluations=jnp.zeros((), jnp.int64 if jax.config.jax_enable_x64
                                        else jnp.int32),
                  idle_evaluations=jnp.zeros((), jnp.int64 if jax.config.jax_enable_x64
                                             else jnp.int32),
                  relaxations=jnp.zeros((), jnp.int32),
                  shake_left=jnp.zeros((), jnp.int32), kicks=jnp.zeros((), jnp.int32),
                  kick_energy=zero, base_kick_energy=zero,
                  moved_energy=forces.normal_energy + forces.tangential_energy)


def observe(protocol, system, forces, status, iterations) -> Observation:
    return Observation(pressure=observed_pressure(forces, protocol.pressure),
                       phi=packing_fraction(system.particles.radius, system.walls),
                       status=status, iterations=iterations)


def make_row(system, result, obs, *, pstate_cycle_leg, landed, displacement, moved_energy,
         kick_energy) -> Row:
    f, d = result.forces, result.state.dissipation
    cycle, leg = pstate_cycle_leg
    return Row(cycle=cycle.astype(jnp.int32), leg=leg.astype(jnp.int32), landed=landed,
               phi=obs.phi, pressure=obs.pressure, stress=f.stress, pair_stress=f.pair_stress,
               wall_force=f.wall_force,
               contacts=f.num_contacts.astype(jnp.int32),
               wall_contacts=f.num_wall_contacts.astype(jnp.int32),
               sliding=f.num_sliding.astype(jnp.int32), normal_energy=f.normal_energy,
               tangential_energy=f.tangential_energy, slip=d.slip,
               contact_damping=d.contact_damping, global_damping=d.global_damping,
               iterations=result.iterations.astype(jnp.int32),
               status=result.status.astype(jnp.int32), displacement=displacement,
               moved_energy=moved_energy, kick_energy=kick_energy)


def make_turn(state, system, cycle, leg) -> Turn:
    return Turn(cycle=cycle.astype(jnp.int32), leg=leg.astype(jnp.int32),
                position=state.position, lo=system.walls.lo, hi=system.walls.hi,
                idx=state.pairs.idx)
