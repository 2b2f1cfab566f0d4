"""Review: the shot table (sort, filter, search), the photo with the marked target over it,
reject / restore, a slice browser, the average BRDF before and after smoothing, per-view light
coverage. A view of :class:`app.models.review.ReviewModel`."""

from __future__ import annotations

from typing import Any

import numpy as np
from PySide6.QtCore import QPointF, Qt, Signal
from PySide6.QtGui import QColor, QPainter, QPen
from PySide6.QtWidgets import (
    QComboBox,
    QGridLayout,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QListWidget,
    QPushButton,
    QSplitter,
    QTableWidget,
    QTableWidgetItem,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.gui import theme
from app.gui.pages.base import Page
from app.gui.widgets.disks import CoverageDisk, ScatterPlot
from app.gui.widgets.image_view import ImageView
from app.models.app_state import AppEvent, AppState
from app.models.review import COLUMNS, FILTERS, ReviewModel
from processing.core.color import linear_to_srgb8

PHOTO_REDUCE = 4


def _display(img: np.ndarray) -> np.ndarray:
    """Linear float image -> sRGB uint8, exposed so its 99th percentile is near white."""
    img = np.asarray(img, dtype=np.float32)
    p = float(np.percentile(img, 99.5)) if img.size else 1.0
    return linear_to_srgb8(img * (0.95 / p if p > 0 else 1.0))


class ReviewPage(Page):
    """The Review step. ``photo_shown(shot_id)`` once a photo is on screen,
    ``slice_shown(name)`` once a slice is."""

    title = "Review"
    photo_shown = Signal(str)
    slice_shown = Signal(str)

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        self.model: ReviewModel | None = None
        self.set_hint("Check every shot: sort by flags, look at the photo, reject what is wrong.")
        split = QSplitter(Qt.Orientation.Horizontal)
        left = QWidget()
        lv = QVBoxLayout(left)
        lv.setContentsMargins(0, 0, 0, 0)
        bar = QHBoxLayout()
        self.filter_box = QComboBox()
        self.filter_box.addItems(FILTERS)
        self.filter_box.setToolTip("Which shots to list")
        self.search_box = QLineEdit()
        self.search_box.setPlaceholderText("Search id, file, flag…")
        bar.addWidget(QLabel("Show"))
        bar.addWidget(self.filter_box)
        bar.addWidget(self.search_box, 1)
        lv.addLayout(bar)
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(list(COLUMNS))
        self.table.setSelectionBehavior(QTableWidget.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QTableWidget.SelectionMode.SingleSelection)
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.horizontalHeader().sectionClicked.connect(self._sort)
        lv.addWidget(self.table, 1)
        buttons = QHBoxLayout()
        self.reject_button = QPushButton("Reject shot")
        self.restore_button = QPushButton("Restore shot")
        self.reject_button.setToolTip("Leave the shot out of processing (its file is kept)")
        buttons.addWidget(self.reject_button)
        buttons.addWidget(self.restore_button)
        buttons.addStretch(1)
        self.count_label = QLabel("")
        buttons.addWidget(self.count_label)
        lv.addLayout(buttons)
        split.addWidget(left)

        self.tabs = QTabWidget()
        # photo
        self.photo = ImageView(placeholder="Select a shot")
        self.photo.overlays.append(self._draw_overlays)
        self.photo_label = QLabel("")
        pw = QWidget()
        pl = QVBoxLayout(pw)
        pl.addWidget(self.photo, 1)
        pl.addWidget(self.photo_label)
        self.tabs.addTab(pw, "Photo")
        # slices
        sw = QWidget()
        sl = QHBoxLayout(sw)
        col = QVBoxLayout()
        self.board_box = QComboBox()
        self.slice_list = QListWidget()
        col.addWidget(QLabel("Board (view)"))
        col.addWidget(self.board_box)
        col.addWidget(QLabel("Slice (shot)"))
        col.addWidget(self.slice_list, 1)
        sl.addLayout(col)
        right = QVBoxLayout()
        self.slice_view = ImageView(placeholder="Pick a board and a shot (process the session)")
        self.slice_label = QLabel("")
        right.addWidget(self.slice_view, 1)
        right.addWidget(self.slice_label)
        sl.addLayout(right, 1)
        self.tabs.addTab(sw, "Slices")
        # average BRDF
        bw = QWidget()
        bl = QHBoxLayout(bw)
        self.brdf_light = ScatterPlot("Average BRDF vs light angle", "θ_i", "mean (luminance)")
        self.brdf_view = ScatterPlot("Average BRDF vs view angle", "θ_v", "mean (luminance)")
        bl.addWidget(self.brdf_light)
        bl.addWidget(self.brdf_view)
        self.tabs.addTab(bw, "Average BRDF")
        # coverage
        self.coverage_widget = QWidget()
        self.coverage_grid = QGridLayout(self.coverage_widget)
        self.tabs.addTab(self.coverage_widget, "Coverage")
        split.addWidget(self.tabs)
        split.setStretchFactor(0, 1)
        split.setStretchFactor(1, 1)
        split.setSizes([720, 780])  # the whole table (flags included) stays in sight
        self.body.addWidget(split, 1)

        self._overlays: dict[str, list] = {}
        self._photo_request = 0
        self._problems = ""  # what the banner says of damaged derived files
        self.filter_box.currentTextChanged.connect(self._filter)
        self.search_box.textChanged.connect(self._search)
        self.table.itemSelectionChanged.connect(self._selected)
        self.reject_button.clicked.connect(self.reject_selected)
        self.restore_button.clicked.connect(self.restore_selected)
        self.board_box.currentTextChanged.connect(self._fill_slices)
        self.slice_list.currentRowChanged.connect(self._show_slice)
        self.listen(AppEvent.SESSION, lambda _s: self.refresh())
        self.listen(AppEvent.SHOT, lambda _s: self.refresh() if self.isVisible() else None)
        self.refresh()

    # ------------------------------------------------------------------ model → view
    def on_show(self) -> None:
        self.refresh()

    def refresh(self) -> None:
        s = self.state.session
        if s is None:
            self.model = None
            self.table.setRowCount(0)
            self.set_hint("Open a session first (Setup page).")
            return
        if self.model is None or self.model.session is not s:
            self.model = ReviewModel(s)
        else:
            self.model.reload()
        self.set_hint("Check every shot: sort by flags, look at the photo, reject what is wrong.")
        problems = "\n".join(self.model.problems)
        if problems:
            self.info(problems, "warn")
        elif self._problems and self.banner.text() == self._problems:
            self.banner.hide()  # processed again since
        self._problems = problems
        self._fill_table()
        self._fill_boards()
        self._fill_brdf()
        self._fill_coverage()

    def _fill_table(self) -> None:
        assert self.model is not None
        keep = self.selected_id()
        rows = self.model.rows()
        c = theme.colors()
        self.table.blockSignals(True)
        self.table.setRowCount(len(rows))
        for i, r in enumerate(rows):
            for j, col in enumerate(COLUMNS):
                item = QTableWidgetItem(r.cell(col))
                item.setData(Qt.ItemDataRole.UserRole, r.id)
                if r.rejected:
                    item.setForeground(c["dim"])
                elif r.flags and col == "flags":
                    item.setForeground(c["warn"])
                if col == "flags" and r.flags:
                    item.setToolTip("\n".join(f"{k}: {v}" for k, v in r.flags.items()))
                self.table.setItem(i, j, item)
        self.table.blockSignals(False)
        self.table.resizeColumnsToContents()
        all_rows = self.model.all_rows()
        self.count_label.setText(
            f"{len(rows)} of {len(all_rows)} shots · "
            f"{sum(r.rejected for r in all_rows)} rejected · "
            f"{sum(bool(r.flags) and not r.rejected for r in all_rows)} flagged"
        )
        if keep is not None:
            self.select(keep)

    def _fill_boards(self) -> None:
        assert self.model is not None
        current = self.board_box.currentText()
        self.board_box.blockSignals(True)
        self.board_box.clear()
        self.board_box.addItems(self.model.boards())
        self.board_box.blockSignals(False)
        if current in self.model.boards():
            self.board_box.setCurrentText(current)
        self._fill_slices(self.board_box.currentText())

    def _fill_slices(self, board: str) -> None:
        self.slice_list.blockSignals(True)
        self.slice_list.clear()
        self._slice_entries = [] if self.model is None else self.model.slices_of(board)
        for e in self._slice_entries:
            self.slice_list.addItem(
                f"shot {e['shot_id']}  ω_i ({e['theta_i']:.0f}°, {e['phi_i']:.0f}°)"
            )
        self.slice_list.blockSignals(False)

    def _fill_brdf(self) -> None:
        assert self.model is not None
        d = self.model.average_brdf()
        c = theme.colors()
        before, after = c["dim"].name(), c["accent"].name()
        self.brdf_light.set_series(
            [("before smoothing", d["theta_i"], d["before"], before, False),
             ("after smoothing", d["theta_i"], d["after"], after, True)]
        )  # fmt: skip
        self.brdf_view.set_series(
            [("before smoothing", d["theta_v"], d["before"], before, False),
             ("after smoothing", d["theta_v"], d["after"], after, True)]
        )  # fmt: skip

    def _fill_coverage(self) -> None:
        assert self.model is not None
        while self.coverage_grid.count():
            item = self.coverage_grid.takeAt(0)
            w = item.widget() if item is not None else None
            if w is not None:
                w.deleteLater()
        cov = self.model.coverage()
        views: dict[str, tuple[float, float]] = {}
        for e in self.model.slice_entries:
            views.setdefault(str(e["board"]), (e["theta_v"], e["phi_v"]))
        if not cov:
            self.coverage_grid.addWidget(QLabel("No slices yet: process the session."), 0, 0)
        for k, (board, lights) in enumerate(cov.items()):
            disk = CoverageDisk(f"{board}: {len(lights)} lights")
            disk.set_data(lights, views.get(board))
            self.coverage_grid.addWidget(disk, k // 5, k % 5)

    # ------------------------------------------------------------------ slots
    def _sort(self, column: int) -> None:
        if self.model is not None:
            self.model.sort_by(COLUMNS[column])
            self._fill_table()

    def _filter(self, text: str) -> None:
        if self.model is not None:
            self.model.filter = text
            self._fill_table()

    def _search(self, text: str) -> None:
        if self.model is not None:
            self.model.search = text
            self._fill_table()

    def selected_id(self) -> str | None:
        items = self.table.selectedItems()
        return None if not items else items[0].data(Qt.ItemDataRole.UserRole)

    def select(self, shot_id: str) -> bool:
        for i in range(self.table.rowCount()):
            item = self.table.item(i, 0)
            if item is not None and item.data(Qt.ItemDataRole.UserRole) == shot_id:
                self.table.selectRow(i)
                return True
        return False

    def _selected(self) -> None:
        sid = self.selected_id()
        if sid is None or self.model is None:
            return
        self._photo_request += 1
        req = self._photo_request
        model = self.model
        self._overlays = model.overlays(PHOTO_REDUCE)
        self.photo_label.setText(f"Loading shot {sid}…")

        def shown(rgb: Any, req: int = req, sid: str = sid) -> None:
            if req != self._photo_request:
                return  # a later selection is on its way
            self.photo.set_image(_display(rgb))
            shot = next((r for r in model.all_rows() if r.id == sid), None)
            flags = (
                ""
                if shot is None or not shot.flags
                else " · " + "; ".join(f"{k}: {v}" for k, v in shot.flags.items())
            )
            self.photo_label.setText(f"Shot {sid} ({shot.name if shot else ''}){flags}")
            self.photo_shown.emit(sid)

        self.work(model.photo, sid, PHOTO_REDUCE, on_result=shown)

    def _draw_overlays(self, p: QPainter, view: ImageView) -> None:
        c = theme.colors()
        p.setTransform(view.transform())
        pen = QPen(c["good"], 0)
        pen.setCosmetic(True)
        pen.setWidthF(1.5)
        for label, color in (("boards", c["good"]), ("cards", c["warn"])):
            pen.setColor(color)
            p.setPen(pen)
            for _id, corners in self._overlays.get(label, []):
                pts = [QPointF(x, y) for x, y in corners]
                p.drawPolygon(pts)
        pen.setColor(QColor(c["highlight"]))
        p.setPen(pen)
        for _id, cx, cy, r in self._overlays.get("spheres", []):
            p.drawEllipse(QPointF(cx, cy), r, r)

    def reject_selected(self) -> None:
        sid = self.selected_id()
        if sid is None or self.model is None:
            self.info("Select a shot first.", "warn")
            return
        try:
            self.model.reject(sid)
        except Exception as exc:  # a session error: say it, keep going
            self.error(str(exc))
            return
        self.info(f"Shot {sid} rejected: it stays on disk and can be restored.", "ok")
        self.state.events.emit(AppEvent.SHOT, None)
        self.refresh()

    def restore_selected(self) -> None:
        sid = self.selected_id()
        if sid is None or self.model is None:
            self.info("Select a shot first.", "warn")
            return
        try:
            self.model.restore(sid)
        except Exception as exc:
            self.error(str(exc))
            return
        self.info(f"Shot {sid} restored.", "ok")
        self.state.events.emit(AppEvent.SHOT, None)
        self.refresh()

    def _show_slice(self, row: int) -> None:
        if self.model is None or not 0 <= row < len(self._slice_entries):
            return
        e = self._slice_entries[row]
        model = self.model

        def shown(img: Any, e: dict = e) -> None:
            self.slice_view.set_image(_display(img))
            self.slice_label.setText(
                f"{e['board']} · shot {e['shot_id']} · ω_i = ({e['theta_i']:.1f}°, "
                f"{e['phi_i']:.1f}°) · ω_v = ({e['theta_v']:.1f}°, {e['phi_v']:.1f}°)"
            )
            self.slice_shown.emit(str(e["name"]))

        self.work(model.slice_image, e, on_result=shown)
