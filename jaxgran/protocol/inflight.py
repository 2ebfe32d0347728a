"""The in-flight ensemble driver: every member runs its own protocol clock on the device.

One compiled ``lax.while_loop`` advances every member by one iteration at a time, and each
iteration is one force evaluation per member:

* a member that is relaxing does one iteration of its relaxation method (FIRE or damped
  MD, :mod:`jaxgran.relax.base`);
* a member whose relaxation has stopped is evaluated once more at ``dt = 0`` (the
  relaxed state's forces, as :func:`~jaxgran.relax.finish` does), and in the same
  iteration its protocol judges the state, the driver writes its row (and its turning
  point) into the member's own buffer, undoes a rejected step, and takes the next move;
* a member with a move pending carries it out (``protocol.apply``) and evaluates the
  moved configuration: the first evaluation of its next relaxation;
* with a protocol that perturbs (``protocol.shake_steps``, e.g. the acoustic perturbation
  of :mod:`jaxgran.protocol.perturbation`), a moved member first runs that many
  velocity-Verlet MD steps (contact damping only), each followed by the protocol's random
  ``kick``, whose energy it books, and then relaxes.

No member waits for another: the only batch-wide decisions are the pair-list rebuild
(taken once for the batch, which changes nothing a member computes: slots are sorted by
pair key) and whether any member needs the rarer protocol work this iteration (a real
``lax.cond``, which skips it on most iterations). Members that have finished idle.

The loop runs in chunks (at most ``max_iterations``; it also stops when a member's row or
turning-point buffer is full, a list overflowed or a member reported an error) and returns
to the host, which reads the buffers, checkpoints, and reallocates on overflow
(:mod:`jaxgran.protocol.drive`). The per-member step is the same arithmetic as
:func:`~jaxgran.protocol.quasi_static_step`, so a replay of the recorded displacements
(:mod:`jaxgran.gradients.forward`) retraces the path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass, replace, select
from jaxgran.forces import compute_forces
from jaxgran.integrate import drift, kick
from jaxgran.protocol.member import (FINISH, IDLE, MOVE, RELAX, SHAKE, Member, make_row,
                                     make_turn, observe)
from jaxgran.protocol.seam import NO_ERROR
from jaxgran.relax import relax_result
from jaxgran import status as st


@pytree_dataclass
class Chunk:
    """Carry of the chunk loop: the stacked ``members`` and the chunk's ``iteration``."""

    members: Member
    iteration: jnp.ndarray


def _write(buffer, count, value, mask):
    """``buffer[count] = value`` where ``mask`` (an index past the end is dropped)."""
    size = jax.tree_util.tree_leaves(buffer)[0].shape[0]
    index = jnp.where(mask, count, size)
    return jax.tree_util.tree_map(lambda b, v: b.at[index].set(v, mode="drop"), buffer, value)


def _finish_one(relaxer, protocol, params, m: Member, forces, finishing) -> Member:
    """Judge a member's relaxed state (``forces``: its dt = 0 evaluation) and take the
    protocol's next move; a member that is not ``finishing`` is returned unchanged."""
    state = m.loop.state
    result = relax_result(m.system, state, forces, m.loop.status, m.loop.iteration,
                          relaxer.config.tolerance)
    obs = observe(protocol, m.system, forces, m.loop.status, m.loop.iteration)
    move, pstate = protocol.next_move(params, m.pstate, obs)
    ok = finishing
    failed = move.error != NO_ERROR
    accept = ok & move.accept & ~failed
    record = ok & move.record & ~failed
    turn = record & move.turn
    row = make_row(m.system, result, obs, pstate_cycle_leg=(move.cycle, move.leg),
               landed=move.landed, displacement=m.displacement,
               moved_energy=m.moved_energy, kick_energy=m.kick_energy)
    kick_energy = jnp.where(ok, jnp.where(accept, m.kick_energy, m.base_kick_energy),
                            m.kick_energy)
    base_state = select(accept, state, m.base_state)
    base_system = select(accept, m.system, m.base_system)
    return replace(
        m,
        system=select(ok, base_system, m.system),
        loop=select(ok, replace(m.loop, state=base_state), m.loop),
        base_system=base_system, base_state=base_state,
        phase=jnp.where(ok, jnp.where(move.stop | failed, IDLE, MOVE), m.phase),
        displacement=jnp.where(ok, move.displacement, m.displacement),
        pstate=select(ok, pstate, m.pstate),
        error=jnp.where(ok & failed, move.error, m.error),
        last=select(ok, obs, m.last),
        rows=_write(m.rows, m.row_count, row, record), row_count=m.row_count + record,
        turns=_write(m.turns, m.turn_count, make_turn(state, m.system, move.cycle, move.leg),
                     turn),
        turn_count=m.turn_count + turn,
        relaxations=m.relaxations + ok,
        kick_energy=kick_energy, base_kick_energy=jnp.where(ok, kick_energy,
                                                            m.base_kick_energy))


