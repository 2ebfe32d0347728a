"""The device side of the power-law fits: L-BFGS on y = y_inf + B n^(-theta), vmapped.

Parametrisation. The optimiser (optax L-BFGS with the zoom linesearch, under
``lax.while_loop``) works on (log B, theta, u) with y_inf = s * softplus(u), s = median |y|.
This keeps B > 0 and y_inf >= 0 without constraints, and puts all three unknowns on an O(1)
scale whatever the units of y. The model therefore assumes a decaying positive excess, B > 0.

:mod:`jaxgran.analysis.fit` prepares the data on the host, calls :func:`solve_one` (one fit)
or :func:`solve_many` (bootstrap resamples), and turns the result into physical parameters
with :func:`from_params`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu

from jaxgran.compiler import jit

# Iterations without a lower loss after which the solver stops (machine precision reached;
# the zoom linesearch may accept steps that do not decrease the loss at all).
PATIENCE = 10


class FitData(NamedTuple):
    """One fit's data, (N,) arrays padded and sanitised on the host (masked: y = 0, s = 1)."""

    log_n: jax.Array
    y: jax.Array
    scale: jax.Array  # s_n, the residual divisor
    mask: jax.Array  # 1.0 for points in the fit
    y_scale: jax.Array  # () median |y|, unit of the offset


class SolverState(NamedTuple):
    params: jax.Array  # (log B, theta[, u])
    opt_state: optax.OptState
    iteration: jax.Array
    best_loss: jax.Array
    stalled: jax.Array  # iterations since best_loss last went down


def residuals(params, data: FitData, offset: bool):
    """Weighted residuals (model - y) / s of the masked points."""
    amplitude, exponent = jnp.exp(params[0]), params[1]
    y_inf = data.y_scale * jax.nn.softplus(params[2]) if offset else 0.0
    model = y_inf + amplitude * jnp.exp(-exponent * data.log_n)
    return data.mask * (model - data.y) / data.scale


def loss(params, data: FitData, offset: bool):
    """Half the mean squared weighted residual."""
    return 0.5 * jnp.sum(residuals(params, data, offset) ** 2) / jnp.sum(data.mask)


def solve(params, data: FitData, max_iterations, tol, *, offset: bool):
    """L-BFGS from ``params``: returns (params, iterations, converged)."""
    loss_fn = functools.partial(loss, data=data, offset=offset)
    optimizer = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss_fn)
    tol = jnp.maximum(tol, 100 * jnp.finfo(params.dtype).eps)

    def close_enough(params):
        # The Gauss-Newton step to the optimum, not the gradient: a gradient tolerance
        # depends on the units of y and sigma, and the value-based linesearch stops
        # decreasing the loss (round-off) while the gradient is still far above 1e-12.
        # lstsq drops the offset direction once softplus saturates at the boundary y_inf = 0.
        jac = jax.jacfwd(residuals)(params, data, offset)
        step = jnp.linalg.lstsq(jac, residuals(params, data, offset))[0]
        return jnp.all(jnp.abs(step) <= tol * (1 + jnp.abs(params)))

    def cond(s: SolverState):
        going = (s.iteration < max_iterations) & (s.stalled < PATIENCE)
        return (s.iteration == 0) | (going & ~close_enough(s.params))

    def body(s: SolverState):
        value, grad = value_and_grad(s.params, state=s.opt_state)
        updates, opt_state = optimizer.update(grad, s.opt_state, s.params, value=value,
                                              grad=grad, value_fn=loss_fn)
        new_value = otu.tree_get(opt_state, "value")
        better = new_value < s.best_loss
        return SolverState(optax.apply_updates(s.params, updates), opt_state,
                            s.iteration + 1, jnp.minimum(new_value, s.best_loss),
                            jnp.where(better, 0, s.stalled + 1))

    inf = jnp.asarray(jnp.inf, params.dtype)
    s = jax.lax.while_loop(cond, body, SolverState(params, optimizer.init(params), 0, inf, 0))
    converged = close_enough(s.params) & jnp.all(jnp.isfinite(s.params))
    return s.params, s.iteration, converged


solve_one = jit(solve, static_argnames="offset")


@functools.partial(jit, static_argnames="offset")
def solve_many(params, data: FitData, max_iterations, tol, *, offset: bool):
    """:func:`solve` over a leading resample axis of ``params`` and ``data``."""
    one = functools.partial(solve, max_iterations=max_iterations, tol=tol, offset=offset)
    return jax.vmap(one)(params, data)


def device_data(n, y, scale, mask, y_scale, dtype) -> FitData:
    """Sanitise (..., N) host arrays and pad N to a power of two (fewer recompilations)."""
    width = max(16, 1 << (np.shape(mask)[-1] - 1).bit_length())

    def pad(a, fill):
        a = np.where(mask, a, fill)
        return np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])],
                      constant_values=fill)

    return FitData(*(jnp.asarray(a, dtype) for a in (
        pad(np.log(np.where(mask, n, 1.0)), 0.0), pad(y, 0.0), pad(scale, 1.0),
        pad(mask, False), y_scale)))


def to_params(guess, y_scale, offset):
    """Solver parameters (log B, theta[, u]) from a physical (B, theta, y_inf) guess."""
    amplitude, exponent, y_inf = guess
    log_amplitude = np.log(amplitude)
    if not offset:
        return np.array([log_amplitude, exponent])
    # Start off the boundary: softplus^-1(0) is -inf.
    ratio = max(y_inf / y_scale, 1e-3)
    return np.array([log_amplitude, exponent, ratio + np.log(-np.expm1(-ratio))])


def from_params(params, y_scale, offset):
    """Physical (B, theta, y_inf) from (..., 2 or 3) solver parameters, on the host."""
    y_inf = (y_scale * np.logaddexp(0.0, params[..., 2]) if offset
             else np.zeros_like(params[..., 0]))
    return np.exp(params[..., 0]), params[..., 1], y_inf
