"""Review, Process, Preview and Export: the pages that part 2 of the application fills.

Until then each says plainly what it will do and what to use meanwhile (the command line).
"""

from __future__ import annotations

from PySide6.QtWidgets import QLabel, QWidget

from app.gui.pages.base import Page
from app.models.app_state import AppState

_TEXT = {
    "Review": (
        "A table of the shots (time, flash direction per ring, power, flags) with the photo"
        " beside it, reject or restore a shot, a slice browser and the average BRDF.",
        "Meanwhile: delete a bad shot on the Capture page; its file stays in the session.",
    ),
    "Process": (
        "Calibrate, process and reconstruct with a progress bar per stage, a log, cancel and"
        " resume.",
        "Meanwhile: btfcap process SESSION, then btfcap reconstruct SESSION.",
    ),
    "Preview": (
        "Pick the light and view directions on two hemispheres and see the reconstructed slice"
        " beside the nearest measured one, and the BTF rendered on a sphere and a cloth.",
        "Meanwhile: btfcap reconstruct SESSION writes every slice.",
    ),
    "Export": (
        "One click writes the exr BTF, the compact stats BTF, preview renders and a report.html.",
        "Meanwhile: btfcap export SESSION --format exr|ubo2003|stats [--out PATH].",
    ),
}


class LaterPage(Page):
    """A workflow step whose page arrives with part 2 of the application."""

    def __init__(self, title: str, state: AppState, parent: QWidget | None = None) -> None:
        self.title = title
        super().__init__(state, parent)
        what, meanwhile = _TEXT[title]
        self.set_hint("This page arrives with part 2 of the application.")
        body = QLabel(f"<p><b>What it will do:</b> {what}</p><p>{meanwhile}</p>")
        body.setWordWrap(True)
        self.body.addWidget(body)
        self.body.addStretch(1)