def iterate(model, pair_fns, relaxer, protocol, params, m: Member) -> Member:
    """One iteration of every (stacked) member: one force evaluation each."""
    moving, relaxing = m.phase == MOVE, m.phase == RELAX
    finishing, idle = m.phase == FINISH, m.phase == IDLE
    state = m.loop.state
    relax_move = jax.vmap(relaxer.move)(m.system, m.loop)
    step_system, step_position = jax.lax.cond(
        jnp.any(moving),
        lambda _: jax.vmap(protocol.apply)(params, m.pstate, m.system, state, m.displacement),
        lambda _: (m.system, state.position), None)
    system = select(moving, step_system, m.system)
    position = select(relaxing, relax_move.position, select(moving, step_position,
                                                              state.position))
    velocity = select(relaxing, relax_move.move_velocity, state.velocity)
    omega = select(relaxing, relax_move.move_angular_velocity, state.angular_velocity)
    dt = jnp.where(relaxing, relax_move.dt, jnp.zeros_like(relax_move.dt))
    perturbs = getattr(protocol, "shake_steps", None) is not None
    if perturbs:  # a static choice: protocols that do not perturb compile none of this
        shaking = m.phase == SHAKE
        shake_dt = jax.vmap(protocol.shake_dt)(params).astype(dt.dtype)
        drifted = jax.vmap(lambda sy, s, h: drift(model, sy, s, h))(m.system, state, shake_dt)
        position = select(shaking, drifted[0], position)
        velocity = select(shaking, drifted[1], velocity)
        omega = select(shaking, drifted[2], omega)
        dt = jnp.where(shaking, shake_dt, dt)
    # the relaxation's forces: without the dashpots for FIRE with dashpots=False (a static
    # choice), with them for the perturbation's MD steps
    force_system = system if relaxer.dashpots else jax.vmap(relaxer.dynamics)(system)
    if perturbs and not relaxer.dashpots:
        force_system = select(shaking, system, force_system)
    pairs = pair_fns.update_batch(position, state.pairs, system.walls,
                                  friction=model.friction)
    forces = jax.vmap(lambda sy, x, v, w, p, h, t: compute_forces(
        model, sy.params, sy.particles, sy.walls, x, v, w, p.idx, p.history, h, t,
        fan_in=p.fan_in, wall_slots=p.wall_list.slots))(
        force_system, position, velocity, omega, pairs, state.wall_history, dt)
    landed = jax.vmap(relaxer.land)(system, relax_move, pairs, forces)

    def start(_):
        moved = replace(state, position=position, force=forces.force, torque=forces.torque,
                        pairs=pairs)
        return jax.vmap(relaxer.start)(system, moved, forces)

    started = jax.lax.cond(jnp.any(moving), start, lambda _: m.loop, None)
    held = replace(m.loop, state=replace(state, pairs=pairs))
    loop = select(relaxing, landed, select(moving, started, held))
    phase = jnp.where(relaxing & (landed.status != st.RUNNING), FINISH, jnp.where(
        moving, jnp.where(started.status == st.RUNNING, RELAX, FINISH), m.phase))
    m = replace(m, system=system, loop=loop, phase=phase.astype(jnp.int32),
                evaluations=m.evaluations + 1, idle_evaluations=m.idle_evaluations + idle,
                moved_energy=jnp.where(moving, forces.normal_energy + forces.tangential_energy,
                                       m.moved_energy))
    if perturbs:
        steps = jax.vmap(protocol.shake_steps)(params, m.pstate)
        m = replace(m, phase=jnp.where(moving & (steps > 0), SHAKE, m.phase).astype(jnp.int32),
                    shake_left=jnp.where(moving, steps, m.shake_left).astype(jnp.int32))
        m = jax.lax.cond(jnp.any(shaking), lambda mm: _shake(
            model, relaxer, protocol, params, mm, state, pairs, drifted, shake_dt, forces,
            shaking), lambda mm: mm, m)
    finish = jax.vmap(lambda p, mm, f, k: _finish_one(relaxer, protocol, p, mm, f, k))
    return jax.lax.cond(jnp.any(finishing), lambda mm: finish(params, mm, forces, finishing),
                        lambda mm: mm, m)


