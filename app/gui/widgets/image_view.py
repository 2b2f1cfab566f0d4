"""A photo with zoom (wheel), pan (right or middle drag), a loupe and overlays drawn on top.

Mouse presses, moves and releases of the left button are reported in *image* pixel coordinates;
what they mean is decided by a Qt-free model (app.models.marking), not here.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QColor, QImage, QMouseEvent, QPainter, QPen, QTransform, QWheelEvent
from PySide6.QtWidgets import QSizePolicy, QWidget

Overlay = Callable[[QPainter, "ImageView"], None]


def qimage_from_rgb(rgb: np.ndarray) -> QImage:
    """A QImage (owning its pixels) from an (H, W, 3) uint8 RGB array."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.ndim == 2:
        rgb = np.ascontiguousarray(np.repeat(rgb[:, :, None], 3, axis=2))
    h, w, _ = rgb.shape
    return QImage(rgb.data, w, h, 3 * w, QImage.Format.Format_RGB888).copy()


class ImageView(QWidget):
    """Shows one image fitted to the widget; wheel zooms about the cursor, right-drag pans."""

    pressed = Signal(float, float)
    moved = Signal(float, float)
    released = Signal(float, float)
    hovered = Signal(float, float)

    def __init__(self, parent: QWidget | None = None, placeholder: str = "No photo yet") -> None:
        super().__init__(parent)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.setMinimumSize(320, 220)
        self.setMouseTracking(True)
        self.image: QImage | None = None
        self.placeholder = placeholder
        self.overlays: list[Overlay] = []
        self.loupe = False
        self.loupe_zoom = 4.0
        self._zoom = 1.0  # relative to fit
        self._center = QPointF(0, 0)  # image point at the widget's centre
        self._pan_from: QPointF | None = None
        self._cursor: QPointF | None = None
        self._left_down = False

    # -- image and geometry -----------------------------------------------------------------
    def set_image(self, image: QImage | np.ndarray | None, keep_view: bool = False) -> None:
        if isinstance(image, np.ndarray):
            image = qimage_from_rgb(image)
        same_size = (
            self.image is not None and image is not None and self.image.size() == image.size()
        )
        self.image = image
        if not (keep_view and same_size):
            self.reset_view()
        self.update()

    def reset_view(self) -> None:
        self._zoom = 1.0
        if self.image is not None:
            self._center = QPointF(self.image.width() / 2, self.image.height() / 2)
        self.update()

    def scale(self) -> float:
        """Screen pixels per image pixel."""
        if self.image is None or self.image.width() == 0:
            return 1.0
        fit = min(self.width() / self.image.width(), self.height() / self.image.height())
        return fit * self._zoom

    def transform(self) -> QTransform:
        """Image → widget coordinates."""
        s = self.scale()
        t = QTransform()
        t.translate(self.width() / 2, self.height() / 2)
        t.scale(s, s)
        t.translate(-self._center.x(), -self._center.y())
        return t

    def to_image(self, p: QPointF) -> QPointF:
        inv, _ = self.transform().inverted()
        return inv.map(p)

    def to_widget(self, x: float, y: float) -> QPointF:
        return self.transform().map(QPointF(x, y))

    def zoom_to_actual(self) -> None:
        """Show the image at 100 %: one image pixel to one screen pixel, about the centre."""
        if self.image is None or self.image.width() == 0:
            return
        fit = min(self.width() / self.image.width(), self.height() / self.image.height())
        self._zoom = 1.0 / fit if fit > 0 else 1.0
        self.update()

    def zoom_by(self, factor: float, about: QPointF | None = None) -> None:
        if self.image is None:
            return
        about = about or QPointF(self.width() / 2, self.height() / 2)
        before = self.to_image(about)
        self._zoom = float(np.clip(self._zoom * factor, 1.0, 40.0))
        after = self.to_image(about)
        self._center += before - after
        self.update()

    # -- events -----------------------------------------------------------------------------
    def wheelEvent(self, e: QWheelEvent) -> None:  # noqa: N802
        steps = e.angleDelta().y() / 120.0
        self.zoom_by(1.25**steps, e.position())

    def mousePressEvent(self, e: QMouseEvent) -> None:  # noqa: N802
        if e.button() in (Qt.MouseButton.RightButton, Qt.MouseButton.MiddleButton):
            self._pan_from = e.position()
        elif e.button() == Qt.MouseButton.LeftButton and self.image is not None:
            self._left_down = True
            p = self.to_image(e.position())
            self.pressed.emit(p.x(), p.y())

    def mouseMoveEvent(self, e: QMouseEvent) -> None:  # noqa: N802
        self._cursor = e.position()
        if self._pan_from is not None:
            d = (e.position() - self._pan_from) / self.scale()
            self._center -= d
            self._pan_from = e.position()
        elif self.image is not None:
            p = self.to_image(e.position())
            (self.moved if self._left_down else self.hovered).emit(p.x(), p.y())
        self.update()

    def mouseReleaseEvent(self, e: QMouseEvent) -> None:  # noqa: N802
        if e.button() in (Qt.MouseButton.RightButton, Qt.MouseButton.MiddleButton):
            self._pan_from = None
        elif e.button() == Qt.MouseButton.LeftButton and self._left_down:
            self._left_down = False
            p = self.to_image(e.position())
            self.released.emit(p.x(), p.y())

    def leaveEvent(self, e) -> None:  # noqa: N802
        self._cursor = None
        self.update()

    def mouseDoubleClickEvent(self, e: QMouseEvent) -> None:  # noqa: N802
        if e.button() in (Qt.MouseButton.RightButton, Qt.MouseButton.MiddleButton):
            self.reset_view()

    # -- painting ---------------------------------------------------------------------------
    def paintEvent(self, e) -> None:  # noqa: N802
        p = QPainter(self)
        p.fillRect(self.rect(), self.palette().base())
        if self.image is None:
            p.setPen(self.palette().placeholderText().color())
            f = p.font()
            f.setPointSizeF(f.pointSizeF() * 1.3)
            p.setFont(f)
            p.drawText(
                self.rect(),
                Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap,
                self.placeholder,
            )
            p.end()
            return
        p.setRenderHint(QPainter.RenderHint.SmoothPixmapTransform, self._zoom < 4)
        p.save()
        p.setTransform(self.transform())
        p.drawImage(QPointF(0, 0), self.image)
        p.restore()
        p.setRenderHint(QPainter.RenderHint.Antialiasing, True)
        for overlay in self.overlays:
            p.save()
            overlay(p, self)
            p.restore()
        if self.loupe and self._cursor is not None and self._pan_from is None:
            c = self.to_image(self._cursor)
            if 0 <= c.x() < self.image.width() and 0 <= c.y() < self.image.height():
                self._draw_loupe(p, self._cursor, self.image)
        p.end()

    def _draw_loupe(self, p: QPainter, at: QPointF, image: QImage) -> None:
        size = 150.0
        src_half = size / 2 / (self.scale() * self.loupe_zoom)
        c = self.to_image(at)
        src = QRectF(c.x() - src_half, c.y() - src_half, 2 * src_half, 2 * src_half)
        # place the loupe up-right of the cursor, inside the widget
        x = at.x() + 24 if at.x() + 24 + size < self.width() else at.x() - 24 - size
        y = at.y() - 24 - size if at.y() - 24 - size > 0 else at.y() + 24
        dst = QRectF(x, y, size, size)
        p.save()
        p.setRenderHint(QPainter.RenderHint.SmoothPixmapTransform, False)
        p.fillRect(dst, QColor("black"))
        p.drawImage(dst, image, src)
        # the overlays inside the loupe too, so a corner can be placed on the mark exactly
        k = size / src.width()
        t = QTransform()
        t.translate(dst.x(), dst.y())
        t.scale(k, k)
        t.translate(-src.x(), -src.y())
        p.setClipRect(dst)
        saved = self.transform
        self.transform = lambda: t  # type: ignore[method-assign]
        try:
            for overlay in self.overlays:
                p.save()
                overlay(p, self)
                p.restore()
        finally:
            self.transform = saved  # type: ignore[method-assign]
        p.setClipping(False)
        pen = QPen(QColor("#ffffff"), 1)
        p.setPen(pen)
        p.drawLine(
            QPointF(dst.center().x() - 8, dst.center().y()),
            QPointF(dst.center().x() + 8, dst.center().y()),
        )
        p.drawLine(
            QPointF(dst.center().x(), dst.center().y() - 8),
            QPointF(dst.center().x(), dst.center().y() + 8),
        )
        p.setPen(QPen(self.palette().highlight().color(), 2))
        p.drawRect(dst)
        p.restore()
