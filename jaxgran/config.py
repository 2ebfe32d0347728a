"""Run configuration: one frozen dataclass per TOML section, validated before any work.

A run is described by a TOML file with the sections ``[run]``, ``[packing]``, ``[contact]``,
``[protocol]``, ``[relax]`` and ``[output]`` (:mod:`jaxgran.config_sections`), and those of
the memory protocols (:mod:`jaxgran.config_memory`: ``[perturbation]``, ``[readout]``);
every key is optional and documented in ``docs/config.md`` (and in the sections'
attribute lists). An unknown
section or key, or an invalid value, raises :class:`ConfigError` naming it, before
anything is computed.

Reduced units throughout: length = small-disk diameter, mass = disk mass, time =
sqrt(mass / k_n') for the Hooke law. Pressures are the 2D mean normal stress
(sigma_xx + sigma_yy) / 2, a force per length.

Example::

    cfg = Config.from_toml("experiments/quick.toml")
    cfg = cfg.replace(protocol={"n_cycles": 3})
"""

from __future__ import annotations

import dataclasses
import pathlib
import tomllib
from typing import Any

from jaxgran.config_memory import MEMORY_SECTIONS, PerturbationSection, ReadoutSection
from jaxgran.config_sections import (DEFAULT_DT, ContactSection, OutputSection,
                                     PackingSection, ProtocolSection, RelaxSection,
                                     RunSection)
from jaxgran.errors import ConfigError, check, is_int, suggest


_SECTIONS = {"run": RunSection, "packing": PackingSection, "contact": ContactSection,
             "protocol": ProtocolSection, "relax": RelaxSection, "output": OutputSection,
             **MEMORY_SECTIONS}


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole run. Build it with :meth:`from_toml` or :meth:`from_dict`."""

    run: RunSection = RunSection()
    packing: PackingSection = PackingSection()
    contact: ContactSection = ContactSection()
    protocol: ProtocolSection = ProtocolSection()
    relax: RelaxSection = RelaxSection()
    output: OutputSection = OutputSection()
    perturbation: PerturbationSection = PerturbationSection()
    readout: ReadoutSection = ReadoutSection()
    source: str | None = dataclasses.field(default=None, compare=False)
    # keys filled in from other sections' values ("relax.dt" from the normal law), which
    # replace() fills in anew
    defaulted: tuple = dataclasses.field(default=(), compare=False)

    def __post_init__(self):
        for name in _SECTIONS:
            getattr(self, name).validate()
        if self.relax.dt is None:
            object.__setattr__(self, "relax", dataclasses.replace(
                self.relax, dt=DEFAULT_DT[self.contact.normal]))
            object.__setattr__(self, "defaulted", ("relax.dt",))
        elif is_int(self.relax.dt):
            object.__setattr__(self, "relax", dataclasses.replace(
                self.relax, dt=float(self.relax.dt)))
        check(not (self.readout.enabled and self.output.dump_every), "[output].dump_every",
              self.output.dump_every, "is written by training runs; a readout run "
              "([readout].after_cycles) writes no trajectory dump: set it to 0")

    @classmethod
    def from_dict(cls, data: dict, *, source: str | None = None) -> "Config":
        if not isinstance(data, dict):
            raise ConfigError(f"a configuration is a table of sections, got {type(data)}")
        sections = {}
        for name, table in data.items():
            if name not in _SECTIONS:
                raise ConfigError(f"unknown section [{name}]{suggest(name, _SECTIONS)}; "
                                  f"the sections are {', '.join(f'[{s}]' for s in _SECTIONS)}")
            if not isinstance(table, dict):
                raise ConfigError(f"[{name}] must be a table of keys, got {table!r}")
            sections[name] = _build(name, table)
        return cls(**sections, source=source)

    @classmethod
    def from_toml(cls, path) -> "Config":
        path = pathlib.Path(path)
        if path.is_dir():
            raise ConfigError(f"configuration file {path} is a folder; give the TOML file")
        try:
            data = tomllib.loads(path.read_bytes().decode("utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"configuration file {path} does not exist") from None
        except PermissionError:
            raise ConfigError(f"configuration file {path} cannot be read (permission "
                              f"denied)") from None
        except UnicodeDecodeError as err:
            raise ConfigError(f"{path} is not UTF-8 text (byte {err.start}): a TOML file "
                              f"is UTF-8; save it as such") from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{path} is not valid TOML: {err}") from None
        packing = data.get("packing")
        files = packing.get("files") if isinstance(packing, dict) else None
        if isinstance(files, list) and all(isinstance(f, str) for f in files):
            packing["files"] = [f if pathlib.Path(f).is_absolute() else
                                str((path.parent / f).resolve()) for f in files]
        return cls.from_dict(data, source=str(path))

    def to_dict(self, *, derived: bool = True) -> dict:
        """Every parameter, section by section (what the results file records).

        ``derived=False`` leaves out the keys filled in from other sections (``defaulted``),
        so that a configuration built from the dict with other values fills them in anew.
        """
        data = {name: _plain(dataclasses.asdict(getattr(self, name))) for name in _SECTIONS}
        if not derived:
            for key in self.defaulted:
                name, field = key.split(".")
                del data[name][field]
        return data

    def replace(self, **sections) -> "Config":
        """A copy with some keys changed: ``cfg.replace(protocol={"n_cycles": 3})``."""
        data = self.to_dict(derived=False)  # the derived keys follow the new values
        for name, changes in sections.items():
            if name not in _SECTIONS:
                raise ConfigError(f"unknown section [{name}]{suggest(name, _SECTIONS)}")
            data[name].update(changes)
        return Config.from_dict(data, source=self.source)

    @property
    def members(self) -> int:
        return len(self.packing.files) if self.packing.files else self.run.members


def _build(name: str, table: dict):
    cls = _SECTIONS[name]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(f"unknown key [{name}].{key}{suggest(key, fields)}; the keys of "
                              f"[{name}] are {', '.join(fields)} (see docs/config.md)")
        default = fields[key].default
        if isinstance(default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"[{name}].{key} = {value!r}: must be a list")
            value = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"[{name}].{key} = {value!r}: must be true or false")
        elif isinstance(default, float) and is_int(value):
            value = float(value)
        elif isinstance(default, int) and isinstance(value, float) and value.is_integer():
            value = int(value)
        values[key] = value
    return cls(**values)


def _plain(value: Any):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value
