"""``run(config)``: a whole training run from a :class:`~jaxgran.config.Config`.

Builds the starting packings, the contact law and the relaxation from the configuration,
trains the ensemble cycle by cycle with :func:`jaxgran.protocol.run_cycles`, and after
every cycle rewrites the results file (with a checkpoint of the ensemble) and appends the
turning-point snapshots. An interrupted run is resumed from its last finished cycle by
running it again with the same configuration and output folder.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import pathlib
import platform
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran import status as st
from jaxgran._dataclass import replace
from jaxgran.config import Config, ConfigError
from jaxgran.contact import ContactModel, contact_params
from jaxgran.integrate import critical_time_step, initial_state
from jaxgran.neighbors import PairList
from jaxgran.packing import Packing, random_packing
from jaxgran.particles import make_particles
from jaxgran.progress import Progress
from jaxgran.protocol import COMPRESS, LoadingProtocol, cycle_table, run_cycles
from jaxgran.protocol.ensemble import prepare_ensemble, stack
from jaxgran.sharding import ensemble_mesh, shard_ensemble, usable_devices
from jaxgran.relax import DampedConfig, FireConfig, Tolerance
from jaxgran.results import FORMAT, UNITS, VERSION, Results
from jaxgran.state import Dissipation


def build_packings(config: Config) -> list[Packing]:
    """The starting configurations: random (seeded) or loaded from ``[packing].files``."""
    pk = config.packing
    if pk.files:
        from jaxgran.io.configuration import load_packing

        return [load_packing(f) for f in pk.files]
    radius = None
    if pk.dispersity == "polydisperse":
        from jaxgran.packing import polydisperse_radii

        radius = polydisperse_radii(pk.n, pk.diameters)
    return [random_packing(pk.n, phi=pk.phi, aspect=pk.aspect, seed=config.run.seed + k,
                           size_ratio=pk.size_ratio, radius=radius)
            for k in range(config.run.members)]


def build_model(config: Config):
    """``(model, params)`` of the ``[contact]`` section in the run's precision."""
    c = config.contact
    model = ContactModel(normal=c.normal, friction=c.friction)
    params = contact_params(k_n=c.k_n, k_t=c.k_t if c.friction else 0.0, gamma_n=c.gamma_n,
                            gamma_t=c.gamma_t if c.friction else 0.0, mu=c.mu,
                            mu_wall=c.mu_wall, reset_ratio=c.reset_ratio,
                            dtype=_dtype(config))
    return model, params


def build_protocol(config: Config) -> LoadingProtocol:
    # [protocol] is LoadingProtocol's keyword list (compression along x, axis 0)
    return LoadingProtocol(**dataclasses.asdict(config.protocol))


def build_relaxation(config: Config, model, params, packings):
    """The FIRE or damped-MD configuration and the Verlet bound it was scaled from."""
    r, p_max = config.relax, config.protocol.p_max
    particles = make_particles(np.concatenate([q.radius for q in packings]),
                               np.concatenate([q.mass for q in packings]))
    bound = critical_time_step(model, params, particles, r.overlap)
    # The absolute criteria are on the scale of the loading (a contact force of P_max times
    # a small diameter, its elastic energy ~ that force times the overlap), so that the
    # loose states near P = 0 are judged as strictly as the loaded ones, not infinitely so.
    tolerance = Tolerance(force_tolerance=r.force_tolerance,
                          kinetic_tolerance=r.kinetic_tolerance,
                          absolute_force=r.absolute_force * p_max,
                          energy_floor=r.kinetic_tolerance * p_max * r.overlap,
                          max_steps=r.max_steps)
    dt = r.dt * bound
    if r.method == "fire":
        return FireConfig(dt_start=dt / 6, dt_max=dt, tolerance=tolerance), bound
    return DampedConfig(dt=dt, global_damping=r.global_damping, tolerance=tolerance), bound


