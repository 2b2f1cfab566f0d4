"""The live-view panel: the camera's live frames with zoom to 100 %, focus peaking and the
target's board outlines drawn over them.

The frames come from :class:`app.models.live_view.LiveView` on its own thread and reach the GUI
thread through a queued signal; the GUI thread never waits on the camera. The stream stops when
the panel is hidden (another page is shown) and starts again when it is shown, if it was on.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from PySide6.QtCore import QObject, QPointF, Qt, Signal
from PySide6.QtGui import QColor, QPen, QPolygonF
from PySide6.QtWidgets import QCheckBox, QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget

from app.gui.widgets.image_view import ImageView
from app.models.live_view import LiveFrame, LiveView, board_outlines

Outlines = Callable[[], tuple[dict[str, Any] | None, tuple[int, int] | None]]


def _guarded(signal: Any) -> Callable[..., None]:
    """``signal.emit``, quiet once the panel is gone (the stream's thread may outlive it)."""

    def emit(*args: Any) -> None:
        try:
            signal.emit(*args)
        except RuntimeError as exc:
            if "deleted" not in str(exc):
                raise

    return emit


class _Relay(QObject):
    frame = Signal(object)
    stopped = Signal(str, str)


class LiveViewPanel(QWidget):
    """Start/stop, 100 %, focus peaking and outlines above the live image.

    Parameters
    ----------
    camera : callable
        Returns the connected camera (or None).
    marks : callable, optional
        Returns ``(target, photo_size)``: the session's marks and the size of the photo they
        were clicked on, for the board outlines.
    hold : callable, optional
        True while the camera is shooting: the stream pauses (``LiveView.hold``).
    """

    frame_shown = Signal(int)  # the frame's index, once it is on screen
    stopped = Signal(str, str)  # message, kind

    def __init__(
        self,
        camera: Callable[[], Any],
        marks: Outlines | None = None,
        parent: QWidget | None = None,
        hold: Callable[[], bool] | None = None,
    ) -> None:
        super().__init__(parent)
        self._camera = camera
        self._streaming: Any = None  # the camera the stream was started on
        self._marks = marks
        self._wanted = False  # the operator turned it on (resumed when shown again)
        self._relay = _Relay(self)
        self._relay.frame.connect(self._show_frame)
        self._relay.stopped.connect(self._on_stopped)
        self.model = LiveView(_guarded(self._relay.frame), _guarded(self._relay.stopped), hold=hold)
        self.last_frame: LiveFrame | None = None

        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        bar = QHBoxLayout()
        self.start_button = QPushButton("Start live view")
        self.start_button.setCheckable(True)
        self.actual_button = QPushButton("100 %")
        self.actual_button.setCheckable(True)
        self.actual_button.setToolTip("One camera pixel per screen pixel, to judge focus")
        self.peaking_box = QCheckBox("Focus peaking")
        self.peaking_box.setToolTip("Paint the sharp edges red: what is in focus")
        self.outline_box = QCheckBox("Board outlines")
        self.outline_box.setChecked(True)
        self.outline_box.setToolTip("Draw the boards as marked on the Target page")
        self.status = QLabel("Live view is off.")
        for w in (self.start_button, self.actual_button, self.peaking_box, self.outline_box):
            bar.addWidget(w)
        bar.addWidget(self.status, 1)
        lay.addLayout(bar)
        self.view = ImageView(
            placeholder="Press “Start live view” to frame and focus before the first shot."
        )
        self.view.overlays.append(self._draw_outlines)
        lay.addWidget(self.view, 1)

        self.start_button.toggled.connect(self.set_running)
        self.actual_button.toggled.connect(self._zoom)
        self.peaking_box.toggled.connect(self._peaking)
        self.outline_box.toggled.connect(lambda _: self.view.update())
        self.destroyed.connect(lambda *_: self.model.stop())

    # -- slots: one call each into the model -----------------------------------------------
    def set_running(self, on: bool) -> None:
        self._wanted = on
        if on and self.isVisible():
            self._start()
        elif on:  # starts when the panel is shown
            self.status.setText("Live view starts when shown.")
        else:
            self.model.stop()
            self.status.setText("Live view is off.")
        self._sync_button()

    def _start(self) -> None:
        camera = self._camera()
        if camera is None:
            self._wanted = False
            self._sync_button()
            self.status.setText("Connect a camera first.")
            return
        self._streaming = camera
        self.model.start(camera)
        self.status.setText("Starting live view …")

    def _peaking(self, on: bool) -> None:
        self.model.peaking = on

    def _zoom(self, actual: bool) -> None:
        if actual:
            self.view.zoom_to_actual()
        else:
            self.view.reset_view()

    def _sync_button(self) -> None:
        self.start_button.blockSignals(True)
        self.start_button.setChecked(self._wanted)
        self.start_button.setText("Stop live view" if self._wanted else "Start live view")
        self.start_button.blockSignals(False)

    # -- the stream (GUI thread) -------------------------------------------------------------
    def _show_frame(self, frame: LiveFrame) -> None:
        if not self._wanted:
            return
        first = self.last_frame is None or self.last_frame.size != frame.size
        self.last_frame = frame
        self.view.set_image(frame.rgb, keep_view=True)
        if first and self.actual_button.isChecked():
            self.view.zoom_to_actual()
        w, h = frame.size
        peaking = f" · {100 * frame.peaking_fraction:.1f} % in focus" if self.model.peaking else ""
        self.status.setText(f"Live: {w}×{h}, {frame.fps:.1f} frames/s{peaking}")
        self.frame_shown.emit(frame.index)

    def _on_stopped(self, message: str, kind: str) -> None:
        if not self._wanted or self._camera() is not self._streaming:
            # stopped on purpose, or the camera was closed or replaced by the application
            self.status.setText("Live view is off.")
            return
        if kind == "info":
            return  # hidden: resumed when shown
        self._wanted = False
        self._sync_button()
        self.status.setText(message)
        self.stopped.emit(message, kind)

    def showEvent(self, e) -> None:  # noqa: N802
        super().showEvent(e)
        if self._wanted and not self.model.running:
            self._start()

    def hideEvent(self, e) -> None:  # noqa: N802
        self.model.stop()  # the camera is free for the other pages; resumed when shown
        super().hideEvent(e)

    # -- overlays ------------------------------------------------------------------------------
    def _draw_outlines(self, p, view: ImageView) -> None:
        if not self.outline_box.isChecked() or self._marks is None or self.last_frame is None:
            return
        target, photo_size = self._marks()
        outlines = board_outlines(target, photo_size, self.last_frame.size)
        pen = QPen(QColor("#00e5ff"), 2)
        pen.setCosmetic(True)
        p.setPen(pen)
        p.setBrush(Qt.BrushStyle.NoBrush)
        for board_id, corners in outlines:
            poly = QPolygonF([view.to_widget(x, y) for x, y in corners])
            p.drawPolygon(poly)
            c = poly.boundingRect().center()
            half = p.fontMetrics().horizontalAdvance(board_id) / 2
            p.drawText(QPointF(c.x() - half, c.y() + p.fontMetrics().ascent() / 2), board_id)
