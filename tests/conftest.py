"""Test set-up: float64 available (tests pick their dtype explicitly), shared scenes, the
persistent compilation cache, and one tiny trained run shared by the whole session.

Tiers: ``python -m pytest -m "not integration" -n 2`` is the everyday fast tier; tests marked
``integration`` (LAMMPS, sharding, dt scans, long relaxations, finite-difference gradient
checks, the docs examples and notebooks) run as well under plain ``python -m pytest``."""

import dataclasses
import os
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
# Compiled programs are kept on disk between runs (most of the suite's time is XLA
# compilation). The folder is git-ignored; JAX_COMPILATION_CACHE_DIR chooses another and
# JAX_ENABLE_COMPILATION_CACHE=false turns the cache off. Subprocesses (the CLI tests, the
# docs examples and notebooks) inherit the folder through the environment.
# Every program is cached, not only those that took over a second to compile: the suite
# compiles thousands of small ones, and loading one is far cheaper than compiling it.
CACHE_DIR = Path(__file__).resolve().parents[1] / ".jax_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(CACHE_DIR))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

import jax.numpy as jnp  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.config import Config  # noqa: E402

DTYPES = [jnp.float32, jnp.float64]
# Relative tolerance per dtype for quantities that should agree to round-off.
RTOL = {jnp.float32: 2e-4, jnp.float64: 1e-10}


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Free every compiled program after each test module. A whole suite in one process
    otherwise keeps thousands of executables loaded (jax's caches and jaxgran's cached jit
    wrappers), and the executable memory mappings approach the kernel's limit
    (vm.max_map_count = 65530), where XLA's compiler crashed with a segmentation fault."""
    yield
    jg.clear_caches()


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


def make_scene(n=60, *, phi=0.86, seed=0, dtype=jnp.float64, model=None, params=None,
               skin=0.3, mode="skin", packing=None, capacity_multiplier=1.5):
    """A random bidisperse configuration squeezed to ``phi`` between walls.

    ``capacity_multiplier`` is the head-room of both pair-list buffers (jax-md's and the
    pair slots): 1.0 gives a list that overflows at the first new pair."""
    model = model or jg.ContactModel()
    params = params or jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0,
                                         gamma_t=10.0, mu=0.3, mu_wall=0.3, dtype=dtype)
    rng = np.random.default_rng(seed)
    radius = jg.bidisperse_radii(n)
    area = np.pi * np.sum(radius**2) / phi
    lengths = np.array([np.sqrt(area * 0.56), np.sqrt(area / 0.56)])
    if packing is None:
        position = rng.uniform(0.9 * radius[:, None], lengths - 0.9 * radius[:, None], (n, 2))
    else:
        position = packing
    particles = jg.make_particles(radius, dtype=dtype)
    walls = jg.make_walls(np.zeros(2), lengths, dtype)
    pair_fns = jg.pair_list_fns(lengths, radius, skin=skin, mode=mode,
                                capacity_multiplier=capacity_multiplier,
                                pair_headroom=capacity_multiplier)
    system = jg.System(params, particles, walls)
    pos = jnp.asarray(position, dtype)
    state = jg.initial_state(model, system, pos, pair_fns.allocate(pos, radius=radius))
    return model, pair_fns, system, state


# The session's tiny training run: 2 members of 40 disks, 2 cycles to P_max = 10.
TINY_RUN = Config.from_dict({
    "run": {"name": "tiny", "members": 2, "seed": 3},
    "packing": {"n": 40, "phi": 0.76},
    "protocol": {"p_max": 10.0, "strain_step": 3e-3, "n_cycles": 2},
    "output": {"figures": False},
})


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A finished run: its output folder (treat as read-only), config and Results."""
    folder: Path
    config: Config
    results: object = dataclasses.field(repr=False)


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory) -> TrainedRun:
    """:data:`TINY_RUN` trained once per session; tests that only read a finished run share
    it instead of training their own."""
    from jaxgran.runner import run

    folder = tmp_path_factory.mktemp("trained_run")
    return TrainedRun(folder, TINY_RUN, run(TINY_RUN, folder, progress=False))


def interrupted_run(monkeypatch, config, out, stop, **kwargs):
    """Run ``config`` into ``out`` with a checkpoint after every chunk and a Ctrl-C right
    after the first save for which ``stop(results, saves_so_far)`` is true, as a user's
    interruption; returns when the run has stopped (the saved file is then in ``out``)."""
    import jaxgran.runner as runner_module
    from jaxgran.results import Results

    monkeypatch.setattr(runner_module, "SAVE_EVERY_S", 0.0)
    real, calls = Results.save, []

    def save_then_stop(self, path):
        written = real(self, path)
        calls.append(self.cycles_done)
        if stop(self, len(calls)):
            raise KeyboardInterrupt
        return written

    monkeypatch.setattr(Results, "save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        runner_module.run(config, out, progress=False, **kwargs)
    monkeypatch.setattr(Results, "save", real)
