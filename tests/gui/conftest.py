"""Fixtures of the GUI tests: an offscreen main window with its own settings file, and a check
that fails a test which leaves top-level widgets behind (napari's ``make_napari_viewer``)."""

from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import pytest  # noqa: E402

pytest.importorskip("PySide6")

from gui_helpers import leaked_widgets  # noqa: E402
from PySide6.QtCore import QSettings  # noqa: E402


@pytest.fixture
def no_leaks(qapp):
    before = set(qapp.topLevelWidgets())
    yield
    leaked = leaked_widgets(qapp, before)
    if leaked:
        names = ", ".join(f"{type(w).__name__}({w.objectName()!r})" for w in leaked)
        pytest.fail(f"the test leaked {len(leaked)} top-level widget(s): {names}")


@pytest.fixture
def make_window(qtbot, qapp, tmp_path, no_leaks):
    """``make_window()`` → a shown MainWindow (settings in tmp_path); closed and deleted after."""
    from app.gui.main_window import MainWindow
    from app.gui.workers import wait_all

    windows = []
    asked: list[str] = []

    def make(settings_name: str = "settings.ini"):
        settings = QSettings(str(tmp_path / settings_name), QSettings.Format.IniFormat)
        w = MainWindow(settings=settings)
        w.asked = asked
        w.ask = lambda title, text: asked.append(title) or True
        w.resize(1400, 900)
        w.show()
        w.activateWindow()
        qtbot.waitExposed(w)
        # keyboard shortcuts go to the active window only
        qtbot.waitUntil(lambda: qapp.activeWindow() is w, timeout=5000)
        windows.append(w)
        return w

    yield make
    for w in windows:
        cap = w.state.capture
        if cap.running:
            cap.runner.cancel()
            cap.runner.wait(10)
            qtbot.waitUntil(lambda cap=cap: not cap.running, timeout=10000)
        if w.isVisible():
            w.close()
        wait_all(10000)
        if w.state.session is not None:
            w.state.close_session()
        w.deleteLater()
