"""Train 6 members in flight, and members 1 and 4 alone; print a JSON verdict.

Run by tests/test_inflight.py in a fresh interpreter with ``--xla_cpu_max_isa=AVX`` (no FMA
contraction: with it LLVM contracts multiply-adds differently for different batch shapes,
and a member would differ by an ulp between a batch of 6 and a batch of 1).
"""

import json
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.protocol import LoadingProtocol, run_cycles  # noqa: E402
from jaxgran.protocol.ensemble import prepare_ensemble  # noqa: E402

FIELDS = ("cycle", "leg", "phi", "pressure", "stress", "contacts", "slip", "iterations",
          "status", "landed", "displacement")


def train(seeds):
    packings = [jg.random_packing(40, phi=0.76, seed=s) for s in seeds]
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0,
                               mu=0.1, mu_wall=0.0)
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    bound = jg.critical_time_step(model, params, packings[0].particles(), 0.01)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=jg.Tolerance(
        force_tolerance=1e-6, kinetic_tolerance=1e-12, absolute_force=1e-5,
        energy_floor=1e-14))
    loading = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=2)
    # small chunks: the members cross many chunk boundaries at different points
    return run_cycles(model, pair_fns, config, loading, system, state, chunk_iterations=700)[2]


def main():
    seeds = [0, 1, 2, 3, 4, 5]
    together = train(seeds)
    verdict = {}
    for k in (1, 4):
        alone = train([seeds[k]])
        mine = together["member"] == k
        verdict[str(k)] = dict(
            rows=[int(mine.sum()), int(alone["member"].size)],
            equal=[f for f in FIELDS if np.array_equal(together[f][mine], alone[f])],
            keys_equal=all(np.array_equal(a[2], b[2]) for a, b in zip(
                together["contact_keys"][k], alone["contact_keys"][0])),
            turns=[len(together["contact_keys"][k]), len(alone["contact_keys"][0])])
    verdict["status"] = np.unique(together["status"]).tolist()
    print(json.dumps(verdict))


if __name__ == "__main__":
    sys.exit(main())
