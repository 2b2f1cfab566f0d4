"""Plain JSON as a session's files hold it, and the plain file names they refer to.

The manifest and every journal line are strict JSON (no NaN or Infinity, which other readers
refuse), and every file name they carry is a plain name inside its folder: these checks are the
session store's, shared by the manifest, the journal replay and the reconciliation.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from pathlib import Path
from typing import Any

from processing.core.errors import SessionError

MAX_NAME_BYTES = 200


def now_iso() -> str:
    """The current UTC time, ISO 8601 with milliseconds (the journal's ``"t"``)."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-standard JSON constant {name}")


def loads_strict(text: str | bytes) -> Any:
    """json.loads that refuses NaN/Infinity; every failure becomes ValueError."""
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except RecursionError as exc:
        raise ValueError("JSON nested too deeply") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(str(exc)) from exc


def dumps_plain(obj: Any, *, where: str, path: Path | None = None) -> str:
    """``obj`` as one line of strict JSON; SessionError naming ``where`` when it is not JSON."""
    try:
        return json.dumps(obj, allow_nan=False, ensure_ascii=False, separators=(",", ":"))
    except (TypeError, ValueError, RecursionError) as exc:
        raise SessionError(f"{where} is not plain JSON data: {exc}", path) from exc


def check_file_name(name: Any, what: str, path: Path | None = None) -> str:
    """A plain file name: no separators, not hidden, not '.'/'..', no NUL, not too long."""
    if not isinstance(name, str) or not name:
        raise SessionError(f"{what} must be a non-empty string, got {name!r}", path)
    if "/" in name or "\\" in name or "\x00" in name:
        raise SessionError(f"{what} {name!r} contains a path separator or NUL", path)
    if name in (".", "..") or name.startswith("."):
        raise SessionError(f"{what} {name!r} is hidden or escapes the session folder", path)
    if os.path.isabs(name):
        raise SessionError(f"{what} {name!r} is an absolute path", path)
    if len(name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        raise SessionError(f"{what} {name[:40]!r}... is longer than {MAX_NAME_BYTES} bytes", path)
    return name


def is_number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
