"""jaxgran.jit: every library program compiles with jaxgran's XLA options, the options
reach the compiler, a user's XLA_FLAGS win, the process flag of jaxgran.xla_flags takes
effect, and the MD motion is the same up to rounding."""

import pathlib

import jax
import numpy as np

import jaxgran as jg
from jaxgran import compiler, xla_flags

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
    assert compiler.compiler_options() == {"xla_cpu_use_fusion_emitters": False}
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=dot "
                                    "--xla_cpu_use_fusion_emitters=true")
    assert compiler.compiler_options() == {}


def test_process_flag_is_appended_unless_the_user_sets_backend_options():
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    xla_flags.add_process_flag(env)
    assert env["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=2 "
                                + xla_flags.PROCESS_FLAG)
    env = {}
    xla_flags.add_process_flag(env)
    assert env["XLA_FLAGS"] == xla_flags.PROCESS_FLAG
    for own in ("--xla_backend_extra_options=foo", "--xla_cpu_use_fusion_emitters=true"):
        env = {"XLA_FLAGS": own}
        xla_flags.add_process_flag(env)
        assert env["XLA_FLAGS"] == own


def test_multi_output_fusions_are_on_in_this_process():
    # conftest imports jaxgran before any JAX computation, as a user should
    assert compiler.multi_output_fusion_active()


def test_options_reach_the_compiler_and_md_agrees_to_rounding():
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
    # the emitters differ, so the roundings may; 300 steps keep them far below the physics
    a, b = jax.jit(run)(state), ours(state)
    assert int(a.pairs.rebuilds) >= 1
    np.testing.assert_array_equal(a.pairs.idx, b.pairs.idx)
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.velocity, b.velocity, rtol=1e-9, atol=1e-12)
