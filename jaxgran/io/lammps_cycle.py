"""A quasi-static training cycle of 2D frictional disks in LAMMPS, relaxed by damped MD
(the seed's own protocol), for timing and cross-checking jaxgran's FIRE-based cycle::

    from jaxgran.io.lammps_cycle import run_lammps_cycle, run_lammps_cycles
    result = run_lammps_cycle(jaxgran.io.load_packing("p.npz"), p_max=2.0)
    results, wall = run_lammps_cycles([p1, p2, p3], processes=2)

The LAMMPS input, the relaxation criterion, the damping rate and the pressure are
described in :mod:`jaxgran.io.lammps_sim`. Reduced units (length = small-disk diameter,
mass = disk mass). Compression is along x. Needs the ``lammps`` extra.
"""

from __future__ import annotations

import multiprocessing
import shutil
import tempfile
import time
import warnings

import numpy as np

from jaxgran.io.lammps_sim import (COMPRESS, DECOMPRESS, DEFAULT_GLOBAL_DAMPING, WalledSim,
                                   packing_arrays, time_step)

__all__ = ["run_lammps_cycle", "run_lammps_cycles", "love_weber_pressure"]




# --------------------------------------------------------------------------------------
# the cycle
# --------------------------------------------------------------------------------------


def run_lammps_cycle(packing, *, k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0,
                     mu=0.1, p_max=2.0, strain_step=2e-4, p_zero=1e-3, p_tolerance=0.02,
                     max_refinements=16, loose_growth=2.0, loose_max_factor=16.0,
                     loose_ceiling=0.02, affine=True, max_steps_per_leg=5000,
                     global_damping=None, dt_fraction=0.1, dt_overlap=0.01, dt=None,
                     check_every=500, force_tol=None, energy_tol=None,
                     max_md_steps=2_000_000, restore=True, skin=None, box_margin=None,
                     workdir=None, n_cycles=1, mu_wall=0.0) -> dict:
    """``n_cycles`` compression--decompression cycles of ``packing`` in LAMMPS (damped MD).

    Args:
      packing: a ``jaxgran.Packing`` (or anything with ``position, radius, mass, lo, hi``).
      k_n, k_t, gamma_n, gamma_t, mu: the contact law (``pair_coeff``); walls use mu = 0.
      p_max, strain_step, p_zero, p_tolerance, max_refinements, loose_growth,
        loose_max_factor, loose_ceiling, affine, max_steps_per_leg: the loading, as
        ``jaxgran.protocol.cycle.LoadingProtocol`` (compression along x).
      global_damping: damping rate gamma (1/time) of ``fix viscous`` and
        ``fix viscous/sphere``; None: ``DEFAULT_GLOBAL_DAMPING`` (1.0).
      dt_fraction, dt_overlap: ``dt = dt_fraction * critical_time_step(.., dt_overlap)``.
      dt: explicit time step (instead of the bound; ``run_lammps_cycles`` passes it).
      check_every: MD steps between convergence checks.
      force_tol, energy_tol: the equilibrium criterion (defaults ``1e-4 p_max`` and
        ``1e-6 p_max 0.005``).
      max_md_steps: MD budget of one relaxation; reaching it flags the row unconverged.
      restore: undo rejected steps by restoring a ``write_restart`` snapshot.
      skin: neighbour skin (default ``min(R) / 2``).
      box_margin: LAMMPS box margin beyond the initial x walls.
      workdir: folder for the data/restart files (default: a temporary folder).
      n_cycles: cycles to run; ``mu_wall``: the walls' friction coefficient.

    Returns:
      dict with per accepted step (row 0: the starting packing relaxed in place) numpy
      arrays ``phi, pressure, sigma_xx, sigma_yy, leg, md_steps, converged, max_force,
      kinetic, step_size, wall_lo, wall_hi, relax_time_s``; scalars ``loop_area``
      (``jaxgran.protocol.observables.loop_area`` of all rows, = cycle_table's A_1),
      ``phi_at_pmax`` (Phi at P = p_max, interpolated as cycle_table's phi_max),
      ``phi_landed``, ``p_landed``, ``overshoot`` (p_landed / p_max - 1),
      ``accepted_steps``, ``rejected_steps``, ``total_md_steps`` (rejected steps
      included), ``rejected_md_steps``, ``converged_relaxations``, ``relaxations``,
      ``completed``, ``wall_time_s`` (whole cycle, LAMMPS start-up and the data file
      included; the dt bound and the summary below excluded),
      ``restart_time_s`` (write_restart + restores), ``n``, ``lammps_version``;
      ``landed_position`` (N, 2), ``landed_lo``, ``landed_hi`` (the state at the turning
      point, for :func:`love_weber_pressure`); and every parameter used.
    """
    arrays = packing_arrays(packing)
    radius, mass = arrays["radius"], arrays["mass"]
    n = radius.size
    if dt is None:
        dt = time_step(radius, mass, k_n=k_n, k_t=k_t, dt_fraction=dt_fraction,
                       overlap=dt_overlap)
    global_damping = DEFAULT_GLOBAL_DAMPING if global_damping is None else global_damping
    force_tol = 1e-4 * p_max if force_tol is None else float(force_tol)
    energy_tol = 1e-6 * p_max * 0.005 if energy_tol is None else float(energy_tol)
    skin = 0.5 * float(radius.min()) if skin is None else float(skin)
    length0 = float(arrays["hi"][0] - arrays["lo"][0])
    if box_margin is None:
        box_margin = max(0.25 * length0, 4.0 * float(radius.max()))
    params = dict(k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu, mu_wall=mu_wall,
                  p_max=p_max, strain_step=strain_step, p_zero=p_zero,
                  p_tolerance=p_tolerance, max_refinements=max_refinements,
                  loose_growth=loose_growth, loose_max_factor=loose_max_factor,
                  loose_ceiling=loose_ceiling, affine=affine,
                  max_steps_per_leg=max_steps_per_leg, global_damping=float(global_damping),
                  dt_fraction=dt_fraction, dt_overlap=dt_overlap, dt=float(dt),
                  check_every=int(check_every), force_tol=force_tol, energy_tol=energy_tol,
                  max_md_steps=int(max_md_steps), restore=restore, skin=skin,
                  box_margin=float(box_margin))

    own_dir = workdir is None
    workdir = tempfile.mkdtemp(prefix="lammps_cycle_") if own_dir else workdir
    rows = {k: [] for k in ("phi", "pressure", "sigma_xx", "sigma_yy", "leg", "md_steps",
                            "converged", "max_force", "kinetic", "step_size", "wall_lo",
                            "wall_hi", "relax_time_s", "cycle")}
    start = time.perf_counter()
    restart_time = 0.0
    sim = WalledSim(arrays, k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu, dt=dt,
               gamma=global_damping, skin=skin, box_margin=box_margin, workdir=workdir,
               mu_wall=mu_wall)
    cycle = 0
    cycle_ends = []
    version = int(sim.lmp.version())
    relax_args = (force_tol, energy_tol, check_every, max_md_steps)
    total_md = rejected_md = rejected = 0
    landed_state = None
    completed = False
    try:
        def record(leg, step_size, outcome, seconds):
            ok, steps, largest, kinetic = outcome
            p, sxx, syy, _ = sim.pressure()
            for key, value in (("phi", sim.phi()), ("pressure", p), ("sigma_xx", sxx),
                               ("sigma_yy", syy), ("leg", leg), ("md_steps", steps),
                               ("converged", ok), ("max_force", largest),
                               ("kinetic", kinetic), ("step_size", step_size),
                               ("wall_lo", sim.lo[0]), ("wall_hi", sim.hi[0]),
                               ("relax_time_s", seconds), ("cycle", cycle)):
                rows[key].append(value)
            return p

        t0 = time.perf_counter()
        outcome = sim.relax(*relax_args)
        total_md += outcome[1]
        p = record(COMPRESS, 0.0, outcome, time.perf_counter() - t0)
        if p >= p_max:
            raise ValueError(f"the starting packing is at P = {p:.4g} >= p_max = {p_max:.4g}")

        full = 0.5 * strain_step * length0
        leg, step_size, refinements, leg_steps = COMPRESS, full, 0, 0
        saved = False  # the restart file holds the current state (just restored)
        while True:
            compressing = leg == COMPRESS
            if compressing and restore and not saved:
                t0 = time.perf_counter()
                sim.save()
                restart_time += time.perf_counter() - t0
            saved = False
            t0 = time.perf_counter()
            sim.move_walls(step_size if compressing else -step_size, affine)
            outcome = sim.relax(*relax_args)
            seconds = time.perf_counter() - t0
            total_md += outcome[1]
            p = sim.pressure()[0]
            enlarged = compressing and step_size > full * (1 + 1e-9)
            too_far = (restore and compressing and not enlarged
                       and p > p_max * (1 + p_tolerance) and refinements < max_refinements)
            too_coarse = restore and enlarged and p > loose_ceiling * p_max
            if too_far or too_coarse:
                rejected += 1
                rejected_md += outcome[1]
                if too_far:
                    step_size, refinements = 0.5 * step_size, refinements + 1
                else:
                    step_size = max(0.5 * step_size, full)
                t0 = time.perf_counter()
                sim.restore()
                restart_time += time.perf_counter() - t0
                saved = True
                continue
            used = step_size
            if compressing and p < p_zero * p_max:  # loose: grow the step
                step_size = min(step_size * loose_growth, full * loose_max_factor)
            elif enlarged:
                step_size = full
            record(leg, used, outcome, seconds)
            leg_steps += 1
            if compressing and p >= p_max:
                landed_state = (sim.positions(), sim.lo.copy(), sim.hi.copy())
                leg, step_size, refinements, leg_steps = DECOMPRESS, full, 0, 0
                continue
            if not compressing and p <= p_zero * p_max:
                cycle_ends.append(time.perf_counter() - start)
                cycle += 1
                if cycle == n_cycles:
                    completed = True
                    break
                leg, step_size, refinements, leg_steps = COMPRESS, full, 0, 0
                continue
            if leg_steps >= max_steps_per_leg:
                warnings.warn(f"{max_steps_per_leg} quasi-static steps in leg {leg} without "
                              f"reaching its turning point (P = {p:.4g})", RuntimeWarning)
                break
    finally:
        sim.close()
        wall_time = time.perf_counter() - start
        if own_dir:
            shutil.rmtree(workdir, ignore_errors=True)

    out = {k: np.asarray(v) for k, v in rows.items()}
    out["converged"] = out["converged"].astype(bool)
    first = {k: v[out["cycle"] == 0] for k, v in out.items()}
    out.update(_summary(first, p_max))
    out["cycle_end_s"] = np.asarray(cycle_ends)
    per_cycle = [_summary(_cycle_rows(out, c), p_max) for c in range(len(cycle_ends))]
    out["cycle_area"] = np.asarray([c["loop_area"] for c in per_cycle])
    out["cycle_phi_at_pmax"] = np.asarray([c["phi_at_pmax"] for c in per_cycle])
    out.update(dict(
        n=n, completed=completed, accepted_steps=int(out["phi"].size - 1),
        rejected_steps=rejected, total_md_steps=int(total_md), rejected_md_steps=int(rejected_md),
        relaxations=int(out["phi"].size), converged_relaxations=int(out["converged"].sum()),
        wall_time_s=wall_time, restart_time_s=restart_time, lammps_version=version,
        landed_position=None if landed_state is None else landed_state[0],
        landed_lo=None if landed_state is None else landed_state[1],
        landed_hi=None if landed_state is None else landed_state[2],
        input_commands=list(sim.command_log[:40]),
    ))
    out.update(params)
    if not out["converged"].all():
        warnings.warn(f"{int((~out['converged']).sum())} of {out['converged'].size} "
                      "relaxations did not converge within max_md_steps", RuntimeWarning)
    return out