def _shake(model, relaxer, protocol, params, m: Member, state, pairs, drifted, dt, forces,
           shaking) -> Member:
    """The shaking members' MD step: the second half kick with ``forces`` (contact damping
    only), then the protocol's random kick; after the last one, the relaxation starts."""
    def one(sy, s, p, d, h, f, pr, count, left, loop):
        new = kick(model, sy, s, p, d, h, 0.0, f)
        velocity, omega, energy = protocol.kick(pr, count, sy.particles, new.velocity,
                                                new.angular_velocity)
        new = replace(new, velocity=velocity, angular_velocity=omega)
        started = relaxer.start(sy, new, f)
        loop = jax.tree_util.tree_map(lambda a, b: jnp.where(left <= 1, a, b), started,
                                      replace(loop, state=new))
        phase = jnp.where(left <= 1, jnp.where(started.status == st.RUNNING, RELAX, FINISH),
                          SHAKE)
        return loop, phase, energy

    loop, phase, energy = jax.vmap(one)(m.system, state, pairs, drifted, dt, forces, params,
                                        m.kicks, m.shake_left, m.loop)
    return replace(m, loop=select(shaking, loop, m.loop),
                   phase=jnp.where(shaking, phase, m.phase).astype(jnp.int32),
                   shake_left=jnp.where(shaking, m.shake_left - 1, m.shake_left),
                   kicks=m.kicks + shaking,
                   kick_energy=m.kick_energy + jnp.where(shaking, energy, 0.0))


def run_chunk(model, pair_fns, relaxer, protocol, params, members: Member,
              max_iterations, *, end_at_finish: bool = True) -> Chunk:
    """Iterate the members until ``max_iterations``, all idle, a member finished (idle
    after running; only with ``end_at_finish``), a buffer full, an overflow or an error
    (jit-able; ``max_iterations`` is a leaf).

    ``end_at_finish`` (static) is for a driver that changes the batch when a member
    finishes. A batch that stays whole runs on: under ``shard_map`` each device ends its
    own loop, so a device whose member finished would otherwise wait, idle, for the rest
    of the other devices' chunk. What a member computes does not depend on where the
    chunks end."""
    wake = ((members.phase == IDLE) & (members.error == NO_ERROR)
            & jax.vmap(protocol.active)(params, members.pstate))
    members = replace(members, phase=jnp.where(wake, MOVE, members.phase).astype(jnp.int32),
                      row_count=jnp.zeros_like(members.row_count),
                      turn_count=jnp.zeros_like(members.turn_count))
    rows = members.rows.cycle.shape[1]
    turns = members.turns.cycle.shape[1]

    started = members.phase != IDLE

    def going(c: Chunk):
        m = c.members
        # a member that finishes ends the chunk, so that the host's batch of running
        # members (protocol.drive) changes at the same iteration whatever the chunk size
        finished = started & (m.phase == IDLE)
        go = ((c.iteration < max_iterations) & jnp.any(m.phase != IDLE)
              & jnp.all(m.row_count < rows) & jnp.all(m.turn_count < turns)
              & ~jnp.any(m.loop.state.pairs.overflow) & ~jnp.any(m.error != NO_ERROR))
        return go & ~jnp.any(finished) if end_at_finish else go

    def body(c: Chunk):
        return Chunk(members=iterate(model, pair_fns, relaxer, protocol, params, c.members),
                     iteration=c.iteration + 1)

    return jax.lax.while_loop(going, body, Chunk(members=members,
                                                 iteration=jnp.zeros((), jnp.int32)))


def run_chunk_each(model, pair_fns, relaxer, protocol, params, members: Member,
                   max_iterations) -> Chunk:
    """:func:`run_chunk` for each member in turn (``lax.map`` over batches of one): no
    member iterates idle, and its arrays stay in the core's cache for its share of the
    chunk (as :func:`jaxgran.steps.verlet_steps_each` for MD). ``iteration``: the most
    any member ran."""
    def one(pm):
        p, m = jax.tree_util.tree_map(lambda a: a[None], pm)
        c = run_chunk(model, pair_fns, relaxer, protocol, p, m, max_iterations,
                      end_at_finish=False)
        return jax.tree_util.tree_map(lambda a: a[0], c.members), c.iteration

    out, iterations = jax.lax.map(one, (params, members))
    return Chunk(members=out, iteration=jnp.max(iterations))


def run_to_idle(model, pair_fns, relaxer, protocol, params, members: Member) -> Member:
    """Iterate until every member is idle (no chunks, no buffers read: for protocols of a
    few steps, such as one quasi-static step replayed under ``jax.jvp``)."""
    return jax.lax.while_loop(lambda m: jnp.any(m.phase != IDLE),
                              lambda m: iterate(model, pair_fns, relaxer, protocol, params, m),
                              members)
