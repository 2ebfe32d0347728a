"""Throughput of the force evaluation and of a full Verlet step, in particle-steps/s.

For each N: a random bidisperse packing at Phi = 0.84 (overlaps removed, then squeezed by
0.5% so that most disks touch), Hertz–Mindlin with friction. Two figures per dtype:

* ``force``: one jitted ``compute_forces`` (gather, contact law, segment sums, walls,
  stress) on a fixed pair list, repeated inside a ``lax.fori_loop``;
* ``step``: velocity Verlet including the skin check, rebuilds and history remap, in a
  ``lax.scan`` (the MD throughput LAMMPS reports).

    python benchmarks/force_throughput.py [--n 1000 4000] [--steps 2000]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.compiler import jit  # noqa: E402


def scene(n, dtype, seed=0):
    packing = jg.random_packing(n, phi=0.84, seed=seed)
    centre = 0.5 * (packing.lo + packing.hi)
    squeeze = 0.995
    lo = centre + squeeze * (packing.lo - centre)
    hi = centre + squeeze * (packing.hi - centre)
    position = centre + squeeze * (packing.position - centre)
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.3, mu_wall=0.3,
                               dtype=dtype)
    particles = jg.make_particles(packing.radius, dtype=dtype)
    walls = jg.make_walls(lo, hi, dtype)
    pair_fns = jg.pair_list_fns(packing.hi - packing.lo, packing.radius)
    system = jg.System(params, particles, walls)
    x = jnp.asarray(position, dtype)
    rng = np.random.default_rng(seed)
    state = jg.initial_state(model, system, x, pair_fns.allocate(x),
                             velocity=jnp.asarray(1e-3 * rng.normal(size=x.shape), dtype))
    return model, pair_fns, system, state


def timed(fn, *args, repeat=3):
    jax.block_until_ready(fn(*args))  # compile
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def bench(n, dtype, steps):
    model, pair_fns, system, state = scene(n, dtype)
    dt = 0.05 * jg.critical_time_step(model, system.params, system.particles, 0.01)

    @jit
    def forces(system, state):
        def body(k, acc):
            res = jg.compute_forces(model, system.params, system.particles, system.walls,
                                    state.position + acc * 1e-30, state.velocity,
                                    state.angular_velocity, state.pairs.idx,
                                    state.pairs.history, state.wall_history, dt)
            return acc + res.force[0, 0]
        return jax.lax.fori_loop(0, steps, body, jnp.zeros((), state.position.dtype))

    @jit
    def md(system, state):
        def body(s, _):
            return jg.verlet_step(model, pair_fns, system, s, dt)[0], None
        return jax.lax.scan(body, state, None, length=steps)[0]

    t_force = timed(forces, system, state)
    t_step = timed(md, system, state)
    final = md(system, state)
    contacts = jg.compute_forces(model, system.params, system.particles, system.walls,
                                 state.position, state.velocity, state.angular_velocity,
                                 state.pairs.idx, state.pairs.history, state.wall_history,
                                 0.0).num_contacts
    return dict(n=n, dtype=jnp.dtype(dtype).name, capacity=state.pairs.capacity,
                contacts=int(contacts), rebuilds=int(final.pairs.rebuilds),
                force=n * steps / t_force, step=n * steps / t_step)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[1000, 4000])
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    print(f"jaxgran {jg.__version__}, jax {jax.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, backend {jax.default_backend()}")
    print(f"{'N':>6} {'dtype':>8} {'pairs':>7} {'contacts':>8} {'rebuilds':>8} "
          f"{'force [p-steps/s]':>18} {'Verlet step [p-steps/s]':>24}")
    for n in args.n:
        for dtype in (jnp.float64, jnp.float32):
            r = bench(n, dtype, args.steps)
            print(f"{r['n']:6d} {r['dtype']:>8} {r['capacity']:7d} {r['contacts']:8d} "
                  f"{r['rebuilds']:8d} {r['force']:18.3e} {r['step']:24.3e}", flush=True)


if __name__ == "__main__":
    main()
