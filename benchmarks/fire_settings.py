"""FIRE's settings against the iterations a trained loop costs (issue 12).

Trains ``--members`` packings of ``--n`` disks for ``--cycles`` cycles (the quick preset's
law and loading, slip reset 1) once per setting, from the same loose starts, on the
in-flight driver, and prints per setting: iterations per relaxation (mean, median, max)
in cycle 1 and in the trained cycles, the in-flight loop's iterations (what the ensemble's
wall time follows), the wall time, and the ensemble's A_n and Phi_n(P_max) with their
standard errors (a setting only counts if these agree with the default's).

Settings: the default (FIRE 2.0 constants of Guenole et al. 2020, dt_max = the law's
``[relax].dt`` of the Verlet bound at ``[relax].overlap``: 0.5 for Hertz, 0.35 for Hooke;
dt_start = dt_max / 6), other fractions of the bound (0.25, 0.35, 0.5, 0.7, 0.9: a Hertz
contact in a loaded state overlaps less than the bound assumes, a Hooke one is as stiff
at every overlap), no ramp (dt_start = dt_max), a shorter delay (n_delay = 5), a weaker
mixing start (alpha_start = 0.1) and the shorter delay without the ramp.

    python benchmarks/fire_settings.py --members 10 --n 256 --cycles 3
    python benchmarks/fire_settings.py --law hooke --members 3 --n 128 --phi 0.76 \
        --reset-ratio 0.8 --cycles 3 --only "dt_max 0.25" "dt_max 0.35" "dt_max 0.5"

``--law hooke`` takes the Hooke constants of ``experiments/sweep_law.toml`` (matched to
the Hertz law at P_max).

Reduced units: length = small-disk diameter, mass = disk mass.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.build import build  # noqa: E402
from jaxgran.protocol import cycle_table, run_cycles  # noqa: E402

SETTINGS = {
    "default": {},
    "dt_max 0.25": dict(fraction=0.25),
    "dt_max 0.35": dict(fraction=0.35),
    "dt_max 0.5": dict(fraction=0.5),
    "dt_max 0.7": dict(fraction=0.7),
    "dt_max 0.9": dict(fraction=0.9),
    "no ramp": dict(dt_start="dt_max"),
    "n_delay 5": dict(n_delay=5),
    "alpha_start 0.1": dict(alpha_start=0.1),
    "n_delay 5, no ramp": dict(n_delay=5, dt_start="dt_max"),
}


# the Hooke constants of experiments/sweep_law.toml
HOOKE = {"normal": "hooke", "k_n": 2000.0, "k_t": 2000.0 * 2 / 7, "gamma_n": 0.9,
         "gamma_t": 0.45}


def fire_config(base: jg.FireConfig, setting: dict, fraction: float) -> jg.FireConfig:
    """``base`` (built with ``[relax].dt = fraction``) with ``setting``'s changes."""
    scale = setting.get("fraction", fraction) / fraction
    changes = dict(dt_start=base.dt_start * scale, dt_max=base.dt_max * scale)
    if setting.get("dt_start") == "dt_max":
        changes["dt_start"] = changes["dt_max"]
    changes.update({k: v for k, v in setting.items() if k not in ("fraction", "dt_start")})
    return dataclasses.replace(base, **changes)


def mean_se(x):
    x = np.asarray(x, float)
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(x.size))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=10)
    parser.add_argument("--n", type=int, default=256)
    parser.add_argument("--cycles", type=int, default=3)
    parser.add_argument("--law", choices=("hertz", "hooke"), default="hertz")
    parser.add_argument("--phi", type=float, default=None,
                        help="starting packing fraction (default: quick.toml's)")
    parser.add_argument("--reset-ratio", type=float, default=1.0)
    parser.add_argument("--only", nargs="*", help="run only these settings")
    parser.add_argument("--json")
    args = parser.parse_args()
    packing = {"n": args.n} | ({} if args.phi is None else {"phi": args.phi})
    config = jg.Config.from_toml("experiments/quick.toml").replace(
        run={"members": args.members, "seed": 0}, packing=packing,
        contact={"reset_ratio": args.reset_ratio} | (HOOKE if args.law == "hooke" else {}),
        protocol={"n_cycles": args.cycles})
    print(f"{args.members} x {args.n} disks, {args.law}, [relax].dt default "
          f"{config.relax.dt} of the Verlet bound; reduced units", flush=True)
    r = build(config)
    records = {}
    for label, setting in SETTINGS.items():
        if args.only and label not in args.only:
            continue
        fire = fire_config(r.relaxation, setting, config.relax.dt)
        loops = []
        t = time.perf_counter()
        _, _, rows = run_cycles(r.model, r.pair_fns, fire, config.protocol, r.system, r.state,
                                overlap=config.relax.overlap,
                                on_chunk=lambda m, rec: loops.append(
                                    int(np.max(np.asarray(m.evaluations)))))
        wall = time.perf_counter() - t
        table = cycle_table(rows, p_max=config.protocol.p_max)
        it, first = rows["iterations"], rows["cycle"] == 1
        records[label] = dict(
            wall_s=wall, loop_iterations=loops[-1],
            cycle1=[float(it[first].mean()), float(np.median(it[first])), int(it[first].max())],
            trained=[float(it[~first].mean()), float(np.median(it[~first])),
                     int(it[~first].max())],
            not_converged=int(np.sum(rows["status"] != jg.status.CONVERGED)),
            area=[mean_se(table["area"][:, n]) for n in range(args.cycles)],
            phi=[mean_se(table["phi_max"][:, n]) for n in range(args.cycles)],
            dt_max=fire.dt_max, dt_start=fire.dt_start)
        x = records[label]
        print(f"{label:16s} wall {wall:6.1f} s  loop its {x['loop_iterations']:7d}  "
              f"cycle 1 mean/median/max {x['cycle1'][0]:6.0f} {x['cycle1'][1]:5.0f} "
              f"{x['cycle1'][2]:6d}  trained {x['trained'][0]:6.0f} {x['trained'][1]:5.0f} "
              f"{x['trained'][2]:6d}  not converged {x['not_converged']}", flush=True)
        print("                 " + "  ".join(
            f"A_{n + 1} {a[0]:.3e}+-{a[1]:.1e} Phi {p[0]:.5f}+-{p[1]:.1e}"
            for n, (a, p) in enumerate(zip(x["area"], x["phi"]))), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(args=vars(args), records=records), fh, indent=1)


if __name__ == "__main__":
    main()
