"""Capture: Fire (button or space bar), the last photo with overlays, quality flags per shot, and
the hemisphere coverage of the top board and the 30° and 60° rings.

The capture runner (app.runner) fires, receives and stores on its own thread; its events reach
this page through a queued signal and each one is a single call into
:class:`app.models.app_state.CaptureModel`.
"""

from __future__ import annotations

from PySide6.QtCore import QObject, QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QBrush, QColor, QFont, QPen
from PySide6.QtWidgets import (
    QDoubleSpinBox,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QSizePolicy,
    QSpinBox,
    QSplitter,
    QVBoxLayout,
    QWidget,
)

from app.gui import theme
from app.gui.pages.base import Page
from app.gui.widgets.hemisphere import HemispherePlot
from app.gui.widgets.image_view import ImageView
from app.models.app_state import AppEvent, AppState
from app.models.coverage import RINGS
from app.models.qa import FLAGS, decode_photo_file
from app.runner import RunEventKind
from processing.store.records import Target


class RunBridge(QObject):
    """Carries the runner's events (emitted on its thread) to the GUI thread."""

    run_event = Signal(object)  # not "event", which would hide the virtual QObject.event


def _fmt_eta(s: float | None) -> str:
    if s is None:
        return "—"
    m, sec = divmod(int(round(s)), 60)
    return f"{m} min {sec:02d} s" if m else f"{sec} s"


