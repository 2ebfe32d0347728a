"""The errors a user can fix, and the small checks that raise them.

:class:`UserError` is the base of every error caused by what a user wrote (a TOML value, a
packing file, a results folder): its message is one line that names the key or the file
and says what to change. The ``jaxgran`` command prints it as ``jaxgran <cmd>: error: ...``
with exit code 2 and no traceback (``jaxgran --debug`` re-raises it). Anything else that
escapes is a bug and keeps its traceback.

Both concrete types are also ``ValueError``s, so ``except ValueError`` callers keep working.
"""

from __future__ import annotations

import difflib
import math


class UserError(Exception):
    """An input that cannot be used; the message names it and what to change."""


class ConfigError(UserError, ValueError):
    """A configuration that cannot be run; the message names the key and what to change."""


class InputError(UserError, ValueError):
    """A file that cannot be used (packing, results folder); the message names the file."""


def check(ok: bool, key: str, value, requirement: str) -> None:
    """Raise ``ConfigError("key = value: requirement")`` unless ``ok``."""
    if not ok:
        quoted = isinstance(value, str) and _looks_numeric(value)
        raise ConfigError(f"{key} = {value!r}: {requirement}"
                          + (" (write the number without quotes)" if quoted else ""))


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def is_real(value) -> bool:
    """A finite int or float (not a bool, not a string)."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def suggest(key, options) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``options``, or nothing."""
    close = difflib.get_close_matches(key, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
