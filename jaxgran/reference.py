"""Reference cases shared by the LAMMPS cross-check test and its benchmark.

``lammps_case`` builds a squeezed random packing with slow random motion;
``run_like_lammps`` runs it in jaxgran with the LAMMPS conventions
(``contact_point="lammps"``, ``history_update="endpoint"``, ``reset_ratio=1``), and
:func:`jaxgran.io.lammps.run_granular` runs the same in LAMMPS.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxgran.contact import ContactModel, contact_params
from jaxgran.engine import simulate
from jaxgran.forces import compute_forces
from jaxgran.integrate import initial_state
from jaxgran.neighbors import PairListFns
from jaxgran.packing import random_packing
from jaxgran.particles import make_particles
from jaxgran.state import System
from jaxgran.walls import make_walls

LAMMPS_PARAMS = dict(k_n=1e5, k_t=8e4, gamma_n=50.0, gamma_t=25.0, mu=0.3)
LAMMPS_DT = 1e-4


def lammps_case(n: int = 200, seed: int = 7, squeeze: float = 0.99, speed: float = 1e-3):
    """A packing at Phi ~ 0.84 squeezed by ``1 - squeeze`` (so nearly every disk and every
    wall has contacts), with random velocities and spins of size ``speed``."""
    packing = random_packing(n, phi=0.84, seed=seed)
    centre = 0.5 * (packing.lo + packing.hi)
    rng = np.random.default_rng(seed + 4)
    return dict(
        position=centre + squeeze * (packing.position - centre),
        radius=packing.radius,
        lo=centre + squeeze * (packing.lo - centre),
        hi=centre + squeeze * (packing.hi - centre),
        velocity=speed * rng.normal(size=packing.position.shape),
        omega=speed * rng.normal(size=n),
    )


def run_like_lammps(case: dict, n_steps: int, *, params: dict = LAMMPS_PARAMS,
                    dt: float = LAMMPS_DT, skin: float = 0.25):
    """Run ``case`` in jaxgran with LAMMPS's conventions (float64 expected).

    Returns:
      ``(final_state, setup_forces)``: the state after ``n_steps`` and the ForceResult of
      the setup evaluation (no history update, like LAMMPS ``run 0``).
    """
    model = ContactModel(contact_point="lammps", history_update="endpoint")
    # the harness's fix wall/gran uses the pair's mu
    p = contact_params(**params, mu_wall=params["mu"], reset_ratio=1.0)
    particles = make_particles(case["radius"])
    walls = make_walls(case["lo"], case["hi"])
    radius = np.asarray(case["radius"])
    margin = 2.0 * radius.max()
    lengths = np.asarray(case["hi"]) - np.asarray(case["lo"])
    pair_fns = PairListFns(box=tuple(float(x) + 2 * margin for x in lengths),
                           max_diameter=2.0 * float(radius.max()),
                           offset=tuple(margin - np.asarray(case["lo"], float)), skin=skin)
    system = System(p, particles, walls)
    x = jnp.asarray(case["position"])
    state = initial_state(model, system, x, pair_fns.allocate(x, radius=radius), velocity=case["velocity"],
                          angular_velocity=case["omega"])
    setup = compute_forces(model, p, particles, walls, state.position, state.velocity,
                           state.angular_velocity, state.pairs.idx, state.pairs.history,
                           state.wall_history, 0.0)
    if n_steps:
        state, _ = simulate(model, pair_fns, system, state, n_steps, dt=dt, overlap=0.05)
    return state, setup
