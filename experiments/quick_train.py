"""Cyclic training of a small ensemble, a handful of cycles (work in progress, issue 3).

Not yet the README's main job: it runs correctly but is not quick. With the batch-wide
rebuild decision, one cycle of 4 x 128 disks at strain step 2e-4 (with affine steps) took
303 s on 2 cores: 166 quasi-static steps, a mean of 2,500 FIRE iterations per relaxation,
and one relaxation of a loose packing near P = 0 that hit max_steps. Each step waits for
the slowest member. Adaptive strain steps in the loose regime and cheaper relaxations near
P = 0 are the next work.

Each member is a random bidisperse packing (diameters 1 and 1.4, equal numbers, unit mass)
in the seed's 57:102 box. The x walls compress it in quasi-static steps, each relaxed with
FIRE, until P lands on P_max; then they decompress it to P <= p_zero * P_max; repeat. Writes
``results.npz`` (every step row, the per-cycle table, every parameter, seeds, versions;
written to a temporary name and renamed, so an interrupted run never leaves a corrupt
file) and ``loops.png`` (the seed's Fig. 3 for member 0, and A_n against n).

Reduced units: length = small-disk diameter, mass = disk mass; P is the 2D mean normal
stress (sigma_xx + sigma_yy) / 2, force per length.

    python experiments/quick_train.py --out out/quick
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.protocol import LoadingProtocol, cycle_table, run_cycles  # noqa: E402
from jaxgran.protocol.ensemble import prepare_ensemble  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=128, help="disks per configuration")
    parser.add_argument("--members", type=int, default=4, help="configurations")
    parser.add_argument("--cycles", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0, help="seed of member 0 (then +1, ...)")
    parser.add_argument("--mu", type=float, default=0.1)
    parser.add_argument("--p-max", type=float, default=2.0)
    parser.add_argument("--strain-step", type=float, default=2e-4)
    parser.add_argument("--phi0", type=float, default=0.78, help="packing fraction at start")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/quick"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    contact = dict(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=args.mu,
                   mu_wall=0.0, reset_ratio=0.8)
    protocol = LoadingProtocol(p_max=args.p_max, strain_step=args.strain_step,
                               n_cycles=args.cycles)
    seeds = [args.seed + k for k in range(args.members)]
    print(f"jaxgran {jg.__version__}: {args.members} x {args.n} disks, {args.cycles} cycles to "
          f"P_max = {args.p_max} (reduced units: length = small diameter, mass = disk mass)",
          flush=True)
    t0 = time.time()
    packings = [jg.random_packing(args.n, phi=args.phi0, seed=s) for s in seeds]
    model = jg.ContactModel()
    params = jg.contact_params(**contact)
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    bound = jg.critical_time_step(model, params, packings[0].particles(), 0.01)
    tolerance = jg.Tolerance(force_tolerance=1e-6, kinetic_tolerance=1e-12,
                             absolute_force=1e-6 * args.p_max, energy_floor=1e-16,
                             max_steps=200_000)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=tolerance)

    def progress(info):
        if info["step"] % 25 == 0 or info["done"].all():
            print(f"  step {info['step']:5d}  cycle {np.min(info['cycle']) + 1}-"
                  f"{np.max(info['cycle']) + 1}/{args.cycles}  "
                  f"P {np.round(info['pressure'], 3)}  Phi {np.round(info['phi'], 4)}  "
                  f"{time.time() - t0:6.0f} s", flush=True)

    _, _, rows = run_cycles(model, pair_fns, config, protocol, system, state,
                            progress=progress)
    table = cycle_table(rows)
    elapsed = time.time() - t0
    meta = dict(
        units="reduced: length = small-disk diameter, mass = disk mass; P = (sxx+syy)/2 "
              "in force/length",
        jaxgran=jg.__version__, jax=jax.__version__, python=platform.python_version(),
        precision="float64", seeds=seeds, n=args.n, phi0=args.phi0, contact=contact,
        model=dict(normal=model.normal, friction=model.friction,
                   contact_point=model.contact_point, history_update=model.history_update),
        protocol=dict(p_max=protocol.p_max, strain_step=protocol.strain_step,
                      n_cycles=protocol.n_cycles, p_tolerance=protocol.p_tolerance,
                      p_zero=protocol.p_zero, axis=protocol.axis, affine=protocol.affine),
        fire=dict(dt_start=config.dt_start, dt_max=config.dt_max,
                  force_tolerance=tolerance.force_tolerance,
                  kinetic_tolerance=tolerance.kinetic_tolerance,
                  absolute_force=tolerance.absolute_force, energy_floor=tolerance.energy_floor,
                  max_steps=tolerance.max_steps),
        wall_time_s=elapsed)
    arrays = {f"row_{k}": v for k, v in rows.items() if k != "contact_keys"}
    arrays.update({f"cycle_{k}": v for k, v in table.items()})
    tmp = args.out / "results.npz.tmp"
    with open(tmp, "wb") as fh:
        np.savez(fh, meta=json.dumps(meta), **arrays)
    os.replace(tmp, args.out / "results.npz")
    _plot(rows, table, args)
    print("cycle   A_n (mean)    Phi_n(P_max)   S_n")
    for n in range(args.cycles):
        print(f"{n + 1:5d}  {np.nanmean(table['area'][:, n]):.4e}   "
              f"{np.nanmean(table['phi_max'][:, n]):.5f}      "
              f"{np.nanmean(table['slip_normalised'][:, n]):.3f}")
    print(f"done in {elapsed:.0f} s; wrote {args.out / 'results.npz'} and {args.out / 'loops.png'}")
    return 0


def _plot(rows, table, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    sel = rows["member"] == 0
    for n in range(args.cycles):
        for leg, colour in ((0, "tab:blue"), (1, "tab:red")):
            c = sel & (rows["cycle"] == n) & (rows["leg"] == leg)
            ax.plot(rows["phi"][c], rows["pressure"][c], ".-", color=colour, ms=3, lw=0.8,
                    label=("compression" if leg == 0 else "decompression") if n == 0 else None)
    ax.set_xlabel(r"packing fraction $\Phi$")
    ax.set_ylabel(r"pressure $P$ [reduced: force/length]")
    ax.set_title(f"member 0 (seed {args.seed}), $\\mu$={args.mu}")
    ax.legend()
    n = np.arange(1, args.cycles + 1)
    bx.loglog(n, np.nanmean(table["area"], axis=0), "ko-", label=r"$A_n$ (ensemble mean)")
    bx.set_xlabel("cycle $n$")
    bx.set_ylabel(r"loop area $A_n=\oint P\,d\Phi$")
    bx.set_title(f"{args.members} x {args.n} disks")
    bx.legend()
    fig.tight_layout()
    fig.savefig(args.out / "loops.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
