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
import re
from pathlib import Path
from typing import Any

from processing.core.errors import SessionError

MAX_NAME_BYTES = 200
MAX_SESSION_ID_CHARS = 128
_SESSION_ID = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")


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


def check_session_id(value: Any, path: Path | None = None) -> str:
    """A session id: one plain file-name component, as exports are named after it.

    btfcap makes ids as uuid4 hex; a hand-edited one may use ASCII letters, digits, ``-``,
    ``_`` and ``.``, must not start with ``.`` and is at most :data:`MAX_SESSION_ID_CHARS`
    characters long, so ``export/<id>.btfstats.npz`` always stays in ``export/``.

    Raises
    ------
    SessionError
        Naming ``path`` and what is wrong with the id.
    """
    if not isinstance(value, str) or not value:
        raise SessionError(f"id must be a non-empty string, got {value!r}", path)
    if len(value) > MAX_SESSION_ID_CHARS:
        raise SessionError(
            f"id {value[:40]!r}... is longer than {MAX_SESSION_ID_CHARS} characters", path
        )
    if not _SESSION_ID.fullmatch(value):
        raise SessionError(
            f"id {value!r} must be a plain name (ASCII letters, digits, '-', '_' and '.', "
            "not starting with '.'; no path separators or control characters)",
            path,
        )
    return value


def is_number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
