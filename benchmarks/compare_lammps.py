"""jaxgran against LAMMPS on the same machine, the same configurations and the same law.

Two ratios, each measured in one run of this script (issue 4, goals 1 and 2):

1. **Throughput** (``--part throughput``): particle-steps per second of plain MD (force
   evaluation + velocity Verlet + neighbour checks), float64, for an ensemble of
   ``--members`` (10) configurations of ``--n`` (1000) disks at Phi ~ 0.84 between four
   frictional walls (Hertz-Mindlin, mu = 0.3, small random velocities).

   * jaxgran: ``verlet_steps_batch`` (one rebuild decision for the batch, taken outside
     the step: ``jaxgran.steps``), on one CPU device and sharded over two
     (``jaxgran.sharding``; this script asks XLA for two host devices), float64 and
     float32; and, as LAMMPS's two serial processes, float64 in two processes of half the
     members each, one per core, timed together (``jaxgran.throughput.split_throughput``).
     Compilation excluded.
   * LAMMPS 2025 (``pip install "lammps[mpi]"``): the same configurations written with
     ``jaxgran.io.lammps.write_data`` and run with the input of
     ``granular_input_script(..., walls=True, n_steps=S)`` (documented line by line there:
     ``pair_style granular`` hertz + mindlin + viscoelastic + limit_damping, ``fix
     wall/gran`` on the four box edges, ``fix nve/sphere disc``, same skin). Two ways to
     give it both cores: two serial processes side by side (each runs half the members one
     after another), and ``mpirun -np 2`` per member. The figure is LAMMPS's own "Loop
     time" (set-up and file reading excluded).

2. **Time to solution** (``--part cycle``): wall time of one full training cycle (compress
   to P_max, decompress to P <= 1e-3 P_max) of ``--members`` packings of ``--cycle-n``
   disks, from the same loose starting packings, at the same equilibrium tolerance:
   residual force <= 1e-4 P_max and kinetic energy per disk <= 1e-6 P_max x 0.005 (LAMMPS
   tests only these absolute criteria, jaxgran accepts either them or the relative ones at
   the same level, so LAMMPS is judged at least as strictly). Both use the same protocol
   (affine wall steps of 2e-4, undo-and-halve landing on P_max, loose-step doubling) and
   the LAMMPS tangential law (slip resets to mu F_n, ``reset_ratio = 1``); frictionless
   walls.

   * jaxgran: ``jaxgran.run`` (FIRE, the training runner), compile included.
   * LAMMPS: ``benchmarks/lammps_cycle.py`` (damped MD, ``fix viscous`` +
     ``fix viscous/sphere``), two serial worker processes.

   Printed: wall times, the ratio, and A_1 and Phi_1(P_max) of both codes (ensemble mean
   and standard error), which must agree for the ratio to count.

Usage::

    python benchmarks/compare_lammps.py                      # both parts (~30 min)
    python benchmarks/compare_lammps.py --part throughput --steps 2000
    python benchmarks/compare_lammps.py --part cycle --cycle-n 256 --members 10

Reduced units: length = small-disk diameter, mass = disk mass.
"""

from __future__ import annotations

import os

from jaxgran.xla_flags import add_cpu_devices  # imports no JAX

add_cpu_devices()  # one XLA:CPU device per core, as the jaxgran command (XLA_FLAGS wins)

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


import jaxgran as jg  # noqa: E402
from jaxgran.io.lammps import granular_input_script, write_data  # noqa: E402
from jaxgran.sharding import usable_devices  # noqa: E402

from jaxgran.throughput import (  # noqa: E402
    LAW,
    SKIN,
    dense_packings,
    initial_velocities,
    jaxgran_throughput,
    split_throughput,
    time_step,
)


# --------------------------------------------------------------------------------------
# 1. throughput
# --------------------------------------------------------------------------------------


def _lammps_env():
    env = dict(os.environ)
    lib = os.path.join(sys.prefix, "lib")
    env["LD_LIBRARY_PATH"] = lib + os.pathsep + env.get("LD_LIBRARY_PATH", "")
    return env


def _lammps_binary(name):
    path = shutil.which(name, path=os.path.join(sys.prefix, "bin")) or shutil.which(name)
    if path is None:
        raise SystemExit(f"{name} not found: pip install 'lammps[mpi]' in this environment")
    return path


def _lammps_inputs(folder, packings, velocities, dt, steps, skin):
    scripts = []
    for k, (p, v) in enumerate(zip(packings, velocities)):
        data = os.path.join(folder, f"member_{k}.data")
        # The LAMMPS box is the wall box; walls are fix wall/gran planes at its edges.
        write_data(data, p.position, p.radius, p.lo, p.hi, p.mass, velocities=v,
                   angular_velocities=np.zeros(len(p.radius)))
        script = granular_input_script(data, **LAW, dt=dt, skin=skin, walls=True,
                                       box_lo=p.lo, box_hi=p.hi, n_steps=steps)
        path = os.path.join(folder, f"member_{k}.in")
        with open(path, "w") as f:
            f.write(script)
        scripts.append(path)
    return scripts


