"""Agreement with LAMMPS GRANULAR on one random ~200-disk configuration (float64).

Prints the largest relative differences of per-particle forces and torques at LAMMPS's
setup (``run 0``), after one step, and of the whole state after ``--steps`` steps, plus the
wall time of both codes for that run (one core each; LAMMPS serial, jaxgran jitted, compile
excluded by a warm-up run). The mapping is in docs/lammps.md.

    python benchmarks/lammps_agreement.py [--steps 1000] [--n 200]
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxgran.io.lammps import run_granular  # noqa: E402
from jaxgran.reference import LAMMPS_DT, LAMMPS_PARAMS, lammps_case, run_like_lammps  # noqa: E402


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    case = lammps_case(args.n)

    def lmp(steps):
        return run_granular(case["position"], case["radius"], case["velocity"], case["omega"],
                            case["lo"], case["hi"], **LAMMPS_PARAMS, dt=LAMMPS_DT,
                            n_steps=steps, walls=True)

    ref0, ref1 = lmp(0), lmp(1)
    _, setup = run_like_lammps(case, 0)
    one, _ = run_like_lammps(case, 1)
    print(f"N = {args.n}, disk-disk contacts = {int(setup.num_contacts)}, "
          f"disk-wall contacts = {int(setup.num_wall_contacts)}, dt = {LAMMPS_DT}, "
          f"params = {LAMMPS_PARAMS}, reset ratio 1")
    print(f"setup (run 0): force {rel(setup.force, ref0['force0']):.2e}  "
          f"torque {rel(setup.torque, ref0['torque0']):.2e}")
    print(f"after 1 step:  force {rel(one.force, ref1['force']):.2e}  "
          f"torque {rel(one.torque, ref1['torque']):.2e}")
    run_like_lammps(case, args.steps)  # compile
    t = time.perf_counter()
    ours, _ = run_like_lammps(case, args.steps)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    ref = lmp(args.steps)
    t_lmp = time.perf_counter() - t
    span = float(np.max(case["hi"] - case["lo"]))
    print(f"after {args.steps} steps: position {np.max(np.abs(np.asarray(ours.position) - ref['position'])) / span:.2e} "
          f"(of the box)  velocity {rel(ours.velocity, ref['velocity']):.2e}  "
          f"angular velocity {rel(ours.angular_velocity, ref['angular_velocity']):.2e}  "
          f"force {rel(ours.force, ref['force']):.2e}  torque {rel(ours.torque, ref['torque']):.2e}")
    print(f"wall time for {args.steps} steps (incl. setup): jaxgran {t_ours:.3f} s, "
          f"LAMMPS {t_lmp:.3f} s")


if __name__ == "__main__":
    main()
