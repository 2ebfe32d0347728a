"""Directions in contact-parameter space: the tangents that the forward and quasi-static
derivatives (:mod:`jaxgran.gradients.forward`, :mod:`jaxgran.gradients.quasistatic`) run
along, and the check that a model can be differentiated along them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.pytrees import replace

#: the contact parameters a tangent may name (the leaves of ``ContactParams``)
PARAMETERS = ("k_n", "k_t", "gamma_n", "gamma_t", "mu", "mu_wall", "reset_ratio")


def system_tangent(system, **directions):
    """A tangent of ``system`` that is zero except for the named contact parameters.

    Example:
      >>> d = system_tangent(system, mu=1.0)   # d/d mu
    """
    unknown = set(directions) - set(PARAMETERS)
    if unknown:
        raise ValueError(f"unknown contact parameters {sorted(unknown)}; use {PARAMETERS}")
    zero = jax.tree_util.tree_map(jnp.zeros_like, system)
    params = replace(zero.params, **{k: jnp.full_like(getattr(zero.params, k), v)
                                     for k, v in directions.items()})
    return replace(zero, params=params)


def check_direction(model, d_params) -> None:
    """Refuse a derivative along ``mu_wall`` of a model whose walls are frictionless
    (``ContactModel.wall_friction`` False, what :func:`jaxgran.build.build_model` gives at
    ``mu_wall = 0``): its wall law does not read ``mu_wall``, so the derivative would come
    out zero where it is not. Traced tangents (inside ``jit``) are not checked."""
    if model.wall_friction or not model.friction:
        return
    try:
        along = float(np.max(np.abs(np.asarray(d_params.mu_wall))))
    except jax.errors.TracerArrayConversionError:
        return
    if along:
        raise ValueError("a derivative along mu_wall needs the walls' friction terms: build "
                         "the model with ContactModel(wall_friction=True) (build_model "
                         "leaves them out at [contact].mu_wall = 0)")


def with_params(system, **values):
    """``system`` with some contact parameters replaced (differentiable leaves)."""
    return replace(system, params=replace(system.params, **values))


__all__ = ["PARAMETERS", "check_direction", "system_tangent", "with_params"]