_LOOP = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms")


def _loop_time(log):
    with open(log) as f:
        times = [float(m.group(1)) for m in _LOOP.finditer(f.read())]
    if not times:
        raise RuntimeError(f"no 'Loop time' line in {log}")
    return times[-1]  # the `run n_steps` after `run 0`


def lammps_throughput(packings, velocities, dt, steps, skin):
    lmp, env = _lammps_binary("lmp"), _lammps_env()
    n, members = packings[0].position.shape[0], len(packings)
    out = {}
    with tempfile.TemporaryDirectory(prefix="jaxgran_compare_") as tmp:
        scripts = _lammps_inputs(tmp, packings, velocities, dt, steps, skin)
        # (a) two serial processes side by side, each running half the members in turn
        halves = [scripts[0::2], scripts[1::2]]
        t = time.perf_counter()
        procs = []
        for h, group in enumerate(halves):
            cmd = " && ".join(f"{lmp} -in {s} -log {s}.log -screen none -nocite"
                              for s in group)
            procs.append(subprocess.Popen(["bash", "-c", cmd], env=env))
        for p in procs:
            if p.wait() != 0:
                raise RuntimeError("a LAMMPS process failed; see the logs")
        wall = time.perf_counter() - t
        loop = [sum(_loop_time(s + ".log") for s in group) for group in halves]
        out["two_serial"] = dict(rate=members * n * steps / max(loop), seconds=max(loop),
                                 wall_seconds=wall)
        # (b) MPI with 2 ranks, one member after another
        mpirun = _lammps_binary("mpirun")
        total = 0.0
        for s in scripts:
            subprocess.run([mpirun, "-np", "2", lmp, "-in", s, "-log", s + ".mpi.log",
                            "-screen", "none", "-nocite"], env=env, check=True)
            total += _loop_time(s + ".mpi.log")
        out["mpi_2_ranks"] = dict(rate=members * n * steps / total, seconds=total)
    return out


def throughput(args):
    packings = dense_packings(args.n, args.members)
    velocities = initial_velocities(packings)
    dt = time_step(packings[0])
    print(f"\n== throughput: {args.members} x {args.n} disks, Phi 0.84, {args.steps} Verlet "
          f"steps, dt = {dt:.3g} (0.05 of the bound at overlap 0.01), skin {args.skin} for "
          f"both codes")
    rows = {}
    devices = usable_devices(args.members)
    for dtype in (jnp.float64, jnp.float32):
        for devs in ([jax.devices()[0]], devices) if len(devices) > 1 else ([devices[0]],):
            name = f"jaxgran {jnp.dtype(dtype).name}, {len(devs)} device(s)"
            rows[name] = jaxgran_throughput(packings, velocities, dt, args.steps, dtype, devs,
                                            skin=args.skin)
            print(f"  {name:36s} {rows[name]['rate']:10.3e} particle-steps/s "
                  f"({rows[name]['rebuilds']} rebuilds)", flush=True)
    if len(devices) > 1:  # as LAMMPS's two serial processes: one process per core
        name = f"jaxgran float64, {len(devices)} processes"
        rows[name] = split_throughput(args.n, args.members, args.steps, args.skin,
                                      parts=len(devices))
        print(f"  {name:36s} {rows[name]['rate']:10.3e} particle-steps/s "
              f"({rows[name]['rebuilds']} rebuilds)", flush=True)
    if not args.no_lammps:
        for name, r in lammps_throughput(packings, velocities, dt, args.steps,
                                              args.skin).items():
            rows[f"LAMMPS {name}"] = r
            print(f"  {'LAMMPS ' + name:36s} {r['rate']:10.3e} particle-steps/s", flush=True)
        best_lammps = max(v["rate"] for k, v in rows.items() if k.startswith("LAMMPS"))
        one_process = {k: v for k, v in rows.items() if "device" in k}
        best_f64 = max(v["rate"] for k, v in one_process.items() if "float64" in k)
        best_f32 = max(v["rate"] for k, v in one_process.items() if "float32" in k)
        print(f"  ratio jaxgran/LAMMPS (best of each, float64, jaxgran in one process): "
              f"{best_f64 / best_lammps:.2f}; float32: {best_f32 / best_lammps:.2f}")
        split = [v["rate"] for k, v in rows.items() if "processes" in k]
        if split:
            print(f"  ratio with jaxgran in one process per core, as LAMMPS's two serial "
                  f"processes (float64): {max(split) / best_lammps:.2f}")
    return rows


