"""Per-step trajectory dumps (``[output].dump_every = K``) in LAMMPS's text dump format.

A training run with ``dump_every = K`` advances in chunks of K iterations of the in-flight
loop, so every member does K force evaluations between two frames (a member that did none
since its last frame, because it is done, gets none). Each frame goes to ``DIR/dump/``:

- ``member_KK.lammpstrj``: a LAMMPS ``dump custom`` frame, ``ITEM: ATOMS id type x y z vx
  vy vz fx fy fz omegaz tqz radius`` (ids from 1 in the packing's order; type 1, 2, … by
  increasing radius; z = 0; the walls are the fixed ``ff`` box bounds). OVITO, ASE
  (``format="lammps-dump-text"``) and LAMMPS's ``read_dump`` read it. Forces and torques
  are evaluated at the frame's positions and velocities with the stored tangential
  history (no history update), as are the contacts below, so the contacts add up to them;
  during a FIRE relaxation the velocities are FIRE's (fictitious dynamics; its own step
  evaluated the dashpots at the velocity of its move), during damped MD the MD velocities.
- ``member_KK.contacts``: the disk–disk contacts of the same frames as a LAMMPS ``dump
  local`` (``ITEM: ENTRIES id1 id2 fn ft fx fy overlap``): normal and tangential force
  magnitudes, the force on ``id1`` as a vector, and the overlap, evaluated at the frame's
  positions with the stored tangential history (no history update).
- ``frames.csv``: one line per frame: member, timestep, the cycle (from 1) and leg (0
  compression, 1 decompression) of the step being relaxed (a finished member's: its
  last), P and Φ of its last relaxed state, and the byte offsets of the frame in both files.

``ITEM: TIMESTEP`` is the member's force evaluations so far. Reduced units throughout
(length = small-disk diameter, mass = disk mass). A resumed run first cuts every file back
to the frames its checkpoint had reached, then writes the same frames again, so a dump of a
resumed run equals the dump of an uninterrupted one.
"""

from __future__ import annotations

import csv
import functools
import pathlib

import numpy as np

INDEX_FIELDS = ("member", "timestep", "cycle", "leg", "pressure", "phi", "atoms_offset",
                "contacts_offset")


@functools.lru_cache(maxsize=None)
def _contacts_fn(model):
    """Jitted, vmapped over members: per pair slot (touching, F_n, F_t, force on i,
    overlap), and the disks' forces and torques, all from one evaluation at the frame's
    positions and velocities with the stored history (dt = 0), so that the contacts add up
    to the disks' forces."""
    import jax  # here, so that reading a dump needs no jax

    from jaxgran.compiler import jit
    from jaxgran.contact import tangent
    from jaxgran.forces import pair_contacts
    from jaxgran.integrate import evaluate

    def one(system, state):
        geometry, law = pair_contacts(model, system.params, system.particles, state.position,
                                      state.velocity, state.angular_velocity,
                                      state.pairs.idx, state.pairs.history, 0.0)
        force = (law.normal_force[..., None] * geometry.normal
                 + law.tangential_force[..., None] * tangent(geometry.normal))
        disks = evaluate(model, system, state, state.pairs, 0.0)
        return (geometry.touching, law.normal_force, law.tangential_force, force,
                geometry.overlap, disks.force, disks.torque)
    return jit(jax.vmap(one))


