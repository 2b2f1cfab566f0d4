"""The camera's settings as the camera allows them (one list each), its battery and its card.

Reading and setting run on workers (a camera answers in tens to hundreds of milliseconds); after
every set the panel shows what the camera reads back, so a value it refused snaps back.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from PySide6.QtCore import Signal
from PySide6.QtWidgets import QComboBox, QFormLayout, QGroupBox, QLabel, QPushButton, QWidget

from app.gui.workers import run_worker
from app.models.app_state import CameraModel
from rig.controls import SETTING_LABELS, SETTING_NAMES, CameraSetting, CameraState


class CameraSettingsPanel(QGroupBox):
    """ISO, shutter speed, aperture, white balance, image format and focus mode."""

    read_back = Signal(dict)  # name -> value, after each read from the camera

    def __init__(self, camera: CameraModel, on_error: Callable[[str], None],
                 parent: QWidget | None = None) -> None:  # fmt: skip
        super().__init__("Camera settings", parent)
        self.camera = camera
        self.on_error = on_error
        self.settings: dict[str, CameraSetting] = {}
        form = QFormLayout(self)
        self.combos: dict[str, QComboBox] = {}
        for name in SETTING_NAMES:
            combo = QComboBox()
            combo.setEnabled(False)
            combo.activated.connect(lambda i, n=name: self.choose(n, self.combos[n].itemText(i)))
            self.combos[name] = combo
            form.addRow(f"{SETTING_LABELS[name]}:", combo)
        self.state_label = QLabel("—")
        self.state_label.setWordWrap(True)
        form.addRow("Camera:", self.state_label)
        self.read_button = QPushButton("Read from the camera")
        self.read_button.setEnabled(False)
        form.addRow("", self.read_button)
        self.read_button.clicked.connect(self.refresh)

    # -- slots: one call each into the model ---------------------------------------------------
    def refresh(self) -> None:
        if not self.camera.connected:
            self.clear()
            return
        self.read_button.setEnabled(False)
        run_worker(self.camera.read_controls, on_result=self._filled, on_error=self._failed)

    def choose(self, name: str, value: str) -> None:
        current = self.settings.get(name)
        if current is not None and current.value == value:
            return
        for combo in self.combos.values():
            combo.setEnabled(False)
        run_worker(self.camera.set_setting, name, value, on_result=self._filled,
                   on_error=self._failed)  # fmt: skip

    # -- views -----------------------------------------------------------------------------------
    def clear(self) -> None:
        self.settings = {}
        for combo in self.combos.values():
            combo.clear()
            combo.setEnabled(False)
            combo.setToolTip("Connect a camera first")
        self.state_label.setText("—")
        self.read_button.setEnabled(False)

    def _failed(self, message: str) -> None:
        self.on_error(message)
        self.refresh()  # show what the camera really has now

    def _filled(self, result: tuple[dict[str, CameraSetting], CameraState]) -> None:
        settings, state = result
        self.settings = dict(settings)
        for name, combo in self.combos.items():
            s: Any = settings.get(name)
            combo.blockSignals(True)
            combo.clear()
            if s is None or not s.supported:
                combo.addItem("—")
                combo.setEnabled(False)
                combo.setToolTip(s.reason if s is not None else "not reported")
            else:
                for choice in s.choices or (s.value,):
                    combo.addItem(choice)
                if s.value is not None and combo.findText(s.value) < 0:
                    combo.addItem(s.value)
                combo.setCurrentText(s.value or "")
                combo.setEnabled(s.writable and len(s.choices) > 1)
                combo.setToolTip(s.reason or f"{s.label}: the values this camera allows")
            combo.blockSignals(False)
        self.state_label.setText(state.summary())
        self.read_button.setEnabled(True)
        self.read_back.emit({n: s.value for n, s in settings.items()})
