"""Stack packings into one ensemble that ``vmap`` can carry (host side)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.pytrees import replace, stack
from jaxgran.integrate import initial_state_batch
from jaxgran.neighbors import PairList
from jaxgran.packing import Packing, pair_list_fns
from jaxgran.state import Dissipation, System
from jaxgran.wall_list import no_wall_list


def prepare_ensemble(model, params, packings: list[Packing], *, dtype=None, skin: float = 0.1,
                     member_params: list | None = None):
    """Systems, states and one pair-list factory for a list of packings of one size.

    Args:
      model, params: the contact law (one parameter set for every member; None when
        ``member_params`` is given).
      packings: starting configurations with the same number of disks and box size.
      dtype: floating dtype (default: that of the params).
      member_params: one ``ContactParams`` per packing, instead of ``params``: members of
        one ensemble with their own contact constants (a sweep over mu runs as one
        vmapped ensemble). The stacked system carries them leaf by leaf; the time step is
        the caller's to size for the stiffest (:func:`jaxgran.build.stiffest_params`).

    Returns:
      ``(pair_fns, system, state)`` with ``system`` and ``state`` stacked over members.
    """
    if not packings:
        raise ValueError("an ensemble needs at least one packing")
    if (params is None) == (member_params is None):
        raise ValueError("give either params (one set for every member) or member_params "
                         "(one set per packing), not both and not neither")
    if member_params is not None and len(member_params) != len(packings):
        raise ValueError(f"member_params has {len(member_params)} entries for "
                         f"{len(packings)} packings: give one per packing")
    per_member = [params] * len(packings) if member_params is None else list(member_params)
    n = {p.position.shape[0] for p in packings}
    lengths = {tuple(np.round(p.hi - p.lo, 9)) for p in packings}
    if len(n) != 1 or len(lengths) != 1:
        raise ValueError("ensemble members must have the same number of disks and box size; "
                         f"got N in {sorted(n)} and boxes {sorted(lengths)}")
    dtype = dtype or per_member[0].k_n.dtype
    first = packings[0]
    pair_fns = pair_list_fns(first.hi - first.lo, first.radius, lo=first.lo, skin=skin)
    systems = [System(own, p.particles(dtype), p.walls(dtype))
               for p, own in zip(packings, per_member)]
    positions = [jnp.asarray(p.position, dtype) for p in packings]
    system = stack(systems)
    lists = pair_fns.allocate_batch(positions, walls=system.walls,
                                    radius=[p.radius for p in packings])
    return pair_fns, system, initial_state_batch(model, system, stack(positions), lists)


def state_arrays(system, state) -> dict:
    """A stacked ensemble's evolving state as numpy arrays (positions, velocities, spins,
    walls, histories by pair, dissipation): what :func:`restore_state` puts back."""
    d = state.dissipation
    return dict(position=np.asarray(state.position), velocity=np.asarray(state.velocity),
                angular_velocity=np.asarray(state.angular_velocity),
                wall_lo=np.asarray(system.walls.lo), wall_hi=np.asarray(system.walls.hi),
                wall_history=np.asarray(state.wall_history), slip=np.asarray(d.slip),
                contact_damping=np.asarray(d.contact_damping),
                global_damping=np.asarray(d.global_damping),
                pair_idx=np.asarray(state.pairs.idx), pair_history=np.asarray(state.pairs.history))


def restore_state(model, pair_fns, system, state, saved: dict):
    """Put :func:`state_arrays` back into a freshly prepared ensemble of the same disks
    (for instance in another precision or with other relaxation settings).

    Pair lists are rebuilt at the saved positions and the tangential histories carried over
    by pair key, so the restored ensemble continues as the saved one would have.
    """
    dtype = state.position.dtype
    if saved["position"].shape != tuple(state.position.shape):
        raise ValueError(f"saved positions of shape {saved['position'].shape}, "
                          f"the configuration gives {tuple(state.position.shape)}")
    walls = replace(system.walls, lo=jnp.asarray(saved["wall_lo"], dtype),
                    hi=jnp.asarray(saved["wall_hi"], dtype))
    system = replace(system, walls=walls)
    positions = [jnp.asarray(x, dtype) for x in saved["position"]]
    old = [PairList(idx=jnp.asarray(saved["pair_idx"][k]),
                    history=jnp.asarray(saved["pair_history"][k], dtype),
                    reference_position=x, overflow=jnp.zeros((), bool),
                    rebuilds=jnp.zeros((), jnp.int32), radius=system.particles.radius[k],
                    needed=jnp.zeros((), jnp.int32),
                    fan_in=jnp.zeros((x.shape[0], 0), jnp.int32),
                    wall_list=no_wall_list(dtype))
           for k, x in enumerate(positions)]
    lists = pair_fns.allocate_batch(positions, walls=walls, previous=old)
    restored = initial_state_batch(
        model, system, jnp.stack(positions), lists,
        velocity=jnp.asarray(saved["velocity"], dtype),
        angular_velocity=jnp.asarray(saved["angular_velocity"], dtype),
        wall_history=jnp.asarray(saved["wall_history"], dtype))
    dissipation = Dissipation(slip=jnp.asarray(saved["slip"], dtype),
                              contact_damping=jnp.asarray(saved["contact_damping"], dtype),
                              global_damping=jnp.asarray(saved["global_damping"], dtype))
    return system, replace(restored, dissipation=dissipation)
