"""The inputs of a run, fingerprinted: :func:`input_digest` records the sha256 of the
effective configuration and of every packing file in the results header, and
:func:`resume_mismatch` names what changed when a resume's inputs differ, so that such a
resume is refused rather than continuing a different run."""

from __future__ import annotations

import hashlib
import json

from jaxgran.errors import ConfigError, InputError

#: Keys a resumed run may change: they change no number the run computes.
RESUMABLE = (("protocol", "n_cycles"), ("relax", "allow_large_overlaps"),
             ("output", "dump_every"), ("run", "devices"))


def input_digest(config) -> dict:
    """sha256 of the effective configuration (every key but :data:`RESUMABLE`) and of the
    contents of every ``[packing].files`` entry, as recorded in the results header."""
    return dict(config_sha256=_sha256(json.dumps(_resumable_view(config.to_dict()),
                                                 sort_keys=True).encode()),
                files=[dict(path=str(f), sha256=_file_sha256(f)) for f in config.packing.files])


def resume_mismatch(header: dict, config) -> str | None:
    """What differs between the run recorded in ``header`` and ``config``, or None.

    Names the changed keys (``[contact].mu 0.1 -> 0.3``) or the packing file whose
    contents changed. A header without a digest (an older jaxgran) is compared by keys.
    """
    from jaxgran.config import Config
    from jaxgran.results import recorded_config

    try:
        before = Config.from_dict(recorded_config(header)).to_dict()  # defaults filled in
    except ConfigError as err:
        return f"its configuration is not valid in this jaxgran ({err})"
    changed = [f"[{s}].{k} {before[s].get(k)!r} -> {v!r}"
               for s, keys in _resumable_view(config.to_dict()).items()
               for k, v in keys.items() if before[s].get(k) != v]
    if changed:
        return "changed " + ", ".join(changed)
    recorded = header.get("inputs", {}).get("files", [])
    for entry, now in zip(recorded, config.packing.files):
        if entry.get("sha256") != _file_sha256(now):
            return (f"the contents of packing file {now} changed since the run started "
                    f"(sha256 {entry.get('sha256', '?')[:12]}... then, "
                    f"{_file_sha256(now)[:12]}... now)")
    return None


def _resumable_view(data: dict) -> dict:
    return {s: {k: v for k, v in keys.items() if (s, k) not in RESUMABLE}
            for s, keys in data.items()}


def _file_sha256(path) -> str:
    try:
        with open(path, "rb") as handle:
            return hashlib.file_digest(handle, "sha256").hexdigest()
    except OSError as err:
        raise InputError(f"{path}: cannot be read ({err.strerror}); [packing].files must "
                         f"name readable files") from None


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
