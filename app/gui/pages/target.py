"""Target: click each board's 4 corners, the spheres' rims and the gray cards on a reference photo.

Every mouse event is forwarded, in image pixels, to :class:`app.models.marking.TargetMarking`;
this page only draws what the model holds.
"""

from __future__ import annotations

from pathlib import Path

from PySide6.QtCore import QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QBrush, QColor, QFont, QKeySequence, QPen, QPolygonF, QShortcut
from PySide6.QtWidgets import (
    QButtonGroup,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QRadioButton,
    QSplitter,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.gui import theme
from app.gui.pages.base import Page
from app.gui.widgets.image_view import ImageView
from app.gui.widgets.live_view import LiveViewPanel
from app.models.app_state import AppEvent, AppState
from app.models.marking import board_fit_notes
from processing.acquire.derived_records import BoardFitRecord, read_board_fits

GRAB_SCREEN_PX = 10.0  # how close (screen pixels) a press must be to grab a corner
SNAP_SCREEN_PX = 14.0  # how far (screen pixels) a click looks for the true corner


class TargetPage(Page):
    title = "Target"
    marks_saved = Signal()
    loaded = Signal()

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        split = QSplitter(Qt.Orientation.Horizontal)
        self.body.addWidget(split, 1)
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        self.load_button = QPushButton("Open the reference photo")
        ll.addWidget(self.load_button)
        ll.addWidget(QLabel("What to mark (click one to mark or redo it):"))
        self.elements = QListWidget()
        self.elements.setMinimumWidth(230)
        ll.addWidget(self.elements, 1)
        modes = QHBoxLayout()
        self.rim_mode = QRadioButton("3 rim clicks")
        self.centre_mode = QRadioButton("centre + drag")
        self.rim_mode.setChecked(True)
        g = QButtonGroup(self)
        g.addButton(self.rim_mode)
        g.addButton(self.centre_mode)
        modes.addWidget(QLabel("Spheres:"))
        modes.addWidget(self.rim_mode)
        modes.addWidget(self.centre_mode)
        ll.addLayout(modes)
        row = QHBoxLayout()
        self.undo_button = QPushButton("Undo")
        self.redo_button = QPushButton("Redo")
        self.clear_button = QPushButton("Clear this")
        for b in (self.undo_button, self.redo_button, self.clear_button):
            row.addWidget(b)
        ll.addLayout(row)
        self.copy_button = QPushButton("Copy marks from an earlier session…")
        ll.addWidget(self.copy_button)
        self.save_button = QPushButton("Save marks into the session")
        self.save_button.setMinimumHeight(40)
        ll.addWidget(self.save_button)
        split.addWidget(left)

        mid = QWidget()
        ml = QVBoxLayout(mid)
        ml.setContentsMargins(0, 0, 0, 0)
        self.view = ImageView(
            placeholder="Take a test shot on the Setup page, then open it here to mark the target."
        )
        self.view.loupe = True
        self.view.overlays.append(self._draw_marks)
        # live view with the saved marks drawn over: has the target or the camera moved?
        self.live = LiveViewPanel(
            lambda: self.state.camera.camera,
            self.state.marks_and_photo_size,
            hold=lambda: self.state.capture.running,
        )
        self.live.stopped.connect(lambda m, k: self.info(m, k) if k != "info" else None)
        self.tabs = QTabWidget()
        self.tabs.addTab(self.view, "Reference photo")
        self.tabs.addTab(self.live, "Live view (marks over it)")
        ml.addWidget(self.tabs, 1)
        self.help = QLabel(
            "Wheel: zoom · right-drag: pan · right double-click: fit ·"
            " drag a corner to move it · Ctrl+Z / Ctrl+Shift+Z: undo / redo"
        )
        self.help.setWordWrap(True)
        ml.addWidget(self.help)
        self.warnings = QLabel("")
        self.warnings.setWordWrap(True)
        ml.addWidget(self.warnings)
        split.addWidget(mid)
        split.setStretchFactor(1, 1)

        self.load_button.clicked.connect(self.load)
        self.elements.itemClicked.connect(self._select)
        self.undo_button.clicked.connect(self.undo)
        self.redo_button.clicked.connect(self.redo)
        self.clear_button.clicked.connect(self.clear)
        self.copy_button.clicked.connect(self.copy_from)
        self.save_button.clicked.connect(self.save)
        self.rim_mode.toggled.connect(self._mode)
        self.view.pressed.connect(self.press)
        self.view.moved.connect(self.drag)
        self.view.released.connect(self.release)
        QShortcut(QKeySequence.StandardKey.Undo, self, self.undo)
        # one shortcut per distinct key: two shortcuts on the same key make it ambiguous
        redo_keys = {k.toString() for k in QKeySequence.keyBindings(QKeySequence.StandardKey.Redo)}
        for key in sorted(redo_keys | {"Ctrl+Shift+Z", "Ctrl+Y"}):
            QShortcut(QKeySequence(key), self, self.redo)
        self._unsub_marking = None
        self._fits: dict[str, BoardFitRecord] = {}  # the last processing's, per board
        self.listen(AppEvent.SESSION, lambda _: self._reset())
        self.listen(AppEvent.REFERENCE, lambda _: self._reset())
        self.listen(AppEvent.PROCESSED, lambda _: self._read_fits())
        self.refresh()

    # -- slots: each one call into the marking model ------------------------------------------
    def load(self) -> None:
        self.load_button.setEnabled(False)
        self.work(
            self.state.start_marking,
            on_result=self._loaded,
            busy="Opening the photo …",
            on_finished=lambda: self.load_button.setEnabled(True),
        )

    def _loaded(self, marking) -> None:
        if self._unsub_marking:
            self._unsub_marking()
        self._unsub_marking = marking.subscribe(self.refresh)
        self.view.set_image(self.state.marking_rgb)
        self.banner.hide()
        self._mode()
        self.refresh()
        self.loaded.emit()

    def _read_fits(self) -> None:
        """The whole-target fit of the last processing (derived/geometry.json), if any."""
        s = self.state.session
        self._fits = {} if s is None else read_board_fits(Path(s.derived_dir) / "geometry.json")
        self.refresh()

    def _reset(self) -> None:
        self._fits = {}
        s = self.state.session
        if s is not None:
            self._fits = read_board_fits(Path(s.derived_dir) / "geometry.json")
        if self._unsub_marking:
            self._unsub_marking()
            self._unsub_marking = None
        self.view.set_image(None)
        self.refresh()

    def _m(self):
        return self.state.marking

    def _screen_to_image_px(self, px: float) -> float:
        return px / max(self.view.scale(), 1e-6)

    def press(self, x: float, y: float) -> None:
        m = self._m()
        if m is None:
            return
        try:
            m.press(
                x,
                y,
                grab_px=self._screen_to_image_px(GRAB_SCREEN_PX),
                snap_px=self._screen_to_image_px(SNAP_SCREEN_PX),
            )
        except ValueError as exc:
            self.info(str(exc), "warn")

    def drag(self, x: float, y: float) -> None:
        """The mouse moved with its button down (QWidget.move, which places the page, is apart)."""
        m = self._m()
        if m is not None:
            m.move(x, y)

    def release(self, x: float, y: float) -> None:
        if self._m() is not None:
            self._m().release(x, y, snap_px=self._screen_to_image_px(SNAP_SCREEN_PX))

    def _select(self, item: QListWidgetItem) -> None:
        if self._m() is not None:
            self._m().select(item.data(Qt.ItemDataRole.UserRole))

    def _mode(self, *_):
        if self._m() is not None:
            self._m().sphere_mode = "rim" if self.rim_mode.isChecked() else "centre"

    def undo(self) -> None:
        if self._m() is not None:
            self._m().undo()

    def redo(self) -> None:
        if self._m() is not None:
            self._m().redo()

    def clear(self) -> None:
        if self._m() is not None:
            self._m().clear()

    def copy_from(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "An earlier session with the same rig")
        if folder:
            self.copy_from_session(folder)

    def copy_from_session(self, folder: str) -> None:
        try:
            copied = self.state.copy_marks_from(folder)
        except Exception as exc:
            self.error(str(exc))
            return
        self.info(
            f"Copied the marks of {len(copied)} items; check each against this photo"
            " (drag a corner that is off).",
            "ok" if copied else "warn",
        )

    def save(self) -> None:
        try:
            self.state.save_marks()
        except Exception as exc:
            self.error(str(exc))
            return
        m = self._m()
        n_warn = len(m.warnings()) if m else 0
        self.info(
            "Marks saved."
            + (
                f" {n_warn} warning(s) remain: check them."
                if n_warn
                else " Next: Capture (sidebar)."
            ),
            "warn" if n_warn else "ok",
        )
        self.marks_saved.emit()

    # -- views ------------------------------------------------------------------------------
    def refresh(self) -> None:
        m = self._m()
        has = m is not None
        for b in (
            self.undo_button,
            self.redo_button,
            self.clear_button,
            self.copy_button,
            self.save_button,
        ):
            b.setEnabled(has)
        self.load_button.setEnabled(self.state.session is not None)
        if not has:
            self.elements.clear()
            self.warnings.setText("")
            self.set_hint(
                "Open the reference photo (the test shot from Setup) to mark the"
                " boards, spheres and gray cards."
                if self.state.session is not None
                else "Open or create a session first (Setup)."
            )
            return
        self.undo_button.setEnabled(m.can_undo)
        self.redo_button.setEnabled(m.can_redo)
        c = theme.colors()
        warned = {w.element for w in m.warnings()}
        session = self.state.session
        notes = board_fit_notes(self._fits, None if session is None else session.target, m.target)
        self.elements.blockSignals(True)
        self.elements.clear()
        for el in m.elements:
            done = m.is_marked(el)
            kind = {"board": "board", "sphere": "sphere", "card": "gray card",
                    "chart": "optional: ColorChecker"}[el.kind]  # fmt: skip
            mark = "⚠" if el.key in warned else ("✓" if done else "·")
            note = notes.get(el.id) if el.kind == "board" else None
            text = f"{mark}  {kind} {el.id}" + ("" if note is None else f"   {note.short}")
            item = QListWidgetItem(text)
            item.setData(Qt.ItemDataRole.UserRole, el.key)
            if note is not None:
                item.setToolTip(note.detail)
            if el.key in warned or (note is not None and note.bad):
                item.setForeground(c["bad"])
            elif not done:
                item.setForeground(c["dim"])
            self.elements.addItem(item)
            if el == m.current:
                item.setSelected(True)
                self.elements.setCurrentItem(item)
        self.elements.blockSignals(False)
        ws = m.warnings()
        fit_lines = [f"⚠ board {bid}: {n.detail}" for bid, n in notes.items() if n.bad]
        self.warnings.setText("\n".join([f"⚠ {w.message}" for w in ws] + fit_lines))
        self.warnings.setStyleSheet(f"color: {c['bad'].name()}; font-weight: bold;")
        el = m.current
        n = len(m.pending)
        if m.complete and not ws:
            self.set_hint("Everything is marked. Save the marks, then go to Capture.")
        elif el.kind == "sphere":
            self.set_hint(
                f"Sphere {el.id}: click 3 points on its rim ({n} of 3)."
                if m.sphere_mode == "rim"
                else f"Sphere {el.id}: press at its centre and drag out to its rim."
            )
        elif el.kind == "chart":
            self.set_hint(
                "ColorChecker (optional; without clicks it is looked for): click the outer"
                " corners of its dark skin, bluish green, black and white patches"
                f" ({n} of 4)."
            )
        else:
            what = "board" if el.kind == "board" else "gray card"
            first = " Start at the marked corner." if n == 0 else ""
            self.set_hint(
                f"{what.capitalize()} {el.id}: click corner {n} of 0–3, going"
                f" counter-clockwise.{first}"
            )
        self.view.update()

    def _draw_marks(self, p, view: ImageView) -> None:
        m = self._m()
        if m is None:
            return
        c = theme.colors()
        warned = {w.element for w in m.warnings()}
        f = QFont(self.font())
        f.setBold(True)
        p.setFont(f)
        for el in m.elements:
            marks = m.marks(el)
            current = el == m.current
            col = (
                c["bad"]
                if el.key in warned
                else (QColor("#ffd600") if current else QColor("#00e676"))
            )
            if el.kind == "sphere":
                if marks is not None:
                    cx, cy, r = marks
                    centre = view.to_widget(cx, cy)
                    rr = r * view.transform().m11()  # the loupe swaps the transform
                    p.setPen(QPen(col, 2))
                    p.setBrush(Qt.BrushStyle.NoBrush)
                    p.drawEllipse(centre, rr, rr)
                    self._label(p, centre + QPointF(rr + 3, 0), el.id, col)
                pts = m.pending if current else []
            else:
                pts = marks if marks is not None else (m.pending if current else [])
            if not pts:
                continue
            q = [view.to_widget(x, y) for x, y in pts]
            p.setPen(QPen(col, 2))
            if len(q) == 4 and el.kind != "sphere":
                p.setBrush(QBrush(QColor(col.red(), col.green(), col.blue(), 40)))
                p.drawPolygon(QPolygonF(q))
                # the name in the middle of a quad big enough on screen, under a small one,
                # clear of its corner numbers either way
                fm = p.fontMetrics()
                mid_x = sum(a.x() for a in q) / 4
                mid_y = sum(a.y() for a in q) / 4
                side = min(
                    ((a.x() - b.x()) ** 2 + (a.y() - b.y()) ** 2) ** 0.5
                    for a, b in zip(q, q[1:] + q[:1], strict=True)
                )
                tw = fm.horizontalAdvance(el.id)
                if side > tw + 12:
                    at = QPointF(mid_x - tw / 2, mid_y + fm.ascent() / 2)
                else:
                    at = QPointF(mid_x - tw / 2, max(a.y() for a in q) + fm.height() + 4)
                self._label(p, at, el.id, col)

            else:
                p.setBrush(Qt.BrushStyle.NoBrush)
                for a, b in zip(q, q[1:], strict=False):
                    p.drawLine(a, b)
            cx = sum(a.x() for a in q) / len(q)
            cy = sum(a.y() for a in q) / len(q)
            for i, a in enumerate(q):
                p.setBrush(QBrush(col))
                p.drawEllipse(a, 3.5, 3.5)
                if el.kind != "sphere":
                    # inside the quad, so the numbers of boards that share a corner stay apart
                    d = QPointF(cx - a.x(), cy - a.y())
                    n = max(1.0, (d.x() ** 2 + d.y() ** 2) ** 0.5)
                    off = d * (14.0 / n) if len(q) > 2 else QPointF(6, -6)
                    self._label(p, a + off - QPointF(4, -5), str(i), col)

    @staticmethod
    def _label(p, at: QPointF, text: str, col: QColor) -> None:
        fm = p.fontMetrics()
        r = QRectF(at.x(), at.y() - fm.ascent(), fm.horizontalAdvance(text) + 6, fm.height())
        p.setPen(Qt.PenStyle.NoPen)
        p.setBrush(QBrush(QColor(0, 0, 0, 150)))
        p.drawRoundedRect(r, 3, 3)
        p.setPen(QPen(col))
        p.drawText(r, Qt.AlignmentFlag.AlignCenter, text)
