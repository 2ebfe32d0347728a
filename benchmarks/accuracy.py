"""Speed against error: one training cycle at many settings, against a converged reference.

For each setting below the same ensemble runs one full cycle (compress to P_max,
decompress to P ~ 0) and is compared with a float64 reference run at tight settings
(time step 0.25 of the Verlet bound, tolerance 1e-6, strain step 5e-5). Each setting is
varied alone from the defaults (time step 0.5, tolerance 1e-4, strain step 2e-4, skin
0.3, float64), plus a few combinations. Two starts:

* ``loose``: the random Phi = 0.78 packings, cycle 1 (A_1 of the issue);
* ``trained``: the same packings after ``--train`` default cycles (the checkpoint, with
  its tangential histories), one more cycle: a trained loop, whose contact network the
  seed finds invariant.

Errors (per member, then averaged over members):

* ``area``: |A - A_ref| / A_ref of the loop area, per member (rms over members) and of
  the ensemble mean (``area_mean``);
* ``phi_max``: |Phi(P_max) - Phi_ref(P_max)|, absolute;
* ``curve``: rms over the reference's points of |P(Phi) - P_ref(Phi)| / P_max, each leg
  interpolated at the reference's Phi values on the common range.

Cost: wall seconds of the cycle after the first step call (which carries the
compilation, ~10-30 s here, paid once per process and setting), and force evaluations
(FIRE iterations) of the slowest member summed over step calls, the machine-independent
figure. Reduced units (length = small-disk diameter, mass = disk mass).

    python benchmarks/accuracy.py --n 128 --members 4 --train 4 --json runs/accuracy.json
    python benchmarks/accuracy.py --plot runs/accuracy.json   # figures into docs/figures/accuracy

Keys of a setting: dt (fraction of the Verlet bound), tol (force_tolerance =
absolute_force = tol, kinetic_tolerance = 100 tol^2, so 1e-4 gives the default 1e-6),
strain (strain step), skin (neighbour skin), precision.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

DEFAULT = dict(dt=0.5, tol=1e-4, strain=2e-4, skin=0.3, precision="float64", perturb=0.0)
REFERENCE = dict(DEFAULT, dt=0.25, tol=1e-6, strain=5e-5)
SWEEPS = dict(
    dt=[0.35, 0.7, 1.0],
    tol=[1e-5, 1e-3, 1e-2],
    strain=[1e-4, 5e-4, 1e-3],
    skin=[0.15, 0.6],
)
COMBOS = [
    dict(precision="float32", tol=1e-3),
    dict(tol=1e-5, strain=1e-4),
    dict(tol=1e-3, strain=5e-4),
]
# The reference again with every position moved by ~1e-10 (round-off scale): how far two
# equally converged runs drift apart on their own, the floor under every error below.
NOISE = dict(REFERENCE, perturb=1e-10, label="reference, x + 1e-10")


def settings(quick: bool = False) -> list[dict]:
    """The reference, its round-off twin, the defaults, one-at-a-time sweeps and the
    combinations."""
    out = [dict(REFERENCE, label="reference"), NOISE, dict(DEFAULT, label="default")]
    for key, values in SWEEPS.items():
        for v in (values[1:3] if quick else values):
            out.append(dict(DEFAULT, **{key: v}, label=f"{key}={v:g}"))
    for c in (COMBOS[:2] if quick else COMBOS):
        out.append(dict(DEFAULT, **c, label=", ".join(
            f"{k}={v:g}" if not isinstance(v, str) else v for k, v in c.items())))
    return out


def config_for(base, s):
    return base.replace(
        run={"precision": s["precision"], "skin": s["skin"]},
        protocol={"strain_step": s["strain"]},
        relax={"dt": s["dt"], "force_tolerance": s["tol"], "absolute_force": s["tol"],
               "kinetic_tolerance": 100.0 * s["tol"] ** 2})


def run_one(config, packings, saved=None, first_cycle: int = 0, initial_length=None,
            perturb: float = 0.0):
    """One cycle (``first_cycle + 1``); rows and timings. ``saved``: a checkpoint to start
    from (the trained start); ``perturb``: move every starting position by this times a
    unit Gaussian (seed 12345)."""
    import dataclasses
    import warnings

    import jax.numpy as jnp

    from jaxgran import build as jgbuild
    from jaxgran.protocol import run_cycles
    from jaxgran.protocol.ensemble import prepare_ensemble, restore_state

    model, params = jgbuild.build_model(config)
    protocol = config.replace(protocol={"n_cycles": first_cycle + 1}).protocol
    relaxation, _ = jgbuild.build_relaxation(config, model, params, packings)
    dtype = jnp.float64 if config.run.precision == "float64" else jnp.float32
    if perturb:
        kick = np.random.default_rng(12345)
        if saved is None:
            packings = [dataclasses.replace(p, position=p.position + perturb * kick.normal(
                size=p.position.shape)) for p in packings]
        else:
            saved = dict(saved, position=saved["position"] + perturb * kick.normal(
                size=saved["position"].shape))
    pair_fns, system, state = prepare_ensemble(model, params, packings, dtype=dtype,
                                               skin=config.run.skin)
    if saved is not None:
        system, state = restore_state(model, pair_fns, system, state, saved)
    marks = []
    calls = []

    def progress(info):
        marks.append(time.perf_counter())
        # the in-flight loop runs until its busiest member is done: its iterations are the
        # ensemble's cost
        calls.append(int(np.max(info["evaluations"])))

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # float32 at tight tolerance: flagged in the rows
        system, state, rows = run_cycles(
            model, pair_fns, relaxation, protocol, system, state, progress=progress,
            first_cycle=first_cycle, overlap=config.relax.overlap,
            initial_length=initial_length)
    t1 = time.perf_counter()
    first = marks[0] if marks else t1
    return dict(rows=rows, system=system, state=state, wall=t1 - first, wall_total=t1 - t0,
                first_call=first - t0, step_calls=len(marks),
                evaluations=int(calls[-1]) if calls else 0)


def loops(rows, cycle: int, p_max: float) -> list[dict]:
    """Per member: the loop's (phi, p, leg) of ``cycle`` (from 1, as the rows), its area,
    Phi(P_max)."""
    from jaxgran.protocol import COMPRESS, loop_area
    from jaxgran.protocol.observables import phi_at

    out = []
    for m in np.unique(rows["member"]):
        sel = rows["member"] == m
        c = sel & (rows["cycle"] == cycle)
        idx = np.flatnonzero(c)
        if cycle == 1:  # the relaxed start (step 0) opens the first loop
            idx = np.concatenate([np.flatnonzero(sel)[:1], idx[idx != np.flatnonzero(sel)[0]]])
        phi, p, leg = rows["phi"][idx], rows["pressure"][idx], rows["leg"][idx]
        landed = rows["landed"][idx]
        k = int(np.flatnonzero(landed)[0])
        out.append(dict(phi=phi, p=p, leg=leg, area=loop_area(phi, p),
                        phi_max=float(phi_at(phi[k - 1:k + 1], p[k - 1:k + 1], p_max)),
                        compress=(leg == COMPRESS), not_converged=int(np.sum(
                            rows["status"][idx] != 0))))
    return out


def curve_error(a: dict, ref: dict, p_max: float) -> float:
    """rms |P(Phi) - P_ref(Phi)| / P_max over both legs, at the reference's Phi values."""
    errs = []
    for leg in (True, False):
        ma, mr = a["compress"] == leg, ref["compress"] == leg
        xa, ya, xr, yr = a["phi"][ma], a["p"][ma], ref["phi"][mr], ref["p"][mr]
        order = np.argsort(xa)
        xa, ya = xa[order], ya[order]
        inside = (xr >= xa[0]) & (xr <= xa[-1])
        errs.append((np.interp(xr[inside], xa, ya) - yr[inside]) / p_max)
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e**2)))


