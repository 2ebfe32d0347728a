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
from jaxgran.sharding import ensemble_mesh, per_device, shard_ensemble
from jaxgran.steps import verlet_steps_each

__all__ = ["LAW", "SKIN", "dense_packings", "initial_velocities", "time_step",
           "jaxgran_throughput", "split_throughput"]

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


def jaxgran_throughput(packings, velocities, dt, steps, dtype, devices, skin=SKIN,
                       before_timing=None):
    """Particle-steps per second of ``steps`` Verlet steps of ``packings`` (best of two
    timed runs after the compiling one); ``before_timing()``, if given, is called between
    the compilation and the timed runs."""
    model = jg.ContactModel()
    params = jg.contact_params(**LAW, mu_wall=LAW["mu"], dtype=dtype)
    pair_fns, system, state = prepare_ensemble(model, params, packings, dtype=dtype, skin=skin)
    state = replace(state, velocity=jnp.asarray(np.stack(velocities), dtype))
    def run(system, state):  # member by member: each member's arrays stay in cache
        return verlet_steps_each(model, pair_fns, system, state, steps, dt)

    if len(devices) > 1:  # each device runs its own members
        mesh = ensemble_mesh(devices)
        system, state = shard_ensemble((system, state), mesh)
        run = per_device(run, mesh)
    md = jit(run)

    final = jax.block_until_ready(md(system, state))  # compile
    if before_timing is not None:
        before_timing()
    best = np.inf
    for _ in range(2):
        t = time.perf_counter()
        final = jax.block_until_ready(md(system, state))
        best = min(best, time.perf_counter() - t)
    n = packings[0].position.shape[0]
    return dict(rate=len(packings) * n * steps / best, seconds=best,
                rebuilds=int(np.max(np.asarray(final.pairs.rebuilds))))


def split_throughput(n, members, steps, skin=SKIN, parts=2):
    """float64 particle-steps per second of the scene with the members split over ``parts``
    processes, one CPU core each, timed together (as LAMMPS's "two serial processes"):
    each child (``python -m jaxgran.throughput``) makes the same packings and velocities,
    takes members ``k::parts``, compiles, and starts its timed runs when every child has
    compiled. The rate is all the particle-steps over the slowest child's time."""
    import json
    import subprocess
    import sys

    procs = [subprocess.Popen([sys.executable, "-m", "jaxgran.throughput", str(n), str(members),
                               str(steps), str(skin), str(k), str(parts)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for k in range(parts)]
    for p in procs:  # every child compiled
        if p.stdout.readline().strip() != "ready":
            raise RuntimeError("a throughput child process failed before timing")
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    outs = [json.loads(p.stdout.readline()) for p in procs]
    for p in procs:
        if p.wait() != 0:
            raise RuntimeError("a throughput child process failed")
    seconds = max(o["seconds"] for o in outs)
    return dict(rate=members * n * steps / seconds, seconds=seconds,
                rebuilds=max(o["rebuilds"] for o in outs), parts=parts)


def _child(argv) -> None:
    """One process of :func:`split_throughput`: ``N MEMBERS STEPS SKIN K PARTS``."""
    import json
    import os
    import sys

    n, members, steps = int(argv[0]), int(argv[1]), int(argv[2])
    skin, k, parts = float(argv[3]), int(argv[4]), int(argv[5])
    os.sched_setaffinity(0, {k % os.cpu_count()})
    jax.config.update("jax_enable_x64", True)
    packings = dense_packings(n, members)
    velocities = initial_velocities(packings)
    dt = time_step(packings[0])

    def barrier():
        print("ready", flush=True)
        sys.stdin.readline()

    r = jaxgran_throughput(packings[k::parts], velocities[k::parts], dt, steps, jnp.float64,
                           [jax.devices()[0]], skin=skin, before_timing=barrier)
    print(json.dumps(r), flush=True)


if __name__ == "__main__":
    import sys

    _child(sys.argv[1:])
