"""Relaxation to mechanical equilibrium: FIRE and damped MD, with shared criteria.

Each method is three pure functions (start, move, land; :mod:`jaxgran.relax.base`); the
loops of :mod:`jaxgran.relax.loop` and the in-flight training driver run any of them.
"""

from jaxgran.relax.base import RelaxMove, RelaxResult, finish, relax_result, relax_status
from jaxgran.relax.convergence import Residual, Tolerance, is_converged, residual
from jaxgran.relax.damped import DampedConfig, DampedLoop
from jaxgran.relax.fire import FireConfig, FireLoop
from jaxgran.relax.loop import (
    Method,
    damped_relax,
    fire_relax,
    method,
    relax_batch,
    relax_one,
    uses_dashpots,
)

__all__ = ["DampedConfig", "DampedLoop", "FireConfig", "FireLoop", "Method", "RelaxMove",
           "RelaxResult", "Residual", "Tolerance", "damped_relax", "finish", "fire_relax",
           "is_converged", "method", "relax_batch", "relax_one", "relax_result",
           "relax_status", "residual", "uses_dashpots"]
