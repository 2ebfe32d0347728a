"""The results file of a training run: one self-describing ``results.npz`` per run.

Every array, with its shape, dtype, units and codes, is described for other tools in
``docs/results_format.md``. :meth:`Results.load` refuses a foreign, truncated or newer
file with an :class:`~jaxgran.errors.InputError` naming it.

Format: a numpy ``.npz`` archive (no dependency beyond numpy; h5py would add one for no
gain at these sizes) holding

* ``header``: a JSON document (format name and version, units, the full configuration,
  seeds, jaxgran / jax / numpy / python versions, precision, device, derived settings such
  as the time step, timings per cycle, relaxation counts, ``cycles_done`` and
  ``complete``);
* ``row_<field>``: every accepted quasi-static step of every member (see
  :func:`jaxgran.protocol.run_cycles` for the fields);
* ``cycle_<field>``: the per-cycle observables, shape (members, cycles done);
* ``keys_*``: the disk–disk contacts at each turning point (pair keys i * N + j,
  concatenated, with member / cycle / leg / offset index arrays);
* ``checkpoint_leaf000 ...``: the complete in-flight state of the ensemble (every leaf of
  :class:`jaxgran.protocol.member.Member`, in ``jax.tree_util`` order: configurations,
  pair lists with their histories, relaxation and protocol state), from which ``jaxgran
  run`` resumes bit for bit; ``header["checkpoint"]`` records the buffer sizes.

Rows are stored member by member, each member's in order. The file is rewritten whenever a
member finishes a cycle (and at least every 5 minutes) to a temporary name in the same
folder, flushed to
disk and renamed over the old one (``os.replace`` is atomic on POSIX), so a crash or an
interrupt leaves either the previous complete file or the new one, never a torn file, and
no finished cycle is lost.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import zipfile

import numpy as np

from jaxgran.errors import InputError

FORMAT = "jaxgran-results"
#: Keys whose default changed: a header without them recorded a run with the old value
#: (the pressure of files written before ``[protocol].pressure`` existed included the
#: disk–wall contacts).
LEGACY_DEFAULTS = {("protocol", "pressure"): "pairs+walls"}
VERSION = 3  # 2: in-flight checkpoints (leaves of the members), rows member by member;
#              3: row_cycle and keys_cycle count from 1 (version 2 and older: from 0,
#                 converted on load)
UNITS = ("reduced: length = small-disk diameter, mass = disk mass, time = the unit that "
         "makes k_n' (Hooke: force/length; Hertz: force/length^1.5) and gamma_n' numeric; "
         "P = (sigma_xx + sigma_yy) / 2 is a force per length; energies in force x length")

CYCLE_NUMBERING = ("cycles count from 1, as the seed's A_n does: row_cycle, keys_cycle, the "
                   "report, the figures and the snapshots' cycle= all say n = 1, 2, ...; "
                   "each member's first row is its starting relaxation (step 0), which "
                   "carries cycle 1; column n - 1 of every cycle_* array is cycle n")


def recorded_config(header: dict) -> dict:
    """The configuration a results ``header`` records, with :data:`LEGACY_DEFAULTS`
    filled in where an older jaxgran did not write a key (a dict for ``Config.from_dict``)."""
    config = {section: dict(keys) for section, keys in header.get("config", {}).items()}
    for (section, key), value in LEGACY_DEFAULTS.items():
        config.setdefault(section, {}).setdefault(key, value)
    return config


#: the header's lists with one entry per member (:meth:`Results.select` slices them)
PER_MEMBER = ("seeds", "box", "evaluations", "idle_evaluations", "max_overlap_at_p_max",
              "member_params", "cycle_end_evaluations")

#: the row fields :meth:`Results.compact` keeps: those the per-cycle table, the analysis,
#: the figures and the readout read
COMPACT_ROWS = ("member", "cycle", "leg", "phi", "pressure", "slip", "landed", "status",
                "iterations", "contacts", "displacement", "made", "broken")


@dataclasses.dataclass
class Results:
    """A run's results (host numpy arrays).

    Attributes:
      header: the JSON header (dict).
      rows: per-step rows, dict of arrays with a leading row axis.
      table: per-cycle observables, dict of (members, cycles) arrays.
      contact_keys: per member a list of (cycle, leg, int64 keys) at each turning point.
      checkpoint: dict of arrays (``leaf000``, ...: the in-flight state) or None.
    """

    header: dict
    rows: dict
    table: dict
    contact_keys: list
    checkpoint: dict | None = None

    @property
    def cycles_done(self) -> int:
        return int(self.header.get("cycles_done", 0))

    @property
    def members(self) -> int:
        return len(self.contact_keys)

    def compact(self, rows=COMPACT_ROWS) -> "Results":
        """A copy to commit or share: the header, the per-cycle table, the turning-point
        contact keys and only the row fields ``rows`` (those the analysis and the figures
        read), without the checkpoint. It cannot be resumed; ``header["compacted"]``
        names what was left out."""
        kept = {k: v for k, v in self.rows.items() if k in rows}
        header = dict(self.header, compacted=dict(
            rows=sorted(kept), dropped_rows=sorted(set(self.rows) - set(kept)),
            checkpoint_dropped=bool(self.checkpoint)))
        return Results(header=header, rows=kept, table=self.table,
                       contact_keys=self.contact_keys, checkpoint=None)

    def select(self, a: int, b: int) -> "Results":
        """Members ``a .. b-1`` as a run of their own (rows renumbered from 0, the header's
        per-member lists and counts theirs), without the checkpoint, which holds every
        member. Its cycles done are the cycles every one of them finished (members run
        ahead of each other), and its per-cycle table is computed from its rows up to
        those as the runner computes it."""
        from jaxgran import status as st
        from jaxgran.protocol import DECOMPRESS, cycle_table

        if not 0 <= a < b <= self.members:
            raise InputError(f"members {a}:{b}: the run has {self.members} members; give "
                             f"A:B with 0 <= A < B <= {self.members}")
        mine = (self.rows["member"] >= a) & (self.rows["member"] < b)
        rows = {k: v[mine] for k, v in self.rows.items()}
        rows["member"] = rows["member"] - a
        keys = self.contact_keys[a:b]
        protocol = self.header.get("config", {}).get("protocol", {})
        n_cycles = int(protocol.get("n_cycles", self.cycles_done))
        done = min(min(sum(leg == DECOMPRESS for _, leg, _ in entries) for entries in keys),
                   n_cycles)
        complete = {k: v[rows["cycle"] <= done] for k, v in rows.items()}
        table = cycle_table(complete, keys, p_max=protocol.get("p_max")) if done else {}
        header = dict(self.header)
        for key in PER_MEMBER:
            if key in header:
                header[key] = header[key][a:b]
        header.pop("checkpoint", None)
        header.update(members=b - a, cycles_done=done, complete=done >= n_cycles,
                      relaxations=int(rows["status"].size),
                      not_converged=int(np.sum(rows["status"] != st.CONVERGED)),
                      force_evaluations=int(np.sum(rows["iterations"])))
        return Results(header=header, rows=rows, table=table, contact_keys=keys)

    def config(self):
        from jaxgran.config import Config

        return Config.from_dict(recorded_config(self.header))

    # -- display ------------------------------------------------------------------------
    # The per-cycle table is :func:`jaxgran.analysis.report.cycle_summary` (no fit).

    def _summary(self) -> dict:
        from jaxgran.analysis.report import cycle_summary

        return cycle_summary(self) if "area" in self.table else {"n": []}

    def _headline(self) -> str:
        h, config = self.header, self.header.get("config", {})
        done, total = self.cycles_done, config.get("protocol", {}).get("n_cycles", "?")
        return (f"{config.get('run', {}).get('name')}: {self.members} "
                f"member{'' if self.members == 1 else 's'} x "
                f"{h.get('n')} disks, {done} of {total} cycles done, "
                f"mu = {config.get('contact', {}).get('mu')}, "
                f"P_max = {config.get('protocol', {}).get('p_max')}")

    def __repr__(self) -> str:
        per, parts = self._summary(), []
        if per["n"]:
            for key, label, fmt in (("area", "A_n", ".4g"), ("phi_max", "Phi_n(P_max)", ".5f"),
                                    ("slip_normalised", "S_n", ".3g")):
                value = per.get(f"{key}_mean", [None])[-1]
                if value is not None:
                    parts.append(f"<{label}> = {value:{fmt}}")
        last = f"; cycle {len(per['n'])}: " + ", ".join(parts) if parts else ""
        return f"Results({self._headline()}{last})"

    def _repr_html_(self) -> str:
        import html

        per = self._summary()
        columns = [column for column in _DISPLAY_COLUMNS if f"{column[0]}_mean" in per]
        head = "".join(f"<th>{label}</th>" for _, label, _ in columns)
        shown = list(range(len(per["n"])))
        if len(shown) > 2 * _DISPLAY_EDGE:
            shown = shown[:_DISPLAY_EDGE] + [None] + shown[-_DISPLAY_EDGE:]
        body = []
        for i in shown:
            if i is None:
                body.append(f'<tr><td colspan="{len(columns) + 1}">...</td></tr>')
                continue
            cells = "".join(f"<td>{_pm(per[f'{k}_mean'][i], per[f'{k}_sem'][i], fmt)}</td>"
                            for k, _, fmt in columns)
            body.append(f"<tr><td>{per['n'][i]}</td>{cells}</tr>")
        return (f"<p><b>jaxgran Results</b> {html.escape(self._headline())}; ensemble mean "
                f"&plusmn; s.e.m. over members per cycle n</p><table><thead><tr><th>n</th>"
                f"{head}</tr></thead><tbody>{''.join(body)}</tbody></table>")

    def to_dataframe(self):
        """The per-cycle table (ensemble mean and s.e.m. of every observable, indexed by
        the cycle n, from 1) as a ``pandas.DataFrame``; needs pandas (``pip install
        jaxgran[pandas]``)."""
        try:
            import pandas
        except ImportError as err:
            raise ImportError("Results.to_dataframe needs pandas: pip install "
                              "'jaxgran[pandas]' (or pip install pandas); without it, "
                              "`jaxgran analyze DIR --csv` writes the same table") from err
        per = self._summary()
        data = {k: np.array([np.nan if v is None else v for v in values], float)
                for k, values in per.items() if k != "n"}
        return pandas.DataFrame(data, index=pandas.Index(per["n"], name="n"))

    def save(self, path) -> pathlib.Path:
        """Write atomically to ``path`` (a file, or a folder that gets ``results.npz``)."""
        path = _file(path)
        arrays = {"header": np.array(json.dumps(self.header, default=_json_default))}
        arrays.update({f"row_{k}": np.asarray(v) for k, v in self.rows.items()})
        arrays.update({f"cycle_{k}": np.asarray(v) for k, v in self.table.items()})
        arrays.update(_flatten_keys(self.contact_keys))
        if self.checkpoint is not None:
            arrays.update({f"checkpoint_{k}": np.asarray(v) for k, v in self.checkpoint.items()})
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            # compressed: the checkpoint's row and turn buffers are mostly empty (10 x 1024
            # disks: 8.1 MB plain, 2.9 MB compressed, 0.2 s to write), so a long run's file
            # stays small enough to commit as it grows; np.load reads it the same way
            np.savez_compressed(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path) -> "Results":
        """Read a results file (or the ``results.npz`` in a folder)."""
        path = _file(path)
        if not path.is_file():
            raise InputError(f"no results file at {path}: run `jaxgran run CONFIG.toml "
                             f"--out {path.parent}` first")
        try:
            with np.load(path, allow_pickle=False) as data:
                header = _header(path, data)
                rows = {k[4:]: data[k] for k in data.files if k.startswith("row_")}
                table = {k[6:]: data[k] for k in data.files if k.startswith("cycle_")}
                checkpoint = {k[11:]: data[k] for k in data.files
                              if k.startswith("checkpoint_")}
                keys = _unflatten_keys(data, int(header["members"]))
        except InputError:
            raise
        except (OSError, EOFError, ValueError, KeyError, IndexError, TypeError,
                zipfile.BadZipFile) as exc:  # a torn, truncated or foreign archive
            lines = str(exc).strip().splitlines() or [type(exc).__name__]
            raise InputError(f"{path} is not a readable jaxgran results file ({lines[0]}); "
                             f"delete it or choose another folder") from exc
        if header["version"] < 3:  # rows and keys counted cycles from 0
            rows, keys = _cycles_from_one(rows, keys)
            # the header now describes the renumbered rows: saved again, it is a version-3
            # file (a version-2 label would renumber them a second time on the next load)
            header = dict(header, version=VERSION, cycle_numbering=CYCLE_NUMBERING,
                          renumbered_from_version=header["version"])
        return cls(header=header, rows=rows, table=table, contact_keys=keys,
                   checkpoint=checkpoint or None)


def _cycles_from_one(rows: dict, contact_keys: list):
    """Rows and turning-point keys of a version-2 file, renumbered to cycles from 1."""
    rows = dict(rows)
    if "cycle" in rows:
        rows["cycle"] = rows["cycle"] + 1
    return rows, [[(c + 1, l, k) for c, l, k in entries] for entries in contact_keys]


def _header(path, data) -> dict:
    """The JSON header of an open archive, checked to be a jaxgran results header."""
    if "header" not in data.files:
        raise InputError(f"{path} is not a jaxgran results file (no header); it was written "
                         f"by another program: choose another folder")
    header = json.loads(str(data["header"]))
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise InputError(f"{path} is not a jaxgran results file (format "
                         f"{header.get('format') if isinstance(header, dict) else None!r}); "
                         f"choose another folder")
    if not isinstance(header.get("version"), int) or header["version"] > VERSION:
        raise InputError(f"{path} has results format version {header.get('version')!r}; "
                         f"this jaxgran reads up to {VERSION}: upgrade jaxgran")
    for key in ("members", "config", "cycles_done"):
        if key not in header:
            raise InputError(f"{path}: the header lacks {key!r}; the file is damaged or "
                             f"from an unfinished write: delete it or choose another folder")
    return header


# (field, column title, format of the mean) of the HTML table
_DISPLAY_COLUMNS = (("area", "A_n", ".4g"), ("phi_max", "&Phi;_n(P_max)", ".6f"),
                    ("compaction", "X_n", ".4g"), ("slip_normalised", "S_n", ".4g"),
                    ("network_change_pmax", "&Delta;net(P_max)", ".4f"),
                    ("network_change_end", "&Delta;net(P&asymp;0)", ".4f"))
_DISPLAY_EDGE = 10  # rows shown at each end of a long table


def _pm(mean, sem, fmt) -> str:
    if mean is None:
        return "nan"
    return f"{mean:{fmt}}" if sem is None else f"{mean:{fmt}} &plusmn; {sem:.2g}"


def _file(path) -> pathlib.Path:
    path = pathlib.Path(path)
    return path if path.suffix == ".npz" else path / "results.npz"


def _flatten_keys(contact_keys) -> dict:
    member, cycle, leg, offsets, values = [], [], [], [0], []
    for m, entries in enumerate(contact_keys):
        for c, l, k in entries:
            member.append(m)
            cycle.append(c)
            leg.append(l)
            values.append(np.asarray(k, np.int64))
            offsets.append(offsets[-1] + len(k))
    return dict(keys_member=np.asarray(member, np.int64), keys_cycle=np.asarray(cycle, np.int64),
                keys_leg=np.asarray(leg, np.int64), keys_offsets=np.asarray(offsets, np.int64),
                keys_values=(np.concatenate(values) if values else np.zeros(0, np.int64)))


def _unflatten_keys(data, members: int) -> list:
    """The turning-point keys of an open archive, as views of one array: an archive's
    ``data[key]`` decompresses the array again on every access, so reading it per entry
    would hold one whole copy per entry (tens of GB for a 100-member study)."""
    out = [[] for _ in range(members)]
    off, values = data["keys_offsets"], data["keys_values"]
    for i, (m, c, l) in enumerate(zip(data["keys_member"], data["keys_cycle"],
                                       data["keys_leg"])):
        out[int(m)].append((int(c), int(l), values[off[i]:off[i + 1]]))
    return out


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value)} is not JSON serialisable")
