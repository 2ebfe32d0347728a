"""Train 3 members 2 cycles with the disk-wall list and with every disk-wall entry; print a
JSON verdict.

Run by tests/test_wall_list.py in a fresh interpreter with ``--xla_cpu_max_isa=AVX`` (no FMA
contraction: with it LLVM contracts the wall law's multiply-adds differently in the (K,)
and the (N, 4) programs, and the torques would differ by an ulp).
"""

import dataclasses
import json
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.protocol import LoadingProtocol, run_cycles  # noqa: E402
from jaxgran.protocol.ensemble import prepare_ensemble  # noqa: E402

EXACT = ("cycle", "leg", "phi", "contacts", "slip", "iterations", "status", "landed",
         "displacement")


def train(wall_list: bool):
    packings = [jg.random_packing(60, phi=0.76, seed=s) for s in (0, 1, 2)]
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0,
                               mu=0.3, mu_wall=0.2)
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    if not wall_list:
        pair_fns = dataclasses.replace(pair_fns, wall_list=False)
        state = dataclasses.replace(state, pairs=pair_fns.allocate_batch(
            state.position, radius=state.pairs.radius))
    bound = jg.critical_time_step(model, params, packings[0].particles(), 0.01)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=jg.Tolerance(
        force_tolerance=1e-6, kinetic_tolerance=1e-12, absolute_force=1e-5,
        energy_floor=1e-14))
    loading = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=2)
    final = run_cycles(model, pair_fns, config, loading, system, state,
                       chunk_iterations=700)
    return final[2], final[1], int(state.pairs.wall_list.capacity)


def main():
    listed, listed_state, slots = train(True)
    every, every_state, none = train(False)
    pressure = np.max(np.abs(listed["pressure"] - every["pressure"])
                      / np.maximum(np.abs(every["pressure"]), 1e-300))
    print(json.dumps(dict(
        slots=[slots, none], rows=[int(listed["cycle"].size), int(every["cycle"].size)],
        equal=[f for f in EXACT if np.array_equal(listed[f], every[f])],
        state_equal=[name for name in ("position", "velocity", "angular_velocity",
                                       "wall_history")
                     if np.array_equal(np.asarray(getattr(listed_state, name)),
                                       np.asarray(getattr(every_state, name)))],
        pressure_rel=float(pressure),
        status=np.unique(listed["status"]).tolist())))


if __name__ == "__main__":
    sys.exit(main())
