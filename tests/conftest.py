"""Test set-up: float64 available (tests pick their dtype explicitly), shared scenes."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import jaxgran as jg  # noqa: E402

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
