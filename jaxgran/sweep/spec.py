"""The sweep file: a grid over configuration keys on top of a base run, validated whole.

A sweep file (``docs/sweeps.md``) has three tables::

    [sweep]                       # name = "sweep_mu"; base = "quick.toml" (optional)
    [grid]                        # "contact.mu" = [0.05, 0.1, 0.3, 1.0]: the points
                                  # "contact.normal+contact.k_n" = [["hertz", 1e5], ...]
    [base.<section>]              # inline keys on top of the base file (or the whole base)

The grid is the outer product of its keys in the order written (the last varies fastest);
a linked key ``"a.x+b.y"`` sets several keys together, one list of values per point.
Every point is a full :class:`~jaxgran.config.Config`, validated like a run TOML before
anything runs: a bad key or value is one :class:`~jaxgran.errors.ConfigError` line naming
the sweep file, the key and what to change. Points whose configurations differ only in
contact constants (the array leaves of :class:`~jaxgran.contact.ContactParams`) form one
:class:`Group`, run as one vmapped ensemble whose members carry their own params.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import pathlib
import tomllib

from jaxgran.config import Config
from jaxgran.contact import ContactParams
from jaxgran.errors import ConfigError, UserError, suggest

#: the ``[contact]`` keys that are array leaves of the params pytree: points that differ
#: only in these share one ensemble.
CONTACT_LEAVES = tuple(f.name for f in dataclasses.fields(ContactParams))
TABLES = ("sweep", "grid", "base")
SWEEP_KEYS = ("name", "base")


@dataclasses.dataclass(frozen=True)
class Point:
    """One grid point: its folder name, the grid values that define it, its run."""

    name: str
    values: dict
    config: Config


@dataclasses.dataclass(frozen=True)
class Group:
    """Points run together as one ensemble (or a single point run on its own).

    Attributes:
      points: the points, in grid order; point ``i`` owns members ``slices[i]``.
      key: sha256 (12 hex digits) of the sweep's name and the points' names and member
        counts: the ensemble's folder name. A resume checks the rest (the runner the
        first point's configuration, :func:`jaxgran.sweep.execute.run_group` every
        member's contact constants), so a configuration key added to jaxgran later, with
        its default, does not orphan a sweep's checkpoint.
    """

    points: tuple
    key: str

    @property
    def slices(self) -> list[tuple[int, int]]:
        bounds = list(itertools.accumulate([0] + [p.config.members for p in self.points]))
        return list(zip(bounds[:-1], bounds[1:]))

    @property
    def members(self) -> int:
        return sum(p.config.members for p in self.points)

    def merged_config(self, sweep_name: str) -> Config:
        """The ensemble's own configuration: the first point's, with every member counted
        (and every point's packing files listed); the per-member contact constants are
        passed beside it (``member_params``)."""
        first = self.points[0].config
        files = [f for p in self.points for f in p.config.packing.files]
        return first.replace(run={"name": f"{sweep_name}/ensemble-{self.key}",
                                  "members": self.members}, packing={"files": files})


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed sweep file: its name, source and points (validated, in grid order)."""

    name: str
    source: str
    points: tuple

    def groups(self) -> list[Group]:
        """The points grouped into ensembles: same configuration up to the contact leaves
        (and the run name), in the order of their first point."""
        found: dict[str, list[Point]] = {}
        for p in self.points:
            found.setdefault(_shape_key(p.config), []).append(p)
        return [Group(points=tuple(ps), key=_digest(
            [self.name] + [f"{p.name} x {p.config.members}" for p in ps]))
                for ps in found.values()]


def load_sweep(path) -> Sweep:
    """Read and validate a sweep file; every point's configuration is built and checked.

    Raises:
      ConfigError: naming the file, the table or key, and what to change.
    """
    path = pathlib.Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"sweep file {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"sweep file {path} is a folder; give the TOML file") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path} is not UTF-8 text (byte {err.start}): save it as "
                          f"UTF-8") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path} is not valid TOML: {err}") from None
    for table in data:
        if table not in TABLES:
            raise ConfigError(f"{path}: unknown table [{table}]{suggest(table, TABLES)}; a "
                              f"sweep file has [sweep], [grid] and [base.<section>] (see "
                              f"docs/sweeps.md)")
    head = _table(path, data, "sweep")
    for key in head:
        if key not in SWEEP_KEYS:
            raise ConfigError(f"{path}: unknown key [sweep].{key}{suggest(key, SWEEP_KEYS)}; "
                              f"the keys of [sweep] are {', '.join(SWEEP_KEYS)}")
    name = head.get("name", path.stem)
    if not isinstance(name, str) or not name or "/" in name:
        raise ConfigError(f"{path}: [sweep].name = {name!r}: must be a non-empty string "
                          f"without '/'")
    base = _base(path, head.get("base"), _table(path, data, "base"))
    grid = _grid(path, _table(path, data, "grid"), base)
    points = expand_grid(path, name, base, grid)
    return Sweep(name=name, source=str(path), points=tuple(points))


