"""``run_readout(config)``: a memory-readout run (issue 14, part 2) on the in-flight driver.

Every packing of ``config`` is trained once per ``[readout].after_cycles`` entry n (n = 0:
the untrained control) by :class:`~jaxgran.protocol.readout.MemoryReadout`, as
:func:`jaxgran.build.build` lays the members out: member ``k * len(after_cycles) + j`` is
packing k with n = ``after_cycles[j]``, so the members of one packing share its
compaction history up to their own n. Each then takes the
readout leg to ``p_ratio * [protocol].p_max``; ``[protocol].n_cycles`` is not used.

At every readout step the host counts the contacts made and broken since the step before
(the row fields ``made``, ``broken``; NaN off the readout leg). The results file keeps the
training's turning-point contacts and those at p_readout, not the contacts of every step.
A readout run writes its results once, at the end (no checkpoint: it cannot be resumed).
Reduced units: length = small-disk diameter, mass = disk mass.
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

from jaxgran import status as st
from jaxgran.build import build
from jaxgran.config import Config
from jaxgran.engine import check_relax_config
from jaxgran.protocol.cycle import ROW_KEYS
from jaxgran.protocol.drive import CHUNK_ITERATIONS, drive, start_members
from jaxgran.protocol.readout import READOUT
from jaxgran.sharding import ensemble_mesh, run_devices, shard_ensemble
from jaxgran.results import CYCLE_NUMBERING, FORMAT, UNITS, VERSION, Results


class ReadoutRecorder:
    """Rows, contact changes along the readout legs and the turning-point contacts of
    members trained for ``member_n`` cycles (host side)."""

    def __init__(self, member_n):
        self.member_n = np.asarray(member_n)
        self.parts: list[dict] = []
        self.last = [np.zeros(0, np.int64) for _ in self.member_n]
        self.changes = [[] for _ in self.member_n]  # (made, broken) per readout row
        self.contact_keys = [[] for _ in self.member_n]
        self.final = [None for _ in self.member_n]

    def add(self, record) -> None:
        if record.rows["member"].size:
            self.parts.append({k: record.rows[k] for k in ROW_KEYS})
        for k, cycle, leg, keys, *_ in record.turns:
            if leg == READOUT:
                self.changes[k].append((np.setdiff1d(keys, self.last[k]).size,
                                        np.setdiff1d(self.last[k], keys).size))
                self.final[k] = (cycle, leg, keys)
            elif self.member_n[k] > 0:  # for the control its only other turn is step 0
                self.contact_keys[k].append((cycle, leg, keys))
            self.last[k] = keys

    def rows(self) -> dict:
        """Every member's rows in order, with ``made`` and ``broken``."""
        rows = {k: np.concatenate([p[k] for p in self.parts]) for k in ROW_KEYS}
        order = np.argsort(rows["member"], kind="stable")
        rows = {k: v[order] for k, v in rows.items()}
        for name, column in (("made", 0), ("broken", 1)):
            rows[name] = np.full(rows["member"].size, np.nan)
            for k, counts in enumerate(self.changes):
                at = np.flatnonzero((rows["member"] == k) & (rows["leg"] == READOUT))
                rows[name][at[:len(counts)]] = [c[column] for c in counts]
        return rows

    def keys(self) -> list:
        return [keys + ([final] if final is not None else [])
                for keys, final in zip(self.contact_keys, self.final)]


def run_readout(config: Config, out=None, *, progress: bool = True, stream=None,
                chunk_iterations: int = CHUNK_ITERATIONS) -> Results:
    """Train and read out every (packing, n) member; write ``out/results.npz`` if given.

    Returns:
      :class:`~jaxgran.results.Results` with ``header["readout"]``: ``after_cycles``,
      ``member_n`` and ``member_packing`` (per member), ``p1`` (= p_max), ``p_readout``.
    """
    t0, stream = time.time(), stream or sys.stderr
    after, p1 = list(config.readout.after_cycles), config.protocol.p_max
    r = build(config)  # its members: build_packings' (packing, n) layout, MemoryReadout
    check_relax_config(r.model, r.relaxation, r.system, config.relax.overlap)
    protocol, params = r.protocol, r.protocol_params
    member_n = np.asarray(params.training.n_cycles, np.int64)
    packings = r.packings[::len(after)]
    members = start_members(r.model, r.relaxation, protocol, params, r.system, r.state, 0)
    devices, _ = run_devices(member_n.size, config.run.devices)  # a readout never resumes
    if len(devices) > 1:  # members spread over the devices, as a training run's
        params, members = shard_ensemble((params, members), ensemble_mesh(devices))
    recorder = ReadoutRecorder(member_n)
    shown = dict(at=0.0)

    def on_chunk(m, record):
        recorder.add(record)
        if progress and time.time() - shown["at"] > 30:
            s = m.pstate
            cycle, reading = np.asarray(s.training.cycle), np.asarray(s.reading)
            stream.write(f"readout {time.time() - t0:.0f} s: {int(np.sum(s.done))} of "
                         f"{member_n.size} members done, {int(np.sum(reading))} reading, "
                         f"training cycles {int(cycle.min())}..{int(cycle.max())}\n")
            shown["at"] = time.time()

    members = drive(r.model, r.pair_fns, r.relaxation, protocol, params, members,
                    chunk_iterations=chunk_iterations, on_chunk=on_chunk)
    rows = recorder.rows()
    header = dict(
        format=FORMAT, version=VERSION, units=UNITS, cycle_numbering=CYCLE_NUMBERING,
        kind="readout", config=config.to_dict(),
        config_file=config.source, members=int(member_n.size), n=int(packings[0].radius.size),
        seeds=[p.seed for p in packings], precision=config.run.precision,
        devices=len(devices), readout=dict(after_cycles=after, member_n=member_n.tolist(),
                     member_packing=np.repeat(np.arange(len(packings)), len(after)).tolist(),
                     p1=p1, p_readout=float(params.p_readout[0]),
                     step_ratio=config.readout.step_ratio),
        cycles_done=int(member_n.max()), complete=True,
        relaxations=int(rows["status"].size),
        not_converged=int(np.sum(rows["status"] != st.CONVERGED)),
        evaluations=np.asarray(members.evaluations).tolist(),
        idle_evaluations=np.asarray(members.idle_evaluations).tolist(),
        wall_time_s=round(time.time() - t0, 3))
    results = Results(header=header, rows=rows, table={}, contact_keys=recorder.keys())
    if out is not None:
        results.save(pathlib.Path(out))
    return results


__all__ = ["ReadoutRecorder", "run_readout"]