class CapturePage(Page):
    title = "Capture"
    shot_shown = Signal(str)  # a shot's photo and plots are on screen
    run_finished = Signal(object)  # the runner's report

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        self.bridge = RunBridge(self)
        self.bridge.run_event.connect(self.on_event)
        self._unsub_runner = None
        self._last: str | None = None
        self._photo_worker = None

        split = QSplitter(Qt.Orientation.Horizontal)
        self.body.addWidget(split, 1)

        # left: fire, series, counters, shots
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        self.fire_button = QPushButton("FIRE\n(space bar)")
        f = QFont(self.font())
        f.setPointSizeF(f.pointSizeF() * 2.0)
        f.setBold(True)
        self.fire_button.setFont(f)
        self.fire_button.setMinimumHeight(110)
        self.fire_button.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Fixed)
        ll.addWidget(self.fire_button)
        series = QGroupBox("Series (fires by itself)")
        sg = QGridLayout(series)
        self.series_count = QSpinBox()
        self.series_count.setRange(1, 1000)
        self.series_count.setValue(10)
        self.series_interval = QDoubleSpinBox()
        self.series_interval.setRange(0, 60)
        self.series_interval.setValue(4.0)
        self.series_interval.setSuffix(" s")
        sg.addWidget(QLabel("Shots:"), 0, 0)
        sg.addWidget(self.series_count, 0, 1)
        sg.addWidget(QLabel("Every:"), 1, 0)
        sg.addWidget(self.series_interval, 1, 1)
        self.series_button = QPushButton("Start series")
        self.stop_button = QPushButton("Stop")
        self.stop_button.setEnabled(False)
        sg.addWidget(self.series_button, 2, 0)
        sg.addWidget(self.stop_button, 2, 1)
        ll.addWidget(series)
        self.counters = QLabel("")
        self.counters.setWordWrap(True)
        f2 = QFont(self.font())
        f2.setPointSizeF(f2.pointSizeF() * 1.15)
        self.counters.setFont(f2)
        ll.addWidget(self.counters)
        self.camera_label = QLabel("")  # battery and card, as the camera reports them
        self.camera_label.setWordWrap(True)
        ll.addWidget(self.camera_label)
        ll.addWidget(QLabel("Shots (newest first):"))
        self.shot_list = QListWidget()
        self.shot_list.setMinimumWidth(250)
        ll.addWidget(self.shot_list, 1)
        row = QHBoxLayout()
        self.delete_button = QPushButton("Delete shot")
        self.delete_button.setToolTip("Leave the shot out of processing (its file is kept)")
        self.retake_button = QPushButton("Retake")
        self.retake_button.setToolTip("Delete the selected shot and fire again")
        row.addWidget(self.delete_button)
        row.addWidget(self.retake_button)
        ll.addLayout(row)
        split.addWidget(left)

        # right: photo + flags above, the three hemispheres below
        right = QSplitter(Qt.Orientation.Vertical)
        top = QWidget()
        tl = QVBoxLayout(top)
        tl.setContentsMargins(0, 0, 0, 0)
        self.photo = ImageView(placeholder="Press FIRE (or the space bar) for the first shot.")
        self.photo.overlays.append(self._draw_overlays)
        tl.addWidget(self.photo, 1)
        self.flags_label = QLabel("")
        self.flags_label.setWordWrap(True)
        tl.addWidget(self.flags_label)
        right.addWidget(top)
        plots = QWidget()
        pl = QHBoxLayout(plots)
        pl.setContentsMargins(0, 0, 0, 0)
        self.plots = {r: HemispherePlot(r) for r in RINGS}
        for r in RINGS:
            pl.addWidget(self.plots[r])
        right.addWidget(plots)
        right.setStretchFactor(0, 3)
        right.setStretchFactor(1, 2)
        split.addWidget(right)
        split.setStretchFactor(1, 1)

        self.fire_button.clicked.connect(self.fire)
        self.series_button.clicked.connect(self.start_series)
        self.stop_button.clicked.connect(self.stop)
        self.delete_button.clicked.connect(self.delete_selected)
        self.retake_button.clicked.connect(self.retake_selected)
        self.shot_list.currentItemChanged.connect(self._selected)
        self.listen(AppEvent.SESSION, lambda _: self.on_show())
        self.listen(AppEvent.CAMERA, lambda _: self.refresh())
        self.listen(AppEvent.TARGET_SAVED, lambda _: self.on_show())
        self.listen(AppEvent.CALIBRATION_SAVED, lambda _: self.on_show())
        self.refresh()

    # -- set up ---------------------------------------------------------------------------
    prepared = Signal(list)  # what is still missing for the coverage plot (empty: ready)

    def on_show(self) -> None:
        """Place the boards and spheres (marks + calibration) on a worker so shots can be
        binned; then say what is missing."""
        if self.state.session is None or self.state.capture.running:
            self.refresh()
            return
        ref = next(self.state.reference_candidates(), None)
        self.work(self.state.capture.prepare, ref, on_result=self._prepared)

    def _prepared(self, missing: list) -> None:
        unreadable = self.state.capture.unreadable
        if missing:
            self.info(
                "Shots will be stored, but the coverage plot needs " + " and ".join(missing) + ".",
                "warn",
            )
        elif unreadable:
            more = f" (and {len(unreadable) - 1} more)" if len(unreadable) > 1 else ""
            self.info(
                f"{len(unreadable)} photo(s) cannot be read; the coverage plot goes on without"
                f" them: {unreadable[0]}{more}",
                "warn",
            )
        elif self.banner.kind == "warn":
            self.banner.hide()
        self.refresh()
        self.prepared.emit(missing)

    # -- slots ----------------------------------------------------------------------------
    def fire(self) -> None:
        """One shot (the Fire button, the space bar, a foot pedal)."""
        self._start(1, interval_s=0.0)

    def start_series(self) -> None:
        self._start(self.series_count.value(), interval_s=self.series_interval.value())

    def _start(self, count: int, interval_s: float) -> None:
        cap = self.state.capture
        if cap.running:
            return
        try:
            cap.interval_s = interval_s
            runner = cap.make_runner(self.state.camera.camera, count)
        except Exception as exc:
            self.error(str(exc))
            return
        self._unsub_runner = runner.subscribe(self.bridge.run_event.emit)
        runner.start()
        self.refresh()

    def stop(self) -> None:
        """Cancel the run: the shot being stored is stored first."""
        if self.state.capture.runner is not None:
            self.state.capture.runner.cancel()
            self.info("Stopping after the current shot …")

    def delete_selected(self) -> None:
        item = self.shot_list.currentItem()
        if item is None:
            return
        sid = item.data(Qt.ItemDataRole.UserRole)
        try:
            self.state.capture.delete_shot(sid)
        except Exception as exc:
            self.error(str(exc))
            return
        self.info(f"Shot {sid} left out (its file stays in the session).", "ok")
        self.refresh()

    def retake_selected(self) -> None:
        if self.state.capture.running:
            return
        self.delete_selected()
        self.fire()

    # -- runner events (GUI thread) ---------------------------------------------------------
    def on_event(self, event) -> None:
        cap = self.state.capture
        if event.kind is RunEventKind.SHOT:
            res = cap.on_run_event(event)
            if res is not None:
                self._last = res.shot_id
                self._show_shot(res.shot_id)
                if "exposure_changed" in res.flags:  # the lock: tell the operator at once
                    self.info(
                        f"Shot {res.shot_id}: exposure changed: {res.flags['exposure_changed']}."
                        " Set the camera back, then retake it.",
                        "warn",
                    )
        elif event.kind is RunEventKind.CAMERA:
            self.camera_label.setText(f"Camera: {event.message}")
        elif event.kind in (
            RunEventKind.MISSING, RunEventKind.PAUSED, RunEventKind.RESUMED, RunEventKind.WARNING
        ):
            self.info(event.message, "warn")
        elif event.kind is RunEventKind.STATE:
            self.state.camera.note(event.status.state.value)
        elif event.kind is RunEventKind.FINISHED:
            rep = event.report
            if self._unsub_runner:
                self._unsub_runner()
                self._unsub_runner = None
            self.state.camera.note("ready")
            kind = "ok" if rep.stopped.value == "done" else "warn"
            if rep.stopped.value == "failed":
                kind = "error"
            if rep.target > 1 or kind != "ok":
                self.info(f"Run {rep.stopped.value}: {rep.reason}.", kind)
            self.run_finished.emit(rep)
        self.refresh()

    # -- views ------------------------------------------------------------------------------
    def _selected(self, item, _prev=None) -> None:
        if item is not None:
            self._show_shot(item.data(Qt.ItemDataRole.UserRole))

    def _show_shot(self, shot_id: str) -> None:
        """Decode the shot's photo on a worker, then show it (JPEG decoding can take > 50 ms)."""
        res = self.state.capture.results.get(shot_id)
        if res is None:
            return
        self._shown = res
        self._update_plots()

        def shown(rgb):
            if getattr(self, "_shown", None) is res:
                self.photo.set_image(rgb, keep_view=True)
                self.shot_shown.emit(res.shot_id)

        self.work(decode_photo_file, res.path, on_result=shown)
        self._update_flags(res)

    def _update_flags(self, res) -> None:
        c = theme.colors()
        if res.flags:
            lines = [f"⚠ {FLAGS.get(k, k)}: {v}" for k, v in res.flags.items()]
            self.flags_label.setStyleSheet(f"color: {c['bad'].name()}; font-weight: bold;")
            self.flags_label.setText(
                f"Shot {res.shot_id}: "
                + "\n".join(lines)
                + "\nRetake it, or keep it and reject it later."
            )
        else:
            self.flags_label.setStyleSheet(f"color: {c['good'].name()};")
            cards = ", ".join(f"{k} {v:.3f}" for k, v in res.cards.items())
            self.flags_label.setText(
                f"Shot {res.shot_id}: no problems found."
                + (f" Gray cards (linear): {cards}." if cards else "")
            )

    def _update_plots(self) -> None:
        snaps = self.state.capture.ring_snapshots()
        for r, plot in self.plots.items():
            plot.set_snapshot(snaps[r], self._last)

    def refresh(self) -> None:
        cap = self.state.capture
        running = cap.running
        has_session = self.state.session is not None
        can_fire = has_session and self.state.camera.connected and not running
        self.fire_button.setEnabled(can_fire)
        self.series_button.setEnabled(can_fire)
        self.stop_button.setEnabled(running)
        self.retake_button.setEnabled(can_fire)
        cnt = cap.counters()
        self.counters.setText(
            f"<b>{cnt['stored']}</b> stored of {cnt['target']} planned · "
            f"<b>{cnt['flagged']}</b> flagged · {cnt['rejected']} deleted<br>"
            f"{cnt['left']} to go · about {_fmt_eta(cnt['eta_s'])} left at this pace"
        )
        # the list, newest first
        c = theme.colors()
        current = self.shot_list.currentItem()
        cur_id = current.data(Qt.ItemDataRole.UserRole) if current else None
        self.shot_list.blockSignals(True)
        self.shot_list.clear()
        for sid in reversed(list(cap.results)):
            res = cap.results[sid]
            if res.rejected:
                text, col = f"{sid}  deleted", c["dim"]
            elif res.flags:
                text = f"{sid}  ⚠ " + ", ".join(FLAGS.get(k, k) for k in res.flags)
                col = c["bad"]
            else:
                text, col = f"{sid}  ok", c["text"]
            item = QListWidgetItem(text)
            item.setData(Qt.ItemDataRole.UserRole, sid)
            item.setForeground(col)
            self.shot_list.addItem(item)
            if sid == (self._last if cur_id is None or running else cur_id):
                self.shot_list.setCurrentItem(item)
        self.shot_list.blockSignals(False)
        self._update_plots()
        if not has_session:
            self.set_hint("Open or create a session first (Setup).")
        elif not self.state.camera.connected:
            self.set_hint("Connect the camera on the Setup page.")
        elif running:
            self.set_hint("Capturing … move the flash to the next place between shots.")
        elif not cnt["stored"]:
            self.set_hint("Hold the flash up, aim it at the target, press FIRE or the space bar.")
        else:
            nxt = self.plots["top"].snapshot.next_direction if self.plots["top"].snapshot else None
            where = (
                f" Next, light the top board from θ {nxt[0]:.0f}°, φ {nxt[1]:.0f}° (red arrow)."
                if nxt is not None
                else ""
            )
            self.set_hint(f"Move the flash and fire again.{where}")

    def _draw_overlays(self, p, view: ImageView) -> None:
        res = getattr(self, "_shown", None)
        if res is None or view.image is None:
            return
        target = self.state.session.target if self.state.session is not None else None
        for _hid, x, y in res.highlights:
            q = view.to_widget(x, y)
            p.setPen(QPen(QColor("#ff1744"), 2))
            p.setBrush(Qt.BrushStyle.NoBrush)
            p.drawEllipse(q, 9, 9)
            p.drawLine(q + QPointF(-14, 0), q + QPointF(-5, 0))
            p.drawLine(q + QPointF(5, 0), q + QPointF(14, 0))
        for card in Target.read(target or {}, partial=True).gray_cards:
            if card.corners_px is None or card.id not in res.cards:
                continue
            xs = [a[0] for a in card.corners_px]
            ys = [a[1] for a in card.corners_px]
            at = view.to_widget(max(xs), min(ys))
            text = f"{card.id}: {res.cards[card.id]:.3f}"
            fm = p.fontMetrics()
            r = QRectF(
                at.x() + 4, at.y() - fm.height(), fm.horizontalAdvance(text) + 8, fm.height() + 2
            )
            p.setPen(Qt.PenStyle.NoPen)
            p.setBrush(QBrush(QColor(0, 0, 0, 170)))
            p.drawRoundedRect(r, 3, 3)
            p.setPen(QColor("#ffffff"))
            p.drawText(r, Qt.AlignmentFlag.AlignCenter, text)
