"""Damped molecular dynamics: the seed's own relaxation (velocity Verlet + global damping).

Runs velocity Verlet with a global viscous damping rate until the same criteria as FIRE
hold (:mod:`jaxgran.relax.convergence`), so the two can be compared on the same state.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxgran.contact import ContactModel
from jaxgran.integrate import evaluate, verlet_step
from jaxgran.neighbors import PairListFns
from jaxgran.relax.convergence import Tolerance, residual
from jaxgran.relax.fire import RelaxResult, _status, finish
from jaxgran.state import State, System
from jaxgran import status as st


@dataclasses.dataclass(frozen=True)
class DampedConfig:
    """Damped-MD constants (static).

    Attributes:
      dt: the MD time step (check it against the stability bound on the host).
      global_damping: damping rate gamma_g (force -gamma_g m v, torque -gamma_g I w).
      tolerance: convergence criteria and ``max_steps``.
    """

    dt: float
    global_damping: float
    tolerance: Tolerance = Tolerance()

    def __post_init__(self):
        if not self.dt > 0:
            raise ValueError(f"damped MD needs dt > 0, got {self.dt!r}")
        if not self.global_damping > 0:
            raise ValueError(f"damped MD needs global_damping > 0, got {self.global_damping!r}")


def damped_relax(model: ContactModel, pair_fns: PairListFns, config: DampedConfig,
                 system: System, state: State) -> RelaxResult:
    """Relax with globally damped velocity Verlet (jit-able, vmap-able)."""
    particles = system.particles

    def body(carry):
        s, _, iteration, _ = carry
        new, forces = verlet_step(model, pair_fns, system, s, config.dt, config.global_damping)
        iteration = iteration + 1
        res = residual(forces, new, particles, config.tolerance)
        code = _status(new, forces, new.pairs.overflow, res, config.tolerance, iteration,
                       jnp.zeros((), bool))
        return new, forces, iteration, code

    first = evaluate(model, system, state, state.pairs, 0.0)
    res0 = residual(first, state, particles, config.tolerance)
    code0 = _status(state, first, state.pairs.overflow, res0, config.tolerance,
                    jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    carry = (state, first, jnp.zeros((), jnp.int32), code0)
    s, _, iterations, code = jax.lax.while_loop(lambda c: c[3] == st.RUNNING, body, carry)
    return finish(model, system, s, code, iterations, config.tolerance)
