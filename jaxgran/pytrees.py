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


def select(mask, new, old):
    """Per-member choice between two stacked pytrees: ``new`` where ``mask`` (shape (B,))."""
    import jax.numpy as jnp

    def pick(a, b):
        m = jnp.reshape(mask, mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree_util.tree_map(pick, new, old)
