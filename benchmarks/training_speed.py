"""Time to a trained loop: jaxgran's in-flight driver against LAMMPS, in one run (issue 12).

For ``--members`` packings of ``--n`` disks from the same loose starts, both codes run the
same cyclic protocol (affine wall steps of 2e-4, undo-and-halve landing on P_max, loose-step
doubling, slip reset to mu F_n) to the same equilibrium tolerance (residual force
<= 1e-4 P_max, kinetic energy per disk <= 1e-6 P_max x 0.005; jaxgran also accepts the
relative criteria at the same level), and the script prints

* the wall time of cycle 1 from the loose start, and of cycles 2..``--cycles`` from the
  trained state (jaxgran: ``jaxgran.run`` of one cycle, compilation included, then the
  same run extended from its checkpoint in the same process, which reuses the compiled
  program; both codes start from the packings made once before the timings, printed
  separately, and ``--make-packings`` has each jaxgran run make them again; LAMMPS:
  two serial worker processes, each cycle's time from the workers' own clocks, so the
  split is cycle 1 against the rest);
* the ratios LAMMPS / jaxgran;
* jaxgran's iterations per relaxation (mean, median, max) and its idle fraction (force
  evaluations spent on members that had finished, over all);
* A_n and Phi_n(P_max) of both codes (ensemble mean +- standard error), which must agree
  for a ratio to count.

Regimes (``--regime``): ``kind`` (P_max = 2, gamma_n' = 50, gamma_t' = 25, frictionless
walls: the regime of ``compare_lammps.py --part cycle``) and ``damped`` (P_max = 10,
gamma_n' = gamma_t' = 2000, mu_wall = 0.1: close to a LAMMPS user's input), and
``damped-light``: the damped regime with the kind regime's dashpots (gamma_n' = 50,
gamma_t' = 25), to tell what the dashpots alone cost FIRE.

Usage::

    python benchmarks/training_speed.py --members 10 --n 256 --cycles 5 --regime kind
    python benchmarks/training_speed.py --regime damped --method fire,damped   # both, one LAMMPS

The figures are those of a cold process: every program compiled. ``jaxgran run`` keeps its
compiled programs on disk (``jaxgran.cli.persistent_compilation_cache``), so a user's
later runs of the same shapes load them instead; for that figure, run the same command
twice with ``JAX_COMPILATION_CACHE_DIR=DIR JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0``
and take the second (docs/performance.md).

Reduced units: length = small-disk diameter, mass = disk mass.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

from jaxgran.xla_flags import add_cpu_devices  # imports no JAX

add_cpu_devices()  # one XLA:CPU device per core, as the jaxgran command (XLA_FLAGS wins)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402


import jaxgran as jg  # noqa: E402
from jaxgran.build import build_packings  # noqa: E402
from jaxgran.protocol import ahead, drive  # noqa: E402

REGIMES = {
    "kind": dict(contact=dict(gamma_n=50.0, gamma_t=25.0, mu_wall=0.0), p_max=2.0),
    "damped": dict(contact=dict(gamma_n=2000.0, gamma_t=2000.0, mu_wall=0.1), p_max=10.0),
    # the damped regime with the kind regime's dashpots: what the dashpots alone cost FIRE
    "damped-light": dict(contact=dict(gamma_n=50.0, gamma_t=25.0, mu_wall=0.1), p_max=10.0),
}


def configuration(args, method: str) -> jg.Config:
    regime = REGIMES[args.regime]
    relax = dict(method="fire", fire_dashpots=False) if method == "fire-nodashpots" else \
        dict(method=method)
    if args.dt is not None:
        relax["dt"] = args.dt
    if args.global_damping is not None:
        relax["global_damping"] = args.global_damping
    for key in ("fire_delay", "fire_ramp"):
        if getattr(args, key) is not None:
            relax[key] = getattr(args, key)
    return jg.Config.from_dict(dict(
        run=dict(name=f"speed_{args.regime}", members=args.members, seed=0),
        packing=dict(n=args.n, phi=0.78),
        contact=dict(k_n=1e5, k_t=1e5 * 2 / 7, mu=args.mu, reset_ratio=1.0,
                     **regime["contact"]),
        protocol=dict(p_max=regime["p_max"], strain_step=2e-4, n_cycles=1,
                      pressure="pairs+walls"),  # LAMMPS: the wall loads
        relax=relax, output=dict(snapshots=False, figures=False)))


def mean_se(x) -> str:
    x = np.asarray(x, float)
    return f"{np.mean(x):.4e} +- {np.std(x, ddof=1) / np.sqrt(x.size):.1e}"


def jaxgran_part(config, cycles, packings=None):
    """jaxgran's two timings; ``packings``: start from these (as LAMMPS does), None: make
    them again inside each run, as a fresh ``jaxgran run`` does."""
    out = tempfile.mkdtemp(prefix="training_speed_")
    t = time.perf_counter()
    jg.run(config, out, progress=False, packings=packings)
    first = time.perf_counter() - t
    t = time.perf_counter()
    results = jg.run(config.replace(protocol={"n_cycles": cycles}), out, progress=False,
                     packings=packings)
    rest = time.perf_counter() - t
    h, rows = results.header, results.rows
    evaluations, idle = np.array(h["evaluations"]), np.array(h["idle_evaluations"])
    it = rows["iterations"]
    return dict(first_s=first, rest_s=rest, iterations_mean=float(it.mean()),
                iterations_median=float(np.median(it)), iterations_max=int(it.max()),
                relaxations=int(it.size), not_converged=h["not_converged"],
                idle_fraction=float(idle.sum() / evaluations.sum()),
                evaluations=int(evaluations.sum()),
                area=results.table["area"].tolist(), phi=results.table["phi_max"].tolist())


def lammps_part(config, packings, cycles):
    from jaxgran.io.lammps_cycle import run_lammps_cycles

    c, p = config.contact, config.protocol
    results, wall = run_lammps_cycles(
        packings, processes=2, k_n=c.k_n, k_t=c.k_t, gamma_n=c.gamma_n, gamma_t=c.gamma_t,
        mu=c.mu, mu_wall=c.mu_wall, p_max=p.p_max, strain_step=p.strain_step,
        n_cycles=cycles)
    ends = np.array([r["cycle_end_s"] for r in results])  # (members, cycles), own clocks
    return dict(wall_s=wall, first_s=float(ends[:, 0].sum() / 2),
                rest_s=float((ends[:, -1] - ends[:, 0]).sum() / 2),
                md_steps=[int(r["total_md_steps"]) for r in results],
                converged=all(bool(np.all(r["converged"])) for r in results),
                area=np.array([r["cycle_area"] for r in results]).tolist(),
                phi=np.array([r["cycle_phi_at_pmax"] for r in results]).tolist())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=10)
    parser.add_argument("--n", type=int, default=256)
    parser.add_argument("--cycles", type=int, default=5)
    parser.add_argument("--regime", choices=sorted(REGIMES), default="kind")
    parser.add_argument("--method", default="fire",
                        help="jaxgran's relaxation: fire, fire-nodashpots (FIRE without the "
                             "contact dashpots in its dynamics), damped, several as "
                             "fire,damped, or none (LAMMPS alone)")
    parser.add_argument("--dt", type=float, default=None, help="[relax].dt (of the bound)")
    parser.add_argument("--global-damping", type=float, default=None)
    parser.add_argument("--fire-delay", type=int, default=None, help="[relax].fire_delay")
    parser.add_argument("--fire-ramp", type=float, default=None, help="[relax].fire_ramp")
    parser.add_argument("--mu", type=float, default=0.1)
    parser.add_argument("--no-lammps", action="store_true")
    parser.add_argument("--make-packings", action="store_true",
                        help="each jaxgran run makes its packings again, as a fresh `jaxgran "
                             "run` does (default: both codes start from the packings made "
                             "once, before the timings)")
    parser.add_argument("--shrink-min-disks", type=int, default=None,
                        help="members of at least this many disks leave the batch as they "
                             "finish (default: jaxgran.protocol.ahead.SHRINK_MIN_DISKS; 0: "
                             "always, as before 2026-12-24 evening; with --batch)")
    parser.add_argument("--batch", action="store_true",
                        help="run jaxgran's members as one batch, an accelerator's way "
                             "(default on a CPU: each member in turn through each chunk, "
                             "jaxgran.protocol.drive.IN_TURN_PLATFORMS)")
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args()
    if args.shrink_min_disks is not None:
        ahead.SHRINK_MIN_DISKS = args.shrink_min_disks
    if args.batch:
        drive.IN_TURN_PLATFORMS = ()
    schedule = (f"as one batch, which shrinks for members of >= {ahead.SHRINK_MIN_DISKS} disks"
                if not drive.in_turn() else "each member in turn through each chunk")
    methods = [] if args.method == "none" else args.method.split(",")
    if not set(methods) <= {"fire", "fire-nodashpots", "damped"}:
        parser.error(f"--method {args.method}: give fire, fire-nodashpots, damped, a comma "
                     f"list of them or none")
    configs = {m: configuration(args, m) for m in methods or ["fire"]}
    print(f"jaxgran {jg.__version__}, jax {jax.__version__}, {os.cpu_count()} cores; "
          f"{args.members} x {args.n} disks, {args.cycles} cycles, regime {args.regime}, "
          f"jaxgran relaxation {args.method}, members {schedule}", flush=True)
    t = time.perf_counter()
    base = configs[(methods or ["fire"])[0]]  # the protocol and packings are the same for all
    packings = build_packings(base)
    packing_s = time.perf_counter() - t
    figures = dict(args=vars(args), packing_s=packing_s)
    given = None if args.make_packings else packings
    print(f"  making the {args.members} starting packings: {packing_s:.1f} s, before the "
          f"timings (not in either code's time: both start from them)" if given is not None
          else f"  making the {args.members} starting packings: {packing_s:.1f} s, before the "
          f"timings (LAMMPS is handed them; each jaxgran run below makes them again, with "
          f"their compilation cached: a fresh process pays up to this much more for cycle 1)")
    for m in methods:
        figures[f"jaxgran_{m}"] = j = jaxgran_part(configs[m], args.cycles, given)
        print(f"  jaxgran ({m}): cycle 1 {j['first_s']:.1f} s (compilation included), cycles "
              f"2-{args.cycles} {j['rest_s']:.1f} s; iterations per relaxation mean "
              f"{j['iterations_mean']:.0f}, median {j['iterations_median']:.0f}, max "
              f"{j['iterations_max']}; idle fraction {j['idle_fraction']:.3f}; "
              f"{j['not_converged']} of {j['relaxations']} not converged", flush=True)
    if not args.no_lammps:
        figures["lammps"] = lm = lammps_part(base, packings, args.cycles)
        print(f"  LAMMPS:  cycle 1 {lm['first_s']:.1f} s, cycles 2-{args.cycles} "
              f"{lm['rest_s']:.1f} s (2 processes; wall {lm['wall_s']:.1f} s; all converged: "
              f"{lm['converged']})")
        for m in methods:
            j = figures[f"jaxgran_{m}"]
            print(f"  ratio LAMMPS / jaxgran ({m}): cycle 1 {lm['first_s'] / j['first_s']:.2f}, "
                  f"trained cycles {lm['rest_s'] / j['rest_s']:.2f}")
    for n in range(args.cycles):
        parts = [f"{m} {mean_se(np.array(figures[f'jaxgran_{m}']['area'])[:, n])}, "
                 f"{mean_se(np.array(figures[f'jaxgran_{m}']['phi'])[:, n])}" for m in methods]
        if "lammps" in figures:
            lm = figures["lammps"]
            parts.append(f"LAMMPS {mean_se(np.array(lm['area'])[:, n])}, "
                         f"{mean_se(np.array(lm['phi'])[:, n])}")
        print(f"  n = {n + 1}: A_n, Phi_n(P_max): " + " | ".join(parts))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figures, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
