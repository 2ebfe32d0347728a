"""Total forces and torques on every disk from disk–disk and disk–wall contacts.

One evaluation gathers the pairs of the half list, runs the contact law once per pair
(Newton's third law by construction: the second disk gets the exact negative of the first
one's force), sums each disk's pair ends along its row of the fan-in table (a gather; a
segment sum, the same terms in the same order, when no table is given), and adds the
disk–wall contacts: those of the disk–wall list (:mod:`jaxgran.wall_list`) when one is
given, else all N x 4. A disk's wall terms come out with the same bits either way without
FMA contraction (an entry off the list exerts an exact zero, and a disk touches at most
two walls, whose two terms add in either order to the same sum); in a compiled step the
sum with the pair forces fuses differently, an ulp apart in some disks, and the sums over
contacts (wall forces, stress, energies) run in another order. It also returns what a step row needs: wall forces,
Love–Weber stress, contact counts and energies.
"""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass
from jaxgran.contact import ContactModel, ContactParams, contact_law, pair_geometry, tangent
from jaxgran.contact import wall_geometry
from jaxgran.particles import Particles
from jaxgran.stress import love_weber_stress
from jaxgran.wall_list import wall_planes
from jaxgran.walls import Walls, wall_gaps, wall_normals, wall_velocities


@pytree_dataclass
class ForceResult:
    """Everything one force evaluation produces.

    Fields:
      force: (N, 2) total contact force on each disk.
      torque: (N,) total contact torque on each disk (z).
      pair_history: (C,) new tangential history per pair slot.
      wall_history: (N, 4) new tangential history per disk–wall contact.
      wall_force: (4, 2) force the disks exert on each wall (x_lo, x_hi, y_lo, y_hi).
      stress: (2, 2) Love–Weber stress (compression positive), disk–disk and disk–wall
        contacts.
      pair_stress: (2, 2) its disk–disk part (the seed's stress).
      boundary_stress: (2, 2) stress from the wall contacts alone, -(1/V) sum x_c F over
        contact points x_c on the walls (all force components, friction included). At
        mechanical equilibrium it equals ``stress``.
      num_contacts: () disk–disk contacts.
      num_wall_contacts: () disk–wall contacts.
      num_sliding: () contacts (both kinds) at the Coulomb limit.
      mean_contact_force: () mean normal force over all contacts (0 if none).
      max_overlap: () largest overlap (disk–disk or disk–wall), 0 if none.
      normal_energy: () elastic normal energy of all contacts.
      tangential_energy: () elastic tangential energy of all contacts.
      slip_energy: () tangential energy removed by slip resets in this evaluation.
      damping_power: () power dissipated by contact dashpots.
    """

    force: jnp.ndarray
    torque: jnp.ndarray
    pair_history: jnp.ndarray
    wall_history: jnp.ndarray
    wall_force: jnp.ndarray
    stress: jnp.ndarray
    pair_stress: jnp.ndarray
    boundary_stress: jnp.ndarray
    num_contacts: jnp.ndarray
    num_wall_contacts: jnp.ndarray
    num_sliding: jnp.ndarray
    mean_contact_force: jnp.ndarray
    max_overlap: jnp.ndarray
    normal_energy: jnp.ndarray
    tangential_energy: jnp.ndarray
    slip_energy: jnp.ndarray
    damping_power: jnp.ndarray


def pair_contacts(model, params, particles, position, velocity, angular_velocity, idx,
                  history, dt):
    """Per-slot geometry and law output for the pair list ``idx`` (2, C).

    Returns:
      ``(geometry, law)``: a ContactGeometry and a ContactForce with batch shape (C,).
    """
    n = position.shape[0]
    valid = idx[0] < n
    i = jnp.where(valid, idx[0], 0)
    j = jnp.where(valid, idx[1], 0)
    geometry = pair_geometry(
        model,
        position[i] - position[j],
        velocity[i] - velocity[j],
        angular_velocity[i],
        angular_velocity[j],
        particles.radius[i],
        particles.radius[j],
        particles.mass[i],
        particles.mass[j],
        valid,
        dt,
    )
    law = contact_law(model, params, geometry, history, dt, params.mu)
    return geometry, law


