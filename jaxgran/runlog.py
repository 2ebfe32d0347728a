"""``DIR/run.log``: what the terminal showed during a ``jaxgran run``, and the configuration.

The log is appended to, one block per start of the command (a resume adds a block), so a
run that took several sittings keeps one history. Each block opens with the time, the
command line, the jaxgran version and every parameter of the run as TOML (reduced units:
length = small-disk diameter, mass = disk mass), then holds the lines the command wrote to
stdout and stderr. A progress line that a terminal redraws in place goes into the log at
most once every ``redraw_every`` seconds; every finished line goes in as written. An error
that ends the command is the block's last line.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import pathlib
import sys
import time

REDRAW = "\r\033[K"
CONFIG_END = "# end of the configuration"  # the line after a block's TOML


def toml_text(sections: dict) -> str:
    """``{section: {key: value}}`` as TOML (keys whose value is None are left out: TOML has
    no null, and None means the key's default)."""
    lines = []
    for name, values in sections.items():
        lines.append(f"[{name}]")
        for key, value in values.items():
            if value is not None:
                lines.append(f"{key} = {json.dumps(value)}")
        lines.append("")
    return "\n".join(lines)


class _Tee:
    """A text stream that writes to ``terminal`` and, finished lines only, to ``log``."""

    def __init__(self, terminal, log, redraw_every: float):
        self.terminal, self.log, self.redraw_every = terminal, log, redraw_every
        self._pending, self._logged_at = "", 0.0

    def write(self, text: str) -> int:
        self.terminal.write(text)
        if text.startswith(REDRAW):
            text = text[len(REDRAW):]
            if not text.endswith("\n"):  # a line redrawn in place: log it now and then
                if time.time() - self._logged_at >= self.redraw_every:
                    self.log.write(text + "\n")
                    self._logged_at = time.time()
                return len(text)
        self.log.write(text)
        return len(text)

    def flush(self) -> None:
        self.terminal.flush()
        self.log.flush()

    def isatty(self) -> bool:
        return bool(getattr(self.terminal, "isatty", lambda: False)())

    def __getattr__(self, name):
        return getattr(self.terminal, name)


@contextlib.contextmanager
def run_log(out, config, argv, *, redraw_every: float = 60.0):
    """Tee ``sys.stdout`` and ``sys.stderr`` into ``out/run.log`` for the block.

    Args:
      out: the run's output folder (created if missing).
      config: the run's :class:`~jaxgran.config.Config` (written at the top).
      argv: the command line, as the user typed it.
      redraw_every: seconds between logged copies of a line redrawn in place.
    """
    from jaxgran import __version__

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "run.log", "a", encoding="utf-8") as log:
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        log.write(f"=== {now}: {' '.join(argv)} (jaxgran {__version__})\n"
                  "# the configuration (reduced units: length = small-disk diameter, "
                  "mass = disk mass)\n" + toml_text(config.to_dict()) + "\n" + CONFIG_END + "\n")
        log.flush()
        stdout, stderr = sys.stdout, sys.stderr
        sys.stdout = _Tee(stdout, log, redraw_every)
        sys.stderr = _Tee(stderr, log, redraw_every)
        try:
            yield
        except BaseException as err:  # the error the command ends with, as the user sees it
            message = " ".join(str(err).split()) or type(err).__name__
            log.write(f"stopped: {type(err).__name__}: {message}\n")
            raise
        finally:
            sys.stdout, sys.stderr = stdout, stderr
            log.flush()
