"""jaxgran.jit: every library program compiles with jaxgran's XLA options, the options
reach the compiler, a user's XLA_FLAGS win, and the MD motion keeps its bits."""

import pathlib

import jax
import numpy as np

import jaxgran as jg
from jaxgran import compiler

from conftest import make_scene

PACKAGE = pathlib.Path(jg.__file__).parent


def test_no_library_module_compiles_with_plain_jax_jit():
    offenders = [str(path.relative_to(PACKAGE)) for path in PACKAGE.rglob("*.py")
                 if path.name != "compiler.py" and "jax.jit" in path.read_text()]
    assert offenders == []


def test_user_xla_flags_name_the_option_and_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert compiler.compiler_options() == compiler.COMPILER_OPTIONS
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=dot")
    assert compiler.compiler_options() == {}


def test_option_reaches_the_compiler_and_md_keeps_its_bits():
    model, pair_fns, system, state = make_scene(80)
    rng = np.random.default_rng(2)
    state = jg.State(**{**state.__dict__,
                        "velocity": state.velocity + 0.05 * rng.normal(size=state.velocity.shape)})

    def run(s):
        def body(s, _):
            return jg.verlet_step(model, pair_fns, system, s, 1e-3)[0], None
        return jax.lax.scan(body, s, None, length=300)[0]

    ours = jg.jit(run)
    assert "%ynn_fusion" not in ours.lower(state).compile().as_text()
    a, b = jax.jit(run)(state), ours(state)
    assert int(a.pairs.rebuilds) >= 1
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
