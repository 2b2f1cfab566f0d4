"""Qt-free progress reporting shared by the command line and the GUI.

Long work takes an optional ``progress`` callback and calls it with :class:`Progress` snapshots;
it checks an optional :class:`CancelToken` between units of work. The CLI draws a bar on the
terminal, the GUI forwards the snapshots to a progress bar through a signal.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from processing.core.errors import Cancelled


@dataclass(frozen=True)
class Progress:
    """One snapshot of long work: ``done`` of ``total`` units of ``stage``."""

    stage: str
    done: int
    total: int | None = None
    message: str = ""

    @property
    def fraction(self) -> float | None:
        if not self.total:
            return None
        return min(1.0, self.done / self.total)


ProgressCallback = Callable[[Progress], None]


def no_progress(_: Progress) -> None:
    """The default callback: report nothing."""


class CancelToken:
    """A flag that a face sets and long work polls between units of work."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def raise_if_cancelled(self) -> None:
        if self._event.is_set():
            raise Cancelled("cancelled by the user")
