"""Recover mu and k_n' from a target P–Φ loop: optax (gradients) against Nelder–Mead.

The target is a loop of a run with hidden parameters (mu = 0.2, k_n' = 1e5, LAMMPS slip
rule reset_ratio = 1): a trained cycle (cycle ``--train + 1``, from the state after
``--train`` cycles) by default, or the first cycle from the loose start (``--loose``).
It is written to CSV and read back, so the fit runs from the CSV as a user's measured or
LAMMPS loop would (Φ, P columns; the wall path follows from Φ). Both fits start from
``--initial`` and get the same budget of loop evaluations; each Adam step costs one
``jacfwd`` replay (two tangents). Reduced units.

    python experiments/calibrate.py --n 64 --train 3 --out runs/calibrate
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--train", type=int, default=3)
    ap.add_argument("--loose", action="store_true", help="fit the first cycle instead")
    ap.add_argument("--lammps", action="store_true",
                    help="the target is LAMMPS's first cycle of the same packing (damped MD, "
                         "jaxgran.io.lammps_cycle; needs the lammps extra)")
    ap.add_argument("--mu", type=float, default=0.2, help="hidden mu")
    ap.add_argument("--k-n", type=float, default=1e5, help="hidden k_n'")
    ap.add_argument("--reset-ratio", type=float, default=1.0)
    ap.add_argument("--initial", type=float, nargs=2, default=[0.1, 1.5e5],
                    metavar=("MU", "K_N"))
    ap.add_argument("--budget", type=int, default=40)
    ap.add_argument("--learning-rate", type=float, default=0.05)
    ap.add_argument("--out", default="runs/calibrate")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxgran import build as jgbuild
    from jaxgran.calibration import (
        LoopFit,
        calibrate,
        nelder_mead,
        save_csv,
        target_from_csv,
        target_from_rows,
    )
    from jaxgran.config import Config
    from jaxgran.protocol import run_cycles

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cycle = 0 if (args.loose or args.lammps) else args.train
    config = Config.from_toml("experiments/quick.toml").replace(
        run={"members": 1, "seed": args.seed}, packing={"n": args.n, "phi": 0.75},
        contact={"mu": args.mu, "k_n": args.k_n, "k_t": args.k_n * 2 / 7,
                 "reset_ratio": args.reset_ratio},
        protocol={"n_cycles": cycle + 1, "strain_step": 5e-4})
    p_max = config.protocol.p_max
    r = jgbuild.build(config)
    packings, model, relaxation, pair_fns = r.packings, r.model, r.relaxation, r.pair_fns
    system, state = r.system, r.state
    if cycle:  # train to the end of cycle `cycle`, then record cycle `cycle` + 1 from there
        train = config.replace(protocol={"n_cycles": cycle})
        system, state, before = run_cycles(model, pair_fns, relaxation, train.protocol,
                                           system, state, overlap=config.relax.overlap)
    _, _, rows = run_cycles(model, pair_fns, relaxation, config.protocol, system, state,
                            first_cycle=cycle, overlap=config.relax.overlap,
                            initial_length=[float(p.hi[0] - p.lo[0]) for p in packings])
    if cycle:
        rows = {k: np.concatenate([before[k], rows[k]]) for k in rows
                if k not in ("contact_keys", "turning_positions")}
    start = {cycle: (system, state)}
    member = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)  # noqa: E731
    system0, state0 = (member(t) for t in start[cycle])
    target = target_from_rows(rows, 0, [cycle + 1], p_max,
                              source=f"jaxgran run, mu = {args.mu}, k_n = {args.k_n:g}")
    if args.lammps:
        from jaxgran.io.lammps_cycle import run_lammps_cycle

        if args.reset_ratio != 1.0:
            raise SystemExit("LAMMPS's slip rule is reset_ratio = 1: use --reset-ratio 1")
        lmp = run_lammps_cycle(packings[0], k_n=args.k_n, k_t=args.k_n * 2 / 7, mu=args.mu,
                               p_max=p_max, strain_step=config.protocol.strain_step)
        print(f"LAMMPS cycle: {lmp['phi'].size} rows, {lmp['total_md_steps']} MD steps, "
              f"{lmp['wall_time_s']:.0f} s, A_1 = {lmp['loop_area']:.3e}", flush=True)
        target = dataclasses.replace(target, phi=np.asarray(lmp["phi"]),
                                     pressure=np.asarray(lmp["pressure"]),
                                     pressure_definition="pairs+walls",  # wall loads
                                     source=f"LAMMPS {lmp['lammps_version']} damped MD, "
                                            f"mu = {args.mu}, k_n = {args.k_n:g}")
    csv = out / "target_loop.csv"
    save_csv(target, csv)
    from_csv = target_from_csv(csv, disk_area=float(np.pi * np.sum(packings[0].radius**2)),
                               lengths=np.asarray(system0.walls.lengths), p_max=p_max,
                               pressure_definition=target.pressure_definition)
    if args.lammps:
        path_error = float("nan")  # LAMMPS's own path: nothing of jaxgran's to compare
        print(f"target: LAMMPS cycle 1, {target.phi.size} rows", flush=True)
    else:
        path_error = float(np.max(np.abs(from_csv.displacement - target.displacement)))
        print(f"target: cycle {cycle + 1}, {target.phi.size} steps; wall path rebuilt from "
              f"the CSV's phi to {path_error:.1e}", flush=True)
    fit = LoopFit(model, pair_fns, relaxation, system0, state0, from_csv)
    initial = {"mu": args.initial[0], "k_n": args.initial[1]}
    truth = {"mu": args.mu, "k_n": args.k_n}
    print(f"loss at the hidden values {fit.loss(np.log([args.mu, args.k_n])):.2e}; at the "
          f"start {fit.loss(np.log(args.initial)):.2e}", flush=True)
    fit.evaluations = 0
    t0 = time.perf_counter()
    adam = calibrate(fit, initial, steps=args.budget, learning_rate=args.learning_rate)
    fit.evaluations = 0
    nm = nelder_mead(fit, initial, budget=args.budget)
    rows_out = []
    for res in (adam, nm):
        err = {k: abs(res.values[k] - v) / v for k, v in truth.items()}
        rows_out.append(dict(method=res.method, values=res.values, relative_error=err,
                             loss=res.loss, evaluations=res.evaluations, wall_s=res.wall,
                             history=res.history))
        print(f"| {res.method} | mu = {res.values['mu']:.4f} ({100 * err['mu']:.1f} %) | "
              f"k_n = {res.values['k_n']:.4g} ({100 * err['k_n']:.2f} %) | loss "
              f"{res.loss:.2e} | {res.evaluations} evaluations | {res.wall:.0f} s |")
    report = dict(units="reduced: length = small-disk diameter, mass = disk mass",
                  n=args.n, seed=args.seed, cycle=cycle + 1, hidden=truth, initial=initial,
                  reset_ratio=args.reset_ratio, budget=args.budget,
                  learning_rate=args.learning_rate, csv=str(csv), results=rows_out,
                  target_source=target.source, path_error=path_error,
                  device=str(jax.devices()[0]), wall_s=time.perf_counter() - t0)
    (out / "calibration.json").write_text(json.dumps(report, indent=1))
    plot(report, out / "calibration.png")
    print(f"wrote {out / 'calibration.json'} and {out / 'calibration.png'}")
    return 0


def plot(report, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for r in report["results"]:
        losses = [h[1] for h in r["history"]]
        axes[0].semilogy(np.arange(1, len(losses) + 1), losses, "o-", ms=3, label=r["method"])
        axes[1].plot([h[0]["mu"] for h in r["history"]], [h[0]["k_n"] for h in r["history"]],
                     "o-", ms=3, label=r["method"])
    axes[1].plot([report["hidden"]["mu"]], [report["hidden"]["k_n"]], "k*", ms=12,
                 label="hidden values")
    axes[0].set_xlabel("loop evaluation")
    axes[0].set_ylabel(r"loss: mean $((P - P_{target})/P_{max})^2$")
    axes[1].set_xlabel(r"$\mu$")
    axes[1].set_ylabel(r"$k_n'$ (reduced units)")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"calibration on cycle {report['cycle']} of {report['n']} disks "
                 f"(reset ratio {report['reset_ratio']})")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
