"""Small painted widgets of the review and preview pages: a clickable hemisphere (direction
picker), a scatter plot (average BRDF before/after smoothing), a light-coverage disk. They draw
what they are given; the mapping between clicks and directions is Qt-free
(:mod:`app.models.preview`)."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QBrush, QColor, QMouseEvent, QPainter, QPen
from PySide6.QtWidgets import QSizePolicy, QWidget

from app.gui import theme
from app.models.preview import direction_to_disk, disk_to_direction

_BONN_RINGS = (15, 30, 45, 60, 75)


class _Disk(QWidget):
    """A unit disk seen from above: θ = 90° at the rim, φ = 0 to the right, 90° up."""

    def __init__(self, title: str, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.title = title
        self.setMinimumSize(170, 190)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)

    def _geometry(self) -> tuple[QPointF, float]:
        r = max(10.0, min(self.width(), self.height() - 22) / 2.0 - 8)
        return QPointF(self.width() / 2.0, 22 + (self.height() - 22) / 2.0), r

    def at(self, theta: float, phi: float) -> QPointF:
        c, r = self._geometry()
        x, y = direction_to_disk(theta, phi)
        return QPointF(c.x() + r * x, c.y() - r * y)

    def disk_xy(self, pos: QPointF) -> tuple[float, float]:
        c, r = self._geometry()
        return ((pos.x() - c.x()) / r, -(pos.y() - c.y()) / r)

    def _frame(self, p: QPainter) -> None:
        col = theme.colors()
        c, r = self._geometry()
        p.setRenderHint(QPainter.RenderHint.Antialiasing, True)
        p.fillRect(self.rect(), col["plot_bg"])
        p.setPen(col["text"])
        p.drawText(QRectF(0, 2, self.width(), 18), Qt.AlignmentFlag.AlignCenter, self.title)
        p.setPen(QPen(col["grid"], 1))
        p.setBrush(Qt.BrushStyle.NoBrush)
        p.drawEllipse(c, r, r)
        for t in _BONN_RINGS:
            s = r * np.sin(np.radians(t))
            p.drawEllipse(c, s, s)
        p.drawLine(QPointF(c.x() - r, c.y()), QPointF(c.x() + r, c.y()))
        p.drawLine(QPointF(c.x(), c.y() - r), QPointF(c.x(), c.y() + r))


class HemispherePicker(_Disk):
    """Click or drag to pick a direction; ``picked(θ, φ)`` in degrees."""

    picked = Signal(float, float)

    def __init__(self, title: str, parent: QWidget | None = None) -> None:
        super().__init__(title, parent)
        self.direction = (0.0, 0.0)
        self.marks: list[tuple[float, float]] = []  # e.g. the measured directions
        self.setCursor(Qt.CursorShape.CrossCursor)
        self.setToolTip(f"{title}: click or drag to choose θ (from the centre) and φ")

    def set_direction(self, theta: float, phi: float) -> None:
        self.direction = (float(theta), float(phi))
        self.update()

    def click_at(self, pos: QPointF) -> tuple[float, float]:
        d = disk_to_direction(*self.disk_xy(pos))
        self.set_direction(*d)
        self.picked.emit(*d)
        return d

    def mousePressEvent(self, e: QMouseEvent) -> None:  # noqa: N802
        if e.button() == Qt.MouseButton.LeftButton:
            self.click_at(e.position())

    def mouseMoveEvent(self, e: QMouseEvent) -> None:  # noqa: N802
        if e.buttons() & Qt.MouseButton.LeftButton:
            self.click_at(e.position())

    def paintEvent(self, e) -> None:  # noqa: N802
        p = QPainter(self)
        self._frame(p)
        col = theme.colors()
        p.setPen(Qt.PenStyle.NoPen)
        p.setBrush(QBrush(col["dim"]))
        for t, ph in self.marks:
            p.drawEllipse(self.at(t, ph), 2.0, 2.0)
        p.setBrush(QBrush(col["accent"]))
        p.setPen(QPen(col["text"], 1))
        p.drawEllipse(self.at(*self.direction), 6.0, 6.0)
        p.end()


class CoverageDisk(_Disk):
    """Light directions of one view as dots, the view direction as a cross."""

    def __init__(self, title: str, parent: QWidget | None = None) -> None:
        super().__init__(title, parent)
        self.setMinimumSize(130, 150)
        self.lights = np.zeros((0, 2))
        self.view: tuple[float, float] | None = None

    def set_data(self, lights: np.ndarray, view: tuple[float, float] | None) -> None:
        self.lights = np.asarray(lights, dtype=np.float64).reshape(-1, 2)
        self.view = view
        self.update()

    def paintEvent(self, e) -> None:  # noqa: N802
        p = QPainter(self)
        self._frame(p)
        col = theme.colors()
        p.setPen(Qt.PenStyle.NoPen)
        p.setBrush(QBrush(col["highlight"]))
        for t, ph in self.lights:
            p.drawEllipse(self.at(t, ph), 3.0, 3.0)
        if self.view is not None:
            p.setPen(QPen(col["bad"], 2))
            c = self.at(*self.view)
            p.drawLine(c + QPointF(-6, 0), c + QPointF(6, 0))
            p.drawLine(c + QPointF(0, -6), c + QPointF(0, 6))
        p.end()


class ScatterPlot(QWidget):
    """Series of (x, y) points with axes; each series (label, xs, ys, colour, filled)."""

    def __init__(self, title: str, xlabel: str, ylabel: str, parent: QWidget | None = None):
        super().__init__(parent)
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel
        self.series: list[tuple[str, np.ndarray, np.ndarray, str, bool]] = []
        self.setMinimumSize(260, 200)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)

    def set_series(self, series: list[tuple[str, np.ndarray, np.ndarray, str, bool]]) -> None:
        self.series = [(a, np.asarray(x, float), np.asarray(y, float), c, f)
                       for a, x, y, c, f in series]  # fmt: skip
        self.update()

    @property
    def point_count(self) -> int:
        return sum(len(x) for _, x, _, _, _ in self.series)

    def paintEvent(self, e) -> None:  # noqa: N802
        col = theme.colors()
        p = QPainter(self)
        p.setRenderHint(QPainter.RenderHint.Antialiasing, True)
        p.fillRect(self.rect(), col["plot_bg"])
        left, top, right, bottom = 52, 24, 12, 36
        plot = QRectF(left, top, self.width() - left - right, self.height() - top - bottom)
        p.setPen(col["text"])
        p.drawText(QRectF(0, 2, self.width(), 18), Qt.AlignmentFlag.AlignCenter, self.title)
        p.drawText(QRectF(left, self.height() - 18, plot.width(), 16),
                   Qt.AlignmentFlag.AlignCenter, self.xlabel)  # fmt: skip
        p.save()
        p.translate(12, top + plot.height() / 2)
        p.rotate(-90)
        p.drawText(QRectF(-plot.height() / 2, -8, plot.height(), 16),
                   Qt.AlignmentFlag.AlignCenter, self.ylabel)  # fmt: skip
        p.restore()
        p.setPen(QPen(col["grid"], 1))
        p.drawRect(plot)
        xs = [x for _, x, _, _, _ in self.series if len(x)]
        ys = [y for _, _, y, _, _ in self.series if len(y)]
        if not xs:
            p.setPen(col["dim"])
            p.drawText(plot, Qt.AlignmentFlag.AlignCenter, "no data yet: process the session")
            p.end()
            return
        x0, x1 = 0.0, max(90.0, float(max(x.max() for x in xs)))
        y0 = 0.0
        y1 = float(max(y.max() for y in ys)) * 1.1 or 1.0
        for k in range(4):
            v = y0 + (y1 - y0) * k / 3
            yy = plot.bottom() - plot.height() * k / 3
            p.setPen(QPen(col["grid"], 1, Qt.PenStyle.DotLine))
            p.drawLine(QPointF(plot.left(), yy), QPointF(plot.right(), yy))
            p.setPen(col["dim"])
            p.drawText(QRectF(0, yy - 8, left - 4, 16), Qt.AlignmentFlag.AlignRight, f"{v:.2g}")
        for t in (0, 30, 60, 90):
            xx = plot.left() + plot.width() * (t - x0) / (x1 - x0)
            p.drawText(QRectF(xx - 20, plot.bottom() + 2, 40, 14), Qt.AlignmentFlag.AlignCenter,
                       f"{t}°")  # fmt: skip
        ly = plot.top() + 4
        for label, x, y, c, filled in self.series:
            qc = QColor(c)
            p.setPen(QPen(qc, 1.2))
            p.setBrush(QBrush(qc) if filled else Qt.BrushStyle.NoBrush)
            for a, b in zip(x, y, strict=True):
                px = plot.left() + plot.width() * (a - x0) / (x1 - x0)
                py = plot.bottom() - plot.height() * (b - y0) / (y1 - y0)
                p.drawEllipse(QPointF(px, py), 2.6, 2.6)
            lw = p.fontMetrics().horizontalAdvance(label) + 8
            p.drawEllipse(QPointF(plot.right() - lw - 12, ly + 7), 3.5, 3.5)
            p.setPen(col["text"])
            p.drawText(QRectF(plot.right() - lw - 4, ly, lw, 16), Qt.AlignmentFlag.AlignLeft, label)
            ly += 16
        p.end()
