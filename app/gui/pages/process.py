"""Process: calibrate, process and reconstruct, a progress bar per stage, a log, cancel and resume
(run again: what is done is skipped). A view of :class:`app.models.process.ProcessModel`; the
work runs on a worker thread, so the window stays responsive."""

from __future__ import annotations

import datetime as _dt
from typing import Any

from PySide6.QtCore import Signal
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QGridLayout,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QProgressBar,
    QPushButton,
    QWidget,
)

from app.gui.pages.base import Page
from app.models.app_state import AppEvent, AppState
from app.models.process import STAGES, ProcessModel, stage_of
from processing.core.errors import InputError
from processing.core.progress import Progress

_TITLES = {"calibrate": "1  Calibrate the camera", "process": "2  Process the shots",
           "reconstruct": "3  Reconstruct the BTF"}  # fmt: skip


class ProcessPage(Page):
    """The Process step. ``finished(results)`` when a run ends (a list of StageResult)."""

    title = "Process"
    finished = Signal(object)
    log_line = Signal(str)

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        self.worker: Any = None
        self.model: ProcessModel | None = None
        self.set_hint("Run the three stages; cancel at any time and run again to resume.")
        opts = QHBoxLayout()
        self.sampling_box = QComboBox()
        self.sampling_box.addItems(["bonn81", "paper13"])
        self.sampling_box.setToolTip("Output directions of the reconstruction: bonn81 (81 × 81 "
                                     "slices) or paper13 (13 × 13, a quick look)")  # fmt: skip
        self.size_box = QComboBox()
        self.size_box.addItems(["512", "256", "128", "64", "32"])
        self.size_box.setToolTip("Slice size in texels")
        self.recalibrate = QCheckBox("Recalibrate even if calibrated")
        opts.addWidget(QLabel("Output sampling"))
        opts.addWidget(self.sampling_box)
        opts.addWidget(QLabel("Slice size"))
        opts.addWidget(self.size_box)
        opts.addWidget(self.recalibrate)
        opts.addStretch(1)
        self.body.addLayout(opts)
        grid = QGridLayout()
        self.bars: dict[str, QProgressBar] = {}
        self.status: dict[str, QLabel] = {}
        self.checks: dict[str, QCheckBox] = {}
        for i, st in enumerate(STAGES):
            cb = QCheckBox(_TITLES[st])
            cb.setChecked(True)
            bar = QProgressBar()
            bar.setRange(0, 1)
            bar.setValue(0)
            lab = QLabel("")
            grid.addWidget(cb, i, 0)
            grid.addWidget(bar, i, 1)
            grid.addWidget(lab, i, 2)
            self.checks[st], self.bars[st], self.status[st] = cb, bar, lab
        grid.setColumnStretch(1, 1)
        grid.setColumnStretch(2, 1)
        self.body.addLayout(grid)
        buttons = QHBoxLayout()
        self.run_button = QPushButton("Run")
        self.run_button.setDefault(True)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        buttons.addWidget(self.run_button)
        buttons.addWidget(self.cancel_button)
        buttons.addStretch(1)
        self.body.addLayout(buttons)
        self.log = QPlainTextEdit()
        self.log.setReadOnly(True)
        self.log.setPlaceholderText("The log of each run appears here.")
        self.body.addWidget(self.log, 1)
        self.run_button.clicked.connect(self.run)
        self.cancel_button.clicked.connect(self.cancel)
        self.log_line.connect(self._append)
        self.listen(AppEvent.SESSION, lambda _s: self.show_state())
        self.show_state()

    @property
    def running(self) -> bool:
        return self.worker is not None and self.worker.is_running

    def on_show(self) -> None:
        if not self.running:
            self.show_state()

    def show_state(self) -> None:
        s = self.state.session
        if s is None:
            self.set_hint("Open a session first (Setup page).")
            self.run_button.setEnabled(False)
            return
        self.run_button.setEnabled(not self.running)
        model = ProcessModel(s)
        try:
            size = model.processed_size()
        except InputError as exc:  # derived/ is made again by the process stage
            size = None
            self.info(str(exc), "warn")
        if size is not None and self.size_box.findText(str(size)) < 0:
            self.size_box.addItem(str(size))
        if size is not None:
            self.size_box.setCurrentText(str(size))  # keep what was processed: no full rerun
        st = model.state()
        for k, v in st.items():
            self.status[k].setText(v)
            self.bars[k].setRange(0, 1)
            self.bars[k].setValue(1 if v == "done" else 0)
        self.set_hint("Run the three stages; cancel at any time and run again to resume.")

    def closeEvent(self, e) -> None:  # noqa: N802
        # the run stops at its next unit of work; what is done stays done
        if self.running:
            self.worker.cancel()
        super().closeEvent(e)

    def _append(self, text: str) -> None:
        stamp = _dt.datetime.now().strftime("%H:%M:%S")
        self.log.appendPlainText(f"{stamp}  {text}")

    def run(self) -> None:
        s = self.state.session
        if s is None or self.running:
            return
        stages = tuple(st for st in STAGES if self.checks[st].isChecked())
        if not stages:
            self.info("Tick at least one stage.", "warn")
            return
        model = ProcessModel(s, self.sampling_box.currentText(), int(self.size_box.currentText()))
        self.model = model
        for st in stages:
            self.bars[st].setRange(0, 0)  # busy until the first progress
            self.status[st].setText("waiting")
        self.run_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        self.banner.hide()
        self._append(f"run: {', '.join(stages)}")
        from app.gui.workers import run_worker

        self.worker = run_worker(
            model.run,
            stages,
            recalibrate=self.recalibrate.isChecked(),
            log=self.log_line.emit,
            on_result=self._done,
            on_error=self._failed,
            on_progress=self._progress,
            on_finished=self._ended,
        )

    def cancel(self) -> None:
        if self.running:
            self.worker.cancel()
            self._append("cancel requested: stopping after the current item")
            self.cancel_button.setEnabled(False)

    def _progress(self, p: Progress) -> None:
        st = stage_of(p.stage)
        bar = self.bars.get(st)
        if bar is None:
            return
        if p.total:
            bar.setRange(0, int(p.total))
            bar.setValue(int(p.done))
        label = p.stage if st == p.stage else f"{p.stage}"
        self.status[st].setText(
            f"{label} {p.done}/{p.total}" + (f" · {p.message}" if p.message else "")
            if p.total
            else p.message
        )

    def _done(self, results: list) -> None:
        for r in results:
            self.status[r.stage].setText(f"{r.status}: {r.message}")
            self.bars[r.stage].setRange(0, 1)
            self.bars[r.stage].setValue(1 if r.status in ("done", "skipped") else 0)
        bad = [r for r in results if r.status in ("failed", "cancelled")]
        if bad:
            kind = "warn" if bad[0].status == "cancelled" else "error"
            self.info(f"{bad[0].stage}: {bad[0].message}", kind)
        else:
            self.info("All stages done. Next: Preview, then Export.", "ok")
        self.state.events.emit(AppEvent.PROCESSED, results)
        self.finished.emit(results)

    def _failed(self, message: str) -> None:
        self.error(message)
        self._append(f"error: {message}")
        self.finished.emit([])

    def _ended(self) -> None:
        cancelled = self.worker is not None and self.worker.cancel_token.cancelled
        if cancelled and self.model is not None:
            # a cancelled worker hands back no result: show what the model recorded
            self._done(list(self.model.results))
        self.cancel_button.setEnabled(False)
        self.run_button.setEnabled(self.state.session is not None)
        for st in STAGES:
            if self.bars[st].maximum() == 0:
                self.bars[st].setRange(0, 1)
                self.bars[st].setValue(0)