def wall_contacts(model, params, particles, walls, position, velocity, angular_velocity,
                  history, dt):
    """Per (disk, wall) geometry and law output, batch shape (N, 4): every entry."""
    dtype = position.dtype
    normals = jnp.broadcast_to(wall_normals(dtype), (position.shape[0], 4, 2))
    v_rel = velocity[:, None, :] - wall_velocities(walls)[None, :, :]
    geometry = wall_geometry(
        model,
        wall_gaps(walls, position),
        normals,
        v_rel,
        angular_velocity[:, None],
        particles.radius[:, None],
        particles.mass[:, None],
        dt,
    )
    wall_model = model if model.wall_friction else replace(model, friction=False)
    law = contact_law(wall_model, params, geometry, history, dt, params.mu_wall)
    return geometry, law


def listed_wall_contacts(model, params, particles, walls, position, velocity,
                         angular_velocity, history, dt, slots):
    """Geometry and law output of the disk–wall entries ``slots`` (K,) (flat ``4 i + w``;
    empty slots hold 4N and are not touching), batch shape (K,); the same operations on
    each entry as :func:`wall_contacts`."""
    n = position.shape[0]
    valid = slots < 4 * n
    entry = jnp.where(valid, slots, 0)
    disk, wall = entry // 4, entry % 4
    x = position[disk]
    planes = wall_planes(walls)[wall]
    coordinate = jnp.where(wall < 2, x[:, 0], x[:, 1])
    gap = jnp.where(wall % 2 == 0, coordinate - planes, planes - coordinate)
    radius = particles.radius[disk]
    geometry = wall_geometry(
        model,
        jnp.where(valid, gap, 2.0 * radius),
        wall_normals(position.dtype)[wall],
        velocity[disk] - wall_velocities(walls)[wall],
        angular_velocity[disk],
        radius,
        particles.mass[disk],
        dt,
    )
    wall_model = model if model.wall_friction else replace(model, friction=False)
    law = contact_law(wall_model, params, geometry, history.reshape(-1)[entry], dt,
                      params.mu_wall)
    return geometry, law


def force_vectors(geometry, law):
    """Force on disk i as a vector: F_n n + F_t t."""
    return (law.normal_force[..., None] * geometry.normal
            + law.tangential_force[..., None] * tangent(geometry.normal))


def sum_pair_ends(idx, n, first, second, fan_in):
    """(N, ...) sums over each disk's pair ends: ``first`` (C, ...) at the first disks,
    ``second`` at the second ones.

    With the fan-in table (N, W) of the list, a gather along each row, added column by
    column: the terms and the order of a segment sum over the 2C ends, hence its bits,
    without its one-term-at-a-time scatter. Without a table (``None``), the segment sum.
    """
    if fan_in is None:
        valid = idx[0] < n
        segments = jnp.concatenate([jnp.where(valid, idx[0], n), jnp.where(valid, idx[1], n)])
        return jax.ops.segment_sum(jnp.concatenate([first, second]), segments,
                                   num_segments=n + 1)[:n]
    ends = jnp.concatenate([first, second, jnp.zeros((1,) + first.shape[1:], first.dtype)])
    gathered = ends.at[fan_in].get(mode="promise_in_bounds")
    total = jnp.zeros((n,) + first.shape[1:], first.dtype)
    if fan_in.shape[1] > 32:  # the all-pairs reference's N - 1 columns: a loop, same order
        return jax.lax.fori_loop(0, fan_in.shape[1], lambda k, t: t + gathered[:, k], total)
    for k in range(fan_in.shape[1]):
        total = total + gathered[:, k]
    return total


def slot_sum(terms):
    """Sum over the slot axis (0) in slot order, as a scatter into a single segment: a
    vectorised reduction groups its terms by the list's capacity, so a member would round
    differently in a batch (whose lists share the largest capacity) and alone. The sums
    over all N x 4 disk–wall entries are the same in any batch and need no such care;
    those over a disk–wall list's slots use this."""
    return jax.ops.segment_sum(terms, jnp.zeros(terms.shape[0], jnp.int32), num_segments=1)[0]


def _sum_walls(values):
    """Sum over the wall axis (1) of an (N, 4, ...) array, written out: XLA:CPU lowers a
    4-wide ``jnp.sum`` to a separate reduction kernel that costs more than the wall law."""
    return values[:, 0] + values[:, 1] + values[:, 2] + values[:, 3]


