"""Relaxation to mechanical equilibrium: FIRE and damped MD, with shared criteria."""

from jaxgran.relax.convergence import Residual, Tolerance, is_converged, residual
from jaxgran.relax.damped import DampedConfig, damped_relax
from jaxgran.relax.fire import FireConfig, RelaxResult, fire_relax, fire_relax_batch

__all__ = ["DampedConfig", "FireConfig", "RelaxResult", "Residual", "Tolerance",
           "damped_relax", "fire_relax", "fire_relax_batch", "is_converged", "residual"]