def run(config: Config, out=None, *, progress: bool = True, resume: bool = True,
        stream=None) -> Results:
    """Train the configured ensemble; write ``out/results.npz`` (and snapshots) per cycle.

    Args:
      config: the run.
      out: output folder (None: nothing is written and nothing can be resumed).
      progress: show a progress line and a summary per cycle on ``stream`` (stderr).
      resume: continue from ``out/results.npz`` if it holds a run of the same
        configuration with fewer cycles done (interrupted, or extended by raising
        ``n_cycles``); False: refuse to.

    Returns:
      The :class:`~jaxgran.results.Results` (``header["complete"]`` is True).

    Raises:
      ConfigError: float64 requested without ``jax_enable_x64``, or ``out`` holds a run of
        another configuration.
    """
    check_precision(config)
    out = None if out is None else pathlib.Path(out)
    previous = _previous(config, out, resume)
    if previous is not None and previous.cycles_done >= config.protocol.n_cycles:
        return previous
    t0 = time.time()
    packings = build_packings(config)
    model, params = build_model(config)
    protocol = build_protocol(config)
    relaxation, bound = build_relaxation(config, model, params, packings)
    pair_fns, system, state = prepare_ensemble(model, params, packings, dtype=_dtype(config),
                                               skin=config.run.skin)
    header = _header(config, packings, relaxation, bound, previous)
    first = 0
    rows_before, keys_before = None, [[] for _ in packings]
    if previous is not None:
        first = previous.cycles_done
        system, state = restore(model, pair_fns, system, state, previous.checkpoint)
        rows_before, keys_before = previous.rows, previous.contact_keys
    devices = usable_devices(config.members)
    if config.run.devices:
        devices = devices[:1] if config.run.devices == 1 else usable_devices(
            config.members, jax.devices()[:config.run.devices])
    if len(devices) > 1:  # members spread over the devices; each member stays on one
        system, state = shard_ensemble((system, state), ensemble_mesh(devices))
    header["devices"] = len(devices)
    shown = Progress(protocol.n_cycles, protocol.p_max, first_cycle=first, stream=stream,
                     enabled=progress)
    if previous is not None and progress:
        shown.stream.write(f"resuming {out} after cycle {first}\n")
    snapshots = out / "snapshots" if (out is not None and config.output.snapshots) else None
    state_of = {}

    def on_cycle(n, system_n, state_n, rows, turning):
        merged = _merge(rows_before, rows)
        keys = [before + [(c, l, k) for c, l, k in now]
                for before, now in zip(keys_before, turning)]
        table = cycle_table(merged, keys, p_max=protocol.p_max)
        header["cycles_done"] = n
        header["cycle_wall_time_s"].append(round(time.time() - shown.cycle_start, 3))
        header.setdefault("step_calls_per_cycle", []).append(calls["n"])
        calls["n"] = 0
        header["wall_time_s"] = round(header.get("wall_time_before_s", 0.0)
                                      + time.time() - t0, 3)
        header["relaxations"] = int(merged["status"].size)
        header["not_converged"] = int(np.sum(merged["status"] != st.CONVERGED))
        header["force_evaluations"] = int(np.sum(merged["iterations"]))
        header["complete"] = n == protocol.n_cycles
        header["finished"] = _now() if header["complete"] else None
        result = Results(header=header, rows=merged, table=table, contact_keys=keys,
                         checkpoint=checkpoint(system_n, state_n))
        if out is not None:
            if snapshots is not None:
                _write_snapshots(snapshots, rows["turning_positions"], n, merged, packings)
            result.save(out)
        for k in range(len(rows["turning_positions"])):  # written: drop the positions
            rows["turning_positions"][k].clear()
        state_of["results"] = result
        shown.cycle_done(n, _summary(table, n - 1))

    calls = {"n": 0}

    def step(info):
        calls["n"] += 1
        shown.step(info)

    run_cycles(model, pair_fns, relaxation, protocol, system, state, progress=step,
               on_cycle=on_cycle, first_cycle=first, overlap=config.relax.overlap,
               initial_length=[float(p.hi[0] - p.lo[0]) for p in packings])
    return state_of.get("results", previous)


