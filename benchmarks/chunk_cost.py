"""Cost of one in-flight iteration of a training run, against one bare force evaluation.

Issue 12/13 groundwork: where a training run's time goes per iteration. The script builds
a run with ``jaxgran.build`` (the kind regime of ``training_speed.py``: mu = 0.1,
P_max = 2, gamma_n' = 50, gamma_t' = 25, frictionless walls, FIRE), starts its members
from the loose packings and runs one chunk of ``--iterations`` in-flight iterations twice
from the same start (the first compiles; the second is timed). It then times, on the same
batch, a bare ``compute_forces`` that returns only what a FIRE step reads (forces,
torques, histories, tallies, convergence sums) and one that returns every diagnostic
(stress tensors, wall forces, counts). Figures are per loop iteration (one force
evaluation of every member) and per particle-iteration, compilation excluded.

    python benchmarks/chunk_cost.py [--members 10] [--n 256] [--iterations 3000]
        [--mu-wall 0.0] [--no-wall-list]

``--mu-wall 0.1`` gives the damped regime's friction walls; ``--no-wall-list`` evaluates
every disk against every wall (the kernel before the disk–wall list, same forces).

Reduced units: length = small-disk diameter, mass = disk mass.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.compiler import jit  # noqa: E402
from jaxgran.build import build  # noqa: E402
from jaxgran.forces import compute_forces  # noqa: E402
from jaxgran.protocol.drive import start_members  # noqa: E402
from jaxgran.protocol.inflight import run_chunk  # noqa: E402
from jaxgran.relax import method  # noqa: E402


def configuration(members: int, n: int, mu_wall: float = 0.0) -> jg.Config:
    return jg.Config.from_dict({
        "run": {"name": "chunk_cost", "members": members, "seed": 0},
        "packing": {"n": n, "phi": 0.78},
        "contact": {"gamma_n": 50.0, "gamma_t": 25.0, "mu": 0.1, "mu_wall": mu_wall,
                    "reset_ratio": 1.0},
        "protocol": {"p_max": 2.0, "strain_step": 2e-4, "n_cycles": 1},
        "output": {"figures": False, "snapshots": False},
    })


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times)


def measure(members: int, n: int, iterations: int, repeats: int, mu_wall: float = 0.0,
            wall_list: bool = True) -> dict:
    run = build(configuration(members, n, mu_wall))
    if not wall_list:
        pair_fns = dataclasses.replace(run.pair_fns, wall_list=False)
        run = dataclasses.replace(run, pair_fns=pair_fns, state=dataclasses.replace(
            run.state, pairs=pair_fns.allocate_batch(run.state.position,
                                                     radius=run.state.pairs.radius)))
    m0 = start_members(run.model, run.relaxation, run.protocol, run.protocol_params,
                       run.system, run.state, 0)
    chunk = jit(lambda p, m, k: run_chunk(run.model, run.pair_fns,
                                          method(run.model, run.relaxation),
                                          run.protocol, p, m, k))
    steps = jnp.asarray(iterations, jnp.int32)
    out = jax.block_until_ready(chunk(run.protocol_params, m0, steps))
    done = int(out.iteration)
    overflow = bool(np.any(np.asarray(out.members.loop.state.pairs.overflow)))
    wall = _best(lambda: chunk(run.protocol_params, m0, steps), repeats)

    state, system = out.members.loop.state, out.members.system

    def forces(lean: bool):
        def one(sy, s):
            f = compute_forces(run.model, sy.params, sy.particles, sy.walls, s.position,
                               s.velocity, s.angular_velocity, s.pairs.idx, s.pairs.history,
                               s.wall_history, 0.01, fan_in=s.pairs.fan_in,
                               wall_slots=s.pairs.wall_list.slots)
            if lean:
                return (f.force, f.torque, f.pair_history, f.wall_history, f.slip_energy,
                        f.damping_power, f.mean_contact_force, f.num_contacts,
                        f.num_wall_contacts, f.normal_energy, f.tangential_energy)
            return f
        return jit(jax.vmap(one))

    timings = {}
    for name, lean in (("lean", True), ("full", False)):
        fn = forces(lean)
        jax.block_until_ready(fn(system, state))
        loops = 200
        timings[name] = _best(lambda: [fn(system, state) for _ in range(loops)][-1],
                              repeats) / loops
    per_iteration = wall / done
    return dict(members=members, n=n, iterations=done, overflow=overflow,
                chunk_s=wall, per_iteration_ms=1e3 * per_iteration,
                per_particle_iteration_ns=1e9 * per_iteration / (members * n),
                forces_lean_ms=1e3 * timings["lean"], forces_full_ms=1e3 * timings["full"],
                slots_per_disk=state.pairs.idx.shape[-1] / n,
                wall_slots=int(state.pairs.wall_list.capacity))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=10)
    parser.add_argument("--n", type=int, default=256)
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--mu-wall", type=float, default=0.0)
    parser.add_argument("--no-wall-list", action="store_true",
                        help="every disk against every wall (no disk-wall list)")
    args = parser.parse_args(argv)
    r = measure(args.members, args.n, args.iterations, args.repeats, args.mu_wall,
                not args.no_wall_list)
    print(f"{r['members']} x {r['n']} disks, mu_wall {args.mu_wall}, "
          f"{r['slots_per_disk']:.2f} pair slots per disk, "
          f"{r['wall_slots'] or 'no'} disk-wall slots (of {4 * r['n']}), "
          f"{r['iterations']} in-flight iterations in {r['chunk_s']:.3f} s"
          + (" (a list overflowed: the chunk stopped early)" if r["overflow"] else ""))
    print(f"  in-flight iteration      {r['per_iteration_ms']:.3f} ms "
          f"({r['per_particle_iteration_ns']:.0f} ns per particle-iteration)")
    for name in ("lean", "full"):
        ms = r[f"forces_{name}_ms"]
        print(f"  compute_forces, {name:<5}   {ms:.3f} ms "
              f"({1e6 * ms / (r['members'] * r['n']):.0f} ns per particle)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
