"""Cost of one FIRE iteration in a batched relaxation, against one Verlet step.

Profiling groundwork for issue 4: how much dearer a FIRE iteration of the quasi-static
protocol (``relax_batch``: force evaluation with history, mixing, batch-wide rebuild
decision, convergence residual) is than a plain velocity-Verlet step on the same
configurations. Each configuration is a ``random_packing`` at Phi = 0.84 squeezed 0.5 %
(as ``force_throughput.py``), Hertz–Mindlin, mu = 0.3, float64. FIRE runs a fixed number
of iterations (an unreachable tolerance; status max_steps is expected); the Verlet baseline runs the
members one after another without ``vmap``. Figures are particle-iterations per second,
compile excluded.

    python benchmarks/relax_cost.py [--n 256 1024] [--members 1 4] [--iterations 2000]
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.compiler import jit  # noqa: E402
from jaxgran.protocol.ensemble import prepare_ensemble  # noqa: E402
from jaxgran.relax import relax_batch  # noqa: E402


def squeezed(n, seed):
    p = jg.random_packing(n, phi=0.84, seed=seed)
    centre = 0.5 * (p.lo + p.hi)
    s = 0.995
    return jg.Packing(position=centre + s * (p.position - centre), radius=p.radius,
                      mass=p.mass, lo=centre + s * (p.lo - centre),
                      hi=centre + s * (p.hi - centre), seed=seed)


def measure(n, members, iterations):
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.3, mu_wall=0.3)
    packings = [squeezed(n, s) for s in range(members)]
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    bound = jg.critical_time_step(model, params, packings[0].particles(), 0.005)
    tol = jg.Tolerance(force_tolerance=1e-300, absolute_force=0.0, kinetic_tolerance=1e-300,
                       energy_floor=1e-300, max_steps=iterations)
    config = jg.FireConfig(dt_start=bound / 12, dt_max=bound / 2, tolerance=tol)
    relax = jit(lambda sy, st: relax_batch(model, pair_fns, config, sy, st))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        jax.block_until_ready(relax(system, state))
        t = time.perf_counter()
        out = jax.block_until_ready(relax(system, state))
        fire = time.perf_counter() - t
    its = int(np.max(np.asarray(out.iterations)))
    step = jg.velocity_verlet(model, pair_fns, 0.1 * bound)

    def run(st, sy):
        return jax.lax.fori_loop(0, iterations, lambda _, s: step.step_fn(sy, s)[0], st)

    # Members one after another, unbatched: plain vmap would turn the rebuild lax.cond into
    # a select that rebuilds every member at every step (issue 4), not a fair baseline.
    verlet = jit(run)
    solo = [(jax.tree_util.tree_map(lambda a, k=k: a[k], state),
             jax.tree_util.tree_map(lambda a, k=k: a[k], system)) for k in range(members)]
    jax.block_until_ready(verlet(*solo[0]))
    t = time.perf_counter()
    for st, sy in solo:
        jax.block_until_ready(verlet(st, sy))
    md = time.perf_counter() - t
    return dict(fire=members * n * its / fire, verlet=members * n * iterations / md, its=its)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--members", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--iterations", type=int, default=2000)
    args = parser.parse_args(argv)
    print("| N | members | batched FIRE particle-its/s | Verlet, members in turn, particle-steps/s | Verlet / FIRE |")
    print("| --- | --- | --- | --- | --- |")
    for n in args.n:
        for b in args.members:
            f = measure(n, b, args.iterations)
            print(f"| {n} | {b} | {f['fire']:.3g} | {f['verlet']:.3g} | "
                  f"{f['verlet'] / f['fire']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
