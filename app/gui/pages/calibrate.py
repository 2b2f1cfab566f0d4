"""Calibrate: checkerboard photos in, detected corners drawn, errors per photo, coverage, save."""

from __future__ import annotations

from pathlib import Path

import cv2
from PySide6.QtCore import QPointF, Qt, Signal
from PySide6.QtGui import QColor, QPen
from PySide6.QtWidgets import (
    QDoubleSpinBox,
    QFileDialog,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QProgressBar,
    QPushButton,
    QSpinBox,
    QSplitter,
    QVBoxLayout,
    QWidget,
)

from app.gui import theme
from app.gui.pages.base import Page
from app.gui.widgets.charts import CornerHeatMap, ErrorBars
from app.gui.widgets.image_view import ImageView
from app.models.app_state import AppEvent, AppState


def _simulated_photos(uri: str, n: int, calibration, progress=None, cancel=None):
    """Render ``n`` checkerboard photos with the simulated rig's camera and add them."""
    from processing.synth.rig import VirtualRig
    from rig.uri import parse_camera_uri

    u = parse_camera_uri(uri or "sim://")
    w, _, h = u.params.get("size", "1200x800").partition("x")
    rig = VirtualRig(
        u.params.get("material", "knit"),
        seed=u.get_int("seed", 0),
        image_size=(int(w), int(h)),
        texture_size=u.get_int("texture", 128),
    )
    start = len(calibration.photos)
    for j in range(n):
        if cancel is not None:
            cancel.raise_if_cancelled()
        data = rig.calibration_photo(start + j)
        photo = calibration.add_photo(data, f"sim_checkerboard_{start + j:02d}.jpg")
        calibration.detect(photo.name)
        if progress is not None:
            from processing.core.progress import Progress

            progress(Progress("rendering", j + 1, n, photo.name))
    return n