@pytree_dataclass
class WallTerms:
    """The disk–wall contacts' share of one evaluation (see :class:`ForceResult`)."""

    force: jnp.ndarray
    torque: jnp.ndarray
    history: jnp.ndarray
    wall_force: jnp.ndarray
    stress: jnp.ndarray
    boundary_stress: jnp.ndarray
    count: jnp.ndarray
    sliding: jnp.ndarray
    normal_sum: jnp.ndarray
    max_overlap: jnp.ndarray
    normal_energy: jnp.ndarray
    tangential_energy: jnp.ndarray
    slip_energy: jnp.ndarray
    damping_power: jnp.ndarray


def all_wall_terms(model, params, particles, walls, position, velocity, angular_velocity,
                   history, dt) -> WallTerms:
    """Every disk against every wall, (N, 4) entries."""
    n = position.shape[0]
    wg, wl = wall_contacts(model, params, particles, walls, position, velocity,
                           angular_velocity, history, dt)
    wall_f = force_vectors(wg, wl)
    torque = (_sum_walls(-wg.arm_i * wl.tangential_force) if model.friction
              and model.wall_friction else jnp.zeros(n, position.dtype))
    contact_point = position[:, None, :] - wg.branch
    return WallTerms(
        force=_sum_walls(wall_f), torque=torque, history=wl.history,
        wall_force=-jnp.sum(wall_f, axis=0),
        stress=love_weber_stress(wg.branch, wall_f, wg.touching, walls.area),
        boundary_stress=-love_weber_stress(contact_point, wall_f, wg.touching, walls.area),
        count=jnp.sum(wg.touching), sliding=jnp.sum(wl.sliding),
        normal_sum=jnp.sum(wl.normal_force),
        max_overlap=jnp.max(jnp.where(wg.touching, wg.overlap, 0.0), initial=0.0),
        normal_energy=jnp.sum(wl.normal_energy),
        tangential_energy=jnp.sum(wl.tangential_energy),
        slip_energy=jnp.sum(wl.slip_energy), damping_power=jnp.sum(wl.damping_power))


