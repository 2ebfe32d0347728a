"""jaxgran: a differentiable, vectorised JAX simulator of frictional granular matter.

Reduced units throughout: length = small-disk diameter, mass = disk mass. The library never
changes ``jax.config``; enable float64 yourself (``jax.config.update("jax_enable_x64",
True)``) when you need it, as the CLI and the tests do. Importing it adds one XLA:CPU flag
to ``XLA_FLAGS`` (:mod:`jaxgran.xla_flags`), so import it before the first JAX computation.

Layout (one responsibility per module):
  contact/   geometry, Hertz–Mindlin and Hooke laws, Coulomb cap with reset ratio
  walls      the four flat walls and their geometry
  neighbors  half pair lists over jax-md with history remapped by pair key
  forces     total forces, torques, wall forces, stress and energies of one configuration
  integrate  velocity Verlet, critical time step
  steps      many Verlet steps in one loop, the list's rebuild outside the step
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

The names below are imported on first use (PEP 562), so that ``import jaxgran`` and the
command line's ``--help`` and ``config`` do not pay for importing jax and compiling nothing.
"""

from __future__ import annotations

import importlib
import sys
import types

__version__ = "0.1.0"

from jaxgran.xla_flags import add_process_flag as _add_process_flag

_add_process_flag()  # before JAX starts a backend; see jaxgran/xla_flags.py

# Public name -> the module that defines it, imported on first access.
_EXPORTS = {
    **dict.fromkeys(["ContactModel", "ContactParams", "contact_params"], "jaxgran.contact"),
    **dict.fromkeys(["relax", "simulate"], "jaxgran.engine"),
    **dict.fromkeys(["ForceResult", "compute_forces"], "jaxgran.forces"),
    **dict.fromkeys(["check_time_step", "critical_time_step", "initial_state",
                     "velocity_verlet", "verlet_step", "verlet_step_batch"],
                    "jaxgran.integrate"),
    **dict.fromkeys(["verlet_steps", "verlet_steps_batch", "verlet_steps_each"],
                    "jaxgran.steps"),
    **dict.fromkeys(["PairList", "PairListFns"], "jaxgran.neighbors"),
    **dict.fromkeys(["Packing", "bidisperse_radii", "far_walls", "pair_list_fns",
                     "polydisperse_radii",
                     "random_packing", "random_packings"], "jaxgran.packing"),
    **dict.fromkeys(["Particles", "make_particles"], "jaxgran.particles"),
    **dict.fromkeys(["DampedConfig", "FireConfig", "RelaxResult", "Tolerance",
                     "damped_relax", "fire_relax"], "jaxgran.relax"),
    **dict.fromkeys(["Dissipation", "State", "System"], "jaxgran.state"),
    **dict.fromkeys(["love_weber_stress", "packing_fraction", "pressure", "stress_trace",
                     "wall_pressure"], "jaxgran.stress"),
    **dict.fromkeys(["Walls", "displace_walls", "make_walls"], "jaxgran.walls"),
    **dict.fromkeys(["Config", "ConfigError"], "jaxgran.config"),
    "Results": "jaxgran.results",
    "jit": "jaxgran.compiler",
    "run": "jaxgran.runner",
    "analyze": "jaxgran.analysis.report",
    "plot": "jaxgran.plots",
}
_SUBMODULES = ("status",)

__all__ = sorted([*_EXPORTS, *_SUBMODULES, "clear_caches"])


def _load(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"jaxgran.{name}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    if name != "relax":  # see _Package
        globals()[name] = value
    return value


def __getattr__(name: str):
    if name in _EXPORTS or name in _SUBMODULES:
        return _load(name)
    raise AttributeError(f"module 'jaxgran' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """``jaxgran.relax`` names both the subpackage and the engine's ``relax`` function. The
    import system binds a subpackage on its parent when it is first imported, which would
    shadow the function once anything imports ``jaxgran.relax.*``; this property keeps
    ``jaxgran.relax`` the function (the subpackage stays reachable through imports)."""

    relax = property(lambda self: _load("relax"), lambda self, value: None)


sys.modules[__name__].__class__ = _Package


def clear_caches() -> None:
    """Drop every compiled program: jax's caches and jaxgran's cached jit wrappers (the
    next call of each compiles again). For long sessions that build many different runs."""
    import functools
    import gc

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
