"""One quasi-static step of uniaxial loading, for one configuration (``vmap`` outside).

Move the two walls normal to the compression axis symmetrically (inward for a positive
``displacement``), optionally displace the disks affinely with them, re-evaluate the forces
(velocities and contact histories carried over) and relax to mechanical equilibrium.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxgran.pytrees import replace
from jaxgran.contact import ContactModel
from jaxgran.integrate import evaluate
from jaxgran.neighbors import PairListFns
from jaxgran.protocol.seam import ProtocolMove
from jaxgran.relax import method, relax_result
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


@dataclasses.dataclass(frozen=True)
class SingleStep:
    """The protocol of one quasi-static step (the seam of :mod:`jaxgran.protocol.seam`):
    move the walls by ``params`` (the displacement), relax, stop. A replay runs its steps
    on the same driver, with the same per-iteration program, as the training run."""

    axis: int = 0
    affine: bool = False
    # the step accepts whatever it relaxes to: its observation's P decides nothing (a
    # replay reports the run's own definition, ``gradients.forward.replay``)
    pressure: str = "pairs"

    def init(self, params, first_cycle):
        return jnp.zeros((), jnp.int32), params

    def active(self, params, pstate):
        return jnp.zeros((), bool)

    def apply(self, params, pstate, system, state, displacement):
        return move_walls(system, state, displacement, axis=self.axis, affine=self.affine)

    def next_move(self, params, pstate, obs):
        yes, no, zero = jnp.ones((), bool), jnp.zeros((), bool), jnp.zeros((), jnp.int32)
        return ProtocolMove(accept=yes, record=no, turn=no, landed=no, cycle=zero, leg=zero,
                            displacement=jnp.zeros_like(params), stop=yes, error=zero), pstate


def quasi_static_step(model: ContactModel, pair_fns: PairListFns, config,
                      system: System, state: State, displacement, *, axis: int = 0,
                      affine: bool = False):
    """Move the walls, then relax. Pure and jit-able, for one configuration.

    Args:
      model, pair_fns: static description of the contact law and the pair list.
      config: a ``FireConfig`` or ``DampedConfig``.
      system, state: one relaxed configuration.
      displacement: () wall displacement of this step (0: relax in place, which converges
        at once for a relaxed state).
      axis: compression axis (0 = x, the seed's short side).
      affine: displace the disks affinely with the walls first.

    Returns:
      ``(system, result)``: the moved walls and the :class:`~jaxgran.relax.RelaxResult`.
    """
    add = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)  # noqa: E731
    new_system, result = quasi_static_step_batch(model, pair_fns, config, add(system),
                                                 add(state), jnp.asarray(displacement)[None],
                                                 axis=axis, affine=affine)
    drop = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731
    return drop(new_system), drop(result)


def quasi_static_step_batch(model: ContactModel, pair_fns: PairListFns, config,
                            system: System, state: State, displacement, *, axis: int = 0,
                            affine: bool = False):
    """:func:`quasi_static_step` over a stacked ensemble (``displacement`` has shape (B,)).

    The step runs on the in-flight driver (:func:`~jaxgran.protocol.inflight.iterate`,
    with :class:`SingleStep` as its protocol), the same per-iteration program as a
    training run, so a replay of a run's displacements retraces it.
    """
    from jaxgran.protocol.inflight import run_to_idle
    from jaxgran.protocol.member import init_member

    relaxer = method(model, config)
    protocol = SingleStep(axis=axis, affine=affine)
    displacement = jnp.asarray(displacement, state.position.dtype)
    members = jax.vmap(lambda d, sy, s: init_member(model, relaxer, protocol, d, sy, s, 0,
                                                    rows=1, turns=1))(
        displacement, system, state)
    members = run_to_idle(model, pair_fns, relaxer, protocol, displacement, members)
    system, state = members.base_system, members.base_state
    forces = jax.vmap(lambda sy, s: evaluate(model, relaxer.dynamics(sy), s, s.pairs, 0.0))(
        system, state)
    result = jax.vmap(lambda sy, s, f, c, i: relax_result(sy, s, f, c, i, config.tolerance))(
        system, state, forces, members.loop.status, members.loop.iteration)
    return system, result
