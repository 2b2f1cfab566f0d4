"""Shared by the GUI tests (a module of its own: ``conftest`` is a name every test folder has)."""

from __future__ import annotations

from PySide6.QtCore import QCoreApplication, QEvent

# Small, fast simulated rig: the flat material renders in well under a second at this size.
SIM = "sim://?material=flat&seed=2&size=900x600&texture=32&trigger_ms=10&download_ms=20"


def leaked_widgets(app, before: set) -> list:
    """Top-level widgets that exist now and did not before (after pending deletions ran)."""
    for _ in range(3):
        QCoreApplication.sendPostedEvents(None, QEvent.Type.DeferredDelete)
        app.processEvents()
    return [w for w in app.topLevelWidgets() if w not in before]