def compare(result_loops, ref_loops, p_max) -> dict:
    area = np.array([l["area"] for l in result_loops])
    area_ref = np.array([l["area"] for l in ref_loops])
    rel = np.abs(area - area_ref) / area_ref
    return dict(
        area=float(np.sqrt(np.mean(rel**2))), area_max=float(rel.max()),
        area_mean=float(abs(area.mean() - area_ref.mean()) / area_ref.mean()),
        phi_max=float(np.mean([abs(a["phi_max"] - r["phi_max"])
                               for a, r in zip(result_loops, ref_loops)])),
        curve=float(np.mean([curve_error(a, r, p_max)
                             for a, r in zip(result_loops, ref_loops)])),
        areas=area.tolist(), not_converged=int(sum(l["not_converged"] for l in result_loops)))


def measure(args) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxgran import build as jgbuild
    from jaxgran.config import Config

    base = Config.from_toml("experiments/quick.toml").replace(
        run={"members": args.members, "seed": args.seed}, packing={"n": args.n},
        contact={"mu": args.mu}, output={"snapshots": False, "figures": False})
    p_max = base.protocol.p_max
    packings = jgbuild.build_packings(base)
    length0 = [float(p.hi[0] - p.lo[0]) for p in packings]
    print(f"{args.members} x {args.n} disks, mu = {args.mu}, P_max = {p_max}; training "
          f"{args.train} default cycles for the trained start ...", flush=True)
    t = time.perf_counter()
    saved = None
    if args.train:
        cfg = config_for(base, DEFAULT)
        from jaxgran.protocol import run_cycles
        from jaxgran.protocol.ensemble import prepare_ensemble, state_arrays

        model, params = jgbuild.build_model(cfg)
        protocol = cfg.replace(protocol={"n_cycles": args.train}).protocol
        relaxation, _ = jgbuild.build_relaxation(cfg, model, params, packings)
        pair_fns, system, state = prepare_ensemble(model, params, packings)
        system, state, _ = run_cycles(model, pair_fns, relaxation, protocol, system, state,
                                      overlap=cfg.relax.overlap)
        saved = state_arrays(system, state)  # restored into the starting packings
    print(f"  trained in {time.perf_counter() - t:.0f} s", flush=True)
    records = []
    starts = [("loose", packings, None, 0)]
    if args.train:
        starts.append(("trained", packings, saved, args.train))
    for start, pk, sv, first in starts:
        ref_loops = None
        for s in settings(args.quick):
            cfg = config_for(base, s)
            r = run_one(cfg, pk, saved=sv, first_cycle=first, initial_length=length0,
                        perturb=s["perturb"])
            lp = loops(r["rows"], first + 1, p_max)  # cycle first + 1, from 1
            if ref_loops is None:
                ref_loops = lp
            err = compare(lp, ref_loops, p_max)
            rec = dict(start=start, **s, wall=r["wall"], wall_total=r["wall_total"],
                       first_call=r["first_call"], step_calls=r["step_calls"],
                       evaluations=r["evaluations"], **err)
            records.append(rec)
            print(f"  {start:8s} {s['label']:28s} wall {r['wall']:7.1f} s  evals "
                  f"{r['evaluations']:8d}  dA/A {err['area']:.2e} (mean {err['area_mean']:.1e})"
                  f"  dPhi {err['phi_max']:.1e}  dP/Pmax {err['curve']:.1e}"
                  f"  unconverged {err['not_converged']}", flush=True)
    return dict(members=args.members, n=args.n, mu=args.mu, seed=args.seed,
                p_max=p_max, train=args.train, reference=REFERENCE, default=DEFAULT,
                units="reduced: length = small-disk diameter, mass = disk mass",
                device=str(jax.devices()[0]), jax=jax.__version__, records=records)


