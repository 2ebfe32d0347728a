"""The disk–wall list: the force kernel visits the disk–wall entries within reach only, and
the forces are those of every disk against every wall."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.neighbors import Capacity
from jaxgran.wall_list import wall_planes, within_wall_reach
from jaxgran.walls import displace_walls, wall_gaps

from conftest import make_scene

N = 120
SCRIPT = os.path.join(os.path.dirname(__file__), "scripts", "wall_list_bits.py")


def _listed(pair_fns, system, state):
    pairs = pair_fns.allocate(state.position, walls=system.walls, previous=state.pairs)
    return dataclasses.replace(state, pairs=pairs)


def _touching(system, position):
    gaps = wall_gaps(system.walls, position) - system.particles.radius[:, None]
    return set(np.flatnonzero(np.asarray(gaps).ravel() < 0).tolist())


def _forces(model, system, state, pairs, slots, velocity, omega, history, dt):
    return jg.compute_forces(model, system.params, system.particles, system.walls,
                             state.position, velocity, omega, pairs.idx, pairs.history,
                             history, dt, fan_in=pairs.fan_in, wall_slots=slots)


@pytest.mark.parametrize("seed", [0, 1])
def test_listed_walls_give_the_forces_of_every_wall(seed):
    """Every field of an evaluation with the list equals the one over all N x 4 entries:
    per disk to the last bit but for FMA contraction (an ulp; bit for bit without it in
    the integration test below), the sums over contacts to round-off."""
    model, pair_fns, system, state = make_scene(N, seed=seed, phi=0.9)
    state = _listed(pair_fns, system, state)
    pairs = state.pairs
    assert 0 < pairs.wall_list.capacity < 4 * N / 3
    assert _touching(system, state.position)  # some disks do touch a wall
    rng = np.random.default_rng(seed)
    v = jnp.asarray(rng.normal(size=(N, 2)) * 0.1)
    w = jnp.asarray(rng.normal(size=N) * 0.1)
    h = jnp.asarray(rng.normal(size=(N, 4)) * 1e-3)
    every = jax.jit(lambda: _forces(model, system, state, pairs, None, v, w, h, 1e-3))()
    listed = jax.jit(lambda: _forces(model, system, state, pairs, pairs.wall_list.slots, v,
                                     w, h, 1e-3))()
    for name in ("num_contacts", "num_wall_contacts", "num_sliding", "max_overlap"):
        assert np.array_equal(getattr(listed, name), getattr(every, name)), name
    # the history of an entry off the list is zero, as the full law makes it for an entry
    # that does not touch
    listed_entries = set(np.asarray(pairs.wall_list.slots).tolist())
    off = np.array([e not in listed_entries for e in range(4 * N)]).reshape(N, 4)
    assert np.all(np.asarray(every.wall_history)[off] == 0.0)
    for name in every.__dataclass_fields__:
        np.testing.assert_allclose(np.asarray(getattr(listed, name)),
                                   np.asarray(getattr(every, name)), rtol=1e-13,
                                   atol=1e-15 * float(jnp.max(jnp.abs(every.force))),
                                   err_msg=name)


def test_the_list_is_rebuilt_when_a_wall_moves_past_half_the_skin():
    """Unlisted entries start at least a skin from touching. The list is rebuilt when a
    disk moved more than skin / 2 or a wall more than skin / 2; short of both, every
    touching entry is on the list."""
    model, pair_fns, system, state = make_scene(N, seed=2, phi=0.88, skin=0.2)
    state = _listed(pair_fns, system, state)
    pairs = state.pairs
    half = 0.5 * pair_fns.skin
    rng = np.random.default_rng(0)
    for trial in range(20):
        step = rng.uniform(0.0, 0.999 * half)
        walls = displace_walls(displace_walls(system.walls, 0, step), 1, rng.uniform(0, half))
        kick = rng.normal(size=(N, 2))
        kick *= 0.999 * half * rng.uniform(0, 1, (N, 1)) / np.linalg.norm(kick, axis=1,
                                                                           keepdims=True)
        x = state.position + jnp.asarray(kick)
        moved = dataclasses.replace(system, walls=walls)
        assert not bool(pair_fns.needs_rebuild(x, pairs, walls)), trial
        assert _touching(moved, x) <= set(np.asarray(pairs.wall_list.slots).tolist()), trial
    far = displace_walls(system.walls, 1, 1.01 * half)
    assert bool(pair_fns.needs_rebuild(state.position, pairs, far))
    rebuilt = jax.jit(pair_fns.rebuild)(state.position, pairs, far)
    np.testing.assert_array_equal(rebuilt.wall_list.planes,
                                  wall_planes(far))
    with pytest.raises(ValueError, match="pass the walls"):
        pair_fns.update(state.position, pairs, None)


def test_a_wall_list_too_short_is_flagged_and_regrown():
    """Squeezing the box brings more entries within reach than the list has slots: the
    rebuild sets the overflow flag, and the regrown list holds them all."""
    model, pair_fns, system, state = make_scene(N, seed=3, phi=0.86)
    pair_fns = dataclasses.replace(pair_fns, pair_headroom=1.0)
    state = _listed(pair_fns, system, state)
    pairs = state.pairs
    have = pairs.wall_list.capacity
    # inward by most of a diameter: disks of the second row come within reach
    squeezed = displace_walls(displace_walls(system.walls, 0, 0.6), 1, 0.6)
    x = jnp.clip(state.position, squeezed.lo + 0.3, squeezed.hi - 0.3)
    rebuilt = jax.jit(pair_fns.rebuild)(x, pairs, squeezed)
    assert bool(rebuilt.overflow) and int(rebuilt.wall_list.needed) > have
    room = pair_fns.grown(rebuilt)
    assert room.walls >= int(rebuilt.wall_list.needed)
    grown = pair_fns.allocate(x, walls=squeezed, previous=pairs, room=room)
    keep, count = within_wall_reach(x, pairs.radius, squeezed, pair_fns.skin)
    assert not bool(grown.overflow) and grown.wall_list.capacity >= int(count)
    assert set(np.asarray(grown.wall_list.slots).tolist()) - {4 * N} == set(
        np.flatnonzero(np.asarray(keep)).tolist())


def test_no_walls_means_every_wall():
    """Without walls at allocation (packings, references) there is no list, and a
    batch must give walls for every member or for none."""
    model, pair_fns, system, state = make_scene(40, seed=4)
    assert state.pairs.wall_list.capacity == 0
    assert dataclasses.replace(pair_fns, wall_list=False).allocate(
        state.position, walls=system.walls).wall_list.capacity == 0
    with pytest.raises(ValueError, match="no walls"):
        pair_fns.allocate(state.position, room=Capacity(walls=8))


@pytest.mark.integration  # two 3-member trainings in a fresh interpreter, ~60 s
def test_training_with_the_list_is_bit_identical_without_fma():
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_max_isa=AVX")
    out = subprocess.run([sys.executable, SCRIPT], env=env, capture_output=True, text=True,
                         timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    verdict = json.loads(out.stdout.strip().splitlines()[-1])
    assert verdict["slots"][0] > 0 and verdict["slots"][1] == 0
    assert verdict["rows"][0] == verdict["rows"][1] > 20
    assert verdict["status"] == [jg.status.CONVERGED]
    # every step, every iteration count, every contact number: the same trajectories
    assert verdict["equal"] == ["cycle", "leg", "phi", "contacts", "slip", "iterations",
                                "status", "landed", "displacement"], verdict
    assert verdict["state_equal"] == ["position", "velocity", "angular_velocity",
                                      "wall_history"], verdict
    # the pressure sums the wall forces in another order
    assert verdict["pressure_rel"] < 1e-13
