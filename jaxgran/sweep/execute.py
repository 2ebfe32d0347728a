"""Run a sweep: every group of points as one ensemble, each point's results in its folder.

Layout of ``--out DIR``:

* ``DIR/<point>/results.npz``: every point's results, readable by ``jaxgran analyze`` and
  ``jaxgran plot``;
* ``DIR/.ensembles/<key>/results.npz``: the merged ensemble of a group of points that
  differ only in contact constants (``<key>``: :attr:`~jaxgran.sweep.spec.Group.key`), with
  its checkpoint, and ``sweep.json`` naming which members are which point.

Resuming. A point alone in its group is a plain ``jaxgran run`` into ``DIR/<point>`` and
resumes as one. A merged group is checkpointed in its ``.ensembles`` folder (the runner's
checkpoint, after every cycle a member finishes); each point's ``results.npz`` is rewritten
from it (its members' rows, table and contacts, renumbered from 0; no checkpoint) when the
group finishes or is interrupted. Rerunning ``jaxgran sweep`` resumes every group where it
stopped; raising ``n_cycles`` extends them.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re
import sys

from jaxgran.build import build_model, build_packings
from jaxgran.digest import input_digest
from jaxgran.errors import ConfigError, UserError
from jaxgran.results import Results
from jaxgran.sweep.spec import Group, Sweep

ENSEMBLES = ".ensembles"


def run_sweep(sweep: Sweep, out, *, progress: bool = True, stream=None) -> list[pathlib.Path]:
    """Run (or resume) every point of ``sweep`` into ``out``.

    Every point's configuration is checked first (:func:`jaxgran.runner.check_inputs`), so
    a point that cannot run stops the sweep before any work.

    Returns:
      The points' folders, in grid order.
    """
    from jaxgran.runner import check_inputs

    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder; choose a folder")
    groups = sweep.groups()
    for group in groups:
        for point in group.points:
            try:
                check_inputs(point.config, None)
            except UserError as err:
                raise type(err)(f"{sweep.source}: point {point.name}: {err}") from None
    for g, group in enumerate(groups):
        if progress:
            names = ", ".join(p.name for p in group.points)
            print(f"sweep {sweep.name}: group {g + 1} of {len(groups)} ({group.members} "
                  f"members: {names})", file=stream or sys.stderr)
        run_group(sweep, group, out, progress=progress, stream=stream)
    return [out / p.name for p in sweep.points]


def run_group(sweep: Sweep, group: Group, out: pathlib.Path, *, progress: bool = True,
              stream=None) -> None:
    """Run one group: a single point into its folder, several as one merged ensemble."""
    from jaxgran.runner import run

    if len(group.points) == 1:
        point = group.points[0]
        try:
            run(point.config, out / point.name, progress=progress, stream=stream)
        except UserError as err:
            raise type(err)(f"{sweep.source}: point {point.name}: {err}") from None
        return
    folder = out / ENSEMBLES / group.key
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sweep.json").write_text(json.dumps(dict(
        sweep=sweep.name, source=sweep.source, units="reduced: length = small-disk "
        "diameter, mass = disk mass",
        points=[dict(name=p.name, values=p.values, members=list(s))
                for p, s in zip(group.points, group.slices)]), indent=1) + "\n")
    packings = [pk for p in group.points for pk in build_packings(p.config)]
    member_params = [build_model(p.config)[1] for p in group.points
                     for _ in range(p.config.members)]
    check_member_params(group, folder, member_params, sweep.source)
    try:
        run(group.merged_config(sweep.name), folder, progress=progress, stream=stream,
            packings=packings, member_params=member_params)
    except UserError as err:  # name the point, not the merged ensemble's member
        raise type(err)(in_point_terms(str(err), group, sweep.source)) from None
    finally:  # also on an interrupt: the points show what the checkpoint holds
        if (folder / "results.npz").exists():
            split_ensemble(Results.load(folder), group, out, folder)


def check_member_params(group: Group, folder: pathlib.Path, member_params: list,
                        source: str) -> None:
    """Refuse to resume an ensemble whose members ran with other contact constants."""
    if not (folder / "results.npz").exists():
        return
    recorded = Results.load(folder).header.get("member_params")
    now = [{k: float(v) for k, v in vars(p).items()} for p in member_params]
    for point, (a, b) in zip(group.points, group.slices):
        if recorded is not None and recorded[a:b] == now[a:b]:
            continue
        before = recorded[a] if recorded and len(recorded) > a else {}
        changed = ", ".join(f"[contact].{k} {before.get(k)!r} -> {v!r}"
                            for k, v in now[a].items() if before.get(k) != v)
        raise ConfigError(f"{source}: point {point.name}: {folder} holds its members' run "
                          f"with other contact constants ({changed or 'other members'}); to "
                          f"start afresh choose another --out folder or delete {folder}")


def in_point_terms(message: str, group: Group, source: str) -> str:
    """A runner error about member k of a merged ensemble, told of the point that owns it
    (``member 5 (seed 1) ...`` -> ``point mu=0.3: member 1 (seed 1) ...``)."""
    found = re.match(r"member (\d+)( \(seed (\d+)\))?", message)
    if found is None:
        return f"{source}: points {', '.join(p.name for p in group.points)}: {message}"
    k = int(found.group(1))
    for point, (a, b) in zip(group.points, group.slices):
        if a <= k < b:
            seed = f" (seed {point.config.run.seed + k - a})" if found.group(2) else ""
            return f"{source}: point {point.name}: member {k - a}{seed}{message[found.end():]}"
    return f"{source}: {message}"


def split_ensemble(merged: Results, group: Group, out: pathlib.Path, folder) -> None:
    """Write each point's ``results.npz`` from the merged ensemble's results."""
    for point, (a, b) in zip(group.points, group.slices):
        point_results(merged, point, a, b, folder).save(out / point.name)


def point_results(merged: Results, point, a: int, b: int, folder) -> Results:
    """The results of members ``a .. b-1`` of ``merged`` as a run of ``point`` alone
    (:meth:`Results.select`: its cycles done are its own members', so a point is complete
    even while another point's member of the ensemble lags behind)."""
    mine = merged.select(a, b)
    header = dict(mine.header)  # the checkpoint is the ensemble's
    header.update(config=point.config.to_dict(), inputs=input_digest(point.config),
                  warnings=_own_warnings(header.get("warnings", []), a, b),
                  sweep=dict(point=point.name, values=point.values, members=[a, b],
                             ensemble=f"../{ENSEMBLES}/{pathlib.Path(folder).name}",
                             note=f"members {a} .. {b - 1} of the merged ensemble, which "
                             f"holds the checkpoint: rerun `jaxgran sweep` to resume"))
    return dataclasses.replace(mine, header=header)


def _own_warnings(warnings: list, a: int, b: int) -> list:
    """The warnings about members a .. b-1 (``member k: ...``), renumbered from 0."""
    kept = []
    for text in warnings:
        found = re.match(r"member (\d+):", text)
        if found is None:
            kept.append(text)
        elif a <= int(found.group(1)) < b:
            kept.append(f"member {int(found.group(1)) - a}:{text[found.end():]}")
    return kept
