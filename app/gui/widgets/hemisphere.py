"""The hemisphere coverage plot of one ring: seen from above, equal-area (a view of
:class:`app.models.coverage.RingCoverage`; it computes nothing)."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt
from PySide6.QtGui import QBrush, QColor, QFont, QPainter, QPainterPath, QPen
from PySide6.QtWidgets import QSizePolicy, QWidget

from app.gui import theme
from app.models.coverage import RING_TITLES, RingCoverage, equal_area_xy


class HemispherePlot(QWidget):
    """Bins shaded by coverage, one dot per shot and board, an arrow to the most useful next
    flash."""

    def __init__(self, ring: str, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.ring = ring
        self.snapshot: RingCoverage | None = None
        self.last_shot: str | None = None
        self.setMinimumSize(200, 230)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.setToolTip(
            f"{RING_TITLES[ring]}: light directions in the boards' own frames, seen from above"
            " (equal-area). Circles: the 81 bonn81 directions, filled as they get covered."
            " Arrow: where the next flash would help most."
        )

    def set_snapshot(self, snap: RingCoverage, last_shot: str | None = None) -> None:
        self.snapshot = snap
        self.last_shot = last_shot
        self.update()

    @property
    def point_count(self) -> int:
        return 0 if self.snapshot is None else len(self.snapshot.points)

    def _geometry(self) -> tuple[QPointF, float, float]:
        title_h = 2.2 * self.fontMetrics().height()
        side = min(self.width(), self.height() - title_h - self.fontMetrics().height())
        r = max(10.0, side / 2 - 14)
        return QPointF(self.width() / 2, title_h + r + 10), r, title_h

    def paintEvent(self, e) -> None:  # noqa: N802
        c = theme.colors()
        p = QPainter(self)
        p.setRenderHint(QPainter.RenderHint.Antialiasing)
        centre, R, title_h = self._geometry()

        def at(xy: np.ndarray) -> QPointF:
            return QPointF(centre.x() + R * xy[0], centre.y() - R * xy[1])

        # title and covered fraction
        snap = self.snapshot
        f = QFont(self.font())
        f.setBold(True)
        f.setPointSizeF(f.pointSizeF() * 1.1)
        p.setFont(f)
        p.setPen(c["text"])
        p.drawText(
            QRectF(0, 0, self.width(), title_h * 0.55),
            Qt.AlignmentFlag.AlignCenter,
            RING_TITLES[self.ring],
        )
        p.setFont(self.font())
        sub = (
            "no boards placed yet"
            if snap is None or not len(snap.bins)
            else (f"{len(snap.points)} lights · {100 * snap.covered_fraction:.0f}% covered")
        )
        p.setPen(c["dim"])
        p.drawText(
            QRectF(0, title_h * 0.5, self.width(), title_h * 0.5), Qt.AlignmentFlag.AlignCenter, sub
        )

        # disk, θ circles at 30° and 60°, φ = 0 axis label
        p.setPen(QPen(c["grid"], 1))
        p.setBrush(QBrush(c["plot_bg"]))
        p.drawEllipse(centre, R, R)
        p.setBrush(Qt.BrushStyle.NoBrush)
        for theta in (30, 60):
            r = R * float(np.linalg.norm(equal_area_xy(theta, 0)))
            p.setPen(QPen(c["grid"], 1, Qt.PenStyle.DashLine))
            p.drawEllipse(centre, r, r)
        p.setPen(c["dim"])
        p.drawText(QPointF(centre.x() + R + 3, centre.y() + 4), "φ0")

        if snap is None:
            self._theta_labels(p, centre, R, c)
            p.end()
            return
        # bins: radius of a disk of 1/81 of the (equal-area) hemisphere
        cell = R * 0.07
        good = c["good"]
        for xy, score in zip(snap.bin_xy, snap.bin_score, strict=True):
            fill = QColor(good)
            fill.setAlphaF(0.08 + 0.82 * float(score))
            p.setPen(QPen(c["grid"], 0.8))
            p.setBrush(QBrush(fill))
            p.drawEllipse(at(xy), cell, cell)
        # lights
        p.setPen(Qt.PenStyle.NoPen)
        for xy, sid in zip(snap.points, snap.shot_ids, strict=True):
            last = sid == self.last_shot
            p.setBrush(QBrush(c["accent"] if last else c["highlight"]))
            p.drawEllipse(at(xy), 5.0 if last else 3.2, 5.0 if last else 3.2)
        # the next most useful direction
        if snap.next_direction is not None:
            tip = at(equal_area_xy(*snap.next_direction))
            pen = QPen(c["bad"], 2.5)
            p.setPen(pen)
            p.setBrush(Qt.BrushStyle.NoBrush)
            p.drawEllipse(tip, cell + 4, cell + 4)  # the bin to light next, even at the centre
            p.drawLine(centre, tip)
            v = tip - centre
            n = max(1e-6, float(np.hypot(v.x(), v.y())))
            u = QPointF(v.x() / n, v.y() / n)
            w = QPointF(-u.y(), u.x())
            head = QPainterPath(tip)
            head.lineTo(tip - u * 12 + w * 6)
            head.lineTo(tip - u * 12 - w * 6)
            head.closeSubpath()
            p.setBrush(QBrush(c["bad"]))
            p.drawPath(head)
            p.setPen(c["text"])
            t, ph = snap.next_direction
            p.drawText(
                QRectF(
                    0,
                    self.height() - self.fontMetrics().height() - 2,
                    self.width(),
                    self.fontMetrics().height() + 2,
                ),
                Qt.AlignmentFlag.AlignCenter,
                f"next: θ {t:.0f}°, φ {ph:.0f}°",
            )
        self._theta_labels(p, centre, R, c)
        p.end()

    def _theta_labels(self, p: QPainter, centre: QPointF, R: float, c) -> None:
        """θ 30° and 60° on their circles, drawn last so bins and dots do not hide them."""
        fm = self.fontMetrics()
        for theta in (30, 60):
            r = R * float(np.linalg.norm(equal_area_xy(theta, 0)))
            label = f"{theta}°"
            at = QPointF(centre.x() + r * 0.7071, centre.y() + r * 0.7071)
            box = QRectF(
                at.x() - fm.horizontalAdvance(label) / 2 - 2,
                at.y() - fm.height() / 2,
                fm.horizontalAdvance(label) + 4,
                fm.height(),
            )
            back = QColor(c["plot_bg"])
            back.setAlphaF(0.85)
            p.fillRect(box, back)
            p.setPen(c["dim"])
            p.drawText(box, Qt.AlignmentFlag.AlignCenter, label)
