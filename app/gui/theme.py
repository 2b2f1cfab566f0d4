"""Dark and light palettes that follow the system's colour scheme.

Qt 6.5+ reports the desktop's scheme (``QStyleHints.colorScheme``) and signals its changes; where
it is unknown (a bare X server, CI) the light palette is used. Colours for the plots come from
:func:`colors` so they stay readable on both.
"""

from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtGui import QColor, QGuiApplication, QPalette
from PySide6.QtWidgets import QApplication

_DARK = {
    "window": "#232629",
    "base": "#1b1e20",
    "alt": "#2a2e32",
    "text": "#eff0f1",
    "dim": "#a0a4a8",
    "button": "#31363b",
    "highlight": "#3daee9",
    "accent": "#f67400",
    "good": "#27ae60",
    "warn": "#f9a825",
    "bad": "#e74c3c",
    "plot_bg": "#15181a",
    "grid": "#4d5257",
}
_LIGHT = {
    "window": "#eff0f1",
    "base": "#ffffff",
    "alt": "#f5f6f7",
    "text": "#1d1f21",
    "dim": "#5c6166",
    "button": "#e3e5e7",
    "highlight": "#2980b9",
    "accent": "#d35400",
    "good": "#1e8449",
    "warn": "#b9770e",
    "bad": "#c0392b",
    "plot_bg": "#fbfbfc",
    "grid": "#b8bcc0",
}

_current = dict(_LIGHT)
BASE_POINT_SIZE = 11.0


def system_is_dark() -> bool:
    hints = QGuiApplication.styleHints()
    scheme = getattr(hints, "colorScheme", None)
    return bool(scheme is not None and scheme() == Qt.ColorScheme.Dark)


def colors() -> dict[str, QColor]:
    """The current theme's named colours."""
    return {k: QColor(v) for k, v in _current.items()}


def apply(app: QApplication, dark: bool | None = None) -> bool:
    """Set the palette (dark when the system is, unless ``dark`` says otherwise); returns dark."""
    dark = system_is_dark() if dark is None else dark
    c = _DARK if dark else _LIGHT
    _current.clear()
    _current.update(c)
    app.setStyle("Fusion")
    p = QPalette()
    p.setColor(QPalette.ColorRole.Window, QColor(c["window"]))
    p.setColor(QPalette.ColorRole.WindowText, QColor(c["text"]))
    p.setColor(QPalette.ColorRole.Base, QColor(c["base"]))
    p.setColor(QPalette.ColorRole.AlternateBase, QColor(c["alt"]))
    p.setColor(QPalette.ColorRole.Text, QColor(c["text"]))
    p.setColor(QPalette.ColorRole.PlaceholderText, QColor(c["dim"]))
    p.setColor(QPalette.ColorRole.Button, QColor(c["button"]))
    p.setColor(QPalette.ColorRole.ButtonText, QColor(c["text"]))
    p.setColor(QPalette.ColorRole.ToolTipBase, QColor(c["base"]))
    p.setColor(QPalette.ColorRole.ToolTipText, QColor(c["text"]))
    p.setColor(QPalette.ColorRole.Highlight, QColor(c["highlight"]))
    p.setColor(QPalette.ColorRole.HighlightedText, QColor("#ffffff"))
    p.setColor(QPalette.ColorRole.Link, QColor(c["highlight"]))
    for role in (
        QPalette.ColorRole.Text,
        QPalette.ColorRole.ButtonText,
        QPalette.ColorRole.WindowText,
    ):
        p.setColor(QPalette.ColorGroup.Disabled, role, QColor(c["dim"]))
    app.setPalette(p)
    f = app.font()
    if f.pointSizeF() < BASE_POINT_SIZE:
        f.setPointSizeF(BASE_POINT_SIZE)  # readable at arm's length from the tripod
        app.setFont(f)
    # widgets styled with theme colours (banners, warnings) pick the new ones up
    for w in app.allWidgets():
        restyle = getattr(w, "restyle", None)
        if callable(restyle):
            restyle()
        elif w.styleSheet():
            w.setStyleSheet(w.styleSheet())
        w.update()
    return dark


def follow_system(app: QApplication, on_change=None) -> None:
    """Re-apply the palette whenever the desktop switches between dark and light."""
    hints = QGuiApplication.styleHints()
    sig = getattr(hints, "colorSchemeChanged", None)
    if sig is None:
        return

    def changed(*_):
        apply(app)
        if on_change is not None:
            on_change()

    sig.connect(changed)