def _cycle_rows(out, c) -> dict:
    """Rows of cycle ``c``, opened by the last row of the cycle before (as cycle_table)."""
    idx = np.flatnonzero(out["cycle"] == c)
    if c > 0:
        idx = np.concatenate([[idx[0] - 1], idx])
    keys = ("phi", "pressure", "leg")
    rows = {k: out[k][idx] for k in keys}
    rows["leg"] = rows["leg"].copy()
    rows["leg"][0] = COMPRESS
    return rows


def _summary(rows, p_max) -> dict:
    """Loop area and Phi(P_max) of the cycle's rows, as jaxgran's ``cycle_table``."""
    from jaxgran.protocol.observables import loop_area

    phi, p, leg = rows["phi"], rows["pressure"], rows["leg"]
    area = loop_area(phi, p) if phi.size else float("nan")
    hit = np.flatnonzero((leg == COMPRESS) & (p >= p_max))
    if hit.size == 0:
        return dict(loop_area=area, phi_at_pmax=float("nan"), phi_landed=float("nan"),
                    p_landed=float("nan"), overshoot=float("nan"))
    k = int(hit[0])
    # cycle_table's phi_max: linear between the row before landing and the landed row
    if k >= 1 and p[k - 1] < p_max <= p[k]:
        phi_at = phi[k - 1] + (phi[k] - phi[k - 1]) * (p_max - p[k - 1]) / (p[k] - p[k - 1])
    else:
        phi_at = phi[k]
    return dict(loop_area=area, phi_at_pmax=float(phi_at), phi_landed=float(phi[k]),
                p_landed=float(p[k]), overshoot=float(p[k] / p_max - 1.0))


