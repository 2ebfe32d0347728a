"""How jaxgran compiles: ``jit``, ``jax.jit`` with the XLA options every jaxgran program uses.

Two options, for XLA:CPU. ``xla_cpu_use_fusion_emitters = False`` emits loop fusions with
XLA's elemental IR emitter instead of the MLIR fusion emitters. With the multi-output
fusions that jaxgran turns on for the process (:mod:`jaxgran.xla_flags`) the MLIR
emitters abort the compilation of the in-flight training loop (a failed check in their
indexing maps, jax 0.10.2), and the two together run the law once per evaluation.
Measured (docs/performance.md section 3a, one core): an in-flight FIRE iteration of
10 x 256 disks 1.55 ms with neither, 1.22 ms with the elemental emitter alone, 0.82 ms with
both; of 10 x 1024 disks 5.91 -> 3.18 ms with both. The roundings of a trajectory change
with the fusions (as between batch sizes), not its physics.

``xla_cpu_experimental_ynn_fusion_type = ""`` turns off the
YNNPACK library fusions. XLA:CPU (jax 0.10) starts such a fusion at a reduction and grows
it upward over every elementwise producer whose users it already holds, so a contact law
that feeds a sum (the wall forces, FIRE's power F.v and norms, the skin check) is no
longer one fused loop but a chain of YNNPACK operations, one pass over memory each. Loop
fusion keeps those producers in registers. Measured (docs/performance.md section 3a, one
core, 10 x 1000 disks): ``compute_forces`` 2.70-2.81 -> 1.61-1.70 ms, a Verlet step
4.05-4.09 -> 3.12-3.29 ms, an in-flight FIRE iteration of 10 x 256 disks 1.61-1.64 ->
1.26-1.28 ms. The MD trajectories are the same to the last bit; FIRE's reductions sum in
another order, so a relaxation's last bits (and, through path sensitivity, a cycle's
roundings) differ from a build without the option, as they differ between batch sizes.

A user's own ``XLA_FLAGS`` win: if they name the option, jaxgran does not set it. The
option is a field of XLA's shared debug options, so other backends (GPU) compile with it
unused.

Use :func:`jit` wherever ``jax.jit`` would do, also for your own programs around jaxgran
functions: a plain ``jax.jit`` of them compiles without the option and runs slower on CPU.
"""

from __future__ import annotations

import functools
import os
import re

import jax

__all__ = ["COMPILER_OPTIONS", "compiler_options", "jit", "multi_output_fusion_active"]

#: The XLA options of every jaxgran program (see the module docstring for why).
COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "",
                    "xla_cpu_use_fusion_emitters": False}


def compiler_options() -> dict:
    """:data:`COMPILER_OPTIONS` less those the environment's ``XLA_FLAGS`` names."""
    flags = os.environ.get("XLA_FLAGS", "")
    return {key: value for key, value in COMPILER_OPTIONS.items() if f"--{key}" not in flags}


def jit(fun=None, **kwargs):
    """``jax.jit(fun, **kwargs)`` compiled with :func:`compiler_options`.

    Works as a call, ``jit(f, static_argnames=...)``, and as a decorator, bare or through
    ``functools.partial(jit, static_argnames=...)``.
    """
    if fun is None:
        return functools.partial(jit, **kwargs)
    return jax.jit(fun, compiler_options=compiler_options(), **kwargs)


@functools.cache
def multi_output_fusion_active() -> bool:
    """Whether XLA:CPU merges sibling fusions in this process (:mod:`jaxgran.xla_flags`):
    False when JAX started its backend before ``import jaxgran`` or the user's
    ``XLA_FLAGS`` set other backend options. Compiles a two-output probe once; True on
    other backends, where the flag does not apply."""
    import jax.numpy as jnp

    if jax.default_backend() != "cpu":
        return True

    def probe(x):
        shared = jnp.exp(x) * jnp.sin(x)
        return shared + 1.0, shared * 2.0

    text = jit(probe).lower(jnp.ones(64, jnp.float32)).compile().as_text()
    return re.search(r"= \([^=]*\) fusion\(", text) is not None
