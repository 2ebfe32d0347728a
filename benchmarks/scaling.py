"""How the cost of an MD step scales with the system size N and the ensemble size B.

* **N sweep** (one configuration, one device): cost per particle-step from N = 256 to
  16384; with neighbour lists and no O(N^2) anywhere it should stay near its best value
  (issue 4 asks for within 1.5x).
* **B sweep** (N = 1000): throughput of ``verlet_steps_batch`` for B = 1 ... 64 members,
  sharded over every CPU device XLA was given (this script asks for two), until the
  memory bandwidth binds.

Scenes as ``compare_lammps.py``: random bidisperse packings at Phi = 0.84 squeezed 0.5 %,
Hertz-Mindlin, mu = 0.3, small random velocities, float64, dt 0.05 of the Verlet bound.
Members beyond the first eight repeat packings 0-7 (the work per member is the same).
Compilation excluded. Writes a plot with ``--plot``.

    python benchmarks/scaling.py [--n 256 1024 4096 16384] [--b 1 2 4 8 16 32 64]
        [--plot docs/figures/performance/scaling.png] [--json out.json]
"""

from __future__ import annotations

import os

from jaxgran.xla_flags import add_cpu_devices  # imports no JAX

add_cpu_devices()  # one XLA:CPU device per core, as the jaxgran command (XLA_FLAGS wins)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from jaxgran.throughput import (  # noqa: E402
    dense_packings,
    initial_velocities,
    jaxgran_throughput,
    time_step,
)
from jaxgran.sharding import usable_devices  # noqa: E402


def n_sweep(sizes, work):
    rows = []
    for n in sizes:
        t = time.perf_counter()
        packings = dense_packings(n, 1)
        made = time.perf_counter() - t
        steps = max(100, int(work / n))
        r = jaxgran_throughput(packings, initial_velocities(packings), time_step(packings[0]),
                               steps, jnp.float64, [jax.devices()[0]])
        r.update(n=n, steps=steps, ns_per_particle_step=1e9 / r["rate"], packing_seconds=made)
        rows.append(r)
        print(f"  N = {n:6d}: {r['rate']:10.3e} particle-steps/s, "
              f"{r['ns_per_particle_step']:7.1f} ns per particle-step ({steps} steps, "
              f"{r['rebuilds']} rebuilds; packing made in {made:.0f} s)", flush=True)
    best = min(r["ns_per_particle_step"] for r in rows)
    for r in rows:
        r["relative_cost"] = r["ns_per_particle_step"] / best
    print("  cost relative to the best: "
          + ", ".join(f"N={r['n']}: {r['relative_cost']:.2f}" for r in rows))
    return rows


def b_sweep(members, n, steps):
    base = dense_packings(n, min(8, max(members)))
    velocities = initial_velocities(base)
    dt = time_step(base[0])
    rows = []
    for b in members:
        packings = [base[k % len(base)] for k in range(b)]
        vel = [velocities[k % len(base)] for k in range(b)]
        devices = usable_devices(b)
        r = jaxgran_throughput(packings, vel, dt, steps, jnp.float64, devices)
        r.update(members=b, devices=len(devices))
        rows.append(r)
        print(f"  B = {b:3d} on {len(devices)} device(s): {r['rate']:10.3e} particle-steps/s",
              flush=True)
    return rows


def plot(path, n_rows, b_rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    if n_rows:
        a.plot([r["n"] for r in n_rows], [r["rate"] for r in n_rows], "o-")
        a.set_xscale("log", base=2)
        a.set_xlabel("disks per configuration N")
        a.set_ylabel("particle-steps / s (float64)")
        a.set_title("one configuration, one CPU device")
    if b_rows:
        b.plot([r["members"] for r in b_rows], [r["rate"] for r in b_rows], "s-")
        b.set_xscale("log", base=2)
        b.set_xlabel("ensemble members B (N = 1000)")
        b.set_ylabel("particle-steps / s (float64)")
        b.set_title(f"sharded over up to {len(jax.devices())} CPU devices")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    fig.suptitle("jaxgran Verlet-step throughput (Hertz-Mindlin, Phi 0.84, 2-core CPU)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"  plot written to {path}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="*", default=[256, 1024, 4096, 16384])
    parser.add_argument("--b", type=int, nargs="*", default=[1, 2, 4, 8, 16, 32, 64])
    parser.add_argument("--work", type=float, default=2e6,
                        help="particle-steps per timing in the N sweep")
    parser.add_argument("--steps", type=int, default=200, help="steps in the B sweep")
    parser.add_argument("--plot")
    parser.add_argument("--json")
    args = parser.parse_args()
    print(f"jax {jax.__version__}, {os.cpu_count()} cores, devices {jax.devices()}")
    print("== N sweep")
    n_rows = n_sweep(args.n, args.work) if args.n else []
    print("== B sweep")
    b_rows = b_sweep(args.b, 1000, args.steps) if args.b else []
    if args.plot:
        plot(args.plot, n_rows, b_rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(n_sweep=n_rows, b_sweep=b_rows), f, indent=1)


if __name__ == "__main__":
    main()
