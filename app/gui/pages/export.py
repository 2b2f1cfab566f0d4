"""Export: one click writes the default bundle (exr BTF, stats BTF, preview renders, report.html)
into the session's export/ or a chosen folder, with a progress bar, then offers to open the
folder. Every single format can be chosen too. The work is
:func:`processing.outputs.export.export_format` on a worker thread."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from PySide6.QtCore import QUrl, Signal
from PySide6.QtGui import QDesktopServices
from PySide6.QtWidgets import (
    QComboBox,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QProgressBar,
    QPushButton,
    QWidget,
)

from app.gui.pages.base import Page
from app.models.app_state import AppEvent, AppState
from processing.core.progress import Progress
from processing.outputs.export_report import format_bytes

_FORMATS = (
    ("bundle", "Bundle: exr BTF + stats BTF + previews + report.html"),
    ("exr", "exr: half-float OpenEXR slices + btf.json"),
    ("ubo2003", "ubo2003: sRGB JPEG zip (Bonn layout)"),
    ("stats", "stats: compact statistical BTF"),
)


def compare_sizes(ratio: float) -> str:
    """How the stats BTF compares with the full BTF, in words."""
    if ratio >= 1.0:
        return f"{ratio:.1f}× smaller"
    return f"{1 / ratio:.1f}× larger than this sparse full BTF"


class ExportPage(Page):
    """The Export step. ``exported(result)`` when the files are written."""

    title = "Export"
    exported = Signal(object)

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        self.worker: Any = None
        self.last_out: Path | None = None
        self.set_hint("One click writes everything a user takes away.")
        row = QHBoxLayout()
        self.format_box = QComboBox()
        for key, label in _FORMATS:
            self.format_box.addItem(label, key)
        self.sampling_box = QComboBox()
        self.sampling_box.addItems(["bonn81", "paper13"])
        row.addWidget(QLabel("Format"))
        row.addWidget(self.format_box, 2)
        row.addWidget(QLabel("Sampling"))
        row.addWidget(self.sampling_box)
        self.body.addLayout(row)
        row2 = QHBoxLayout()
        self.out_edit = QLineEdit()
        self.out_edit.setPlaceholderText("default: the session's export/ folder")
        self.choose_button = QPushButton("Choose…")
        row2.addWidget(QLabel("Into"))
        row2.addWidget(self.out_edit, 1)
        row2.addWidget(self.choose_button)
        self.body.addLayout(row2)
        row3 = QHBoxLayout()
        self.export_button = QPushButton("Export")
        self.export_button.setDefault(True)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.open_button = QPushButton("Open the folder")
        self.open_button.setVisible(False)
        row3.addWidget(self.export_button)
        row3.addWidget(self.cancel_button)
        row3.addWidget(self.open_button)
        row3.addStretch(1)
        self.body.addLayout(row3)
        self.bar = QProgressBar()
        self.bar.setRange(0, 1)
        self.bar.setValue(0)
        self.stage_label = QLabel("")
        self.body.addWidget(self.bar)
        self.body.addWidget(self.stage_label)
        self.result_label = QLabel("")
        self.result_label.setWordWrap(True)
        self.body.addWidget(self.result_label)
        self.body.addStretch(1)
        self.export_button.clicked.connect(self.export)
        self.cancel_button.clicked.connect(self.cancel)
        self.choose_button.clicked.connect(self.choose)
        self.open_button.clicked.connect(self.open_folder)
        self.out_edit.textChanged.connect(lambda _t: self.on_show())
        self.listen(AppEvent.SESSION, lambda _s: self.on_show())
        self.on_show()

    @property
    def running(self) -> bool:
        return self.worker is not None and self.worker.is_running

    def on_show(self) -> None:
        s = self.state.session
        self.export_button.setEnabled(s is not None and not self.running)
        if s is None:
            self.set_hint("Open a session first (Setup page).")
        else:
            self.set_hint(f"Writes into {self.out_path() or s.export_dir} — process the session "
                          "first; a reconstruction in derived/btf is reused.")  # fmt: skip

    def out_path(self) -> Path | None:
        text = self.out_edit.text().strip()
        return Path(text) if text else None

    def choose(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Export into")
        if path:
            self.out_edit.setText(path)
            self.on_show()

    def export(self) -> None:
        from app.gui.workers import run_worker
        from processing.outputs.export import default_output, export_format, stats_path
        from processing.store.outputs import check_output
        from processing.store.session import Session

        s = self.state.session
        if s is None or self.running:
            return
        fmt = self.format_box.currentData()
        out = self.out_path()
        if out is not None and fmt in ("ubo2003", "stats"):
            out = (out / "btf_ubo2003.zip") if fmt == "ubo2003" else stats_path(s, out)
        elif out is not None and fmt == "exr":
            out = out / "btf"
        sampling = self.sampling_box.currentText()
        self.export_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        self.open_button.setVisible(False)
        self.result_label.setText("")
        self.banner.hide()
        self.bar.setRange(0, 0)
        self.stage_label.setText("starting…")
        path = s.path

        def job(progress=None, cancel=None):
            # its own read-only view of the session: no lock, nothing shared with the GUI thread
            with Session.open(path, readonly=True) as ro:
                # never onto a session's photos, manifest or journal, a device or a foreign
                # file; an earlier export of ours at the chosen place is replaced
                check_output(
                    out if out is not None else default_output(ro, fmt),
                    kind="folder" if fmt in ("exr", "bundle") else "file",
                    force=True, default_place=out is None,
                )  # fmt: skip
                return export_format(ro, fmt, out, lights=sampling, views=sampling,
                                     progress=progress, cancel=cancel)  # fmt: skip

        self.worker = run_worker(
            job,
            on_result=self._done,
            on_error=self._failed,
            on_progress=self._progress,
            on_finished=self._ended,
        )

    def cancel(self) -> None:
        if self.running:
            self.worker.cancel()
            self.stage_label.setText("cancelling…")

    def _progress(self, p: Progress) -> None:
        if p.total:
            self.bar.setRange(0, int(p.total))
            self.bar.setValue(int(p.done))
        self.stage_label.setText(
            f"{p.stage}: {p.done}/{p.total}" if p.total else f"{p.stage}: {p.message}"
        )

    def _done(self, result: dict) -> None:
        out = Path(result["out"])
        self.last_out = out if out.is_dir() else out.parent
        self.bar.setRange(0, 1)
        self.bar.setValue(1)
        if result["format"] == "bundle":
            sz = result["sizes"]
            text = (
                f"Bundle written to {out}: full BTF {format_bytes(sz['exr_bytes'])}, stats BTF "
                f"{format_bytes(sz['stats_bytes'])} ({compare_sizes(sz['ratio'])}), previews and "
                "report.html."
            )
        else:
            text = f"{result['format']} written to {out} ({format_bytes(result['bytes'])})."
        self.result_label.setText(text)
        self.info(text + " Open the folder?", "ok")
        self.open_button.setVisible(True)
        self.exported.emit(result)

    def _failed(self, message: str) -> None:
        self.error(message)

    def _ended(self) -> None:
        self.cancel_button.setEnabled(False)
        self.export_button.setEnabled(self.state.session is not None)
        if self.bar.maximum() == 0:
            self.bar.setRange(0, 1)
            self.bar.setValue(0)
        if self.worker is not None and self.worker.cancel_token.cancelled:
            self.stage_label.setText("cancelled: the files written so far are kept")

    def open_folder(self) -> bool:
        """Open the export folder in the desktop's file manager (tests replace this)."""
        if self.last_out is None:
            return False
        if os.environ.get("QT_QPA_PLATFORM") == "offscreen":
            return False
        return QDesktopServices.openUrl(QUrl.fromLocalFile(str(self.last_out)))
