"""Where one MD step's time goes: the force evaluation taken apart, stage by stage.

Each stage is timed on its own in a jitted ``lax.fori_loop`` over a stacked ensemble
(``vmap``), cumulatively: gather the pair ends; + contact geometry; + contact law; +
accumulation onto the disks (fan-in gathers); the wall contacts alone; the whole
``compute_forces`` with only what a step uses, and with every diagnostic (stress,
energies, counts); the skin check; a forced rebuild of the pair list with the history
remap; and a full batched Verlet step (``verlet_step_batch``, in a scan) against plain
``vmap`` of ``verlet_step`` (which rebuilds every member at every step) and against the
nested loops of ``verlet_steps_batch`` (the rebuild outside the step), which the
library's MD runs. Differences between
consecutive stages are what each stage costs. Every stage's loop moves the positions and
the velocities (by ~1e-30 of its carry), so that XLA cannot hoist the velocity gathers
out of the loop; before 2026-12-23 only the positions moved and the stages undercounted.

    python benchmarks/profile_step.py [--members 10] [--n 1000] [--iterations 200]
        [--skin 0.3] [--pair-headroom 1.2] [--one-cutoff] [--stages a,b,...]
        [--mu-wall 0.3] [--full-walls] [--no-wall-list] [--fusions K]

``--one-cutoff`` lists every pair within ``2 R_max + skin`` (the list before issue 13)
instead of the per-species ``R_i + R_j + skin``; ``--pair-headroom`` is the slots' head-room
over the pairs within reach. ``--mu-wall 0`` gives frictionless walls, which the model then
evaluates without tangential terms (``ContactModel.wall_friction``, as ``build_model`` does);
``--full-walls`` keeps those terms (the law before that lever, same forces).
``--no-wall-list`` evaluates every disk against every wall instead of the disk–wall list's
entries (the kernel before that lever, same forces).

Float64, Hertz-Mindlin, mu = 0.3, Phi = 0.84 squeezed 0.5 %; one CPU device (pin it with
``taskset -c 0`` for a single-core figure).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.compiler import jit  # noqa: E402
from jaxgran.throughput import dense_packings, time_step  # noqa: E402
from jaxgran.forces import force_vectors, pair_contacts, sum_pair_ends  # noqa: E402
from jaxgran.forces import all_wall_terms, listed_wall_terms  # noqa: E402
from jaxgran.fusion_profile import fusion_times  # noqa: E402
from jaxgran.protocol.ensemble import prepare_ensemble  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=10)
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--skin", type=float, default=0.3)
    parser.add_argument("--pair-headroom", type=float, default=1.2)
    parser.add_argument("--one-cutoff", action="store_true")
    parser.add_argument("--stages", default="", help="comma-separated stage numbers (0-based)")
    parser.add_argument("--mu-wall", type=float, default=0.3)
    parser.add_argument("--full-walls", action="store_true",
                        help="tangential wall terms even at mu_wall = 0")
    parser.add_argument("--no-wall-list", action="store_true",
                        help="every disk against every wall (no disk-wall list)")
    parser.add_argument("--fusions", type=int, default=0, metavar="K",
                        help="also print the K longest XLA:CPU kernels of the full batched "
                             "Verlet step, from the JAX profiler (times include its "
                             "overhead)")
    args = parser.parse_args()
    b, n, k_iter = args.members, args.n, args.iterations
    model = jg.ContactModel(wall_friction=args.full_walls or args.mu_wall > 0)
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.3,
                               mu_wall=args.mu_wall)
    packings = dense_packings(n, b)
    pair_fns, system, state = prepare_ensemble(model, params, packings, skin=args.skin)
    pair_fns = dataclasses.replace(pair_fns, pair_headroom=args.pair_headroom,
                                   wall_list=not args.no_wall_list)
    radius = None if args.one_cutoff else [p.radius for p in packings]
    state = dataclasses.replace(state, pairs=pair_fns.allocate_batch(
        state.position, walls=system.walls, radius=radius))
    dt = time_step(packings[0])
    within = float(jnp.mean(state.pairs.needed)) / n
    print(f"{b} x {n} disks, skin {args.skin}, "
          f"{'one cutoff 2 R_max' if args.one_cutoff else 'per-species cutoff R_i + R_j'}"
          f" + skin: {within:.2f} pairs within reach per disk, {state.pairs.capacity / n:.2f} "
          f"slots per disk (head-room {args.pair_headroom}); mu_wall {args.mu_wall}, wall "
          f"friction terms {'on' if model.wall_friction else 'off'}; "
          f"{state.pairs.wall_list.capacity} disk-wall slots of {4 * n}; backend "
          f"{jax.default_backend()}, {os.cpu_count()} cores")

    def pairs_of(sy, st, eps):
        return pair_contacts(model, sy.params, sy.particles, st.position + eps,
                             st.velocity + eps, st.angular_velocity + eps, st.pairs.idx,
                             st.pairs.history, dt)

    def gather(sy, st, eps):
        x, idx = st.position + eps, st.pairs.idx
        i = jnp.where(idx[0] < n, idx[0], 0)
        j = jnp.where(idx[0] < n, idx[1], 0)
        v, w = st.velocity + eps, st.angular_velocity + eps
        return (jnp.sum(x[i] - x[j]) + jnp.sum(v[i] - v[j]) + jnp.sum(w[i] + w[j])
                + jnp.sum(sy.particles.radius[i] + sy.particles.radius[j]))

    def geometry(sy, st, eps):
        g, _ = pairs_of(sy, st, eps)
        return jnp.sum(g.overlap) + jnp.sum(g.slip_velocity) + jnp.sum(g.normal_velocity)

    def law(sy, st, eps):
        _, law_ = pairs_of(sy, st, eps)
        return jnp.sum(law_.normal_force) + jnp.sum(law_.tangential_force) + jnp.sum(law_.history)

    def accumulate(sy, st, eps):
        g, law_ = pairs_of(sy, st, eps)
        pf = force_vectors(g, law_)
        f = sum_pair_ends(st.pairs.idx, n, pf, -pf, st.pairs.fan_in)
        t = sum_pair_ends(st.pairs.idx, n, -g.arm_i * law_.tangential_force,
                          -g.arm_j * law_.tangential_force, st.pairs.fan_in)
        return jnp.sum(f) + jnp.sum(t) + jnp.sum(law_.history)

    def walls(sy, st, eps):
        args_ = (model, sy.params, sy.particles, sy.walls, st.position + eps,
                 st.velocity + eps, st.angular_velocity + eps, st.wall_history, dt)
        slots = st.pairs.wall_list.slots
        w = listed_wall_terms(*args_, slots) if slots.shape[-1] else all_wall_terms(*args_)
        return jnp.sum(w.force) + jnp.sum(w.torque) + jnp.sum(w.history)

    def forces(sy, st, eps, everything=False):
        r = jg.compute_forces(model, sy.params, sy.particles, sy.walls, st.position + eps,
                              st.velocity + eps, st.angular_velocity + eps, st.pairs.idx,
                              st.pairs.history, st.wall_history, dt,
                              fan_in=st.pairs.fan_in, wall_slots=st.pairs.wall_list.slots)
        if everything:
            return sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(r))
        return (jnp.sum(r.force) + jnp.sum(r.torque) + jnp.sum(r.pair_history)
                + jnp.sum(r.wall_history))

    def skin_check(sy, st, eps):
        return pair_fns.needs_rebuild(st.position + eps, st.pairs, sy.walls).astype(jnp.float64)

    def rebuild(sy, st, eps):
        p = pair_fns.rebuild(st.position + eps, st.pairs, sy.walls)
        return jnp.sum(p.history) + jnp.sum(p.idx)

    def looped(one):
        def run(sy, st):
            def body(_, acc):
                return acc + 1e-30 * jax.vmap(one)(sy, st, acc)
            return jax.lax.fori_loop(0, k_iter, body, jnp.zeros(b))
        return run

    def batched_step(sy, st):
        def body(s, _):
            return jg.verlet_step_batch(model, pair_fns, sy, s, dt)[0], None
        return jax.lax.scan(body, st, None, length=k_iter)[0]

    def nested_steps(sy, st):
        return jg.verlet_steps_batch(model, pair_fns, sy, st, k_iter, dt)[0]

    def vmapped_step(sy, st):
        def body(s, _):
            return jax.vmap(lambda a, c: jg.verlet_step(model, pair_fns, a, c, dt)[0])(sy, s), None
        return jax.lax.scan(body, st, None, length=k_iter)[0]

    stages = [
        ("gather pair ends", looped(gather)),
        ("+ contact geometry", looped(geometry)),
        ("+ contact law", looped(law)),
        ("+ sums onto disks (fan-in)", looped(accumulate)),
        ("wall contacts alone", looped(walls)),
        ("compute_forces (what a step uses)", looped(forces)),
        ("compute_forces (every diagnostic)", looped(lambda a, c, e: forces(a, c, e, True))),
        ("skin check", looped(skin_check)),
        ("forced rebuild + history remap", looped(rebuild)),
        ("verlet_step_batch (full step)", batched_step),
        ("vmap(verlet_step) (rebuilds always)", vmapped_step),
        ("verlet_steps_batch (nested loops)", nested_steps),
    ]
    print(f"{'stage':38s} {'ms per call':>12s} {'particle-its/s':>15s}")
    chosen = {int(k) for k in args.stages.split(",") if k}
    for number, (name, fn) in enumerate(stages):
        if chosen and number not in chosen:
            continue
        g = jit(fn)
        jax.block_until_ready(g(system, state))
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            jax.block_until_ready(g(system, state))
            best = min(best, time.perf_counter() - t)
        print(f"{name:38s} {best / k_iter * 1e3:12.3f} {b * n * k_iter / best:15.3e}",
              flush=True)
    if args.fusions:
        g = jit(batched_step)
        jax.block_until_ready(g(system, state))
        times = fusion_times(g, system, state)
        total = sum(t.seconds for t in times)
        print(f"\nkernels of verlet_step_batch under the profiler: {total / k_iter * 1e3:.3f} "
              f"ms per step in all; the {args.fusions} longest:")
        for t in times[:args.fusions]:
            print(f"  {t.seconds / k_iter * 1e3:8.3f} ms  {t.count / k_iter:5.1f}x per step  "
                  f"{t.name}")


if __name__ == "__main__":
    main()
