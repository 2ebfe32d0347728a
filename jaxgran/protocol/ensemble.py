"""Stack packings into one ensemble that ``vmap`` can carry (host side)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.engine import stack_pair_lists
from jaxgran.integrate import initial_state
from jaxgran.packing import Packing, pair_list_fns
from jaxgran.state import System


def stack(trees):
    """Stack a list of identically structured pytrees along a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def prepare_ensemble(model, params, packings: list[Packing], *, dtype=None, skin: float = 0.3):
    """Systems, states and one pair-list factory for a list of packings of one size.

    Args:
      model, params: the contact law (one parameter set for every member).
      packings: starting configurations with the same number of disks and box size.
      dtype: floating dtype (default: that of ``params``).

    Returns:
      ``(pair_fns, system, state)`` with ``system`` and ``state`` stacked over members.
    """
    if not packings:
        raise ValueError("an ensemble needs at least one packing")
    n = {p.position.shape[0] for p in packings}
    lengths = {tuple(np.round(p.hi - p.lo, 9)) for p in packings}
    if len(n) != 1 or len(lengths) != 1:
        raise ValueError("ensemble members must have the same number of disks and box size; "
                         f"got N in {sorted(n)} and boxes {sorted(lengths)}")
    dtype = dtype or params.k_n.dtype
    first = packings[0]
    pair_fns = pair_list_fns(first.hi - first.lo, first.radius, skin=skin)
    systems, positions, lists = [], [], []
    for p in packings:
        systems.append(System(params, p.particles(dtype), p.walls(dtype)))
        x = jnp.asarray(p.position, dtype)
        positions.append(x)
        lists.append(pair_fns.allocate(x))
    lists = stack_pair_lists(pair_fns, positions, lists)
    states = [initial_state(model, s, x, jax.tree_util.tree_map(lambda a, k=k: a[k], lists))
              for k, (s, x) in enumerate(zip(systems, positions))]
    return pair_fns, stack(systems), stack(states)