def pareto(cost, err):
    """Indices of the points no other point beats in both cost and error."""
    order = np.argsort(cost)
    front, best = [], np.inf
    for i in order:
        if err[i] < best:
            front.append(i)
            best = err[i]
    return front


def plot(data, folder) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    metrics = [("area", "rms relative error of A (per member)"),
               ("phi_max", r"mean $|\Delta\Phi(P_{max})|$"),
               ("curve", r"rms $|\Delta P(\Phi)|/P_{max}$")]
    colors = dict(dt="C0", tol="C1", strain="C2", skin="C3", combo="C4", default="k")
    for start in ("loose", "trained"):
        recs = [r for r in data["records"] if r["start"] == start
                and not r["label"].startswith("reference")]
        noise = [r for r in data["records"] if r["start"] == start
                 and r["label"].startswith("reference, x")]
        if not recs:
            continue
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
        # iterations of the in-flight loop (the busiest member's evaluations): the cost without
        # the VM's timing noise (wall times are in the table)
        cost = np.array([float(r["evaluations"]) for r in recs])
        for ax, (key, name) in zip(axes, metrics):
            err = np.array([max(r[key], 1e-12) for r in recs])
            for r, c, e in zip(recs, cost, err):
                kind = ("default" if r["label"] == "default" else
                        r["label"].split("=")[0] if "," not in r["label"] and
                        r["label"].split("=")[0] in colors else "combo")
                ax.scatter(c, e, color=colors[kind], s=28, zorder=3)
                ax.annotate(r["label"], (c, e), fontsize=6, xytext=(3, 2),
                            textcoords="offset points")
            if noise:
                ax.axhline(max(noise[0][key], 1e-12), color="0.5", ls=":", lw=1,
                           label="reference against its 1e-10 twin (round-off floor)")
            front = pareto(cost, err)
            ax.plot(cost[front], err[front], "k--", lw=0.8, label="Pareto front")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("force evaluations per cycle (iterations of the in-flight ensemble loop)")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3, which="both")
        for kind, c in colors.items():
            axes[0].scatter([], [], color=c, label=kind)
        axes[0].legend(fontsize=6)
        fig.suptitle(f"{start} start: {data['members']} x {data['n']} disks, mu = "
                     f"{data['mu']}, one cycle to P_max = {data['p_max']} against the "
                     f"float64 reference (dt 0.25, tol 1e-6, strain 5e-5); reduced units")
        fig.tight_layout()
        fig.savefig(folder / f"pareto_{start}.png", dpi=130)
        plt.close(fig)