def _worker(job):
    arrays, kwargs = job
    return run_lammps_cycle(arrays, **kwargs)


def run_lammps_cycles(packings, *, processes=2, **kwargs):
    """:func:`run_lammps_cycle` for each packing over ``processes`` worker processes.

    Each worker (``spawn``) runs its own serial LAMMPS instance, one packing at a time.
    The time step is computed here once per packing (unless ``dt`` is given). With
    ``processes <= 1`` (or one packing) everything runs in this process.

    Returns:
      ``(results, wall_time_s)``: the result dicts in the order of ``packings`` and the
      total wall time (pool start-up included).
    """
    start = time.perf_counter()
    jobs = []
    for packing in packings:
        arrays = packing_arrays(packing)
        kw = dict(kwargs)
        if kw.get("dt") is None:
            kw["dt"] = time_step(arrays["radius"], arrays["mass"], k_n=kw.get("k_n", 1e5),
                                 k_t=kw.get("k_t", 1e5 * 2 / 7),
                                 dt_fraction=kw.get("dt_fraction", 0.1),
                                 overlap=kw.get("dt_overlap", 0.01))
        jobs.append((arrays, kw))
    if int(processes) <= 1 or len(jobs) <= 1:
        results = [_worker(job) for job in jobs]
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(int(processes), len(jobs))) as pool:
            results = pool.map(_worker, jobs, chunksize=1)
    return results, time.perf_counter() - start


