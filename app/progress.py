"""The terminal face of :mod:`processing.core.progress`: a progress bar on stderr."""

from __future__ import annotations

import sys
import time
from typing import TextIO

from processing.core.progress import Progress


class TerminalProgress:
    """A callback that draws ``stage [#####.....] done/total`` on a terminal.

    On a terminal the bar is redrawn in place at most 10 times a second; elsewhere (a log, CI) a
    line is printed at each tenth of the work so logs stay short.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30) -> None:
        self.stream = stream or sys.stderr
        self.width = width
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_draw = 0.0
        self._last_decile: dict[str, int] = {}
        self._open_stage: str | None = None

    def __call__(self, p: Progress) -> None:
        frac = p.fraction
        if self._tty:
            now = time.monotonic()
            final = p.total is not None and p.done >= p.total
            if not final and now - self._last_draw < 0.1 and p.stage == self._open_stage:
                return
            self._last_draw = now
            self.stream.write("\r\x1b[2K" + self._line(p, frac))
            self._open_stage = p.stage
            if final:
                self.stream.write("\n")
                self._open_stage = None
            self.stream.flush()
        else:
            decile = -1 if frac is None else int(frac * 10)
            if self._last_decile.get(p.stage) == decile:
                return
            self._last_decile[p.stage] = decile
            self.stream.write(self._line(p, frac) + "\n")
            self.stream.flush()

    def _line(self, p: Progress, frac: float | None) -> str:
        if frac is None:
            bar = f"{p.done}"
        else:
            filled = int(round(frac * self.width))
            bar = f"[{'#' * filled}{'.' * (self.width - filled)}] {p.done}/{p.total}"
        msg = f"  {p.message}" if p.message else ""
        return f"{p.stage:<14} {bar}{msg}"

    def close(self) -> None:
        if self._tty and self._open_stage is not None:
            self.stream.write("\n")
            self.stream.flush()
            self._open_stage = None
