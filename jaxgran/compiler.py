"""How jaxgran compiles: ``jit``, ``jax.jit`` with the XLA options every jaxgran program uses.

One option today, for XLA:CPU: ``xla_cpu_experimental_ynn_fusion_type = ""`` turns off the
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

import jax

__all__ = ["COMPILER_OPTIONS", "compiler_options", "jit"]

#: The XLA options of every jaxgran program (see the module docstring for why).
COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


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
