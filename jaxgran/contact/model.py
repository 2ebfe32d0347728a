"""Contact-law parameters (array leaves) and the static choice of law.

Reduced units throughout: length = small-disk diameter, mass = disk mass, and time such
that the stiffness ``k_n`` carries the units of force / length^(3/2) (Hertz) or
force / length (Hooke).

The law is the seed's (Bandi et al., SI, "Details of the Numerical Simulations"):

    F_n = k_n' a delta - gamma_n' m_eff a v_n          (never attractive: F_n >= 0)
    F_t = -k_t' a t    - gamma_t' m_eff a v_t          (Coulomb: |F_t| <= mu F_n)

with ``a = sqrt(delta R_eff)`` for Hertz–Mindlin and ``a = 1`` for the linear (Hooke) law.
The SI writes the damping as ``(gamma'/2) sqrt(delta R) v``; all its disks have unit mass, so
``m_eff = 1/2`` and the two forms are identical. Writing it with ``m_eff`` is what LAMMPS's
``damping viscoelastic`` does, keeps the law well defined against a wall (``m_eff = m_i``)
and for unequal masses.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp

from jaxgran.pytrees import pytree_dataclass

NormalLaw = Literal["hertz", "hooke"]
ContactPoint = Literal["midpoint", "lammps"]
HistoryUpdate = Literal["midpoint", "endpoint"]


@pytree_dataclass
class ContactParams:
    """Material constants of the contact law. Every field is a scalar array leaf.

    Fields:
      k_n: normal stiffness k_n' (Hertz: force/length^1.5; Hooke: force/length).
      k_t: tangential stiffness k_t' (same units as ``k_n``).
      gamma_n: normal damping gamma_n' (1/(time length^0.5) for Hertz, 1/time for Hooke).
      gamma_t: tangential damping gamma_t'.
      mu: disk–disk Coulomb friction coefficient.
      mu_wall: disk–wall Coulomb friction coefficient.
      reset_ratio: r in (0, 1]: after a slip the tangential force is reset to
        ``r * mu * F_n``. The seed uses 0.8; 1 is the LAMMPS convention.
    """

    k_n: jnp.ndarray
    k_t: jnp.ndarray
    gamma_n: jnp.ndarray
    gamma_t: jnp.ndarray
    mu: jnp.ndarray
    mu_wall: jnp.ndarray
    reset_ratio: jnp.ndarray


def contact_params(
    *,
    k_n: float,
    k_t: float,
    gamma_n: float = 0.0,
    gamma_t: float = 0.0,
    mu: float = 0.0,
    mu_wall: float = 0.0,
    reset_ratio: float = 0.8,
    dtype=None,
) -> ContactParams:
    """Build :class:`ContactParams`, validating values before any work starts.

    Args:
      k_n, k_t, gamma_n, gamma_t, mu, reset_ratio: see :class:`ContactParams`.
      mu_wall: disk–wall friction. Like every optional term here it defaults to off
        (frictionless walls), which is also the default of ``[contact].mu_wall``, so a
        Python user and a TOML user get the same walls.
      dtype: floating dtype of the leaves (default: JAX's default float).

    Returns:
      A ``ContactParams`` pytree.

    Example:
      >>> p = contact_params(k_n=1e5, k_t=1e5 * 2 / 7, mu=0.1)
    """
    values = dict(k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu,
                  mu_wall=mu_wall, reset_ratio=reset_ratio)
    for name, value in values.items():
        if not _is_concrete_number(value):
            continue  # traced values (inside grad/vmap) are the caller's responsibility
        if not jnp.isfinite(value):
            raise ValueError(f"contact parameter {name}={value!r} is not finite")
        if value < 0:
            raise ValueError(f"contact parameter {name}={value!r} must be >= 0")
    if _is_concrete_number(k_n) and k_n <= 0:
        raise ValueError(f"k_n={k_n!r} must be > 0: a contact needs a normal stiffness")
    if _is_concrete_number(reset_ratio) and not 0 < reset_ratio <= 1:
        raise ValueError(
            f"reset_ratio={reset_ratio!r} must lie in (0, 1]: the seed uses 0.8, LAMMPS 1"
        )
    dtype = dtype or jnp.result_type(float)
    return ContactParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})


def _is_concrete_number(value) -> bool:
    try:
        float(value)
        return True
    except (TypeError, Exception):  # tracers raise ConcretizationTypeError
        return False


@dataclasses.dataclass(frozen=True)
class ContactModel:
    """Static switches of the contact model (hashable; part of the compiled program).

    Attributes:
      normal: ``"hertz"`` (a = sqrt(delta R_eff), the seed's Hertz–Mindlin) or ``"hooke"``
        (a = 1, linear spring–dashpot with a linear tangential spring).
      friction: with ``False`` the scene pays for no tangential history and no rotation.
      wall_friction: with ``False`` the disk–wall contacts are frictionless and pay for no
        tangential terms (no history, torque, slip or tangential damping; ``mu_wall`` is
        not read). At ``mu_wall = 0`` this is the same force on every disk as with
        ``True``, whose capped tangential force is exactly zero, at about half the cost of
        the wall contacts; what differs is bookkeeping the frictionless wall should not
        have: with ``True`` a wall contact counts as sliding and its spring is left
        holding the dashpot force (``history = gamma_t' m v_t / k_t'``, energy
        ``k_t' a h^2 / 2``). :func:`jaxgran.build.build_model` sets it from
        ``[contact].mu_wall > 0``; derivatives with respect to ``mu_wall`` need ``True``.
      contact_point: lever arms from the disk centres to the contact point.
        ``"midpoint"`` is the SI verbatim: ``v_t = v_ij - v_n - (w_i + w_j) x r_ij / 2`` and
        ``tau_i = -r_ij x F_t / 2``, the same arm |r_ij|/2 for both disks. It is exact for
        equal radii and makes the tangential force do work exactly ``F_t . v_t`` (energy is
        conserved when nothing dissipates). ``"lammps"`` reproduces LAMMPS GRANULAR: the
        velocity uses the arms R_i and R_j, the torque uses R_i - delta/2 and R_j - delta/2.
      limit_damping: clamp the total normal force at zero so a contact never attracts
        (LAMMPS keyword ``limit_damping``). On by default, as the issue requires.
      history_update: how ``t += dt v_t`` is evaluated over a step that moved the disks
        from x(n) to x(n+1) with velocity v(n+1/2). ``"midpoint"`` takes the tangent and
        the lever arms at the midpoint configuration x(n+1/2) = x(n+1) - dt v / 2: the
        increment is then second order, like the positions, and energy is conserved to
        O(dt^2). ``"endpoint"`` takes them at x(n+1), which is first order and is what
        LAMMPS does by default (without ``synchronized_verlet``); use it to compare with
        LAMMPS.
    """

    normal: NormalLaw = "hertz"
    friction: bool = True
    wall_friction: bool = True
    contact_point: ContactPoint = "midpoint"
    limit_damping: bool = True
    history_update: HistoryUpdate = "midpoint"

    def __post_init__(self):
        if self.normal not in ("hertz", "hooke"):
            raise ValueError(f"ContactModel.normal={self.normal!r}: use 'hertz' or 'hooke'")
        if self.contact_point not in ("midpoint", "lammps"):
            raise ValueError(
                f"ContactModel.contact_point={self.contact_point!r}: use 'midpoint' (the SI)"
                " or 'lammps'"
            )
        if self.history_update not in ("midpoint", "endpoint"):
            raise ValueError(
                f"ContactModel.history_update={self.history_update!r}: use 'midpoint' or"
                " 'endpoint' (LAMMPS)"
            )
