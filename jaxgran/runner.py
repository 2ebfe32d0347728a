"""``run(config)``: a whole training run from a :class:`~jaxgran.config.Config`.

Assembles the run with :func:`jaxgran.build.build`, trains the ensemble on the in-flight
driver (:mod:`jaxgran.protocol.drive`: every member on its own protocol clock), and
rewrites the results file whenever a member finishes a cycle (and at least every
``SAVE_EVERY_S`` seconds), with a checkpoint of the complete in-flight state. An
interrupted run is resumed from its last checkpoint by running it again with the same
configuration and output folder, and continues bit for bit.
"""

from __future__ import annotations

import datetime
import functools
import os
import pathlib
import platform
import sys
import time
import warnings

import jax
import numpy as np

from jaxgran import status as st
from jaxgran.build import build, build_packings
from jaxgran.checks import preflight, start_above_error
from jaxgran.digest import input_digest, resume_mismatch
from jaxgran.checks import non_finite_advice, time_step_error, watch_overlaps
from jaxgran.checkpoint import checkpoint, restore_members
from jaxgran.config import Config
from jaxgran.errors import ConfigError, InputError
from jaxgran.engine import check_relax_config, relax_time_step
from jaxgran.engine import time_step_bound
from jaxgran.progress import Progress, building_message
from jaxgran.relax import uses_dashpots
from jaxgran.protocol import COMPRESS, DECOMPRESS, cycle_table
from jaxgran.protocol.cycle import Recorder, member_error, member_overlaps, progress_info
from jaxgran.protocol.cycle import warn_flags
from jaxgran.protocol.drive import CHUNK_ITERATIONS, ROW_CAPACITY, TURN_CAPACITY, drive
from jaxgran.protocol.drive import in_turn, start_members
from jaxgran.protocol.training import STARTS_ABOVE_P_MAX
from jaxgran.io.dump import TrajectoryDump
from jaxgran.results import CYCLE_NUMBERING, FORMAT, UNITS, VERSION, Results
from jaxgran.runlog import run_log
from jaxgran.sharding import ensemble_mesh, run_devices, shard_ensemble

SAVE_EVERY_S = 300.0
PRESSURE_NOTES = {"pairs": "P = (sigma_xx + sigma_yy) / 2 of the disk-disk contacts' "
                           "Love-Weber stress (the seed's; [protocol].pressure = \"pairs\")",
                  "pairs+walls": "P = (sigma_xx + sigma_yy) / 2 of the Love-Weber stress of "
                                 "the disk-disk and disk-wall contacts (= the wall loads at "
                                 "equilibrium; [protocol].pressure = \"pairs+walls\")"}


def run(config: Config, out=None, *, progress: bool = True, resume: bool = True,
        stream=None, chunk_iterations: int | None = None, packings: list | None = None,
        member_params: list | None = None, log: bool = True) -> Results:
    """Train the configured ensemble; write ``out/results.npz`` (and snapshots) as it goes.

    Args:
      config: the run.
      out: output folder (None: nothing is written and nothing can be resumed).
      progress: show a progress line and a summary per cycle on ``stream`` (stderr).
      resume: continue from ``out/results.npz`` if it holds a run of the same
        configuration with fewer cycles done (interrupted, or extended by raising
        ``n_cycles``); False: refuse to.
      chunk_iterations: iterations per compiled chunk between progress updates and
        checkpoints (default ``protocol.drive.CHUNK_ITERATIONS``; results do not depend
        on it).
      packings, member_params: an ensemble that ``config`` alone does not describe (a
        sweep's merged points, :mod:`jaxgran.sweep`): these packings instead of
        ``[packing]``'s, and one contact params set per packing (see
        :func:`jaxgran.build.build`). A resume is then checked against ``config`` only.
      log: also write what ``sys.stdout`` and ``sys.stderr`` show to ``out/run.log``,
        after the configuration (:mod:`jaxgran.runlog`; the ``jaxgran run`` command logs
        its own lines and passes False).

    Returns:
      The :class:`~jaxgran.results.Results` (``header["complete"]`` is True).

    Raises:
      ConfigError: float64 requested without ``jax_enable_x64``; ``out`` holds a run of
        another configuration or of changed packing files (named); a check of
        :func:`jaxgran.checks.preflight` failed; the overlap at P_max grew beyond
        :data:`jaxgran.checks.MAX_OVERLAP` (the finished cycles are saved first).
      InputError: an unreadable packing file or results file, or ``out`` is a file.
    """
    out = None if out is None else pathlib.Path(out)
    previous, from_files = check_inputs(config, out, resume=resume)
    packings = from_files if packings is None else packings
    if previous is not None and previous.cycles_done >= config.protocol.n_cycles:
        return previous
    train = functools.partial(_train, config, out, previous, packings, progress=progress,
                              stream=stream, chunk_iterations=chunk_iterations,
                              member_params=member_params)
    if out is None or not log:
        return train()
    with run_log(out, config, ["jaxgran.run", config.source or "(a Config)", "->", str(out)]):
        return train()