def check_precision(config: Config) -> None:
    """Refuse float64 without 64-bit JAX; warn when float32 cannot reach the tolerance."""
    if config.run.precision == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError('[run].precision = "float64" needs 64-bit JAX: call '
                          'jax.config.update("jax_enable_x64", True) first (the jaxgran CLI '
                          'does), or set precision = "float32"')
    if config.run.precision == "float32" and config.relax.force_tolerance < 1e-3:
        # Positions are absolute coordinates of order the box size L: float32 resolves
        # them to ~6e-8 L, so a contact of stiffness k ~ k_n' sqrt(delta R) cannot balance
        # better than ~k * 6e-8 L, a few 1e-4 of its force at these overlaps.
        warnings.warn(f"float32 with [relax].force_tolerance = {config.relax.force_tolerance:g}"
                      f": float32 positions limit the force balance to about 1e-3 of the "
                      f"contact force, so relaxations may end at max_steps (flagged); use "
                      f"float64 or force_tolerance >= 1e-3", RuntimeWarning, stacklevel=3)


def checkpoint(system, state) -> dict:
    """The ensemble's evolving state as numpy arrays (see ``results.CHECKPOINT_FIELDS``)."""
    d = state.dissipation
    return dict(position=np.asarray(state.position), velocity=np.asarray(state.velocity),
                angular_velocity=np.asarray(state.angular_velocity),
                wall_lo=np.asarray(system.walls.lo), wall_hi=np.asarray(system.walls.hi),
                wall_history=np.asarray(state.wall_history), slip=np.asarray(d.slip),
                contact_damping=np.asarray(d.contact_damping),
                global_damping=np.asarray(d.global_damping),
                pair_idx=np.asarray(state.pairs.idx), pair_history=np.asarray(state.pairs.history))


def restore(model, pair_fns, system, state, saved: dict):
    """Put a checkpoint back into a freshly prepared ensemble of the same configuration.

    Pair lists are rebuilt at the saved positions and the tangential histories carried over
    by pair key, so the restored ensemble continues as the saved one would have.
    """
    if saved is None:
        raise ConfigError("the results file has no checkpoint to resume from")
    dtype = state.position.dtype
    size = state.position.shape[0]
    if saved["position"].shape != tuple(state.position.shape):
        raise ConfigError(f"checkpoint holds positions of shape {saved['position'].shape}, "
                          f"the configuration gives {tuple(state.position.shape)}")
    walls = replace(system.walls, lo=jnp.asarray(saved["wall_lo"], dtype),
                    hi=jnp.asarray(saved["wall_hi"], dtype))
    system = replace(system, walls=walls)
    systems = [jax.tree_util.tree_map(lambda a, k=k: a[k], system) for k in range(size)]
    states = []
    lists = []
    for k in range(size):
        x = jnp.asarray(saved["position"][k], dtype)
        old = PairList(idx=jnp.asarray(saved["pair_idx"][k]),
                       history=jnp.asarray(saved["pair_history"][k], dtype),
                       reference_position=x, overflow=jnp.zeros((), bool),
                       rebuilds=jnp.zeros((), jnp.int32))
        lists.append(pair_fns.allocate(x, previous=old))
    from jaxgran.engine import stack_pair_lists

    lists = stack_pair_lists(pair_fns, [jnp.asarray(x, dtype) for x in saved["position"]],
                             lists)
    for k in range(size):
        s = initial_state(model, systems[k], jnp.asarray(saved["position"][k], dtype),
                          jax.tree_util.tree_map(lambda a, k=k: a[k], lists),
                          velocity=saved["velocity"][k],
                          angular_velocity=saved["angular_velocity"][k],
                          wall_history=saved["wall_history"][k])
        dissipation = Dissipation(slip=jnp.asarray(saved["slip"][k], dtype),
                                  contact_damping=jnp.asarray(saved["contact_damping"][k], dtype),
                                  global_damping=jnp.asarray(saved["global_damping"][k], dtype))
        states.append(replace(s, dissipation=dissipation))
    return system, stack(states)


def _dtype(config: Config):
    return jnp.float64 if config.run.precision == "float64" else jnp.float32


def _same_run(a: dict, b: dict) -> bool:
    """Equal configurations up to the number of cycles (a run can be extended)."""
    strip = [{**c, "protocol": {k: v for k, v in c["protocol"].items() if k != "n_cycles"}}
             for c in (a, b)]
    return strip[0] == strip[1]