# --------------------------------------------------------------------------------------
# 2. time to solution
# --------------------------------------------------------------------------------------


def cycle(args):
    from jaxgran.io.lammps_cycle import run_lammps_cycles

    from jaxgran.build import build_packings

    config = jg.Config.from_dict(dict(
        run=dict(name="compare_lammps", members=args.members, seed=0, devices=args.devices),
        packing=dict(n=args.cycle_n, phi=0.78),
        contact=dict(**{k: v for k, v in LAW.items()}, mu_wall=0.0, reset_ratio=1.0),
        protocol=dict(p_max=2.0, strain_step=2e-4, n_cycles=1,
                      pressure="pairs+walls"),  # LAMMPS: the wall loads
        output=dict(snapshots=False, figures=False)))
    config = config.replace(contact=dict(mu=args.mu))
    packings = build_packings(config)
    print(f"\n== time to solution: one training cycle, {args.members} x {args.cycle_n} disks, "
          f"mu = {args.mu}, P_max 2, strain step 2e-4")
    t = time.perf_counter()
    results = jg.run(config, None, progress=False)
    jax_wall = time.perf_counter() - t
    print(f"  jaxgran done in {jax_wall:.1f} s; LAMMPS next", flush=True)
    table = results.table
    jax_area = np.asarray(table["area"])[:, 0]
    jax_phi = np.asarray(table["phi_max"])[:, 0]
    if args.no_lammps:
        print(f"  jaxgran A_1 {np.mean(jax_area):.4e}, Phi_1(P_max) {np.mean(jax_phi):.5f}")
        return dict(jaxgran_seconds=jax_wall, jaxgran_area=jax_area.tolist(),
                    jaxgran_phi=jax_phi.tolist())
    law = {k: v for k, v in LAW.items() if k != "mu"}
    lammps, lammps_wall = run_lammps_cycles(packings, processes=2, mu=args.mu, **law,
                                            p_max=2.0, strain_step=2e-4)
    l_area = np.array([r["loop_area"] for r in lammps])
    l_phi = np.array([r["phi_at_pmax"] for r in lammps])
    md_steps = np.array([r["total_md_steps"] for r in lammps])
    converged = all(bool(np.all(r["converged"])) for r in lammps)

    def mean_se(x):
        return f"{np.mean(x):.4e} +- {np.std(x, ddof=1) / np.sqrt(len(x)):.1e}"

    print(f"  jaxgran (FIRE, compile included, {results.header['devices']} device(s)): "
          f"{jax_wall:8.1f} s")
    print(f"  LAMMPS (damped MD, 2 processes):  {lammps_wall:8.1f} s "
          f"({md_steps.mean():.3g} MD steps per member, all converged: {converged})")
    print(f"  ratio LAMMPS / jaxgran: {lammps_wall / jax_wall:.2f}")
    print(f"  A_1        jaxgran {mean_se(jax_area)}   LAMMPS {mean_se(l_area)}   "
          f"mean ratio {np.mean(jax_area) / np.mean(l_area):.3f}")
    print(f"  Phi_1(P_max) jaxgran {mean_se(jax_phi)}   LAMMPS {mean_se(l_phi)}")
    print(f"  per member A_1 ratio jaxgran/LAMMPS: "
          f"{np.array2string(jax_area / l_area, precision=3)}")
    return dict(jaxgran_seconds=jax_wall, lammps_seconds=lammps_wall,
                jaxgran_area=jax_area.tolist(), lammps_area=l_area.tolist(),
                jaxgran_phi=jax_phi.tolist(), lammps_phi=l_phi.tolist(),
                lammps_md_steps=md_steps.tolist())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=["throughput", "cycle", "all"], default="all")
    parser.add_argument("--members", type=int, default=10)
    parser.add_argument("--n", type=int, default=1000, help="disks for the throughput part")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--skin", type=float, default=SKIN,
                        help="Verlet skin of the throughput part, both codes (jaxgran's "
                             "[run].skin default is 0.1)")
    parser.add_argument("--cycle-n", type=int, default=256, help="disks for the cycle part")
    parser.add_argument("--mu", type=float, default=0.1, help="friction for the cycle part")
    parser.add_argument("--devices", type=int, default=0,
                        help="[run].devices for jaxgran's cycle (0: both CPU devices)")
    parser.add_argument("--no-lammps", action="store_true", help="jaxgran figures only")
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args()
    print(f"jaxgran {jg.__version__}, jax {jax.__version__}, {os.cpu_count()} cores, "
          f"devices {jax.devices()}")
    out = {}
    if args.part in ("throughput", "all"):
        out["throughput"] = throughput(args)
    if args.part in ("cycle", "all"):
        out["cycle"] = cycle(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, default=float)


if __name__ == "__main__":
    main()