def listed_wall_terms(model, params, particles, walls, position, velocity,
                      angular_velocity, history, dt, slots) -> WallTerms:
    """The entries of a disk–wall list ``slots`` (K,). Per disk, the forces, torques and
    histories equal :func:`all_wall_terms`' bits without FMA contraction: an entry off the
    list is not touching and adds an exact zero there, and a disk is listed at most once
    per wall, so its terms (at most two touching) add in slot order to the same sum. The
    sums over contacts run in slot order (``slot_sum``: the same bits at any capacity)."""
    n = position.shape[0]
    wg, wl = listed_wall_contacts(model, params, particles, walls, position, velocity,
                                  angular_velocity, history, dt, slots)
    valid = slots < 4 * n
    disk = jnp.where(valid, slots // 4, n)
    wall = jnp.where(valid, slots % 4, 0)
    wall_f = force_vectors(wg, wl)
    dtype = position.dtype
    force = jnp.zeros((n, 2), dtype).at[disk].add(wall_f, mode="drop")
    if model.friction and model.wall_friction:
        torque = jnp.zeros(n, dtype).at[disk].add(-wg.arm_i * wl.tangential_force,
                                                 mode="drop")
    else:
        torque = jnp.zeros(n, dtype)
    new_history = jnp.zeros(4 * n, dtype).at[jnp.where(valid, slots, 4 * n)].set(
        wl.history, mode="drop").reshape(n, 4)
    weighted = jnp.where(wg.touching[:, None], wall_f, 0.0)
    contact_point = position[jnp.where(valid, slots // 4, 0)] - wg.branch
    terms = jnp.concatenate([_outer(wg.branch, weighted), -_outer(contact_point, weighted),
                             jnp.stack([wl.normal_force, wl.normal_energy,
                                        wl.tangential_energy, wl.slip_energy,
                                        wl.damping_power], axis=1)], axis=1)
    sums = slot_sum(terms)
    return WallTerms(
        force=force, torque=torque, history=new_history,
        wall_force=-jax.ops.segment_sum(wall_f, wall, num_segments=4),
        stress=sums[0:4].reshape(2, 2) / walls.area,
        boundary_stress=sums[4:8].reshape(2, 2) / walls.area,
        count=jnp.sum(wg.touching), sliding=jnp.sum(wl.sliding), normal_sum=sums[8],
        max_overlap=jnp.max(jnp.where(wg.touching, wg.overlap, 0.0), initial=0.0),
        normal_energy=sums[9], tangential_energy=sums[10], slip_energy=sums[11],
        damping_power=sums[12])


def _outer(branch, force):
    """(K, 4) terms l_a F_b of a Love–Weber sum, in the order xx, xy, yx, yy."""
    return jnp.stack([branch[:, 0] * force[:, 0], branch[:, 0] * force[:, 1],
                      branch[:, 1] * force[:, 0], branch[:, 1] * force[:, 1]], axis=1)


def compute_forces(
    model: ContactModel,
    params: ContactParams,
    particles: Particles,
    walls: Walls,
    position: jnp.ndarray,
    velocity: jnp.ndarray,
    angular_velocity: jnp.ndarray,
    idx: jnp.ndarray,
    pair_history: jnp.ndarray,
    wall_history: jnp.ndarray,
    dt=0.0,
    fan_in=None,
    wall_slots=None,
) -> ForceResult:
    """Forces, torques and new histories for one configuration.

    Args:
      model, params: the contact law.
      particles: radii and masses.
      walls: wall positions and velocities.
      position, velocity, angular_velocity: (N, 2), (N, 2), (N,).
      idx: (2, C) half pair list (empty slots hold N).
      pair_history, wall_history: (C,) and (N, 4) tangential histories.
      dt: time over which the histories advance with the relative tangential velocity;
        0 gives a pure force evaluation that leaves the history unchanged.
      fan_in: the list's fan-in table (:attr:`~jaxgran.neighbors.PairList.fan_in`), or
        None to sum the pair ends with a segment sum (the same bits, slower).
      wall_slots: the disk–wall list's slots (:attr:`~jaxgran.wall_list.WallList.slots`),
        or None (or no slots) to evaluate every disk against every wall.

    Returns:
      A :class:`ForceResult`.
    """
    n = position.shape[0]
    pg, pl = pair_contacts(model, params, particles, position, velocity, angular_velocity,
                           idx, pair_history, dt)
    if wall_slots is None or wall_slots.shape[-1] == 0:
        w = all_wall_terms(model, params, particles, walls, position, velocity,
                           angular_velocity, wall_history, dt)
    else:
        w = listed_wall_terms(model, params, particles, walls, position, velocity,
                              angular_velocity, wall_history, dt, wall_slots)
    pair_f = force_vectors(pg, pl)
    if model.friction:
        torque_i = -pg.arm_i * pl.tangential_force
        torque_j = -pg.arm_j * pl.tangential_force
    else:
        torque_i = torque_j = jnp.zeros_like(pl.tangential_force)
    # Both ends of every pair, each pair evaluated once.
    force = sum_pair_ends(idx, n, pair_f, -pair_f, fan_in) + w.force
    torque = sum_pair_ends(idx, n, torque_i, torque_j, fan_in) + w.torque
    # The pair sums (stress, energies, dissipation) in slot order. Each group is its own
    # scatter, so that XLA drops the groups a caller does not use (an MD step needs only
    # the dissipation; one scatter of every column cost a step 10 %).
    weighted = jnp.where(pg.touching[:, None], pair_f, 0.0)
    pair_stress = slot_sum(_outer(pg.branch, weighted)).reshape(2, 2) / walls.area
    pair_normal, pair_normal_energy, pair_tangential_energy, pair_slip, pair_damping = (
        slot_sum(x) for x in (pl.normal_force, pl.normal_energy, pl.tangential_energy,
                                  pl.slip_energy, pl.damping_power))
    num_contacts = jnp.sum(pg.touching)
    total = num_contacts + w.count
    normal_sum = pair_normal + w.normal_sum
    max_overlap = jnp.maximum(
        jnp.max(jnp.where(pg.touching, pg.overlap, 0.0), initial=0.0), w.max_overlap)
    return ForceResult(
        force=force,
        torque=torque,
        pair_history=pl.history,
        wall_history=w.history,
        wall_force=w.wall_force,
        stress=pair_stress + w.stress,
        pair_stress=pair_stress,
        boundary_stress=w.boundary_stress,
        num_contacts=num_contacts,
        num_wall_contacts=w.count,
        num_sliding=jnp.sum(pl.sliding) + w.sliding,
        mean_contact_force=jnp.where(total > 0, normal_sum / jnp.maximum(total, 1), 0.0),
        max_overlap=max_overlap,
        normal_energy=pair_normal_energy + w.normal_energy,
        tangential_energy=pair_tangential_energy + w.tangential_energy,
        slip_energy=pair_slip + w.slip_energy,
        damping_power=pair_damping + w.damping_power,
    )
