"""One quasi-static training cycle of 2D frictional disks in LAMMPS, relaxed by damped MD,
from the command line (the library: :mod:`jaxgran.io.lammps_cycle`). ::

    python benchmarks/lammps_cycle.py PACKING.npz [PACKING.npz ...] [--processes 2]
        [--p-max 2] [--strain-step 2e-4] [--gamma G] [--check-every 500] [--json out.json]

Reduced units (length = small-disk diameter, mass = disk mass). Needs the ``lammps`` extra.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from jaxgran.io.lammps_cycle import love_weber_pressure, run_lammps_cycles


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("packings", nargs="+", help="packing .npz files (jaxgran.io)")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--p-max", type=float, default=2.0)
    parser.add_argument("--strain-step", type=float, default=2e-4)
    parser.add_argument("--p-zero", type=float, default=1e-3)
    parser.add_argument("--p-tolerance", type=float, default=0.02)
    parser.add_argument("--loose-max-factor", type=float, default=16.0)
    parser.add_argument("--loose-ceiling", type=float, default=0.02)
    parser.add_argument("--mu", type=float, default=0.1)
    parser.add_argument("--k-n", type=float, default=1e5)
    parser.add_argument("--k-t", type=float, default=1e5 * 2 / 7)
    parser.add_argument("--gamma-n", type=float, default=50.0)
    parser.add_argument("--gamma-t", type=float, default=25.0)
    parser.add_argument("--gamma", type=float, default=None,
                        help="global damping rate (default 1.0, see the docstring)")
    parser.add_argument("--dt-fraction", type=float, default=0.1)
    parser.add_argument("--check-every", type=int, default=500)
    parser.add_argument("--max-md-steps", type=int, default=2_000_000)
    parser.add_argument("--no-affine", action="store_true")
    parser.add_argument("--no-restore", action="store_true")
    parser.add_argument("--validate", action="store_true",
                        help="compare P at the turning point with jaxgran's Love-Weber P")
    parser.add_argument("--json", help="write the per-packing summaries to this file")
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxgran.io import load_packing

    packings = [load_packing(path) for path in args.packings]
    kwargs = dict(k_n=args.k_n, k_t=args.k_t, gamma_n=args.gamma_n, gamma_t=args.gamma_t,
                  mu=args.mu, p_max=args.p_max, strain_step=args.strain_step,
                  p_zero=args.p_zero, p_tolerance=args.p_tolerance,
                  loose_max_factor=args.loose_max_factor, loose_ceiling=args.loose_ceiling,
                  affine=not args.no_affine, global_damping=args.gamma,
                  dt_fraction=args.dt_fraction, check_every=args.check_every,
                  max_md_steps=args.max_md_steps, restore=not args.no_restore)
    results, wall = run_lammps_cycles(packings, processes=args.processes, **kwargs)
    print("| packing | N | A_1 | Phi_1(P_max) | P landed | accepted (rejected) steps | "
          "MD steps | converged | wall [s] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    summaries = []
    for path, packing, r in zip(args.packings, packings, results):
        print(f"| {os.path.basename(path)} | {r['n']} | {r['loop_area']:.6g} | "
              f"{r['phi_at_pmax']:.6f} | {r['p_landed']:.5g} | {r['accepted_steps']} "
              f"({r['rejected_steps']}) | {r['total_md_steps']} | "
              f"{r['converged_relaxations']}/{r['relaxations']} | {r['wall_time_s']:.2f} |")
        s = {k: v for k, v in r.items() if np.isscalar(v) or v is None}
        s["packing"] = path
        if args.validate and r["landed_position"] is not None:
            s["love_weber_p_landed"] = love_weber_pressure(
                r["landed_position"], packing.radius, packing.mass, r["landed_lo"],
                r["landed_hi"],
                k_n=args.k_n, k_t=args.k_t, gamma_n=args.gamma_n, gamma_t=args.gamma_t,
                mu=args.mu)
            print(f"  P landed: LAMMPS boundary {r['p_landed']:.10g}, jaxgran Love-Weber "
                  f"{s['love_weber_p_landed']:.10g}")
        summaries.append(s)
    print(f"total wall time {wall:.2f} s over {args.processes} process(es); "
          f"dt = {results[0]['dt']:.4g}, gamma = {results[0]['global_damping']:.4g}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(summaries, handle, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