def table(data) -> str:
    lines = ["| start | setting | wall [s] | force evals | step calls | rel. error A (rms, max) "
             "| error of mean A | abs. error Φ(P_max) | rms ΔP(Φ)/P_max | unconverged |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in data["records"]:
        lines.append(f"| {r['start']} | {r['label']} | {r['wall']:.1f} | {r['evaluations']} | "
                     f"{r['step_calls']} | {r['area']:.1e}, {r['area_max']:.1e} | "
                     f"{r['area_mean']:.1e} | {r['phi_max']:.1e} | {r['curve']:.1e} | "
                     f"{r['not_converged']} |")
    return "\n".join(lines)


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--mu", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train", type=int, default=4, help="default cycles before the "
                    "trained start (0: loose start only)")
    ap.add_argument("--quick", action="store_true", help="fewer settings (a smoke run)")
    ap.add_argument("--json", help="write the records here")
    ap.add_argument("--plot", help="read records from this JSON and draw the figures")
    ap.add_argument("--figures", default="docs/figures/accuracy")
    args = ap.parse_args(argv)
    if args.plot:
        data = json.loads(pathlib.Path(args.plot).read_text())
        plot(data, args.figures)
        print(table(data))
        return 0
    data = measure(args)
    print()
    print(table(data))
    if args.json:
        path = pathlib.Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=1))
        print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
