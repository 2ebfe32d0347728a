"""Neighbour-list skin in quasi-static training: rebuild rate, pair slots and time.

A thin skin lists fewer pairs (every slot costs a contact evaluation at every FIRE
iteration) but rebuilds more often (a rebuild costs about five force evaluations). This
runs the same small training at several skins, one after another, and prints for each the
pair slots per disk, the rebuilds per member, the force evaluations per rebuild and the
wall time (compilation included: every skin compiles its own programs).

    python benchmarks/skin_rebuilds.py [--config experiments/quick.toml] [--members 2]
        [--cycles 2] [--skins 0.3,0.1,0.05]

Reduced units: the skin is in small-disk diameters.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxgran import build as jgbuild  # noqa: E402
from jaxgran.config import Config  # noqa: E402
from jaxgran.protocol.cycle import run_cycles  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="experiments/quick.toml")
    parser.add_argument("--members", type=int, default=2)
    parser.add_argument("--cycles", type=int, default=2)
    parser.add_argument("--skins", default="0.3,0.1,0.05")
    args = parser.parse_args()
    base = Config.from_toml(args.config).replace(run={"members": args.members},
                                                 protocol={"n_cycles": args.cycles})
    packings = jgbuild.build_packings(base)
    print(f"{args.config}: {args.members} x {base.packing.n} disks, {args.cycles} cycles")
    print(f"{'skin':>6s} {'slots/disk':>11s} {'rebuilds/member':>16s} "
          f"{'evaluations/rebuild':>20s} {'wall s':>8s} {'<P> last':>10s}")
    for skin in (float(s) for s in args.skins.split(",")):
        r = jgbuild.build(base.replace(run={"skin": skin}), packings)
        seen = np.zeros(args.members, np.int64)
        total = np.zeros(args.members, np.int64)

        def on_chunk(members, record):
            now = np.asarray(members.loop.state.pairs.rebuilds).astype(np.int64)
            # the counter restarts at a reallocation: count what it showed before
            total[:] += np.where(now < seen, seen, 0)
            seen[:] = now

        start = time.perf_counter()
        _, _, rows = run_cycles(r.model, r.pair_fns, r.relaxation, r.loading, r.system,
                                r.state, on_chunk=on_chunk)
        wall = time.perf_counter() - start
        rebuilds = (total + seen).mean()
        evaluations = np.sum(rows["iterations"]) / args.members
        last = rows["cycle"] == rows["cycle"].max()
        mean_p = float(np.mean(rows["pressure"][last]))  # same physics: same value
        print(f"{skin:6.3f} {r.state.pairs.capacity / base.packing.n:11.2f} "
              f"{rebuilds:16.1f} {evaluations / max(rebuilds, 1):20.0f} {wall:8.1f} "
              f"{mean_p:10.6f}", flush=True)


if __name__ == "__main__":
    main()
