"""Contacts held sticking or sliding at a relaxed state, for both linearisations.

The implicit adjoint (:mod:`~jaxgran.gradients.implicit`) and the quasi-static tangent
(:mod:`~jaxgran.gradients.quasistatic`) linearise the force balance at a relaxed state
with each contact's state held: a *sticking* contact's history advances by its elastic
displacement (no Coulomb cap acts), a *sliding* one stays at its limit ``reset_ratio mu
F_n``. Both paths take the sets from :func:`sliding_sets`, so they classify a contact at
its Coulomb limit alike: sliding with LAMMPS's rule (reset ratio 1), sticking under a
reset ratio below 1 (a slip there is a jump, with no derivative).

:func:`edge_counts` counts the contacts where such a derivative is one-sided: within a
tolerance of their Coulomb limit, or at zero gap (about to open or to close).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass, replace
from jaxgran.forces import compute_forces, pair_contacts, wall_contacts


def static_params(params):
    """The contact constants without dashpots (they do no work at equilibrium)."""
    zero = jnp.zeros_like(params.gamma_n)
    return replace(params, gamma_n=zero, gamma_t=zero)


def _at_rest(model, params, particles, walls, position, idx, pair_history, wall_history):
    """Pair and wall ``(geometry, law)`` of a state evaluated at rest, histories as they are."""
    zeros = jnp.zeros_like(position)
    spin = jnp.zeros(position.shape[0], position.dtype)
    pg, pl = pair_contacts(model, params, particles, position, zeros, spin, idx,
                           pair_history, 0.0)
    wg, wl = wall_contacts(model, params, particles, walls, position, zeros, spin,
                           wall_history, 0.0)
    return pg, pl, wg, wl


def sliding_sets(model, params, particles, walls, position, idx, pair_history, wall_history,
                 slide_tolerance):
    """(C,), (N, 4) masks of the contacts held sliding at a relaxed state: those at their
    Coulomb limit, with ``reset_ratio = 1`` only (``slide_tolerance`` None: none), except
    the contacts of a disk whose every contact is at its limit."""
    if slide_tolerance is None or not model.friction:
        return jnp.zeros(idx.shape[1], bool), jnp.zeros(position.shape[:1] + (4,), bool)
    _, pl, _, wl = _at_rest(model, params, particles, walls, position, idx, pair_history,
                            wall_history)
    # Only LAMMPS's rule (reset_ratio 1) slides continuously at the limit; under a reset
    # ratio below 1 a contact at its limit slips by a jump, so it is held sticking.
    continuous = params.reset_ratio >= 1.0
    limit = lambda law, mu: (jnp.abs(law.tangential_force)  # noqa: E731
                             >= (1 - slide_tolerance) * mu * law.normal_force) & (
                                 law.normal_force > 0) & continuous
    pair_sliding, wall_sliding = limit(pl, params.mu), limit(wl, params.mu_wall)
    # A disk whose every contact slides has no rotational stiffness: its spin is a zero
    # mode of K that a change of mu loads (the torques mu F_n arm cannot balance), and the
    # tangent would blow up through it. Such a disk's contacts are held sticking.
    n = position.shape[0]
    valid = idx[0] < n
    ends = jnp.concatenate([jnp.where(valid, idx[0], n), jnp.where(valid, idx[1], n)])
    count = lambda pair, wall: (jax.ops.segment_sum(  # noqa: E731
        jnp.concatenate([pair, pair]).astype(jnp.int32), ends, num_segments=n + 1)[:n]
        + jnp.sum(wall, axis=1))
    touching = count(pl.normal_force > 0, wl.normal_force > 0)
    all_sliding = (touching > 0) & (count(pair_sliding, wall_sliding) == touching)
    free = jnp.concatenate([all_sliding, jnp.zeros(1, bool)])
    pair_free = free[jnp.where(valid, idx[0], n)] | free[jnp.where(valid, idx[1], n)]
    return pair_sliding & ~pair_free, wall_sliding & ~all_sliding[:, None]


NO_CAP = 1e100  # the friction coefficient of a contact held sticking: no cap acts


def pinned_history(history, sliding):
    """History inputs that make the cap act on the sliding contacts (sign kept): the
    trial force is far beyond mu F_n, so the law resets it to reset_ratio mu F_n."""
    big = 1e6 * (jnp.abs(history) + 1.0)
    return jnp.where(sliding, jnp.where(history < 0, -big, big), history)


def step_forces(model, params, particles, walls, anchor_position, idx, pair_history,
                wall_history, pair_sliding, wall_sliding, u, eta_pair, eta_wall, shift):
    """Forces at the anchor displaced by ``u`` (N, 3), histories ``anchor + eta`` advanced by
    the elastic displacement of ``u - shift`` (sticking, no Coulomb cap), sliding contacts
    at the limit ``reset_ratio mu F_n``."""
    walls = replace(walls, velocity_lo=jnp.zeros_like(walls.velocity_lo),
                    velocity_hi=jnp.zeros_like(walls.velocity_hi))
    move = u - shift
    # the sets are held: a sticking contact never meets the cap, a sliding one always does
    params = replace(params, mu=jnp.where(pair_sliding, params.mu, NO_CAP),
                     mu_wall=jnp.where(wall_sliding, params.mu_wall, NO_CAP))
    return compute_forces(model, static_params(params), particles, walls,
                          anchor_position + u[:, :2], move[:, :2],
                          move[:, 2] / particles.radius, idx,
                          pinned_history(pair_history + eta_pair, pair_sliding),
                          pinned_history(wall_history + eta_wall, wall_sliding), 1.0)


@pytree_dataclass
class Edges:
    """Contacts at which a derivative at the relaxed state is one-sided.

    Fields:
      near_limit: () disk–disk and disk–wall contacts whose tangential force lies within
        ``limit_tolerance`` of mu F_n (relative), whether held sliding or sticking: a
        perturbation one way slides them, the other way sticks them.
      zero_gap: () pairs and disk–wall pairs whose overlap or gap is at most
        ``gap_tolerance`` times the sum of the radii (the disk's radius for a wall): a
        contact about to open or to close.
    """

    near_limit: jnp.ndarray
    zero_gap: jnp.ndarray


def edge_counts(model, params, particles, walls, position, idx, pair_history, wall_history,
                *, limit_tolerance=1e-3, gap_tolerance=1e-8) -> Edges:
    """:class:`Edges` of a relaxed state (evaluated at rest, the histories as they are)."""
    pg, pl, wg, wl = _at_rest(model, params, particles, walls, position, idx, pair_history,
                              wall_history)
    n = position.shape[0]
    valid = idx[0] < n
    i, j = jnp.where(valid, idx[0], 0), jnp.where(valid, idx[1], 0)
    radius = particles.radius

    def near(law, mu):
        bound = mu * law.normal_force
        return (law.normal_force > 0) & (
            jnp.abs(jnp.abs(law.tangential_force) - bound) <= limit_tolerance * bound)

    near_limit = jnp.zeros((), jnp.int32)
    if model.friction:
        near_limit = (jnp.sum(near(pl, params.mu) & valid)
                      + jnp.sum(near(wl, params.mu_wall))).astype(jnp.int32)
    pair_gap = valid & (jnp.abs(pg.overlap) <= gap_tolerance * (radius[i] + radius[j]))
    wall_gap = jnp.abs(wg.overlap) <= gap_tolerance * radius[:, None]
    return Edges(near_limit=near_limit,
                 zero_gap=(jnp.sum(pair_gap) + jnp.sum(wall_gap)).astype(jnp.int32))
