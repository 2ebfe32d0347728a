"""Random bidisperse packings between walls (the starting configurations).

Equal numbers of small (diameter 1) and large (diameter ``size_ratio``) unit-mass disks are
placed uniformly at random in a box of aspect ``aspect`` = L_x / L_y sized to the requested
packing fraction, then their overlaps are relaxed with frictionless FIRE. Reproducible from
``seed``. The seed's box is 57 x 102 (aspect 0.559) with compression along x.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxgran.contact import ContactModel, contact_params
from jaxgran.integrate import critical_time_step, initial_state
from jaxgran.neighbors import Capacity, PairListFns
from jaxgran.particles import Particles, make_particles
from jaxgran.relax import FireConfig, Tolerance
from jaxgran.state import System
from jaxgran.walls import Walls, make_walls

SEED_ASPECT = 57.0 / 102.0


@dataclasses.dataclass(frozen=True)
class Packing:
    """A configuration on the host: numpy arrays, ready to be trained.

    Attributes:
      position: (N, 2) disk centres.
      radius: (N,) radii.
      mass: (N,) masses.
      lo, hi: (2,) wall positions (x_lo, y_lo) and (x_hi, y_hi).
      seed: the random seed it was made from (None if loaded).
    """

    position: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    seed: int | None = None

    def particles(self, dtype=None) -> Particles:
        return make_particles(self.radius, self.mass, dtype)

    def walls(self, dtype=None) -> Walls:
        return make_walls(self.lo, self.hi, dtype)


def bidisperse_radii(n: int, size_ratio: float = 1.4) -> np.ndarray:
    """Radii of n disks, half of diameter 1 and half of diameter ``size_ratio``
    (alternating, so any prefix is balanced)."""
    if n < 2:
        raise ValueError(f"a bidisperse packing needs n >= 2 disks, got {n}")
    return np.where(np.arange(n) % 2 == 0, 0.5, 0.5 * size_ratio)


def polydisperse_radii(n: int, diameters=(1.0, 1.1, 1.2, 1.4)) -> np.ndarray:
    """Radii of n disks with equal numbers of each of ``diameters`` (reduced units: the
    smallest should be 1, the small-disk diameter).

    Diameters are assigned cyclically (disk i gets ``diameters[i % k]``), so every prefix
    is balanced: the counts differ by at most one, and are equal when k divides n.

    Args:
      n: number of disks, at least ``k = len(diameters)``.
      diameters: the k > 0 diameters.

    Returns:
      (n,) radii ``diameters[i % k] / 2``.

    Example:
      >>> polydisperse_radii(6, (1.0, 1.4))
      array([0.5, 0.7, 0.5, 0.7, 0.5, 0.7])
    """
    diameters = np.asarray(diameters, dtype=np.float64)
    if diameters.ndim != 1 or diameters.size == 0:
        raise ValueError(f"diameters must be a non-empty 1-D sequence, got shape "
                         f"{diameters.shape}")
    if not np.all(np.isfinite(diameters) & (diameters > 0)):
        raise ValueError(f"diameters must be finite and > 0, got {diameters.tolist()}")
    if int(n) != n or n < diameters.size:
        raise ValueError(f"n={n!r} must be an integer >= len(diameters) = {diameters.size} "
                         "so that every diameter is present")
    return 0.5 * diameters[np.arange(int(n)) % diameters.size]


def random_packing(n: int, *, phi: float = 0.78, aspect: float = SEED_ASPECT,
                   seed: int = 0, size_ratio: float = 1.4, radius=None,
                   max_steps: int = 100_000) -> Packing:
    """Random disks between walls at packing fraction ``phi``, overlaps relaxed away.

    Args:
      n: number of disks.
      phi: packing fraction sum(pi R^2) / (L_x L_y) of the box.
      aspect: L_x / L_y.
      seed: numpy random seed.
      size_ratio: large / small diameter (ignored when ``radius`` is given).
      radius: optional (n,) radii (e.g. a polydisperse set).
      max_steps: FIRE budget for removing the overlaps.

    Returns:
      A :class:`Packing`; below jamming (phi < ~0.84) its disks barely touch.
    """
    return random_packings(n, [seed], phi=phi, aspect=aspect, size_ratio=size_ratio,
                           radius=radius, max_steps=max_steps)[0]


def random_packings(n: int, seeds, *, phi: float = 0.78, aspect: float = SEED_ASPECT,
                    size_ratio: float = 1.4, radius=None,
                    max_steps: int = 100_000) -> list[Packing]:
    """:func:`random_packing` of each of ``seeds``, made one after another with shared
    buffer sizes.

    Each packing's overlap removal runs with pair-list buffers at least as large as every
    earlier one needed (with head-room), so the packings of a run share one shape and
    compile the relaxation once instead of once each (about 7 s a packing at N = 256).
    Buffer sizes do not change a packing's bits (``tests/test_packing.py``): packing k is
    the same whatever seeds come before it.
    """
    if not 0 < phi < 0.95:
        raise ValueError(f"phi={phi!r} must lie in (0, 0.95)")
    if not aspect > 0:
        raise ValueError(f"aspect={aspect!r} must be > 0")
    radius = bidisperse_radii(n, size_ratio) if radius is None else np.asarray(radius, float)
    lengths = box_lengths(radius, phi, aspect)
    packings, room = [], Capacity()
    for seed in seeds:
        rng = np.random.default_rng(seed)
        position = rng.uniform(radius[:, None], lengths[None, :] - radius[:, None], (n, 2))
        position, used = _remove_overlaps(position, radius, lengths, max_steps, room)
        room = _headroom(room, used)
        packings.append(Packing(position=position, radius=radius, mass=np.ones(n),
                                lo=np.zeros(2), hi=lengths, seed=seed))
    return packings


def _headroom(room: Capacity, used: Capacity) -> Capacity:
    """Room for the next packing: ``room`` where it sufficed; where a packing needed more,
    a quarter more than it used (half more cells, whose occupancy in a random start
    fluctuates most), so that the packings after it mostly fit at once."""
    def grow(have, need, factor):
        return have if need <= have else int(np.ceil(factor * need))
    return Capacity(pairs=grow(room.pairs, used.pairs, 1.25),
                    candidates=grow(room.candidates, used.candidates, 1.25),
                    cells=grow(room.cells, used.cells, 1.5),
                    fan_in=grow(room.fan_in, used.fan_in, 1.25))


def box_lengths(radius, phi: float, aspect: float) -> np.ndarray:
    """(2,) box lengths (L_x, L_y) of aspect L_x / L_y holding disks ``radius`` at
    packing fraction ``phi``: the box of :func:`random_packing`, known before it is made."""
    area = np.pi * np.sum(np.asarray(radius, float) ** 2) / phi
    return np.array([np.sqrt(area * aspect), np.sqrt(area / aspect)])


def _remove_overlaps(position, radius, lengths, max_steps, room: Capacity):
    """Positions with the overlaps relaxed away (frictionless FIRE), and the buffer sizes
    the relaxation ended with."""
    from jaxgran.engine import relax  # the engine depends on this module's callers only

    dtype = jnp.result_type(float)
    model = ContactModel(normal="hooke", friction=False)
    params = contact_params(k_n=1.0, k_t=0.0, dtype=dtype)
    particles = make_particles(radius, dtype=dtype)
    walls = make_walls(np.zeros(2), lengths, dtype)
    pair_fns = pair_list_fns(lengths, radius)
    system = System(params, particles, walls)
    pos = jnp.asarray(position, dtype)
    state = initial_state(model, system, pos, pair_fns.allocate(pos, radius=radius, room=room))
    bound = critical_time_step(model, params, particles, 1.0)
    config = FireConfig(dt_start=0.1 * bound, dt_max=0.5 * bound,
                        tolerance=Tolerance(force_tolerance=1e-3, absolute_force=1e-4,
                                            energy_floor=1e-8, max_steps=max_steps))
    result = relax(model, pair_fns, config, system, state, overlap=1.0)
    return (np.asarray(result.state.position, float),
            PairListFns.capacity(result.state.pairs))


def pair_list_fns(lengths, radius, *, lo=None, skin: float = 0.1, mode: str = "skin",
                  capacity_multiplier: float = 1.5, pair_headroom: float = 1.2) -> PairListFns:
    """A pair-list factory whose cell-list box covers the walls' initial extent
    ``[lo, lo + lengths]`` (``lo`` default 0) with a margin of one large diameter on every
    side: ``pair_list_fns(walls.hi - walls.lo, radius, lo=walls.lo)``."""
    radius = np.asarray(radius, float)
    lo = np.zeros(2) if lo is None else np.asarray(lo, float)
    margin = 2.0 * radius.max()
    box = tuple(float(x) + 2.0 * margin for x in np.asarray(lengths, float))
    return PairListFns(box=box, max_diameter=2.0 * float(radius.max()),
                       offset=tuple(float(margin - x) for x in lo), skin=skin, mode=mode,
                       capacity_multiplier=capacity_multiplier, pair_headroom=pair_headroom)


def far_walls(position, radius, *, gap: float = 10.0, dtype=None) -> Walls:
    """Walls ``gap`` beyond the outermost disks on every side: a scene without walls, for
    free-particle work such as a two-disk collision (no disk reaches a wall while it moves
    less than ``gap``). Build its lists with
    ``pair_list_fns(walls.hi - walls.lo, radius, lo=walls.lo)``.

    Example:
      >>> walls = far_walls([[0.0, 0.0], [1.2, 0.1]], [0.5, 0.7])
      >>> [float(x) for x in walls.lo], [float(x) for x in walls.hi]
      ([-10.5, -10.6], [11.9, 10.8])
    """
    position = np.asarray(position, float)
    radius = np.asarray(radius, float)[:, None]
    lo = np.min(position - radius, axis=0) - gap
    hi = np.max(position + radius, axis=0) + gap
    return make_walls(lo, hi, dtype)
