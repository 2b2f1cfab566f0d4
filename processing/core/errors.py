"""Domain errors. Each names the file (when there is one) and what is wrong with it.

The faces catch :class:`BtfcapError` and show its message; anything else is a bug.
"""

from __future__ import annotations

from pathlib import Path


class BtfcapError(Exception):
    """Base of every error that is the user's input or environment, not a bug."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        super().__init__(f"{path}: {message}" if path is not None else message)


class InputError(BtfcapError, ValueError):
    """Bad input data: a file that cannot be read, a value out of range."""


class SessionError(BtfcapError, ValueError):
    """A session folder, manifest or journal that is malformed or inconsistent."""


class Cancelled(BtfcapError):
    """Long work stopped because the user asked it to."""


class UsageError(BtfcapError, ValueError):
    """A command-line argument out of its range or of the wrong kind (the faces exit 2)."""
