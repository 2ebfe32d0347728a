"""jaxgran: a differentiable, vectorised JAX simulator of frictional granular matter.

Reduced units throughout: length = small-disk diameter, mass = disk mass. The library never
changes ``jax.config``; enable float64 yourself (``jax.config.update("jax_enable_x64",
True)``) when you need it, as the CLI and the tests do.

Layout (one responsibility per module):
  contact/   geometry, Hertz–Mindlin and Hooke laws, Coulomb cap with reset ratio
  walls      the four flat walls and their geometry
  neighbors  half pair lists over jax-md with history remapped by pair key
  forces     total forces, torques, wall forces, stress and energies of one configuration
  integrate  velocity Verlet, critical time step
  relax/     FIRE and damped MD as start/move/land functions, their loops, criteria
  stress     Love–Weber stress, pressure, packing fraction
  engine     host drivers: overflow reallocation, status -> errors
  packing    random starting configurations
  io/        starting configurations, snapshots, LAMMPS reference runner and data files
  protocol/  the in-flight ensemble driver (every member on its own protocol clock), the
             protocol seam, the seed's cyclic training, the quasi-static step, observables
  config     the TOML run configuration; build: build(config) assembles a run for the
             runner, experiments and benchmarks; runner: run(config); results: the file
  analysis/  power-law fits (optax) with a bootstrap; plots: the seed's figures
  gradients/ forward mode through replayed cycles, the quasi-static tangent, implicit
             adjoint at equilibrium, checkpointed dynamics; calibration: parameters
             from a target loop

The training workflow: ``run(Config.from_toml(path), out)``, then ``analyze(results)`` and
``plot(results, folder)`` (also the ``jaxgran`` command).
"""

from jaxgran import status
from jaxgran.contact import ContactModel, ContactParams, contact_params
from jaxgran.engine import relax, simulate, stack_pair_lists
from jaxgran.forces import ForceResult, compute_forces
from jaxgran.integrate import (
    check_time_step,
    critical_time_step,
    initial_state,
    velocity_verlet,
    verlet_step,
    verlet_step_batch,
)
from jaxgran.neighbors import PairList, PairListFns
from jaxgran.packing import (
    Packing,
    bidisperse_radii,
    pair_list_fns,
    polydisperse_radii,
    random_packing,
)
from jaxgran.particles import Particles, make_particles
from jaxgran.relax import DampedConfig, FireConfig, RelaxResult, Tolerance, damped_relax
from jaxgran.relax import fire_relax
from jaxgran.state import Dissipation, State, System
from jaxgran.stress import (
    love_weber_stress,
    packing_fraction,
    pressure,
    stress_trace,
    wall_pressure,
)
from jaxgran.walls import Walls, displace_walls, make_walls

__version__ = "0.1.0"


def clear_caches() -> None:
    """Drop every compiled program: jax's caches and jaxgran's cached jit wrappers (the
    next call of each compiles again). For long sessions that build many different runs."""
    import functools
    import gc
    import sys

    import jax

    for name, module in list(sys.modules.items()):
        if not name.startswith("jaxgran") or module is None:
            continue
        for key, value in list(vars(module).items()):
            # the cached jit wrappers; not neighbors' jax-md closures, whose identity keeps
            # lists of one geometry stackable
            if key.startswith("_compiled") and isinstance(value, functools._lru_cache_wrapper):
                value.cache_clear()
    jax.clear_caches()
    gc.collect()

# The training workflow (imports the pieces above).
from jaxgran.config import Config, ConfigError  # noqa: E402
from jaxgran.results import Results  # noqa: E402
from jaxgran.runner import run  # noqa: E402
from jaxgran.analysis.report import analyze  # noqa: E402
from jaxgran.plots import plot  # noqa: E402

__all__ = [
    "Config", "ConfigError", "Results", "analyze", "clear_caches", "plot", "run",
    "ContactModel", "ContactParams", "DampedConfig", "Dissipation", "FireConfig",
    "ForceResult", "Packing", "PairList", "PairListFns", "Particles", "RelaxResult", "State",
    "System", "Tolerance", "Walls", "bidisperse_radii", "check_time_step", "compute_forces",
    "contact_params", "critical_time_step", "damped_relax", "displace_walls", "fire_relax",
    "initial_state", "love_weber_stress", "make_particles", "make_walls", "packing_fraction",
    "pair_list_fns", "polydisperse_radii", "pressure", "random_packing", "relax", "simulate",
    "stack_pair_lists", "status", "stress_trace", "velocity_verlet", "verlet_step", "verlet_step_batch", "wall_pressure",
]