class TrajectoryDump:
    """Writes a frame of every member that moved since its last one (host side)."""

    def __init__(self, folder, model, packings, n_cycles: int, *, resume_at=None):
        """``n_cycles``: the run's cycles (a finished member's frame says the last);
        ``resume_at``: per member, the force evaluations of the checkpoint a resumed run
        starts from (frames beyond are cut); None starts fresh dump files."""
        self.folder = pathlib.Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.model, self.n_cycles = model, n_cycles
        self.radius = [np.asarray(p.radius, float) for p in packings]
        self.types = [np.unique(r, return_inverse=True)[1] + 1 for r in self.radius]
        self.index = self.folder / "frames.csv"
        self.last = [-1] * len(packings)
        kept = self._cut(resume_at) if resume_at is not None else None
        if kept is None:
            for k in range(len(packings)):
                for path in self._files(k):
                    path.write_text("")
            kept = []
        with open(self.index, "w", newline="") as fh:
            csv.writer(fh).writerows([INDEX_FIELDS] + kept)

    def _files(self, k):
        return (self.folder / f"member_{k:02d}.lammpstrj",
                self.folder / f"member_{k:02d}.contacts")

    def _cut(self, resume_at):
        """Truncate every member's files after its last frame at or before ``resume_at``;
        the index lines kept (None if there is no index to resume from)."""
        if not self.index.is_file():
            return None
        with open(self.index, newline="") as fh:
            lines = list(csv.reader(fh))[1:]
        kept, cut = [], {}
        for line in lines:
            k, step = int(line[0]), int(line[1])
            if step <= int(resume_at[k]):
                kept.append(line)
                self.last[k] = step
            else:
                cut.setdefault(k, (int(line[6]), int(line[7])))
        for k, offsets in cut.items():
            for path, offset in zip(self._files(k), offsets):
                with open(path, "r+b") as fh:
                    fh.truncate(offset)
        return kept

    def write(self, members) -> int:
        """One frame per member whose force evaluations moved on; returns how many."""
        evaluations = np.asarray(members.evaluations)
        moved = [k for k in range(evaluations.size) if evaluations[k] != self.last[k]]
        if not moved:
            return 0
        state, system = members.loop.state, members.system
        touching, fn, ft, force, overlap, disk_force, disk_torque = (
            np.asarray(a) for a in _contacts_fn(self.model)(system, state))
        arrays = {name: np.asarray(getattr(state, name)) for name in
                  ("position", "velocity", "angular_velocity")}
        arrays.update(force=disk_force, torque=disk_torque)
        idx = np.asarray(state.pairs.idx)
        lo, hi = np.asarray(system.walls.lo), np.asarray(system.walls.hi)
        clock = getattr(members.pstate, "training", members.pstate)
        cycle = np.minimum(np.asarray(clock.cycle) + 1, self.n_cycles)
        leg = np.asarray(clock.leg)
        pressure, phi = np.asarray(members.last.pressure), np.asarray(members.last.phi)
        lines = []
        for k in moved:
            step = int(evaluations[k])
            box = (f"ITEM: BOX BOUNDS ff ff pp\n{float(lo[k, 0])!r} {float(hi[k, 0])!r}\n"
                   f"{float(lo[k, 1])!r} {float(hi[k, 1])!r}\n-0.5 0.5\n")
            atoms_path, contacts_path = self._files(k)
            offsets = (atoms_path.stat().st_size, contacts_path.stat().st_size)
            x, v, w = arrays["position"][k], arrays["velocity"][k], arrays["angular_velocity"][k]
            f, t = arrays["force"][k], arrays["torque"][k]
            n = x.shape[0]
            table = np.column_stack([np.arange(1, n + 1), self.types[k], x, np.zeros(n), v,
                                     np.zeros(n), f, np.zeros(n), w, t, self.radius[k]])
            with open(atoms_path, "a") as fh:
                fh.write(f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n{n}\n{box}"
                         "ITEM: ATOMS id type x y z vx vy vz fx fy fz omegaz tqz radius\n")
                np.savetxt(fh, table, fmt=["%d", "%d"] + ["%.17g"] * 12)
            on = touching[k]
            i, j = idx[k][0][on], idx[k][1][on]
            local = np.column_stack([i + 1, j + 1, fn[k][on], ft[k][on], force[k][on],
                                     overlap[k][on]])
            with open(contacts_path, "a") as fh:
                fh.write(f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ENTRIES\n{int(on.sum())}\n"
                         f"{box}ITEM: ENTRIES id1 id2 fn ft fx fy overlap\n")
                np.savetxt(fh, local, fmt=["%d", "%d"] + ["%.17g"] * 5)
            lines.append((k, step, int(cycle[k]), int(leg[k]), repr(float(pressure[k])),
                          repr(float(phi[k])), *offsets))
            self.last[k] = step
        with open(self.index, "a", newline="") as fh:
            csv.writer(fh).writerows(lines)
        return len(lines)


def read_dump(path) -> list[dict]:
    """The frames of a ``member_KK.lammpstrj`` or ``.contacts`` file: per frame a dict with
    ``timestep``, ``lo``, ``hi`` (2,) and one array per column (a small reader for tests and
    notebooks; OVITO and ASE read the files as they are)."""
    frames, lines = [], pathlib.Path(path).read_text().splitlines()
    at = 0
    while at < len(lines):
        step = int(lines[at + 1])
        count = int(lines[at + 3])
        bounds = np.array([lines[at + 5 + d].split() for d in range(2)], float)
        names = lines[at + 8].split()[2:]
        block = np.array([line.split() for line in lines[at + 9:at + 9 + count]], float)
        block = block.reshape(count, len(names))
        frame = dict(timestep=step, lo=bounds[:, 0], hi=bounds[:, 1])
        frame.update({name: block[:, c] for c, name in enumerate(names)})
        frames.append(frame)
        at += 9 + count
    return frames