class CalibratePage(Page):
    title = "Calibrate"
    calibrated = Signal(object)
    saved = Signal()

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        self._worker = None
        split = QSplitter(Qt.Orientation.Horizontal)
        self.body.addWidget(split, 1)

        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        pat = QGroupBox("Chessboard")
        pg = QGridLayout(pat)
        self.cols = QSpinBox()
        self.cols.setRange(2, 40)
        self.rows = QSpinBox()
        self.rows.setRange(2, 40)
        self.square = QDoubleSpinBox()
        self.square.setRange(0.1, 500)
        self.square.setSuffix(" mm")
        pg.addWidget(QLabel("Inner corners:"), 0, 0)
        pg.addWidget(self.cols, 0, 1)
        pg.addWidget(QLabel("×"), 0, 2)
        pg.addWidget(self.rows, 0, 3)
        pg.addWidget(QLabel("Square:"), 1, 0)
        pg.addWidget(self.square, 1, 1, 1, 3)
        ll.addWidget(pat)
        add = QHBoxLayout()
        self.import_button = QPushButton("Import photos…")
        self.capture_button = QPushButton("Capture one")
        self.capture_button.setToolTip("Fire the camera with the checkerboard in view")
        add.addWidget(self.import_button)
        add.addWidget(self.capture_button)
        ll.addLayout(add)
        self.sim_button = QPushButton("Add 8 simulated checkerboards")
        self.sim_button.setToolTip("For the simulated rig (sim://): photos of a 9×6 checkerboard")
        ll.addWidget(self.sim_button)
        self.photo_list = QListWidget()
        self.photo_list.setMinimumWidth(240)
        ll.addWidget(self.photo_list, 1)
        self.reject_button = QPushButton("Leave this photo out")
        ll.addWidget(self.reject_button)
        split.addWidget(left)

        self.view = ImageView(
            placeholder="Add checkerboard photos: about 10–15, with the board"
            " tilted and reaching every part of the frame."
        )
        self.view.overlays.append(self._draw_corners)
        split.addWidget(self.view)

        right = QWidget()
        rl = QVBoxLayout(right)
        rl.setContentsMargins(0, 0, 0, 0)
        self.calibrate_button = QPushButton("Calibrate")
        self.calibrate_button.setMinimumHeight(40)
        rl.addWidget(self.calibrate_button)
        prow = QHBoxLayout()
        self.progress = QProgressBar()
        self.progress.setVisible(False)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setVisible(False)
        prow.addWidget(self.progress, 1)
        prow.addWidget(self.cancel_button)
        rl.addLayout(prow)
        self.result_label = QLabel("Not calibrated yet.")
        self.result_label.setWordWrap(True)
        rl.addWidget(self.result_label)
        rl.addWidget(QLabel("Reprojection error per photo (click a bar to leave it out):"))
        self.bars = ErrorBars()
        rl.addWidget(self.bars)
        rl.addWidget(QLabel("Where the corners fell in the frame:"))
        self.heat = CornerHeatMap()
        rl.addWidget(self.heat)
        rl.addStretch(1)
        self.save_button = QPushButton("Save calibration into the session")
        self.save_button.setMinimumHeight(40)
        self.save_button.setEnabled(False)
        rl.addWidget(self.save_button)
        right.setMinimumWidth(330)
        split.addWidget(right)
        split.setStretchFactor(1, 1)

        self.import_button.clicked.connect(self.import_photos)
        self.capture_button.clicked.connect(self.capture_photo)
        self.sim_button.clicked.connect(self.add_simulated)
        self.photo_list.currentRowChanged.connect(self.show_photo)
        self.reject_button.clicked.connect(self.toggle_current)
        self.bars.toggled.connect(self.toggle)
        self.calibrate_button.clicked.connect(self.calibrate)
        self.cancel_button.clicked.connect(self.cancel)
        self.save_button.clicked.connect(self.save)
        for w in (self.cols, self.rows):
            w.valueChanged.connect(self._pattern_changed)
        self.square.valueChanged.connect(self._pattern_changed)
        self.listen(AppEvent.CALIBRATION, lambda _: self.refresh())
        self.listen(AppEvent.SESSION, lambda _: self.refresh())
        self.refresh()

    # -- slots ------------------------------------------------------------------------------
    def _pattern_changed(self, *_):
        try:
            self.state.calibration.set_pattern(
                self.cols.value(), self.rows.value(), self.square.value()
            )
        except ValueError as exc:
            self.error(str(exc))

    def import_photos(self) -> None:
        files, _ = QFileDialog.getOpenFileNames(
            self, "Checkerboard photos", "", "Images (*.jpg *.jpeg *.png *.tif *.tiff)"
        )
        if files:
            self._start(self._import_job, [Path(f) for f in files], "Importing and detecting …")

    def _import_job(self, files, progress=None, cancel=None):
        cal = self.state.calibration
        for i, f in enumerate(files):
            if cancel is not None:
                cancel.raise_if_cancelled()
            p = cal.add_photo(f, f.name)
            cal.detect(p.name)
            if progress:
                from processing.core.progress import Progress

                progress(Progress("importing", i + 1, len(files), f.name))
        return len(files)

    def capture_photo(self) -> None:
        self._start(self._capture_job, None, "Firing the camera …")

    def _capture_job(self, _unused, progress=None, cancel=None):
        data, name = self.state.camera.test_shot()
        p = self.state.calibration.add_photo(data, name)
        self.state.calibration.detect(p.name)
        return 1

    def add_simulated(self) -> None:
        self._start(
            lambda n, progress=None, cancel=None: _simulated_photos(
                self.state.camera.uri or "sim://", n, self.state.calibration, progress, cancel
            ),
            8,
            "Rendering simulated checkerboards …",
        )

    def toggle_current(self) -> None:
        item = self.photo_list.currentItem()
        if item is not None:
            self.toggle(item.data(Qt.ItemDataRole.UserRole))

    def toggle(self, name: str) -> None:
        p = self.state.calibration.photo(name)
        self.state.calibration.set_rejected(name, not p.rejected)
        self.info(
            f"{name} {'left out' if not p.rejected else 'back in'}; calibrate again to"
            " update the result.",
            "warn",
        )

    def calibrate(self) -> None:
        self._start(
            lambda _u, progress=None, cancel=None: self.state.calibration.calibrate(
                progress, cancel
            ),
            None,
            "Calibrating …",
            done=self._calibrated,
        )

    def cancel(self) -> None:
        if self._worker is not None:
            self._worker.cancel()

    def save(self) -> None:
        try:
            self.state.calibration.save()
        except Exception as exc:
            self.error(str(exc))
            return
        self.info("Calibration saved into the session. Next: Target (sidebar).", "ok")
        self.saved.emit()

    # -- work -------------------------------------------------------------------------------
    def _start(self, fn, arg, busy: str, done=None) -> None:
        if self._worker is not None:
            return
        self.progress.setVisible(True)
        self.progress.setRange(0, 0)
        self.cancel_button.setVisible(True)
        for b in (self.calibrate_button, self.import_button, self.capture_button, self.sim_button):
            b.setEnabled(False)

        def finished():
            self._worker = None
            self.progress.setVisible(False)
            self.cancel_button.setVisible(False)
            for b in (self.calibrate_button, self.import_button, self.sim_button):
                b.setEnabled(True)
            self.capture_button.setEnabled(self.state.camera.connected)
            self.refresh()

        def ok(result):
            if done is not None:
                done(result)
            else:
                self.info(f"{result} photo(s) added.", "ok")

        self._worker = self.work(
            fn, arg, busy=busy, on_result=ok, on_progress=self._progress, on_finished=finished
        )

    def _progress(self, p) -> None:
        if p.total:
            self.progress.setRange(0, p.total)
            self.progress.setValue(p.done)
            self.progress.setFormat(f"{p.stage} {p.done}/{p.total}")

    def _calibrated(self, res) -> None:
        self.info(
            f"Calibrated from {res.n_used} photos: RMS {res.rms_px:.3f} px. Check the"
            " bars, leave out outliers, then save.",
            "ok",
        )
        self.refresh()
        self.calibrated.emit(res)

    # -- views ------------------------------------------------------------------------------
    def refresh(self) -> None:
        cal = self.state.calibration
        for box, n in ((self.cols, cal.pattern_size[0]), (self.rows, cal.pattern_size[1])):
            box.blockSignals(True)
            box.setValue(n)
            box.blockSignals(False)
        self.square.blockSignals(True)
        self.square.setValue(cal.square_mm)
        self.square.blockSignals(False)
        current = self.photo_list.currentRow()
        self.photo_list.blockSignals(True)
        self.photo_list.clear()
        c = theme.colors()
        for p in cal.photos:
            if p.rejected:
                mark, col = "left out", c["dim"]
            elif p.detected is None:
                mark, col = "not checked", c["dim"]
            elif p.detected:
                mark = "corners found" + (f", {p.error_px:.2f} px" if p.error_px else "")
                col = c["text"]
            else:
                mark, col = "no board", c["bad"]
            item = QListWidgetItem(f"{p.name}\n   {mark}")
            item.setData(Qt.ItemDataRole.UserRole, p.name)
            item.setForeground(col)
            self.photo_list.addItem(item)
        self.photo_list.blockSignals(False)
        if cal.photos:
            self.photo_list.setCurrentRow(min(max(current, 0), len(cal.photos) - 1))
            self.show_photo(self.photo_list.currentRow())
        res = cal.result
        sel = self.photo_list.currentItem()
        sel_name = sel.data(Qt.ItemDataRole.UserRole) if sel else None

        def status(p) -> str:
            if p.rejected:
                return "left out"
            if p.detected is None:
                return "not checked yet"
            return "calibrate to see its error" if p.detected else "no board found"

        self.bars.set_rows(
            [(p.name, p.error_px, p.rejected, p.name == sel_name, status(p)) for p in cal.photos]
        )
        if res is not None:
            K = res.K
            self.result_label.setText(
                f"RMS {res.rms_px:.3f} px from {res.n_used} photos · f = {K[0, 0]:.1f} px ·"
                f" centre ({K[0, 2]:.1f}, {K[1, 2]:.1f}) · frame coverage"
                f" {100 * res.coverage:.0f}%"
            )
            self.heat.set_grid(res.coverage_grid, res.image_size)
        elif self.state.session is not None and self.state.session.calibration:
            d = self.state.session.calibration
            self.result_label.setText(
                f"Saved calibration: RMS {d.get('rms_px', 0):.3f} px from"
                f" {d.get('n_used', '?')} photos."
            )
            self.heat.set_grid(d.get("coverage_grid"), tuple(d.get("image_size", (3, 2))))
        else:
            self.result_label.setText("Not calibrated yet.")
        self.save_button.setEnabled(res is not None)
        self.capture_button.setEnabled(self.state.camera.connected and self._worker is None)
        have = self.state.session is not None
        for b in (self.import_button, self.sim_button, self.calibrate_button):
            b.setEnabled(have and self._worker is None)
        n = sum(1 for p in cal.photos if p.detected and not p.rejected)
        if not have:
            self.set_hint("Open or create a session first (Setup).")
        elif n < 3:
            self.set_hint(
                f"Add checkerboard photos ({n} usable so far; at least 3, better 10–15"
                " covering the whole frame)."
            )
        elif res is None:
            self.set_hint(f"{n} usable photos. Press Calibrate.")
        elif res.coverage < 0.7:
            self.set_hint(
                f"The corners cover {100 * res.coverage:.0f}% of the frame: add photos with the"
                " board where the heat map is empty, or save as it is."
            )
        else:
            self.set_hint("Leave out photos with long red bars, calibrate again, then save.")

    def show_photo(self, row: int) -> None:
        cal = self.state.calibration
        if not 0 <= row < len(cal.photos):
            self.view.set_image(None)
            return
        p = cal.photos[row]
        img = cv2.imread(str(p.path), cv2.IMREAD_COLOR)
        if img is None:
            self.view.set_image(None)
            self.error(f"{p.path}: cannot be read as an image")
            return
        self._shown = p
        self.view.set_image(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), keep_view=True)
        self.reject_button.setText("Put this photo back" if p.rejected else "Leave this photo out")

    def _draw_corners(self, painter, view: ImageView) -> None:
        p = getattr(self, "_shown", None)
        if p is None or p.corners is None:
            return
        c = theme.colors()
        col = c["dim"] if p.rejected else QColor("#00e676")
        painter.setPen(QPen(col, 2))
        cols = self.state.calibration.pattern_size[0]
        prev = None
        for i, (x, y) in enumerate(p.corners):
            q = view.to_widget(float(x), float(y))
            painter.drawEllipse(q, 4, 4)
            if prev is not None and i % cols:
                painter.drawLine(prev, q)
            prev = q
        first = view.to_widget(*map(float, p.corners[0]))
        painter.setPen(QPen(QColor("#ff5252"), 3))
        painter.drawEllipse(first, 7, 7)
        painter.drawText(first + QPointF(9, -9), "0")