def expand_grid(path, name: str, base: dict, grid: dict) -> list[Point]:
    """The outer product of ``grid`` (``{"section.key": [values]}``) on top of ``base`` (a
    configuration dict), as validated :class:`Point`s."""
    labels = _labels([key.split("+")[0] for key in grid])
    points = []
    for combination in itertools.product(*grid.values()):
        values = {}
        for key, value in zip(grid, combination):  # a linked key sets all its keys
            parts = key.split("+")
            values.update(zip(parts, value) if len(parts) > 1 else [(key, value)])
        # a linked key's points are named by its first key
        point = "__".join(f"{labels[k.split('+')[0]]}={_format(values[k.split('+')[0]])}"
                          for k in grid)
        data = json.loads(json.dumps(base))  # a deep copy of plain data
        for key, value in values.items():
            section, field = key.split(".")
            data[section][field] = value
        data["run"]["name"] = f"{name}/{point}"
        try:
            config = Config.from_dict(data, source=str(path))
        except UserError as err:
            raise ConfigError(f"{path}: point {point}: {err}") from None
        points.append(Point(name=point, values=values, config=config))
    return points


def _table(path, data, name) -> dict:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [{name}] must be a table, got {table!r}")
    return table


def _base(path, base_file, inline: dict) -> dict:
    """The base configuration dict: the base file's keys, then the inline ones."""
    data = Config().to_dict(derived=False)  # derived keys follow each point's values
    if base_file is not None:
        if not isinstance(base_file, str) or not base_file:
            raise ConfigError(f"{path}: [sweep].base = {base_file!r}: must be the path of a "
                              f"run TOML (relative to the sweep file)")
        file = pathlib.Path(base_file)
        file = file if file.is_absolute() else path.parent / file
        if not file.is_file():
            raise ConfigError(f"{path}: [sweep].base = {base_file!r}: no such file {file}; "
                              f"give the path of a run TOML relative to the sweep file")
        try:
            data = Config.from_toml(file).to_dict(derived=False)
        except UserError as err:
            raise ConfigError(f"{path}: [sweep].base {file}: {err}") from None
    for section, table in inline.items():
        if section not in data:
            raise ConfigError(f"{path}: unknown section [base.{section}]"
                              f"{suggest(section, data)}; the sections are "
                              f"{', '.join(data)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [base.{section}] must be a table of keys")
        if section == "packing" and isinstance(table.get("files"), list):
            table = dict(table, files=[f if not isinstance(f, str) or pathlib.Path(f).is_absolute()
                                       else str((path.parent / f).resolve())
                                       for f in table["files"]])
        data[section].update(table)
    try:
        Config.from_dict(data, source=str(path))
    except UserError as err:
        raise ConfigError(f"{path}: the base configuration: {err}") from None
    return data


def _grid(path, table: dict, base: dict) -> dict:
    """``{"section.key": values}`` from [grid] (quoted or dotted keys), each checked."""
    grid = {}
    for section, value in table.items():
        entries = ({f"{section}.{k}": v for k, v in value.items()} if isinstance(value, dict)
                   else {section: value})
        grid.update(entries)
    if not grid:
        raise ConfigError(f"{path}: [grid] is empty: give at least one key, e.g. "
                          f'"contact.mu" = [0.1, 0.3]')
    known = [f"{s}.{k}" for s, keys in base.items() for k in keys]
    seen = set()
    for key, values in grid.items():
        parts = key.split("+")
        for part in parts:
            if isinstance(values, dict) or part not in known:
                raise ConfigError(f"{path}: unknown key [grid].{part}{suggest(part, known)}; "
                                  f"grid keys are section.key of the run configuration "
                                  f"(`jaxgran config` lists them)")
            if part == "run.name":
                raise ConfigError(f"{path}: [grid].run.name: a point's run name is set by "
                                  f"the sweep (name/point); remove it from [grid]")
            if part in seen:
                raise ConfigError(f"{path}: [grid].{part} is given twice; give it once")
            seen.add(part)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: [grid].{key} = {values!r}: must be a non-empty list "
                              f"of values")
        if len(parts) > 1 and not all(isinstance(v, list) and len(v) == len(parts)
                                      for v in values):
            raise ConfigError(f"{path}: [grid].\"{key}\": a linked key takes a list of "
                              f"[{', '.join(parts)}] lists, one per point")
        firsts = [v[0] for v in values] if len(parts) > 1 else values
        if len({json.dumps(v) for v in firsts}) != len(firsts):
            raise ConfigError(f"{path}: [grid].{parts[0]} = {firsts!r}: lists a value twice; "
                              f"give each value once (a linked key's points are named by "
                              f"its first key)")
    return grid


def _labels(keys: list[str]) -> dict:
    """A grid key's name in point names: the key alone, or section.key where two clash."""
    short = [k.split(".")[1] for k in keys]
    return {k: s if short.count(s) == 1 else k for k, s in zip(keys, short)}


def _format(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list):
        return "-".join(_format(v) for v in value)
    text = str(value)
    return "".join(c if c.isalnum() or c in "._+-" else "-" for c in text)


def _shape_key(config: Config) -> str:
    data = config.to_dict()
    data["run"] = {k: v for k, v in data["run"].items() if k != "name"}
    data["contact"] = {k: v for k, v in data["contact"].items() if k not in CONTACT_LEAVES}
    return json.dumps(data, sort_keys=True)


def _digest(parts: list[str]) -> str:
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:12]
