"""Small charts for the Calibrate page: per-image error bars (click to reject) and a heat map of
where the corners fell in the frame."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import QRectF, Qt, Signal
from PySide6.QtGui import QBrush, QColor, QMouseEvent, QPainter, QPen
from PySide6.QtWidgets import QSizePolicy, QWidget

from app.gui import theme


class ErrorBars(QWidget):
    """One horizontal bar per calibration image: its RMS reprojection error in pixels.

    Rejected images are drawn struck through; clicking a bar emits ``toggled(name)``.
    """

    toggled = Signal(str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        # (name, error px or None, rejected, selected[, status shown without an error])
        self.rows: list[tuple] = []
        self.limit_px = 1.0
        self.setMinimumHeight(120)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Preferred)
        self.setToolTip("Reprojection error per photo. Click a bar to leave that photo out.")

    def set_rows(self, rows: list[tuple]) -> None:
        self.rows = rows
        self.setMinimumHeight(max(120, self._row_h() * (len(rows) + 1) + 12))
        self.update()

    def _row_h(self) -> int:
        return self.fontMetrics().height() + 8

    def _label_w(self) -> int:
        fm = self.fontMetrics()
        return min(180, max([fm.horizontalAdvance(n) for n, *_ in self.rows] + [60]) + 10)

    def mousePressEvent(self, e: QMouseEvent) -> None:  # noqa: N802
        i = int((e.position().y() - 6) // self._row_h())
        if 0 <= i < len(self.rows):
            self.toggled.emit(self.rows[i][0])

    def paintEvent(self, e) -> None:  # noqa: N802
        c = theme.colors()
        p = QPainter(self)
        p.setRenderHint(QPainter.RenderHint.Antialiasing)
        fm = self.fontMetrics()
        rh = self._row_h()
        lw = self._label_w()
        errs = [r[1] for r in self.rows if r[1] is not None]
        # scaled to the largest error; the limit line is drawn when it falls on the chart
        top = max(errs + [0.05]) * 1.25
        bar_w = max(40, self.width() - lw - 70)
        if not self.rows:
            p.setPen(c["dim"])
            p.drawText(
                self.rect(),
                Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap,
                "Errors per photo appear here after calibrating.",
            )
            p.end()
            return
        for i, row in enumerate(self.rows):
            name, err, rejected, selected = row[:4]
            status = row[4] if len(row) > 4 else ("left out" if rejected else "no error yet")
            y = 6 + i * rh
            if selected:
                p.fillRect(QRectF(0, y, self.width(), rh), self.palette().alternateBase())
            p.setPen(c["dim"] if rejected else c["text"])
            p.drawText(
                QRectF(2, y, lw - 6, rh),
                Qt.AlignmentFlag.AlignVCenter,
                fm.elidedText(name, Qt.TextElideMode.ElideMiddle, lw - 6),
            )
            if err is None:
                p.drawText(QRectF(lw, y, bar_w + 60, rh), Qt.AlignmentFlag.AlignVCenter, status)
                continue
            w = bar_w * err / top
            col = c["dim"] if rejected else (c["bad"] if err > self.limit_px else c["good"])
            p.fillRect(QRectF(lw, y + 3, w, rh - 6), QBrush(col))
            p.setPen(c["text"])
            label = f"{err:.2f} px" + ("  (left out)" if rejected else "")
            p.drawText(QRectF(lw + w + 4, y, 200, rh), Qt.AlignmentFlag.AlignVCenter, label)
            if rejected:
                p.setPen(QPen(c["text"], 1))
                p.drawLine(lw, int(y + rh / 2), int(lw + w), int(y + rh / 2))
        if not errs:
            pass
        elif self.limit_px <= top:
            x = lw + bar_w * self.limit_px / top
            p.setPen(QPen(c["warn"], 1, Qt.PenStyle.DashLine))
            p.drawLine(int(x), 4, int(x), int(6 + len(self.rows) * rh))
        else:
            p.setPen(c["dim"])
            p.drawText(
                QRectF(lw, 6 + len(self.rows) * rh, bar_w + 60, rh),
                Qt.AlignmentFlag.AlignVCenter,
                f"all under the {self.limit_px:g} px limit",
            )
        p.end()


class CornerHeatMap(QWidget):
    """Corners per cell of the frame (rows down, columns across), with the frame's aspect."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.grid: np.ndarray | None = None
        self.aspect = 1.5
        self.setMinimumSize(240, 170)
        self.setToolTip(
            "Where the checkerboard corners fell in the frame. Empty cells near the"
            " edges leave the lens distortion poorly known: add photos there."
        )

    def set_grid(self, grid: np.ndarray | None, image_size: tuple[int, int] | None = None) -> None:
        self.grid = None if grid is None else np.asarray(grid)
        if image_size:
            self.aspect = image_size[0] / max(1, image_size[1])
        self.update()

    def paintEvent(self, e) -> None:  # noqa: N802
        c = theme.colors()
        p = QPainter(self)
        w = min(self.width() - 4, (self.height() - 4) * self.aspect)
        h = w / self.aspect
        x0, y0 = (self.width() - w) / 2, (self.height() - h) / 2
        p.fillRect(QRectF(x0, y0, w, h), QBrush(c["plot_bg"]))
        if self.grid is not None and self.grid.size:
            rows, cols = self.grid.shape
            top = max(1, int(self.grid.max()))
            for r in range(rows):
                for col in range(cols):
                    v = self.grid[r, col] / top
                    if v <= 0:
                        continue
                    q = QColor(c["highlight"])
                    q.setAlphaF(0.2 + 0.8 * float(v))
                    p.fillRect(
                        QRectF(
                            x0 + col * w / cols, y0 + r * h / rows, w / cols + 0.5, h / rows + 0.5
                        ),
                        q,
                    )
            p.setPen(QPen(c["grid"], 0.5))
            for col in range(1, cols):
                p.drawLine(int(x0 + col * w / cols), int(y0), int(x0 + col * w / cols), int(y0 + h))
            for r in range(1, rows):
                p.drawLine(int(x0), int(y0 + r * h / rows), int(x0 + w), int(y0 + r * h / rows))
        else:
            p.setPen(c["dim"])
            p.drawText(
                QRectF(x0, y0, w, h),
                Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap,
                "Corner coverage of the frame",
            )
        p.setPen(QPen(c["grid"], 1))
        p.setBrush(Qt.BrushStyle.NoBrush)
        p.drawRect(QRectF(x0, y0, w, h))
        p.end()
