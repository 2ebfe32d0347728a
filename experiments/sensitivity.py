"""A worked sensitivity study: d A_n / d mu and d Phi_n(P_max) / d mu against the cycle n.

Trains a small ensemble (the quick preset, resized), then replays every member's recorded
path under ``jax.jvp`` (:func:`jaxgran.gradients.loop_sensitivities`) and compares with
central finite differences of the same path (mu +- h, path held) at several h, and with
re-running the protocol at mu +- h (path re-decided: what a user running two simulations
would see). Counts the contact changes and slipping steps each cycle crossed. Reduced
units (length = small-disk diameter, mass = disk mass).

    python experiments/sensitivity.py --members 4 --n 64 --cycles 8 --out runs/sensitivity

Writes ``sensitivity.json`` and ``sensitivity.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--cycles", type=int, default=8)
    ap.add_argument("--mu", type=float, default=0.1)
    ap.add_argument("--reset-ratio", type=float, default=0.8,
                    help="slip reset: the seed's 0.8, or LAMMPS's 1 (continuous sliding)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--h", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5])
    ap.add_argument("--out", default="runs/sensitivity")
    ap.add_argument("--reuse", default=None,
                    help="a sensitivity.json of the same settings: take its jvp and "
                         "finite differences, compute only the quasi-static tangent")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxgran import build as jgbuild
    from jaxgran.config import Config
    from jaxgran.gradients import loop_tangents
    from jaxgran.gradients import (
        Path,
        cycle_observables,
        loop_sensitivities,
        member_output,
        padded_displacements,
        run_replay,
        with_params,
    )
    from jaxgran.protocol import cycle_table, run_cycles

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = Config.from_toml("experiments/quick.toml").replace(
        run={"members": args.members, "seed": args.seed}, packing={"n": args.n},
        contact={"mu": args.mu, "reset_ratio": args.reset_ratio},
        protocol={"n_cycles": args.cycles})
    p_max = config.protocol.p_max
    packings = jgbuild.build_packings(config)
    relaxation = None

    def train(mu):
        nonlocal relaxation
        cfg = config.replace(contact={"mu": mu})
        r = jgbuild.build(cfg, packings)
        relaxation = r.relaxation
        _, _, rows = run_cycles(r.model, r.pair_fns, relaxation, cfg.protocol, r.system,
                                r.state, overlap=cfg.relax.overlap)
        return r.model, r.pair_fns, r.system, r.state, rows

    t0 = time.perf_counter()
    model, pair_fns, system, state, rows = train(args.mu)
    t_run = time.perf_counter() - t0
    print(f"trained {args.members} x {args.n} disks for {args.cycles} cycles in {t_run:.0f} s",
          flush=True)
    cycles = np.arange(1, args.cycles + 1)  # n from 1, as rows["cycle"]
    t0 = time.perf_counter()
    tangents = loop_tangents(model, pair_fns, relaxation, system, state, rows,
                                         p_max, direction={"mu": 1.0}, cycles=cycles)
    t_tangent = time.perf_counter() - t0
    print(f"quasi-static tangent through every cycle: {t_tangent:.0f} s; largest solve "
          f"residual {tangents['solve_residual'].max():.1e}", flush=True)
    if args.reuse:
        old = json.loads(pathlib.Path(args.reuse).read_text())
        old.setdefault("reset_ratio", 0.8)  # files written before --reset-ratio existed
        for key in ("members", "n", "cycles", "mu", "seed", "reset_ratio"):
            if old[key] != getattr(args, key):
                raise SystemExit(f"--reuse {args.reuse}: its {key} is {old[key]}, this run's "
                                 f"{getattr(args, key)}; rerun without --reuse")
        as_arrays = lambda d: {k: np.asarray(v) for k, v in d.items()}  # noqa: E731
        sens = dict(area=tangents["area"], **{k: np.asarray(old[k]) for k in (
            "d_area", "d_phi_max", "contact_changes", "slip_steps", "replay_error")},
            phi_max=tangents["phi_max"])
        fd_path = {float(h): as_arrays(d) for h, d in old["fd_path"].items()}
        h_run = old["fd_rerun"]["h"]
        fd_run = as_arrays({k: v for k, v in old["fd_rerun"].items() if k != "h"})
        t_jvp, t_fd, t_rerun = (old["wall_s"][k] for k in ("jvp", "fd_path_per_h", "rerun"))
        t_fd *= len(fd_path)
        args.h = sorted(fd_path, reverse=True)
    else:
        t0 = time.perf_counter()
        sens = loop_sensitivities(model, pair_fns, relaxation, system, state, rows, p_max,
                                  direction={"mu": 1.0}, cycles=cycles)
        t_jvp = time.perf_counter() - t0
        print(f"jvp through every cycle: {t_jvp:.0f} s; replay error (|dP|/P_max) per member "
              f"{np.array2string(sens['replay_error'], precision=1)}", flush=True)

        paths = [Path.from_rows(rows, k) for k in range(args.members)]
        disp = padded_displacements(paths)

        def replayed(mu):
            _, _, o = run_replay(model, pair_fns, relaxation,
                                 with_params(system, mu=jnp.full((args.members,), mu)), state, disp)
            return [jax.tree_util.tree_map(np.asarray, cycle_observables(
                p, member_output(o, k, p.displacement.size), cycles, p_max))
                for k, p in enumerate(paths)]

        fd_path = {}
        t0 = time.perf_counter()
        for h in args.h:
            plus, minus = replayed(args.mu + h), replayed(args.mu - h)
            fd_path[h] = dict(
                d_area=np.array([(a["area"] - b["area"]) / (2 * h) for a, b in zip(plus, minus)]),
                d_phi_max=np.array([(a["phi_max"] - b["phi_max"]) / (2 * h)
                                    for a, b in zip(plus, minus)]))
        t_fd = time.perf_counter() - t0
        h_run = max(args.h)
        tables = []
        t0 = time.perf_counter()
        for mu in (args.mu + h_run, args.mu - h_run):
            tables.append(cycle_table(train(mu)[4], p_max=p_max))
        t_rerun = time.perf_counter() - t0
        fd_run = dict(d_area=(tables[0]["area"] - tables[1]["area"]) / (2 * h_run),
                      d_phi_max=(tables[0]["phi_max"] - tables[1]["phi_max"]) / (2 * h_run))


    def summary(x):
        return dict(mean=np.nanmean(x, axis=0).tolist(), std=np.nanstd(x, axis=0).tolist())

    report = dict(
        units="reduced: length = small-disk diameter, mass = disk mass",
        members=args.members, n=args.n, cycles=args.cycles, mu=args.mu, seed=args.seed,
        reset_ratio=args.reset_ratio,
        p_max=p_max, config=config.to_dict(), device=str(jax.devices()[0]),
        wall_s=dict(run=t_run, jvp=t_jvp, tangent=t_tangent, fd_path_per_h=t_fd / len(args.h),
                    rerun=t_rerun),
        reused=args.reuse,
        tangent=dict(d_area=tangents["d_area"].tolist(),
                     d_phi_max=tangents["d_phi_max"].tolist(),
                     sliding=tangents["sliding"].tolist(),
                     largest_du=tangents["largest_du"].tolist(),
                     solve_residual=tangents["solve_residual"].tolist()),
        area=sens["area"].tolist(), d_area=sens["d_area"].tolist(),
        phi_max=sens["phi_max"].tolist(), d_phi_max=sens["d_phi_max"].tolist(),
        contact_changes=sens["contact_changes"].tolist(),
        slip_steps=sens["slip_steps"].tolist(), replay_error=sens["replay_error"].tolist(),
        fd_path={str(h): {k: v.tolist() for k, v in d.items()} for h, d in fd_path.items()},
        fd_rerun=dict(h=h_run, **{k: v.tolist() for k, v in fd_run.items()}),
        d_area_summary=summary(sens["d_area"]),
        d_area_relative_summary=summary(sens["d_area"] / sens["area"]))
    (out / "sensitivity.json").write_text(json.dumps(report, indent=1))

    print("\n| cycle n | A_n (mean) | dA_n/dmu jvp (mean ± std) | quasi-static tangent "
          "(mean ± std) | FD path, h = "
          + ", ".join(f"{h:g}" for h in args.h) + f" (mean) | FD re-run h = {h_run:g} (mean) "
          "| |jvp - FD path(h_min)| / |FD| (median) | contact changes | slipping steps |")
    print("| --- " * (8 + len(args.h) - 1) + "|")
    h_min = min(args.h)
    for c in cycles:
        jv = sens["d_area"][:, c]
        fds = [np.nanmean(fd_path[h]["d_area"][:, c]) for h in args.h]
        rel = np.nanmedian(np.abs(jv - fd_path[h_min]["d_area"][:, c])
                           / np.abs(fd_path[h_min]["d_area"][:, c]))
        tg = tangents["d_area"][:, c]
        print(f"| {c + 1} | {np.mean(sens['area'][:, c]):.3e} | {np.mean(jv):.3e} ± "
              f"{np.std(jv):.1e} | {np.mean(tg):.3e} ± {np.std(tg):.1e} | "
              + ", ".join(f"{v:.3e}" for v in fds)
              + f" | {np.nanmean(fd_run['d_area'][:, c]):.3e} | {rel:.1e} | "
              f"{np.mean(sens['contact_changes'][:, c]):.0f} | "
              f"{np.mean(sens['slip_steps'][:, c]):.0f} |")
    plot(report, out / "sensitivity.png")
    print(f"\nwrote {out / 'sensitivity.json'} and {out / 'sensitivity.png'}")
    return 0


def plot(report, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.arange(1, report["cycles"] + 1)
    d = np.asarray(report["d_area"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    for k in range(d.shape[0]):
        ax.plot(n, d[k], "-", color="0.75", lw=0.8)
    ax.errorbar(n, d.mean(0), d.std(0) / np.sqrt(d.shape[0]), fmt="o-", color="C0",
                label="jvp through the replayed path (mean ± s.e.)")
    if "tangent" in report:
        t = np.asarray(report["tangent"]["d_area"])
        ax.errorbar(n * 1.03, t.mean(0), t.std(0) / np.sqrt(t.shape[0]), fmt="D-",
                    color="C3", ms=4, label="quasi-static tangent (mean ± s.e.)")
    for (h, fd), marker in zip(report["fd_path"].items(), "sdv^p<>"):
        ax.plot(n, np.nanmean(np.asarray(fd["d_area"]), 0), marker, ms=4, mfc="none",
                label=f"FD, path held, h = {float(h):g}")
    ax.plot(n, np.nanmean(np.asarray(report["fd_rerun"]["d_area"]), 0), "x", color="k",
            label=f"FD, protocol re-run, h = {report['fd_rerun']['h']:g}")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.set_xlabel("cycle n")
    ax.set_ylabel(r"$dA_n/d\mu$ (reduced units)")
    ax.set_title(f"{report['members']} x {report['n']} disks, mu = {report['mu']}, "
                 f"reset ratio {report.get('reset_ratio', 0.8)}")
    ax.legend(fontsize=7)
    ax = axes[1]
    ax.plot(n, np.mean(report["slip_steps"], 0), "o-", label="slipping steps per cycle")
    ax.plot(n, np.mean(report["contact_changes"], 0), "s-", label="contact changes per cycle")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("cycle n")
    ax.set_ylabel("events crossed (ensemble mean)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
