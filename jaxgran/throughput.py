"""The plain-MD throughput scene of the benchmarks (issue 13): dense packings of disks that
mostly touch, the contact law LAMMPS runs the same, its time step, and jaxgran's rate in
particle-steps per second for a batched ensemble.

``benchmarks/compare_lammps.py --part throughput`` sets this against LAMMPS in one run;
``benchmarks/profile_step.py`` and ``benchmarks/scaling.py`` time its parts and sizes.
Reduced units (length = small-disk diameter, mass = disk mass).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import jit
import jaxgran as jg
from jaxgran.pytrees import replace
from jaxgran.protocol.ensemble import prepare_ensemble
from jaxgran.sharding import ensemble_mesh, shard_ensemble
from jaxgran.steps import verlet_steps_batch

__all__ = ["LAW", "SKIN", "dense_packings", "initial_velocities", "time_step",
           "jaxgran_throughput"]

#: The contact law of the throughput scene (Hertz-Mindlin, history on; the walls use mu).
LAW = dict(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.3)
#: Verlet skin of the scene (LAMMPS's ``neighbor`` distance).
SKIN = 0.3


def dense_packings(n, members):
    """Random packings at Phi = 0.84, squeezed 0.5 % so that most disks touch."""
    out = []
    for seed in range(members):
        p = jg.random_packing(n, phi=0.84, seed=seed)
        c = 0.5 * (p.lo + p.hi)
        s = 0.995
        out.append(jg.Packing(position=c + s * (p.position - c), radius=p.radius,
                              mass=p.mass, lo=c + s * (p.lo - c), hi=c + s * (p.hi - c),
                              seed=seed))
    return out


def initial_velocities(packings, scale=1e-3):
    return [np.random.default_rng(100 + k).normal(scale=scale, size=p.position.shape)
            for k, p in enumerate(packings)]


def time_step(packing):
    model = jg.ContactModel()
    params = jg.contact_params(**LAW, mu_wall=LAW["mu"])  # LAMMPS's walls use the pair's mu
    return 0.05 * jg.critical_time_step(model, params, jg.make_particles(packing.radius), 0.01)


def jaxgran_throughput(packings, velocities, dt, steps, dtype, devices, skin=SKIN):
    model = jg.ContactModel()
    params = jg.contact_params(**LAW, mu_wall=LAW["mu"], dtype=dtype)
    pair_fns, system, state = prepare_ensemble(model, params, packings, dtype=dtype, skin=skin)
    state = replace(state, velocity=jnp.asarray(np.stack(velocities), dtype))
    if len(devices) > 1:
        system, state = shard_ensemble((system, state), ensemble_mesh(devices))

    @jit
    def md(system, state):
        return verlet_steps_batch(model, pair_fns, system, state, steps, dt)[0]

    final = jax.block_until_ready(md(system, state))  # compile
    best = np.inf
    for _ in range(2):
        t = time.perf_counter()
        final = jax.block_until_ready(md(system, state))
        best = min(best, time.perf_counter() - t)
    n = packings[0].position.shape[0]
    return dict(rate=len(packings) * n * steps / best, seconds=best,
                rebuilds=int(np.max(np.asarray(final.pairs.rebuilds))))