def _train(config: Config, out, previous, packings, *, progress, stream, chunk_iterations,
           member_params) -> Results:
    """:func:`run` after its inputs were checked: build, train, save."""
    t0 = time.time()
    say = (stream or sys.stderr).write if progress else (lambda text: None)
    say(building_message(config, given=packings is not None))
    # a resumed run keeps the time step it started with (bit for bit, whatever bound this
    # jaxgran would compute)
    kept = None if previous is None else previous.header.get("relaxation", {}).get(
        "verlet_bound")
    r = build(config, packings, member_params=member_params, bound=kept)
    check_relax_config(r.model, r.relaxation, r.system, config.relax.overlap)
    header = _header(config, r.packings, r.relaxation, r.bound, previous)
    bound_at = lambda overlap: time_step_bound(  # noqa: E731
        r.model, r.system, overlap, dashpots=uses_dashpots(r.relaxation))
    header.pop("stopped", None)  # set when a run stops with an error; a resume goes on
    if member_params is not None:  # the contact constants [contact] does not say
        header["member_params"] = [{k: float(v) for k, v in vars(p).items()}
                                   for p in member_params]
    rows_before, keys_before = None, [[] for _ in r.packings]
    first = 0
    if previous is not None:
        first = previous.cycles_done
        members = restore_members(r, previous.checkpoint, previous.header)
        rows_before, keys_before = previous.rows, previous.contact_keys
    else:
        too_stiff = time_step_error(config, relax_time_step(r.relaxation), bound_at,
                                    member_overlaps(r.state, r.system),
                                    lambda k: f"the starting packing of member {k} has")
        if too_stiff is not None:  # before any work: it would go NaN in its first steps
            raise too_stiff
        members = start_members(r.model, r.relaxation, r.protocol, r.protocol_params,
                                r.system, r.state, 0)
    params = r.protocol_params
    devices, note = run_devices(config.members, config.run.devices, None if previous is None
                                else previous.header.get("devices", 1))
    if note is not None:
        warnings.warn(note, RuntimeWarning, stacklevel=3)
    if len(devices) > 1:  # members spread over the devices; each member stays on one
        params, members = shard_ensemble((params, members), ensemble_mesh(devices))
    header["devices"] = len(devices)
    header["checkpoint"] = dict(rows=ROW_CAPACITY, turns=TURN_CAPACITY)
    n_cycles = config.protocol.n_cycles
    shown = Progress(n_cycles, config.protocol.p_max, first_cycle=first, stream=stream,
                     enabled=progress, past_cycle_times=header.get("cycle_wall_time_s", []),
                     in_turn=in_turn(members), devices=len(devices),
                     past_cycle_ends=header.get("cycle_end_evaluations"))
    if previous is not None and progress:
        shown.stream.write(f"resuming {out} after cycle {first}, with the time step it "
                           f"started with ({relax_time_step(r.relaxation):.4g})\n")
    say(f"built in {time.time() - t0:.0f} s; compiling the training loop (the first "
        f"progress line follows its first chunk)\n")
    snapshots = out / "snapshots" if (out is not None and config.output.snapshots) else None
    if snapshots is not None and previous is None:
        for old in snapshots.glob("member_*.xyz"):  # a fresh run starts fresh snapshots
            old.unlink()
    dump = None
    if out is not None and config.output.dump_every:  # a frame at every chunk's end
        dump = TrajectoryDump(out / "dump", r.model, r.packings, n_cycles, resume_at=None
                              if previous is None else np.asarray(members.evaluations))
        chunk_iterations = config.output.dump_every
    recorder = Recorder(len(r.packings))
    saved = dict(at=time.time(), done=first, results=previous)

    def save(members_now, done):
        merged = _merge(rows_before, recorder.rows())
        order = np.argsort(merged["member"], kind="stable")  # each member's rows together
        merged = {k: v[order] for k, v in merged.items()}
        keys = [before + now for before, now in zip(keys_before, recorder.contact_keys)]
        complete_rows = {k: v[merged["cycle"] <= done] for k, v in merged.items()}
        table = (cycle_table(complete_rows, keys, p_max=config.protocol.p_max) if done
                 else {})
        header["cycles_done"] = done
        header["wall_time_s"] = round(header.get("wall_time_before_s", 0.0)
                                      + time.time() - t0, 3)
        header["relaxations"] = int(merged["status"].size)
        header["not_converged"] = int(np.sum(merged["status"] != st.CONVERGED))
        header["force_evaluations"] = int(np.sum(merged["iterations"]))
        header["evaluations"] = np.asarray(members_now.evaluations).tolist()
        header["idle_evaluations"] = np.asarray(members_now.idle_evaluations).tolist()
        header["cycle_end_evaluations"] = [sorted(ends.items())
                                           for ends in shown.cycle_ends or []]
        header["complete"] = done >= n_cycles
        header["finished"] = _now() if header["complete"] else None
        result = Results(header=header, rows=merged, table=table, contact_keys=keys,
                         checkpoint=checkpoint(members_now))
        if out is not None:
            result.save(out)  # first the results: extras never cost a finished cycle
            if snapshots is not None:
                _write_snapshots(snapshots, recorder.turning_positions, merged, r.packings)
        for entries in recorder.turning_positions:  # written: drop the positions
            entries.clear()
        saved.update(at=time.time(), results=result)
        return result, table

    def on_chunk(members_now, record):
        if dump is not None:
            dump.write(members_now)
        recorder.add(record)
        above = np.flatnonzero(np.asarray(members_now.error) == STARTS_ABOVE_P_MAX)
        if above.size:  # the start relaxed above P_max: a user error, not a failure
            k = int(above[0])
            raise start_above_error(config, k, float(np.asarray(members_now.last.pressure)[k]))
        too_large = watch_overlaps(config, header, record.turns, r.packings)
        if too_large is not None:  # save what is done, then refuse to go on
            header["stopped"] = str(too_large)
            save(members_now, saved["done"])
            raise too_large
        info = progress_info(members_now, n_cycles)
        shown.watch(info)
        done = int(min(info["cycle"].min(), n_cycles))
        finished = any(leg == DECOMPRESS for _, _, leg, *_ in record.turns)
        if finished or done > saved["done"] or time.time() - saved["at"] > SAVE_EVERY_S:
            before = saved["done"]
            for _ in range(before, done):
                header["cycle_wall_time_s"].append(round(time.time() - shown.cycle_start, 3))
            result, table = save(members_now, done)
            for n in range(before + 1, done + 1):
                shown.cycle_done(n, _summary(table, n - 1))
            saved["done"] = done
        stop = stop_error(members_now, info)
        if stop is not None:  # the finished cycles are saved; then say what to change
            header["stopped"] = str(stop)
            save(members_now, saved["done"])
            saved_at = "" if out is None else (f" ({saved['done']} finished cycles are saved "
                                               f"in {out / 'results.npz'})")
            raise type(stop)(f"{stop}{saved_at}")
        shown.step(dict(info, step=int(np.sum(info["relaxations"]))))

    def stop_error(members_now, info):
        """A member's error (NaN, a stuck leg), or a time step above the Verlet bound at
        the overlaps the members' current and last accepted states have reached."""
        error = member_error(r.model, r.relaxation, r.protocol, params, members_now,
                             advice=non_finite_advice(config))
        if error is not None:
            return error
        reached = np.fmax(member_overlaps(members_now.loop.state, members_now.system),
                          member_overlaps(members_now.base_state, members_now.base_system))
        where = lambda k: f"member {k} in cycle {int(info['cycle'][k]) + 1} reached"  # noqa
        return time_step_error(config, relax_time_step(r.relaxation), bound_at, reached, where)

    members = drive(r.model, r.pair_fns, r.relaxation, r.protocol, params, members,
                    on_chunk=on_chunk, chunk_iterations=chunk_iterations or CHUNK_ITERATIONS)
    result = saved["results"]
    if result is None or result.cycles_done < n_cycles:
        result, _ = save(members, n_cycles)
    warn_flags(result.rows, config.protocol)
    return result


