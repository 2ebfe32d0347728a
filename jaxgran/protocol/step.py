"""One quasi-static step of uniaxial loading, for one configuration (``vmap`` outside).

Move the two walls normal to the compression axis symmetrically (inward for a positive
``displacement``), optionally displace the disks affinely with them, re-evaluate the forces
(velocities and contact histories carried over) and relax to mechanical equilibrium.
"""

from __future__ import annotations

import jax

from jaxgran._dataclass import replace
from jaxgran.contact import ContactModel
from jaxgran.integrate import initial_state
from jaxgran.neighbors import PairListFns
from jaxgran.relax import FireConfig, damped_relax, fire_relax, fire_relax_batch
from jaxgran.state import State, System
from jaxgran.walls import displace_walls


def move_walls(system: System, state: State, displacement, *, axis: int = 0,
               affine: bool = False):
    """Displace the ``axis`` walls by ``displacement`` each (inward positive).

    With ``affine`` the disks are first mapped affinely along ``axis`` from the old to the
    new box, which removes most of the elastic work the relaxation would otherwise do.

    Returns:
      ``(system, position)`` after the move.
    """
    old = system.walls
    walls = displace_walls(old, axis, displacement)
    position = state.position
    if affine:
        scale = walls.lengths[axis] / old.lengths[axis]
        moved = walls.lo[axis] + (position[:, axis] - old.lo[axis]) * scale
        position = position.at[:, axis].set(moved)
    return replace(system, walls=walls), position


def prepare_step(model: ContactModel, pair_fns: PairListFns, system: System, state: State,
                 displacement, *, axis: int = 0, affine: bool = False):
    """Move the walls (and optionally the disks) and re-evaluate the forces.

    Velocities, contact histories and the dissipation tally are carried over.

    Returns:
      ``(system, state)`` ready to be relaxed.
    """
    system, position = move_walls(system, state, displacement, axis=axis, affine=affine)
    # An affine move can carry disks past half the skin: check the list before evaluating.
    pairs = pair_fns.update(position, state.pairs, friction=model.friction)
    moved = initial_state(model, system, position, pairs, velocity=state.velocity,
                          angular_velocity=state.angular_velocity,
                          wall_history=state.wall_history)
    return system, replace(moved, dissipation=state.dissipation)


def quasi_static_step(model: ContactModel, pair_fns: PairListFns, config,
                      system: System, state: State, displacement, *, axis: int = 0,
                      affine: bool = False):
    """Move the walls, then relax. Pure and jit-able, for one configuration.

    Args:
      model, pair_fns: static description of the contact law and the pair list.
      config: a ``FireConfig`` or ``DampedConfig``.
      system, state: one relaxed configuration.
      displacement: () wall displacement of this step (0: relax in place, which converges
        at once for a relaxed state and is how finished ensemble members idle).
      axis: compression axis (0 = x, the seed's short side).
      affine: displace the disks affinely with the walls first.

    Returns:
      ``(system, result)``: the moved walls and the :class:`~jaxgran.relax.RelaxResult`.
    """
    system, moved = prepare_step(model, pair_fns, system, state, displacement, axis=axis,
                                 affine=affine)
    relax = fire_relax if isinstance(config, FireConfig) else damped_relax
    return system, relax(model, pair_fns, config, system, moved)


def quasi_static_step_batch(model: ContactModel, pair_fns: PairListFns, config,
                            system: System, state: State, displacement, *, axis: int = 0,
                            affine: bool = False):
    """:func:`quasi_static_step` over a stacked ensemble (``displacement`` has shape (B,)).

    FIRE runs as :func:`~jaxgran.relax.fire_relax_batch` (one batch-wide rebuild decision
    per iteration), damped MD as a plain ``vmap``. Same numbers per member as solo steps.
    """
    prepare = jax.vmap(lambda sy, s, d: prepare_step(model, pair_fns, sy, s, d, axis=axis,
                                                     affine=affine))
    system, moved = prepare(system, state, displacement)
    if isinstance(config, FireConfig):
        return system, fire_relax_batch(model, pair_fns, config, system, moved)
    return system, jax.vmap(lambda sy, s: damped_relax(model, pair_fns, config, sy, s))(
        system, moved)
