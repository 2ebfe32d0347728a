"""The quasi-static tangent: forward sensitivities of a path, one linear solve per step.

Forward mode through FIRE (:mod:`jaxgran.gradients.forward`) differentiates the
relaxation's *dynamics*. Near marginally stable states those tangents grow exponentially
over the iterations (``docs/gradients.md`` measures 1e5 to 1e6 for d A_n/d mu on trained
loops), although the relaxed states themselves move smoothly. This module differentiates
the sequence of *relaxed* states instead, as the incremental (tangent-stiffness) analysis
of quasi-static mechanics does.

At step k the relaxed state x_k (translations and rotations as arc lengths R phi) solves
the force balance G(x_k; xi_k, theta) = 0, where the tangential history xi_k of each
contact is what it was after step k - 1 plus the elastic tangential displacement of the
step. A perturbation (u_k: displacements, eta_k: histories) then obeys

    K_k u_k = -(dG/dtheta dtheta + dG/dxi eta_in + dG/dshift shift),

* ``eta_in``: eta_{k-1} carried to this step's pair slots by pair key (a contact made in
  this step starts at 0, a broken one is dropped);
* ``shift``: u_{k-1} moved by the step's affine pre-displacement (which, in the engine,
  moves the disks without advancing any history): a *sticking* contact's history
  advances by the elastic displacement of u_k - shift, the engine's own history update
  with that velocity over unit time (midpoint rule and walls as in a step);
* a contact *sliding* at the relaxed state (its tangential force within ``slide_tolerance``
  of mu F_n) keeps sliding: its history follows the Coulomb limit
  ``reset_ratio mu F_n / (k_t' a)``, whatever its history perturbation was.
  Exception: a disk whose every contact is at its limit keeps them sticking (its spin
  would be a zero mode of K that a change of mu loads).

K_k is the stiffness at the relaxed state with these contact states (the rhs and K
from ``jax.jvp`` / ``jax.jacfwd`` of the force evaluation; dashpots do no work at
equilibrium and are left out). The sliding set, the contact set and the path (the wall
displacements) are those of the primal run: this is the derivative of the branch the run
took, one-sided where a contact opens, closes, starts or stops sliding within the
perturbation (:func:`~jaxgran.gradients.forward.path_events` counts those).

What it is the derivative of, exactly: the anchored map of :func:`anchored_path`, which
solves each step's balance by Newton with the histories updated as above (tested against
its central differences). The FIRE path differs from that map in one place: FIRE
integrates the history along its relaxation trajectory, the map in one increment per
step, a difference of the order of the strain step relative to the history increment.
The slip rule matters for what "sliding" means: with ``reset_ratio = 1`` (LAMMPS) a
sliding contact stays at its Coulomb limit and the branch is well defined. With the
seed's 0.8 a slip drops the force to 0.8 mu F_n, a jump: contacts that end a relaxation
at their limit (about 25 of 150 in a 64-disk packing) are about to jump, and the tangent
holds every contact sticking. It does not see the resets inside the relaxations either,
which is where mu acts under that rule, so d/d mu is then (nearly) zero by construction.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass
from jaxgran.gradients.held import sliding_sets, step_forces
from jaxgran.pair_ops import remap_history
from jaxgran.stress import observed_pressure, observed_stress, pressure
from jaxgran.walls import Walls


@dataclasses.dataclass(frozen=True)
class Tangent:
    """Keyword-only settings of the quasi-static tangent (static).

    Attributes:
      solver: ``"dense"`` (K built by ``jacfwd``, solved by LU: robust, for N up to a few
        hundred) or ``"gmres"`` (matrix-free, for larger N).
      sliding: hold the contacts at their Coulomb limit sliding (``False``: every contact
        sticks, the purely elastic incremental response).
      slide_tolerance: a contact whose |F_t| >= (1 - slide_tolerance) mu F_n at the
        relaxed state counts as sliding (FIRE stops at a finite residual, so the last
        slip's force is a little off the final mu F_n).
      regularization: Tikhonov term relative to the contact stiffness (rattlers and free
        rotations are zero modes of K; they carry no force).
      rtol, restart, maxiter: GMRES settings.
    """

    solver: str = "dense"
    sliding: bool = True
    slide_tolerance: float = 1e-3
    regularization: float = 1e-10
    rtol: float = 1e-11
    restart: int = 100
    maxiter: int = 50

    def __post_init__(self):
        if self.solver not in ("dense", "gmres"):
            raise ValueError(f"Tangent.solver={self.solver!r}: use 'dense' or 'gmres'")
        if not 0 <= self.slide_tolerance < 1:
            raise ValueError(f"Tangent.slide_tolerance={self.slide_tolerance!r} must lie "
                             f"in [0, 1)")


@pytree_dataclass
class StepAnchors:
    """The relaxed state after each step of a path (leading axis: steps).

    Fields:
      position: (S, N, 2).
      idx: (S, 2, C) pair slots.
      pair_history, wall_history: (S, C) and (S, N, 4) tangential histories.
      walls: stacked :class:`~jaxgran.walls.Walls` after each step.
      scale: (S,) the affine pre-displacement's factor along the compression axis
        (new / old box length; 1 without ``affine``).
    """

    position: jnp.ndarray
    idx: jnp.ndarray
    pair_history: jnp.ndarray
    wall_history: jnp.ndarray
    walls: Walls
    scale: jnp.ndarray


@pytree_dataclass
class TangentOutput:
    """Per step (leading axis: steps): the tangents of the relaxed states.

    Fields:
      pressure: (S,) dP.
      stress: (S, 2, 2) d(Love–Weber stress).
      displacement: (S, N, 3) du (translations, arc-length rotations R dphi).
      sliding: (S,) contacts counted as sliding at each step (their number, primal).
      residual: (S,) relative residual of each step's linear solve.
    """

    pressure: jnp.ndarray
    stress: jnp.ndarray
    displacement: jnp.ndarray
    sliding: jnp.ndarray
    residual: jnp.ndarray


def anchors_from_states(states, walls, start_walls, *, axis: int = 0,
                        affine: bool = True) -> StepAnchors:
    """:class:`StepAnchors` from stacked states and walls of a replay (one member)."""
    lengths = walls.hi[:, axis] - walls.lo[:, axis]
    before = jnp.concatenate([(start_walls.hi - start_walls.lo)[axis][None], lengths[:-1]])
    scale = lengths / before if affine else jnp.ones_like(lengths)
    return StepAnchors(position=states.position, idx=states.pairs.idx,
                       pair_history=states.pairs.history, wall_history=states.wall_history,
                       walls=walls, scale=scale)


def _balance(f, radius):
    return jnp.concatenate([f.force, (f.torque / radius)[:, None]], axis=1)


def _scale(model, params, max_overlap):
    if model.normal == "hertz":
        return params.k_n * jnp.sqrt(jnp.maximum(max_overlap, 1e-12) * 0.25)
    return params.k_n


def _solve(matvec, rhs, n, settings: Tangent, dtype):
    if settings.solver == "dense":
        basis = jnp.eye(3 * n, dtype=dtype).reshape(3 * n, n, 3)
        columns = jax.vmap(matvec)(basis)  # (3N, N, 3): K e_j
        k = columns.reshape(3 * n, 3 * n).T
        sol = jnp.linalg.solve(k, rhs.reshape(-1)).reshape(n, 3)
    else:
        from jax.scipy.sparse.linalg import gmres

        sol, _ = gmres(matvec, rhs, x0=jnp.zeros_like(rhs), tol=settings.rtol, atol=0.0,
                       restart=settings.restart, maxiter=settings.maxiter,
                       solve_method="batched")
    norm = jnp.linalg.norm(rhs)
    residual = jnp.linalg.norm(matvec(sol) - rhs) / jnp.where(norm > 0, norm, 1.0)
    return sol, residual


def _shift_of(u_prev, scale, axis):
    return u_prev.at[:, axis].multiply(scale)


def _step_map(model, particles, a: StepAnchors, base_params, params, carry,
              settings: Tangent, axis, newton: int):
    """One step of the anchored map: Newton from u = 0 on the step's balance.

    ``base_params``: the parameters the anchors were relaxed with (they fix the sliding
    set and the histories' reference); ``params``: those the balance is solved with.

    Returns ``(forces, u, pieces)``; ``pieces`` holds what a linearisation at the solution
    needs (the step's force function, its inputs, the sliding sets, the base histories).
    """
    u_prev, eta_prev, eta_wall_prev, idx_prev = carry
    n = a.position.shape[0]
    dtype = a.position.dtype
    base_params = jax.lax.stop_gradient(base_params)
    pair_sliding, wall_sliding = sliding_sets(
        model, base_params, particles, a.walls, a.position, a.idx, a.pair_history,
        a.wall_history, settings.slide_tolerance if settings.sliding else None)
    eta_in = remap_history(idx_prev, eta_prev, a.idx, n)
    shift = _shift_of(u_prev, a.scale, axis)

    def forces(u, p, e, ew, sh):
        return step_forces(model, p, particles, a.walls, a.position, a.idx, a.pair_history,
                           a.wall_history, pair_sliding, wall_sliding, u, e, ew, sh)

    zero = jnp.zeros((n, 3), dtype)
    anchor = forces(zero, base_params, 0 * eta_in, 0 * eta_wall_prev, 0 * shift)
    eps = settings.regularization * _scale(model, base_params, anchor.max_overlap)
    u = zero
    g = _balance(forces(u, params, eta_in, eta_wall_prev, shift), particles.radius)
    for _ in range(newton):
        matvec = lambda w, u=u: (jax.jvp(  # noqa: E731
            lambda v: _balance(forces(v, params, eta_in, eta_wall_prev, shift),
                               particles.radius), (u,), (w,))[1] + eps * w)
        du, _ = _solve(matvec, -g, n, settings, dtype)
        g_new = _balance(forces(u + du, params, eta_in, eta_wall_prev, shift),
                         particles.radius)
        # a step is kept only if it lowers the largest residual (a near-singular K at a
        # marginal state can send Newton far off)
        better = jnp.max(jnp.abs(g_new)) < jnp.max(jnp.abs(g))
        u = jnp.where(better, u + du, u)
        g = jnp.where(better, g_new, g)
    f = forces(u, params, eta_in, eta_wall_prev, shift)
    pieces = dict(forces=forces, inputs=(params, eta_in, eta_wall_prev, shift), eps=eps,
                  anchor=anchor, sliding=jnp.sum(pair_sliding) + jnp.sum(wall_sliding))
    return f, u, pieces


def _carry_of(f, u, anchor, a):
    # histories measured from the anchor's own contact-law output (for a sliding contact:
    # its limit at the anchor, which FIRE's last slip met only to its residual)
    return (u, f.pair_history - anchor.pair_history, f.wall_history - anchor.wall_history,
            a.idx)


def _initial_carry(start, anchors, n):
    zero = jnp.zeros((n, 3), start.position.dtype)
    # the first step's slots may differ from the start's (a rebuild): carry its capacity
    return (zero, remap_history(start.pairs.idx, jnp.zeros_like(start.pairs.history),
                                anchors.idx[0], n),
            jnp.zeros_like(start.wall_history), anchors.idx[0])


def quasi_static_tangent(model, system, start, anchors: StepAnchors, d_params, *,
                         axis: int = 0, newton: int = 2, settings: Tangent = Tangent(),
                         pressure_definition: str = "pairs") -> TangentOutput:
    """Tangents of every relaxed state of a path along the parameter direction ``d_params``.

    Pure JAX (a ``lax.scan`` over the steps); ``jit`` and ``vmap`` (over members or over
    directions) freely.

    Args:
      model: contact switches.
      system: the member's params and particles (its walls are not used: each step's
        walls are in ``anchors``).
      start: the state the path started from (its pair slots; its positions and histories
        do not depend on the parameters).
      anchors: the relaxed state after each step (:func:`record_anchors`).
      d_params: a tangent of ``system.params`` (e.g. ``system_tangent(system,
        mu=1.0).params``).
      axis: the compression axis (for the affine pre-displacement).
      newton: Newton steps that first solve each step's anchored balance at the primal
        parameters (0: linearise at FIRE's state itself; the sliding contacts, pinned at
        their limit, then leave a residual of the order of ``slide_tolerance`` and the
        tangent is the anchored map's derivative only to that order).
      settings: :class:`Tangent`.
      pressure_definition: the run's ``[protocol].pressure``: the stress ``pressure`` is of.

    Returns:
      :class:`TangentOutput`.
    """
    particles = system.particles
    params = jax.lax.stop_gradient(system.params)
    n = start.position.shape[0]

    def body(carry, a):
        base, tan = carry
        f, u, pc = _step_map(model, particles, a, params, params, base, settings, axis,
                             newton)
        forces, inputs = pc["forces"], pc["inputs"]
        eta_in, eta_wall, shift = tan[1], tan[2], _shift_of(tan[0], a.scale, axis)
        eta_in = remap_history(tan[3], eta_in, a.idx, n)

        def g_u(w):
            return jax.jvp(lambda v: _balance(forces(v, *inputs), particles.radius),
                           (u,), (w,))[1] + pc["eps"] * w

        _, rhs = jax.jvp(lambda *x: _balance(forces(u, *x), particles.radius), inputs,
                         (d_params, eta_in, eta_wall, shift))
        du, residual = _solve(g_u, -rhs, n, settings, f.force.dtype)
        _, d_f = jax.jvp(forces, (u,) + inputs, (du, d_params, eta_in, eta_wall, shift))
        d_p = pressure(observed_stress(d_f, pressure_definition))  # P is linear in it
        out = TangentOutput(pressure=d_p, stress=d_f.stress, displacement=du,
                            sliding=pc["sliding"], residual=residual)
        new_tan = (du, d_f.pair_history, d_f.wall_history, a.idx)
        return (_carry_of(f, u, pc["anchor"], a), new_tan), out

    init = _initial_carry(start, anchors, n)
    _, out = jax.lax.scan(body, (init, init), anchors)
    return out


def anchored_path(model, system, start, anchors: StepAnchors, params, *, axis: int = 0,
                  newton: int = 6, settings: Tangent = Tangent(),
                  pressure_definition: str = "pairs"):
    """The map the quasi-static tangent differentiates, solved by Newton (for checks).

    With the parameters ``params`` (the anchors were relaxed with ``system.params``),
    solve each step's balance ``G(u_k; eta_in, shift) = 0`` by ``newton`` Newton steps from
    u = 0, the contact and sliding sets held, and carry (u_k, eta_k) to the next step.

    Returns:
      ``(pressure (S,), max_residual (S,))``: P after each step and the largest force and
      torque / radius left by Newton.
    """
    particles = system.particles
    n = start.position.shape[0]

    def body(carry, a):
        f, u, pc = _step_map(model, particles, a, system.params, params, carry, settings,
                             axis, newton)
        worst = jnp.max(jnp.abs(_balance(f, particles.radius)))
        return _carry_of(f, u, pc["anchor"], a), (observed_pressure(f, pressure_definition),
                                                  worst)

    _, (p, worst) = jax.lax.scan(body, _initial_carry(start, anchors, n), anchors)
    return p, worst