def _previous(config: Config, out, resume: bool):
    if out is None or not (out / "results.npz").exists():
        return None
    previous = Results.load(out)
    if not _same_run(previous.header.get("config", {}), config.to_dict()):
        raise ConfigError(f"{out} holds a run of another configuration; choose a new --out "
                          f"folder or delete {out / 'results.npz'}")
    if previous.cycles_done < config.protocol.n_cycles and not resume:
        raise ConfigError(f"{out} holds a run of {previous.cycles_done} cycles; resume it (the "
                          f"default) or choose a new --out folder")
    return previous


def _header(config: Config, packings, relaxation, bound, previous) -> dict:
    if previous is not None:
        header = dict(previous.header)
        header["config"] = config.to_dict()  # n_cycles may have grown (an extension)
        header["wall_time_before_s"] = header.get("wall_time_s", 0.0)
        header["resumed"] = header.get("resumed", []) + [_now()]
        return header
    relax = {k: getattr(relaxation, k) for k in ("dt_start", "dt_max", "dt") if
             hasattr(relaxation, k)}
    tol = relaxation.tolerance
    relax.update(force_tolerance=tol.force_tolerance, kinetic_tolerance=tol.kinetic_tolerance,
                 absolute_force=tol.absolute_force, energy_floor=tol.energy_floor,
                 max_steps=tol.max_steps, verlet_bound=bound)
    return dict(
        format=FORMAT, version=VERSION, units=UNITS, config=config.to_dict(),
        config_file=config.source, members=len(packings), n=int(packings[0].radius.size),
        seeds=[p.seed for p in packings], precision=config.run.precision,
        relaxation=relax, box=[np.asarray(p.hi - p.lo).tolist() for p in packings],
        jaxgran=_version(), jax=jax.__version__, numpy=np.__version__,
        python=platform.python_version(), platform=platform.platform(),
        device=str(jax.devices()[0]), cpu_count=os.cpu_count(), started=_now(),
        cycles_done=0, cycle_wall_time_s=[], complete=False)


def _merge(before, now: dict) -> dict:
    keys = [k for k in now if k not in ("contact_keys", "turning_positions")]
    if before is None:
        return {k: now[k] for k in keys}
    # a field added since the earlier part was written (e.g. ``displacement``) is NaN there
    size = len(before["member"])
    before = {k: before[k] if k in before else np.full((size,) + now[k].shape[1:], np.nan)
              for k in keys}
    return {k: np.concatenate([before[k], now[k]]) if now[k].size else before[k] for k in keys}


def _write_snapshots(folder, positions, n, rows, packings):
    from jaxgran.io.configuration import write_extxyz

    folder.mkdir(parents=True, exist_ok=True)
    for k, entries in enumerate(positions):
        for c, leg, x, lo, hi in entries:
            sel = (rows["member"] == k) & (rows["cycle"] == c) & (rows["leg"] == leg)
            p = float(rows["pressure"][sel][-1]) if sel.any() else float("nan")
            phi = float(rows["phi"][sel][-1]) if sel.any() else float("nan")
            pk = packings[k]
            write_extxyz(folder / f"member_{k:02d}.xyz", x, pk.radius, lo, hi, append=True,
                         comment_fields=dict(member=k, seed=pk.seed, cycle=c + 1,
                                             leg="compression" if leg == COMPRESS
                                             else "decompression",
                                             point="P_max" if leg == COMPRESS else "P_zero",
                                             P=p, phi=phi, units="reduced"))


def _summary(table: dict, n: int) -> str:
    parts = [f"<A_n> {np.nanmean(table['area'][:, n]):.4g}",
             f"<Phi_n(P_max)> {np.nanmean(table['phi_max'][:, n]):.5f}"]
    if n > 0:
        parts.append(f"<X_n-1> {np.nanmean(table['compaction'][:, n - 1]):.3g}")
        parts.append(f"<S_n> {np.nanmean(table['slip_normalised'][:, n]):.3f}")
        parts.append(f"network change at P_max "
                     f"{np.nanmean(table['network_change_pmax'][:, n]):.3f}")
    return ", ".join(parts)


def _version() -> str:
    from jaxgran import __version__

    return __version__


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
