"""Relaxation loops over any method of :mod:`jaxgran.relax.base`: one or a batch.

One iteration is the method's move, a pair-list update, one force evaluation and the
method's land. :func:`relax_batch` takes the list's rebuild decision once for the whole
batch (a real ``lax.cond`` outside ``vmap``); plain ``vmap`` of :func:`relax_one` would turn
that cond into a select that rebuilds every member at every iteration. A rebuild a member
did not need changes nothing it computes (slots are sorted by pair key), so every member's
result equals its solo run.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxgran.pytrees import replace, select
from jaxgran.integrate import evaluate
from jaxgran.relax.base import RelaxResult, finish, moved_state
from jaxgran.relax.damped import DampedConfig, damped_land, damped_move, damped_start
from jaxgran.relax.fire import FireConfig, fire_land, fire_move, fire_start
from jaxgran import status as st


@dataclasses.dataclass(frozen=True)
class Method:
    """The three functions of a relaxation method, bound to its static ``config``.

    Build it with :func:`method`. ``start(system, state, forces)``, ``move(system, loop)``
    and ``land(system, move, pairs, forces)`` each take one configuration.
    """

    model: object
    config: object

    def _fns(self):
        if isinstance(self.config, FireConfig):
            return fire_start, fire_move, fire_land
        if isinstance(self.config, DampedConfig):
            return damped_start, damped_move, damped_land
        raise TypeError(f"no relaxation method for {type(self.config).__name__}: use "
                        f"FireConfig or DampedConfig")

    def start(self, system, state, forces):
        return self._fns()[0](self.model, self.config, system, state, forces)

    def move(self, system, loop):
        return self._fns()[1](self.model, self.config, system, loop)

    def land(self, system, move, pairs, forces):
        return self._fns()[2](self.model, self.config, system, move, pairs, forces)

    @property
    def dashpots(self) -> bool:
        """Whether the method's dynamics includes the contact dashpots."""
        return uses_dashpots(self.config)

    def dynamics(self, system):
        """The system whose forces the method relaxes under: ``system`` itself, or with
        the dashpots' gamma_n', gamma_t' set to 0 (FIRE with ``dashpots=False``)."""
        if self.dashpots:
            return system
        p = system.params
        return replace(system, params=replace(p, gamma_n=jnp.zeros_like(p.gamma_n),
                                              gamma_t=jnp.zeros_like(p.gamma_t)))


def uses_dashpots(config) -> bool:
    """Whether a relaxation config's dynamics includes the contact dashpots: damped MD
    always, FIRE unless ``FireConfig.dashpots`` is False."""
    return not isinstance(config, FireConfig) or bool(config.dashpots)


def method(model, config) -> Method:
    """The relaxation method of ``config`` (a ``FireConfig`` or a ``DampedConfig``)."""
    m = Method(model, config)
    m._fns()  # refuse an unknown config now, not inside jit
    return m


def relax_one(model, pair_fns, config, system, state) -> RelaxResult:
    """Relax one configuration to mechanical equilibrium (jit-able).

    Args:
      model: static contact switches.
      pair_fns: pair-list factory (rebuilds inside the loop).
      config: a ``FireConfig`` or ``DampedConfig`` (constants and tolerances).
      system, state: the configuration; ``state.force`` need not be current.

    Returns:
      A :class:`RelaxResult`; check ``status`` (the host driver does).
    """
    m = method(model, config)
    system = m.dynamics(system)

    def body(loop):
        move = m.move(system, loop)
        pairs = pair_fns.update(move.position, loop.state.pairs, system.walls,
                                friction=model.friction)
        forces = evaluate(model, system, moved_state(move), pairs, move.dt)
        return m.land(system, move, pairs, forces)

    if state.pairs.wall_list.capacity:  # the walls may have moved since the last update
        state = replace(state, pairs=pair_fns.update(state.position, state.pairs,
                                                     system.walls, friction=model.friction))
    loop = m.start(system, state, evaluate(model, system, state, state.pairs, 0.0))
    loop = jax.lax.while_loop(lambda l: l.status == st.RUNNING, body, loop)
    return finish(model, system, loop.state, loop.status, loop.iteration, config.tolerance)


def relax_batch(model, pair_fns, config, system, state) -> RelaxResult:
    """:func:`relax_one` over a stacked ensemble, one rebuild decision per iteration."""
    m = method(model, config)
    system = jax.vmap(m.dynamics)(system)
    running = lambda l: l.status == st.RUNNING  # noqa: E731

    def body(loop):
        move = jax.vmap(m.move)(system, loop)
        pairs = pair_fns.update_batch(move.position, loop.state.pairs, system.walls,
                                      friction=model.friction)
        forces = jax.vmap(lambda sy, mv, p: evaluate(model, sy, moved_state(mv), p, mv.dt))(
            system, move, pairs)
        return select(running(loop), jax.vmap(m.land)(system, move, pairs, forces), loop)

    if state.pairs.wall_list.capacity:  # the walls may have moved since the last update
        state = replace(state, pairs=pair_fns.update_batch(
            state.position, state.pairs, system.walls, friction=model.friction))
    first = jax.vmap(lambda sy, s: evaluate(model, sy, s, s.pairs, 0.0))(system, state)
    loop = jax.vmap(m.start)(system, state, first)
    loop = jax.lax.while_loop(lambda l: jnp.any(running(l)), body, loop)
    return jax.vmap(lambda sy, s, c, i: finish(model, sy, s, c, i, config.tolerance))(
        system, loop.state, loop.status, loop.iteration)


def fire_relax(model, pair_fns, config: FireConfig, system, state) -> RelaxResult:
    """FIRE relaxation of one configuration (:func:`relax_one` with a ``FireConfig``)."""
    return relax_one(model, pair_fns, config, system, state)


def damped_relax(model, pair_fns, config: DampedConfig, system, state) -> RelaxResult:
    """Damped-MD relaxation of one configuration (:func:`relax_one`, ``DampedConfig``)."""
    return relax_one(model, pair_fns, config, system, state)