# --------------------------------------------------------------------------------------
# cross-check with jaxgran
# --------------------------------------------------------------------------------------


def love_weber_pressure(position, radius, mass, lo, hi, *, k_n=1e5, k_t=1e5 * 2 / 7,
                        gamma_n=50.0, gamma_t=25.0, mu=0.1) -> float:
    """jaxgran's Love--Weber pressure ``pressure(compute_forces(...).stress)`` at rest.

    Velocities and tangential histories are zero: the pressure (the trace) of disk--disk
    contacts depends on the normal forces only (``l . F_t = 0``) and the walls are
    frictionless, so the history does not enter. Enable jax float64 first for a
    round-off-level comparison.
    """
    import jax.numpy as jnp

    import jaxgran as jg

    position = np.asarray(position, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dtype = jnp.result_type(float)
    model = jg.ContactModel(contact_point="lammps", history_update="endpoint")
    params = jg.contact_params(k_n=k_n, k_t=k_t, gamma_n=gamma_n, gamma_t=gamma_t, mu=mu,
                               mu_wall=0.0, reset_ratio=1.0, dtype=dtype)
    particles = jg.make_particles(radius, mass, dtype)
    lengths = hi - lo
    walls = jg.make_walls(np.zeros(2), lengths, dtype)
    pos = jnp.asarray(position - lo, dtype)  # the pair-list box starts at the lower walls
    pairs = jg.pair_list_fns(lengths, radius).allocate(pos)
    zeros = jnp.zeros_like(pos)
    result = jg.compute_forces(model, params, particles, walls, pos, zeros, zeros[:, 0],
                               pairs.idx, pairs.history, jnp.zeros((pos.shape[0], 4), dtype),
                               0.0)
    return float(jg.pressure(result.stress))
