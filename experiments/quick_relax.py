"""The README's main job (until the cyclic protocol of issue 3 lands).

Makes a small random bidisperse packing in the seed's 57 x 102 aspect, compresses it
uniaxially along x in quasi-static steps (both x walls move inward, y walls fixed), relaxes
each step to mechanical equilibrium with FIRE, and prints pressure and packing fraction.
Writes a results JSON with every parameter and a labelled P-Phi plot.

Reduced units: length = small-disk diameter, mass = disk mass; stiffness k_n' in
force / length^1.5; pressure is force / length (2D).

    python experiments/quick_relax.py --out out/quick
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=256, help="number of disks")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the packing")
    parser.add_argument("--steps", type=int, default=12, help="quasi-static compression steps")
    parser.add_argument("--strain", type=float, default=4e-3,
                        help="wall strain per step (each x wall moves strain * L_x / 2)")
    parser.add_argument("--mu", type=float, default=0.1, help="disk-disk friction")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/quick"))
    args = parser.parse_args(argv)
    if args.n < 4 or args.steps < 1 or not 0 < args.strain < 0.05:
        parser.error("need n >= 4, steps >= 1 and 0 < strain < 0.05")
    args.out.mkdir(parents=True, exist_ok=True)

    params_dict = dict(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=args.mu,
                       mu_wall=0.0, reset_ratio=0.8)
    print(f"jaxgran {jg.__version__}: quasi-static uniaxial compression of {args.n} disks "
          f"(reduced units: length = small diameter, mass = disk mass)", flush=True)
    t0 = time.time()
    packing = jg.random_packing(args.n, phi=0.80, seed=args.seed)
    model = jg.ContactModel()
    params = jg.contact_params(**params_dict)
    particles = packing.particles()
    walls = packing.walls()
    pair_fns = jg.pair_list_fns(packing.hi - packing.lo, packing.radius)
    bound = jg.critical_time_step(model, params, particles, 0.01)
    # Below jamming the contact forces themselves vanish, so a relative criterion cannot be
    # met; the absolute one accepts residual forces below 1e-6 of the force scale at
    # P ~ 100 (a mean contact force ~ 100 in reduced units).
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound,
                           tolerance=jg.Tolerance(force_tolerance=1e-6,
                                                  kinetic_tolerance=1e-12,
                                                  absolute_force=1e-4, energy_floor=1e-14,
                                                  max_steps=200_000))
    position = jnp.asarray(packing.position)
    state = jg.initial_state(model, jg.System(params, particles, walls), position,
                             pair_fns.allocate(position))
    rows = []
    print(f"{'step':>4} {'Phi':>8} {'P':>11} {'contacts':>8} {'sliding':>7} "
          f"{'iters':>6} status", flush=True)
    for step in range(args.steps + 1):
        if step:
            walls = jg.displace_walls(walls, 0, 0.5 * args.strain * float(walls.lengths[0]))
        system = jg.System(params, particles, walls)
        state = _carry(model, system, state)
        result = jg.relax(model, pair_fns, config, system, state, overlap=0.01)
        state = result.state
        f = result.forces
        row = dict(step=step, phi=float(jg.packing_fraction(particles.radius, walls)),
                   pressure=float(jg.pressure(f.stress)),
                   stress=np.asarray(f.stress).tolist(),
                   wall_pressure=np.asarray(jg.wall_pressure(f.wall_force, walls)).tolist(),
                   contacts=int(f.num_contacts), wall_contacts=int(f.num_wall_contacts),
                   sliding=int(f.num_sliding), iterations=int(result.iterations),
                   status=jg.status.status_name(result.status),
                   slip_dissipation=float(state.dissipation.slip),
                   max_overlap=float(f.max_overlap))
        rows.append(row)
        print(f"{step:4d} {row['phi']:8.5f} {row['pressure']:11.4e} {row['contacts']:8d} "
              f"{row['sliding']:7d} {row['iterations']:6d} {row['status']}", flush=True)
    elapsed = time.time() - t0
    results = dict(
        units="reduced: length = small-disk diameter, mass = disk mass, "
              "pressure = force/length (2D mean normal stress (sxx+syy)/2)",
        jaxgran=jg.__version__, jax=jax.__version__, python=platform.python_version(),
        precision="float64", seed=args.seed, n=args.n, steps=args.steps, strain=args.strain,
        contact_params=params_dict, model=dict(normal=model.normal, friction=model.friction,
                                               contact_point=model.contact_point,
                                               history_update=model.history_update),
        fire=dict(dt_start=config.dt_start, dt_max=config.dt_max,
                  force_tolerance=config.tolerance.force_tolerance,
                  kinetic_tolerance=config.tolerance.kinetic_tolerance,
                  absolute_force=config.tolerance.absolute_force,
                  energy_floor=config.tolerance.energy_floor,
                  max_steps=config.tolerance.max_steps),
        box_initial=dict(lo=packing.lo.tolist(), hi=packing.hi.tolist()),
        wall_time_s=elapsed, rows=rows)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    _plot(rows, args.out / "compression.png", args)
    print(f"done in {elapsed:.1f} s; wrote {args.out / 'results.json'} and "
          f"{args.out / 'compression.png'}")
    return 0 if all(r["status"] == "converged" for r in rows) else 1


def _carry(model, system, state):
    """Re-evaluate forces after the walls moved, keeping velocities and histories."""
    return jg.initial_state(model, system, state.position, state.pairs,
                            velocity=state.velocity, angular_velocity=state.angular_velocity,
                            wall_history=state.wall_history)


def _plot(rows, path, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phi = [r["phi"] for r in rows]
    p = [r["pressure"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(phi, p, "o-", color="tab:blue", label="compression (FIRE-relaxed)")
    ax.set_xlabel(r"packing fraction $\Phi$")
    ax.set_ylabel(r"pressure $P=(\sigma_{xx}+\sigma_{yy})/2$ [reduced]")
    ax.set_title(f"N={args.n}, $\\mu$={args.mu}, seed={args.seed}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
