"""What every page has: the app state, a heading with what to do next, and a message banner."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtGui import QFont
from PySide6.QtWidgets import QHBoxLayout, QLabel, QVBoxLayout, QWidget

from app.gui import theme
from app.gui.workers import run_worker
from app.models.app_state import AppEvent, AppState


class Relay(QObject):
    """Carries an app-state event to the GUI thread (events may come from worker threads)."""

    fired = Signal(object)


class Banner(QLabel):
    """A one-line message: info, success, warning or error, coloured by the theme."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setWordWrap(True)
        self.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.hide()
        self.kind = ""

    def restyle(self) -> None:
        """Re-colour for the current theme (called when the palette changes)."""
        if self.kind:
            self.show_message(self.text(), self.kind)

    def show_message(self, text: str, kind: str = "info") -> None:
        c = theme.colors()
        col = {"info": c["highlight"], "ok": c["good"], "warn": c["warn"], "error": c["bad"]}[kind]
        self.kind = kind
        self.setStyleSheet(
            f"QLabel {{ border: 1px solid {col.name()}; border-left: 6px solid {col.name()};"
            f" padding: 6px 10px; border-radius: 3px; color: {c['text'].name()}; }}"
        )
        self.setText(text)
        self.setVisible(bool(text))


class Page(QWidget):
    """A workflow page. ``title`` names it in the sidebar; ``hint`` says what to do next."""

    title = "Page"

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.state = state
        self._unsubscribe: list[Callable[[], None]] = []
        outer = QVBoxLayout(self)
        outer.setContentsMargins(16, 12, 16, 12)
        outer.setSpacing(8)
        head = QHBoxLayout()
        self.heading = QLabel(self.title)
        f = QFont(self.font())
        f.setPointSizeF(f.pointSizeF() * 1.6)
        f.setBold(True)
        self.heading.setFont(f)
        head.addWidget(self.heading)
        head.addStretch(1)
        outer.addLayout(head)
        self.hint = QLabel("")
        self.hint.setWordWrap(True)
        f2 = QFont(self.font())
        f2.setPointSizeF(f2.pointSizeF() * 1.1)
        self.hint.setFont(f2)
        outer.addWidget(self.hint)
        self.banner = Banner()
        outer.addWidget(self.banner)
        self.body = QVBoxLayout()
        outer.addLayout(self.body, 1)
        unsubs = self._unsubscribe
        self.destroyed.connect(lambda *_: [u() for u in list(unsubs)])

    def listen(self, event: AppEvent, slot: Callable[[Any], None]) -> None:
        """Subscribe to an app-state event for the page's lifetime; ``slot`` runs on the GUI
        thread whichever thread emitted the event."""
        relay = Relay(self)
        relay.fired.connect(slot)
        self._unsubscribe.append(self.state.events.subscribe(event, relay.fired.emit))

    def _disconnect_all(self, *_: Any) -> None:
        for u in self._unsubscribe:
            u()
        self._unsubscribe.clear()

    def closeEvent(self, e) -> None:  # noqa: N802
        self._disconnect_all()
        super().closeEvent(e)

    def set_hint(self, text: str) -> None:
        self.hint.setText(text)

    def error(self, text: str) -> None:
        self.banner.show_message(text, "error")

    def info(self, text: str, kind: str = "info") -> None:
        self.banner.show_message(text, kind)

    def work(self, fn, *args, on_result=None, busy: str = "", **kw):
        """Run ``fn`` on a worker; errors go to the banner."""
        if busy:
            self.info(busy)
        return run_worker(fn, *args, on_result=on_result, on_error=self.error, **kw)

    def on_show(self) -> None:
        """Called when the sidebar switches to this page."""
