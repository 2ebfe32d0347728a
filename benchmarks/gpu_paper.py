"""The paper preset on an accelerator: wall time and particle-steps per second (issue 4, goal 4).

Runs ``experiments/paper.toml`` (10 x 4000 disks, mu = 0.1, 50 cycles) or its first
``--cycles`` cycles, timed, into ``--out``; then prints the wall time per cycle, the FIRE
iterations, particle-iterations per second of the protocol, the MD throughput of
``verlet_steps_batch`` on the same ensemble size, and an extrapolation to the full 50
cycles. Everything goes to ``--out/gpu_report.json`` as well.

The goal is the full preset in under 15 minutes on one H100. On the CPU the same script
checks itself on a small case::

    python benchmarks/gpu_paper.py --smoke                 # CPU, 2 x 256, 1 cycle
    python benchmarks/gpu_paper.py --cycles 3 --out runs/gpu_paper   # a timed fraction
    python benchmarks/gpu_paper.py --out runs/gpu_paper              # the whole preset

Results are written after every cycle (``jaxgran run`` semantics), so a run cut short by a
time limit still reports the cycles it finished.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))

import jaxgran as jg  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=os.path.join(HERE, "..", "experiments", "paper.toml"))
    parser.add_argument("--cycles", type=int, help="run only this many cycles")
    parser.add_argument("--out", default="runs/gpu_paper")
    parser.add_argument("--smoke", action="store_true", help="2 x 256 disks, 1 cycle")
    parser.add_argument("--md-steps", type=int, default=500)
    args = parser.parse_args()
    config = jg.Config.from_toml(args.config)
    full_cycles = config.protocol.n_cycles
    if args.smoke:
        config = config.replace(run={"members": 2}, packing={"n": 256})
        args.cycles = 1
    if args.cycles:
        config = config.replace(protocol={"n_cycles": args.cycles})
    device = str(jax.devices()[0])
    print(f"device {device} ({jax.default_backend()}), {config.members} x {config.packing.n} "
          f"disks, {config.protocol.n_cycles} cycle(s)", flush=True)

    t = time.perf_counter()
    results = jg.run(config, args.out, progress=True)
    wall = time.perf_counter() - t
    rows = results.rows
    iterations = float(np.sum(rows["iterations"]))
    n = config.packing.n
    timings = results.header.get("cycle_wall_time_s") or []
    report = dict(device=device, backend=jax.default_backend(), members=config.members, n=n,
                  cycles=config.protocol.n_cycles, wall_seconds=wall,
                  fire_iterations=iterations,
                  protocol_particle_iterations_per_s=iterations * n / wall,
                  cycle_seconds=timings)
    per_cycle = wall / config.protocol.n_cycles
    later = timings[1:] if len(timings) > 1 else timings
    report["extrapolated_full_seconds"] = (
        (timings[0] + np.mean(later) * (full_cycles - 1)) if timings else per_cycle * full_cycles)
    print(f"training: {wall:.1f} s for {config.protocol.n_cycles} cycle(s); "
          f"{iterations:.3g} FIRE iterations (summed over members); "
          f"{report['protocol_particle_iterations_per_s']:.3e} particle-iterations/s; "
          f"{full_cycles} cycles extrapolated: {report['extrapolated_full_seconds']:.0f} s")

    from jaxgran.throughput import dense_packings, initial_velocities, jaxgran_throughput, time_step

    packings = dense_packings(n, config.members)
    md = jaxgran_throughput(packings, initial_velocities(packings), time_step(packings[0]),
                            args.md_steps, jnp.float64, [jax.devices()[0]])
    report["md_particle_steps_per_s"] = md["rate"]
    print(f"MD throughput ({config.members} x {n}, float64): {md['rate']:.3e} particle-steps/s")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "gpu_report.json"), "w") as f:
        json.dump(report, f, indent=1, default=float)


if __name__ == "__main__":
    main()
