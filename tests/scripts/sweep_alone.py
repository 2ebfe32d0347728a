"""Run a tiny sweep (2 mu points x 1 member x 32 disks x 2 cycles: one merged ensemble)
through the CLI, then each point alone with ``jaxgran.runner.run``; print a JSON verdict.

Run by tests/test_sweep.py in a fresh interpreter with ``--xla_cpu_max_isa=AVX`` (no FMA
contraction, as tests/scripts/inflight_alone.py: with it a member may differ by an ulp
between a batch of 2 and a batch of 1). Usage: ``sweep_alone.py SWEEP.toml OUT``.
"""

import json
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxgran.cli import main  # noqa: E402
from jaxgran.results import Results  # noqa: E402
from jaxgran.runner import run  # noqa: E402
from jaxgran.sweep import load_sweep  # noqa: E402

FIELDS = ("cycle", "leg", "phi", "pressure", "stress", "contacts", "slip", "iterations",
          "status", "landed", "displacement")


def main_() -> int:
    sweep_file, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    code = main(["sweep", str(sweep_file), "--out", str(out / "sweep"), "--quiet",
                 "--bootstrap", "20"])
    start = time.time()
    again = main(["sweep", str(sweep_file), "--out", str(out / "sweep"), "--quiet",
                  "--bootstrap", "20"])
    verdict = dict(code=code, again=again, again_s=time.time() - start, points={})
    for point in load_sweep(sweep_file).points:
        mine = Results.load(out / "sweep" / point.name)
        alone = run(point.config, out / "alone" / point.name, progress=False)
        verdict["points"][point.name] = dict(
            rows=[int(mine.rows["member"].size), int(alone.rows["member"].size)],
            equal=[f for f in FIELDS if np.array_equal(mine.rows[f], alone.rows[f])],
            table_equal=sorted(k for k in alone.table
                               if np.array_equal(mine.table[k], alone.table[k],
                                                 equal_nan=True)),
            table_keys=sorted(alone.table),
            keys_equal=all(np.array_equal(a[2], b[2]) for a, b in zip(
                mine.contact_keys[0], alone.contact_keys[0])),
            mu=[p["mu"] for p in mine.header["member_params"]],
            slip=float(np.sum(mine.rows["slip"])),
            cycles=mine.cycles_done)
    print(json.dumps(verdict))
    return 0


if __name__ == "__main__":
    sys.exit(main_())
