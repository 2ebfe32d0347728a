"""Frozen dataclasses that are JAX pytrees (the jax-md habit, on `jax.tree_util`).

Fields marked with :func:`static_field` are part of the tree structure (shapes, switches,
capacities); every other field is an array leaf that `jit`, `vmap`, `grad` and `jvp` see.
"""

from __future__ import annotations

import dataclasses

import jax


def pytree_dataclass(cls):
    """Decorate ``cls`` as a frozen dataclass registered as a pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def static_field(**kwargs):
    """A dataclass field that is static (hashed into the tree structure, not traced)."""
    return dataclasses.field(metadata=dict(static=True), **kwargs)


def replace(obj, **changes):
    """``dataclasses.replace`` re-exported so callers need one import."""
    return dataclasses.replace(obj, **changes)


def stack(trees):
    """Stack a list of identically structured pytrees along a new leading axis.

    Leaves are stacked with numpy on the host and put on the device with ``device_put``,
    which compiles nothing; ``jnp.stack`` would compile one small program per leaf shape (a
    cold 10 x 256 run compiled 13 of them). A leaf that is weakly typed in any tree is stacked with
    ``jnp.stack``, which keeps its weak type, so the result is the same array either way.
    """
    import jax.numpy as jnp
    import numpy as np

    def one(*xs):
        if any(getattr(x, "weak_type", False) for x in xs):
            return jnp.stack(xs)
        return jax.device_put(np.stack([np.asarray(x) for x in xs]))  # jnp.asarray would
        # compile a program (lax.stage) per shape

    return jax.tree_util.tree_map(one, *trees)


def select(mask, new, old):
    """Per-member choice between two stacked pytrees: ``new`` where ``mask`` (shape (B,))."""
    import jax.numpy as jnp

    def pick(a, b):
        m = jnp.reshape(mask, mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree_util.tree_map(pick, new, old)
