"""The acoustic perturbation on the protocol seam: random kicks after each quasi-static move.

The seed's experiment forces a packing to its asymptotic, memoryless state by an acoustic
perturbation after every quasi-static step; the loops it then traces have the area A_∞.
:class:`AcousticPerturbation` wraps another protocol (the cyclic training), delegating its
moves, and adds the kicks (``[perturbation]``, :mod:`jaxgran.config_memory`): after every
move of a cycle ``>= from_cycle`` the driver (:mod:`jaxgran.protocol.inflight`) runs
``steps`` velocity-Verlet MD steps of time step ``dt`` with contact damping only, calling
:meth:`AcousticPerturbation.kick` after each, then relaxes as usual.

Each kick adds to every disk's velocity an independent Gaussian increment ``F dt / m`` with
a force ``F`` of standard deviation ``force`` per component (and to its angular velocity
``T dt / I`` with a torque of standard deviation ``force * R``), white in time (a new draw
every MD step), with the net momentum change removed so the centre of mass stays put. The
kicks' energy ``sum m (|v + dv|^2 - |v|^2) / 2`` (+ rotation) is returned exactly, so the
driver books what it injects. The random stream is ``fold_in(fold_in(key(seed), member),
kick count)``: a run resumed from a checkpoint (which holds the count) draws the same kicks.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.pytrees import pytree_dataclass


@pytree_dataclass
class PerturbationParams:
    """One member's numbers (array leaves).

    Fields:
      base: the wrapped protocol's params.
      from_cycle: () int, first perturbed cycle (0-based; beyond ``n_cycles``: none).
      force: () kick force scale (``amplitude * p_max * d``).
      steps: () int, MD steps per perturbation.
      dt: () the MD time step.
      key: (2,) uint32, the member's random key.
    """

    base: object
    from_cycle: jnp.ndarray
    force: jnp.ndarray
    steps: jnp.ndarray
    dt: jnp.ndarray
    key: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class AcousticPerturbation:
    """``base`` (a protocol whose state has a ``cycle`` field) with kicks after its moves.

    ``rotation`` (static): kick the rotations too.
    """

    base: object
    rotation: bool = True

    @property
    def pressure(self) -> str:
        return self.base.pressure

    @staticmethod
    def params(section, base_params, *, p_max: float, dt: float, dtype=jnp.float64,
               first_member: int = 0) -> PerturbationParams:
        """Stacked params of the ``[perturbation]`` ``section`` around ``base_params``
        (B members; member k draws the stream (seed, first_member + k))."""
        size = jax.tree_util.tree_leaves(base_params)[0].shape[0]
        from_cycle = section.from_cycle - 1 if section.from_cycle > 0 else np.iinfo(np.int32).max
        steps = max(1, int(np.ceil(section.duration / dt - 1e-9)))
        root = jax.random.PRNGKey(section.seed)
        keys = jax.vmap(lambda k: jax.random.fold_in(root, k))(
            jnp.arange(first_member, first_member + size))
        leaf = lambda value, kind=dtype: jnp.full(size, value, kind)  # noqa: E731
        return PerturbationParams(base=base_params, from_cycle=leaf(from_cycle, jnp.int32),
                                  force=leaf(section.amplitude * p_max),
                                  steps=leaf(steps, jnp.int32), dt=leaf(dt), key=keys)

    # -- the seam: the base protocol's moves -----------------------------------------------

    def init(self, params: PerturbationParams, first_cycle):
        return self.base.init(params.base, first_cycle)

    def active(self, params: PerturbationParams, pstate):
        return self.base.active(params.base, pstate)

    def apply(self, params: PerturbationParams, pstate, system, state, displacement):
        return self.base.apply(params.base, pstate, system, state, displacement)

    def next_move(self, params: PerturbationParams, pstate, obs):
        return self.base.next_move(params.base, pstate, obs)

    def error(self, code: int, member: int, params: PerturbationParams, pstate, obs):
        return self.base.error(code, member, params.base, pstate, obs)

    # -- the kicks -------------------------------------------------------------------------

    def shake_steps(self, params: PerturbationParams, pstate):
        """MD steps of kicks before relaxing the move just applied (0: none)."""
        return jnp.where(pstate.cycle >= params.from_cycle, params.steps, 0)

    def shake_dt(self, params: PerturbationParams):
        return params.dt

    def kick(self, params: PerturbationParams, count, particles, velocity, angular_velocity):
        """``(velocity, angular_velocity, energy)`` after kick number ``count``."""
        mass, inertia = particles.mass, particles.inertia
        key = jax.random.fold_in(params.key, count)
        k_force, k_torque = jax.random.split(key)
        force = params.force * jax.random.normal(k_force, velocity.shape, velocity.dtype)
        force = force - jnp.mean(force, axis=0)  # no net force: the centre of mass stays
        dv = params.dt * force / mass[:, None]
        new_velocity = velocity + dv
        energy = 0.5 * jnp.sum(mass[:, None] * (new_velocity**2 - velocity**2))
        if self.rotation:
            torque = (params.force * particles.radius
                      * jax.random.normal(k_torque, angular_velocity.shape, velocity.dtype))
            new_omega = angular_velocity + params.dt * torque / inertia
            energy = energy + 0.5 * jnp.sum(inertia * (new_omega**2 - angular_velocity**2))
        else:
            new_omega = angular_velocity
        return new_velocity, new_omega, energy
