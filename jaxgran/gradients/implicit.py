"""Reverse mode at equilibrium: implicit differentiation of the force balance.

A relaxed state satisfies G(x*, theta) = 0, where G is the residual force and torque of
every disk. The derivative of a scalar J(x*, theta) is

    dJ/dtheta = dJ/dtheta|_x - lambda^T dG/dtheta,   with   K^T lambda = dJ/dx,

K = dG/dx the stiffness at the relaxed state. The FIRE iterations are not differentiated:
the primal comes from :func:`~jaxgran.relax.fire_relax` (under ``stop_gradient``), the
derivative from one adjoint solve, matrix-free (K^T w products by ``jax.vjp``; GMRES).

Which tangential state is held fixed
------------------------------------
With friction the force balance depends on the tangential history xi, which the
relaxation accumulated along its path. The linearisation keeps each contact's history at
its relaxed value xi* and lets it change only by the contact's elastic tangential
displacement under a perturbation: displacing the disks by u (translations, and rotations
as arc lengths R dphi) gives xi = xi* + T u, the Mindlin increment of a sticking contact
(the engine's own history update with velocity u over a unit time, so the midpoint rule
and the wall contacts are treated exactly as in a step). This is the incremental
quasi-static (sticking) stiffness. The history anchors are relative to where the
relaxation started: moving the starting positions x0 by v shifts every anchor by -T v, so
dx*/dx0 is the part of the response carried by the tangential springs (zero without
friction, where the relaxed state does not depend on where the relaxation began within
its basin). Which contacts are held *sliding* is decided as in the quasi-static tangent
(:func:`~jaxgran.gradients.held.sliding_sets`): with reset ratio 1, those within
``Adjoint.slide_tolerance`` of their Coulomb limit stay at it (their tangential force
follows mu F_n); under a reset ratio below 1 every contact is held sticking (a slip is a
jump there). Contacts that open or close, and slips that start or stop, are outside the
linearisation: there the derivative is one-sided. Every backward pass counts the contacts
within a tolerance of their limit or at zero gap (:func:`edge_contacts`) and warns when
there are any.

The dashpots do no work at equilibrium (every velocity is zero), so gamma_n' and gamma_t'
get zero gradient here: the static state does not depend on them once the history is held.
Their influence on which state the relaxation reaches is path dependence, available by
forward mode through the relaxation (:func:`jaxgran.gradients.forward`).

Rattlers (disks without contacts) and rotations held by no sticking contact are zero
modes of K. A small Tikhonov term (``Adjoint.regularization`` times the contact
stiffness) makes the solve well posed; such a mode carries no force, so it contributes
nothing to the gradient of any quantity built from contact forces.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.sparse.linalg import gmres

from jaxgran.pytrees import pytree_dataclass, replace
from jaxgran.forces import compute_forces
from jaxgran.gradients.held import Edges, edge_counts, sliding_sets, step_forces
from jaxgran.state import State, System


@dataclasses.dataclass(frozen=True)
class Adjoint:
    """Keyword-only settings of the implicit linear solves (static).

    Attributes:
      rtol: relative residual GMRES aims for.
      restart: Krylov dimension between restarts.
      maxiter: restarts allowed.
      regularization: Tikhonov term relative to the contact stiffness scale (zero modes).
      check: relative residual above which a solve is reported (a ``RuntimeWarning``
        naming what to change); the gradient is still returned.
      slide_tolerance: with reset ratio 1, a contact whose |F_t| >= (1 - slide_tolerance)
        mu F_n is held sliding (as ``Tangent.slide_tolerance``); None: every contact sticks.
        Also the tolerance of :class:`~jaxgran.gradients.held.Edges`' ``near_limit``.
      gap_tolerance: a pair whose overlap or gap is at most this times the sum of its radii
        counts as at zero gap (:class:`~jaxgran.gradients.held.Edges`).
      warn_edges: warn, on every backward pass, when some contact is at an edge.
    """

    rtol: float = 1e-11
    restart: int = 100
    maxiter: int = 50
    regularization: float = 1e-10
    check: float = 1e-6
    slide_tolerance: float | None = 1e-3
    gap_tolerance: float = 1e-8
    warn_edges: bool = True


@pytree_dataclass
class Anchor:
    """The relaxed state the linearisation is built around (no derivative flows into it).

    Fields:
      position: (N, 2) relaxed positions.
      idx: (2, C) its half pair list.
      pair_history, wall_history: (C,) and (N, 4) relaxed tangential histories.
      start: (N, 2) where the relaxation started (the history anchors' reference).
      scale: () contact stiffness scale (force / length) of the Tikhonov term.
      pair_sliding, wall_sliding: (C,), (N, 4) the contacts held sliding.
      edges: the contacts at which the derivative is one-sided.
    """

    position: jnp.ndarray
    idx: jnp.ndarray
    pair_history: jnp.ndarray
    wall_history: jnp.ndarray
    start: jnp.ndarray
    scale: jnp.ndarray
    pair_sliding: jnp.ndarray
    wall_sliding: jnp.ndarray
    edges: Edges


def make_anchor(model, system: System, relaxed: State, start=None,
                adjoint: Adjoint = Adjoint()) -> Anchor:
    """The anchor of ``relaxed`` (``start``: where its relaxation began; default: itself)."""
    sg = jax.lax.stop_gradient
    start = relaxed.position if start is None else start
    forces = compute_forces(model, sg(system.params), sg(system.particles), sg(system.walls),
                            sg(relaxed.position), jnp.zeros_like(relaxed.position),
                            jnp.zeros_like(relaxed.angular_velocity), relaxed.pairs.idx,
                            sg(relaxed.pairs.history), sg(relaxed.wall_history), 0.0)
    k_n = sg(system.params.k_n)
    if model.normal == "hertz":  # k_n' sqrt(delta R_eff) at the largest overlap, R_eff ~ 1/4
        scale = k_n * jnp.sqrt(jnp.maximum(forces.max_overlap, 1e-12) * 0.25)
    else:
        scale = k_n
    held = (sg(system.params), sg(system.particles), sg(system.walls), sg(relaxed.position),
            relaxed.pairs.idx, sg(relaxed.pairs.history), sg(relaxed.wall_history))
    pair_sliding, wall_sliding = sliding_sets(model, *held, adjoint.slide_tolerance)
    edges = edge_counts(model, *held, limit_tolerance=adjoint.slide_tolerance or 1e-3,
                        gap_tolerance=adjoint.gap_tolerance)
    return Anchor(position=sg(relaxed.position), idx=relaxed.pairs.idx,
                  pair_history=sg(relaxed.pairs.history), wall_history=sg(relaxed.wall_history),
                  start=sg(start), scale=scale, pair_sliding=pair_sliding,
                  wall_sliding=wall_sliding, edges=edges)


def edge_contacts(model, system: System, relaxed: State, *,
                  adjoint: Adjoint = Adjoint()) -> Edges:
    """The contacts of a relaxed state at which implicit derivatives are one-sided: within
    ``adjoint.slide_tolerance`` of their Coulomb limit, or at zero gap (host or ``jit``)."""
    return make_anchor(model, system, relaxed, adjoint=adjoint).edges


def displaced_forces(model, system: System, anchor: Anchor, u, start):
    """Forces at the anchor displaced by ``u`` (N, 3): translations and arc lengths R dphi.

    The tangential histories of the sticking contacts advance by their elastic
    displacement, relative to ``start`` moved from ``anchor.start``: the engine's history
    update with velocity ``u - (start - anchor.start)`` over unit time; the sliding ones
    stay at their limit. Walls are held still.
    """
    shift = jnp.concatenate([start - anchor.start, jnp.zeros_like(u[:, 2:])], axis=1)
    zero_pair = jnp.zeros_like(anchor.pair_history)
    return step_forces(model, system.params, system.particles, system.walls, anchor.position,
                       anchor.idx, anchor.pair_history, anchor.wall_history,
                       anchor.pair_sliding, anchor.wall_sliding, u, zero_pair,
                       jnp.zeros_like(anchor.wall_history), shift)


def balance(model, system: System, anchor: Anchor, u, start):
    """(N, 3) residual: force and torque / radius at the displaced anchor."""
    f = displaced_forces(model, system, anchor, u, start)
    return jnp.concatenate([f.force, (f.torque / system.particles.radius)[:, None]], axis=1)


def solve_adjoint(model, adjoint: Adjoint, system: System, anchor: Anchor, start, rhs,
                  *, transpose: bool = True):
    """Solve ``K^T lam = rhs`` (``transpose=False``: ``K lam = rhs``) at the anchor.

    Returns:
      ``(lam, relative_residual)``.
    """
    u0 = jnp.zeros(anchor.position.shape[:1] + (3,), anchor.position.dtype)
    g = lambda u: balance(model, system, anchor, u, start)  # noqa: E731
    eps = adjoint.regularization * anchor.scale
    if transpose:
        _, vjp = jax.vjp(g, u0)
        matvec = lambda w: vjp(w)[0] + eps * w  # noqa: E731
    else:
        matvec = lambda w: jax.jvp(g, (u0,), (w,))[1] + eps * w  # noqa: E731
    lam, _ = gmres(matvec, rhs, x0=jnp.zeros_like(rhs), tol=adjoint.rtol, atol=0.0,
                   restart=adjoint.restart, maxiter=adjoint.maxiter, solve_method="batched")
    norm = jnp.linalg.norm(rhs)
    residual = jnp.linalg.norm(matvec(lam) - rhs) / jnp.where(norm > 0, norm, 1.0)
    return lam, residual


def _report(residual, check):
    residual = float(residual)
    if not residual <= check:
        warnings.warn(
            f"implicit adjoint solve reached a relative residual of {residual:.2e} (> "
            f"{check:g}): the stiffness at the relaxed state is singular or the relaxation "
            f"did not reach equilibrium. Relax to a tighter force_tolerance, raise "
            f"Adjoint(maxiter=...) / Adjoint(restart=...), or check "
            f"jaxgran.gradients.edge_contacts for contacts at an edge.", RuntimeWarning,
            stacklevel=2)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _displacement(model, adjoint, system, anchor, start):
    """u* = 0 at the anchor; its derivative is the implicit one (``custom_vjp``)."""
    del system, start
    return jnp.zeros(anchor.position.shape[:1] + (3,), anchor.position.dtype)


def _displacement_fwd(model, adjoint, system, anchor, start):
    return _displacement(model, adjoint, system, anchor, start), (system, anchor, start)


def _zero_cotangent(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, dtype=jax.dtypes.float0)


def _report_edges(near_limit, zero_gap, slide_tolerance, gap_tolerance):
    near_limit, zero_gap = int(np.sum(near_limit)), int(np.sum(zero_gap))
    if near_limit or zero_gap:
        warnings.warn(
            f"implicit gradient at a state with {near_limit} contact(s) within "
            f"{slide_tolerance:g} of their Coulomb limit and {zero_gap} at zero gap (within "
            f"{gap_tolerance:g} of the radii): the derivative is one-sided there (a slip "
            f"that starts or stops, a contact that opens or closes); compare finite "
            f"differences on both sides, or jaxgran.gradients.edge_contacts",
            RuntimeWarning, stacklevel=2)


def _displacement_bwd(model, adjoint, residuals, u_bar):
    system, anchor, start = residuals
    lam, residual = solve_adjoint(model, adjoint, system, anchor, start, u_bar)
    jax.debug.callback(_report, residual, adjoint.check)
    if adjoint.warn_edges:
        jax.debug.callback(_report_edges, anchor.edges.near_limit, anchor.edges.zero_gap,
                           adjoint.slide_tolerance or 1e-3, adjoint.gap_tolerance)
    u0 = jnp.zeros_like(u_bar)
    _, vjp = jax.vjp(lambda sy, st: balance(model, sy, anchor, u0, st), system, start)
    system_bar, start_bar = vjp(-lam)
    return system_bar, jax.tree_util.tree_map(_zero_cotangent, anchor), start_bar


_displacement.defvjp(_displacement_fwd, _displacement_bwd)


def newton_polish(model, system: System, anchor: Anchor, start=None, *, steps: int = 3,
                  adjoint: Adjoint = Adjoint()) -> Anchor:
    """Newton steps on the anchored force balance, from a FIRE result to round-off.

    Each step solves ``K du = -G`` and is kept only if it lowers the largest residual; the
    histories move with the displacement (sticking contacts). ``start``: the relaxation's
    start (default ``anchor.start``; another one shifts the histories, see
    :func:`equilibrium`). Returns the new anchor; once a step is taken its histories
    include that shift and its ``start`` is ``start``.
    """
    sg = jax.lax.stop_gradient
    system = sg(system)
    start = anchor.start if start is None else sg(start)
    zero = jnp.zeros(anchor.position.shape[:1] + (3,), anchor.position.dtype)

    def worst(a):
        return jnp.max(jnp.abs(balance(model, system, a, zero, start)))

    for _ in range(steps):
        g = balance(model, system, anchor, zero, start)
        du, _ = solve_adjoint(model, adjoint, system, anchor, start, -g, transpose=False)
        f = displaced_forces(model, system, anchor, du, start)
        # The moved anchor's histories already hold T (du - shift of the start): measured
        # from ``start`` itself, the balance at u = 0 keeps them as they are.
        moved = replace(anchor, position=anchor.position + du[:, :2],
                        pair_history=f.pair_history, wall_history=f.wall_history,
                        start=start)
        better = worst(moved) < worst(anchor)
        anchor = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), moved, anchor)
    return anchor


def equilibrium(model, system: System, relaxed: State, *, start=None, reference_start=None,
                adjoint: Adjoint = Adjoint(), polish: int = 0):
    """A relaxed state whose derivatives are the implicit ones.

    Args:
      model: contact switches.
      system: params, particles and walls; derivatives flow to ``params`` and ``walls``.
      relaxed: the state a relaxation reached (its values are used, never differentiated).
      start: where that relaxation started (derivatives flow to it); default ``relaxed``'s
        own positions (then no history anchor moves).
      reference_start: where the relaxation that produced ``relaxed`` really started, if
        ``start`` differs from it (a what-if: the histories are shifted by the elastic
        displacement ``-T (start - reference_start)`` and, with ``polish``, the balance
        solved again). Default: ``start``.
      adjoint: the linear-solve settings.
      polish: Newton steps on the anchored balance before linearising (0: use the FIRE
        state as it is; 2-3 bring the residual to round-off).

    Returns:
      ``(state, forces)``: the relaxed :class:`~jaxgran.state.State` (zero velocities) and
      its :class:`~jaxgran.forces.ForceResult` (stress, energies, wall forces, contact
      counts) without dashpots, both carrying implicit derivatives. The result's
      ``slip_energy`` and ``damping_power`` are not meaningful.

    Example:
      >>> def p_of(params):
      ...     system_p = jg.System(params, system.particles, system.walls)
      ...     _, forces = equilibrium(model, system_p, relaxed)
      ...     return jg.pressure(forces.stress)
      >>> jax.grad(p_of)(system.params)
    """
    own_start = start is None
    reference = start if reference_start is None else reference_start
    anchor = make_anchor(model, system, relaxed, reference, adjoint)
    start = anchor.start if own_start else start
    if polish:
        anchor = newton_polish(model, system, anchor, start, steps=polish, adjoint=adjoint)
    u = _displacement(model, adjoint, system, anchor, start)
    forces = displaced_forces(model, system, anchor, u, start)
    n = relaxed.position.shape[0]
    state = replace(relaxed, position=anchor.position + u[:, :2],
                    velocity=jnp.zeros_like(relaxed.velocity),
                    angular_velocity=jnp.zeros(n, relaxed.position.dtype),
                    force=forces.force, torque=forces.torque,
                    pairs=replace(relaxed.pairs, history=forces.pair_history),
                    wall_history=forces.wall_history)
    return state, forces