def check_inputs(config: Config, out=None, *, resume: bool = True):
    """Every check of ``run(config, out)`` that needs no compiled code, in the order it
    makes them; nothing is written.

    Returns:
      ``(previous, packings)``: the results already in ``out`` (None if there are none) and
      the packings of ``[packing].files`` (None for random packings, built later).

    Raises:
      ConfigError, InputError: naming the key or the file, and what to change.
    """
    check_precision(config)
    if config.output.dump_every and out is None:
        raise ConfigError("[output].dump_every writes its frames to DIR/dump/: give the run "
                          "an output folder (run(config, DIR) or jaxgran run ... --out DIR), "
                          "or set [output].dump_every = 0")
    packings = build_packings(config) if config.packing.files else None
    notes = preflight(config, packings)  # what is wrong with the run itself comes first
    previous = _previous(config, None if out is None else pathlib.Path(out), resume)
    for note in notes:  # only once nothing is refused
        warnings.warn(note, RuntimeWarning, stacklevel=3)
    return previous, packings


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


def _previous(config: Config, out, resume: bool):
    if out is not None and out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file, not a folder; choose a folder")
    if out is None or not (out / "results.npz").exists():
        return None
    previous = Results.load(out)
    changed = resume_mismatch(previous.header, config)
    if changed is not None:
        raise ConfigError(f"{out} holds a run of another configuration ({changed}); to start "
                          f"afresh choose another --out folder or delete "
                          f"{out / 'results.npz'}")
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
        header.setdefault("inputs", input_digest(config))  # a header of an older jaxgran
        return header
    relax = {k: getattr(relaxation, k) for k in ("dt_start", "dt_max", "dt") if
             hasattr(relaxation, k)}
    tol = relaxation.tolerance
    relax.update(force_tolerance=tol.force_tolerance, kinetic_tolerance=tol.kinetic_tolerance,
                 absolute_force=tol.absolute_force, energy_floor=tol.energy_floor,
                 max_steps=tol.max_steps, verlet_bound=bound)
    return dict(
        format=FORMAT, version=VERSION, units=UNITS, cycle_numbering=CYCLE_NUMBERING,
        config=config.to_dict(),
        pressure=PRESSURE_NOTES[config.protocol.pressure],
        config_file=config.source, inputs=input_digest(config), members=len(packings), n=int(packings[0].radius.size),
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


def _write_snapshots(folder, positions, rows, packings):
    from jaxgran.io.configuration import write_extxyz

    folder.mkdir(parents=True, exist_ok=True)
    for k, entries in enumerate(positions):
        for c, leg, x, lo, hi in entries:
            sel = (rows["member"] == k) & (rows["cycle"] == c) & (rows["leg"] == leg)
            p = float(rows["pressure"][sel][-1]) if sel.any() else float("nan")
            phi = float(rows["phi"][sel][-1]) if sel.any() else float("nan")
            pk = packings[k]
            write_extxyz(folder / f"member_{k:02d}.xyz", x, pk.radius, lo, hi, append=True,
                         comment_fields=dict(member=k, cycle=c,
                                             leg="compression" if leg == COMPRESS
                                             else "decompression",
                                             point="P_max" if leg == COMPRESS else "P_zero",
                                             P=p, phi=phi, units="reduced",
                                             # a packing read from a file has no seed
                                             **({} if pk.seed is None else {"seed": pk.seed})))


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
