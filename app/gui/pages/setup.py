"""Setup: the session, the camera (pick from the list or type a URI), connect, its settings, live
view for framing and focus, test shot."""

from __future__ import annotations

from PySide6.QtCore import Signal
from PySide6.QtWidgets import (
    QComboBox,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.gui.pages.base import Page
from app.gui.widgets.camera_settings import CameraSettingsPanel
from app.gui.widgets.image_view import ImageView
from app.gui.widgets.live_view import LiveViewPanel
from app.models.app_state import AppEvent, AppState, list_cameras
from app.models.qa import decode_photo


class SetupPage(Page):
    title = "Setup"
    connected = Signal(dict)
    test_shot_taken = Signal(str)

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        row = QHBoxLayout()
        self.body.addLayout(row, 1)
        side_box = QWidget()
        side_box.setMaximumWidth(470)  # the photo gets the rest
        side = QVBoxLayout(side_box)
        side.setContentsMargins(0, 0, 0, 0)
        row.addWidget(side_box, 0)

        sess = QGroupBox("Session")
        sl = QVBoxLayout(sess)
        self.session_label = QLabel("No session open.")
        self.session_label.setWordWrap(True)
        sl.addWidget(self.session_label)
        b = QHBoxLayout()
        self.new_button = QPushButton("New session…")
        self.open_button = QPushButton("Open session…")
        b.addWidget(self.new_button)
        b.addWidget(self.open_button)
        sl.addLayout(b)
        side.addWidget(sess)

        cam = QGroupBox("Camera")
        form = QFormLayout(cam)
        self.camera_combo = QComboBox()
        uri_edit = QLineEdit()  # the combo's own line edit: it makes the combo editable
        uri_edit.setPlaceholderText("sim://  or  serial:///dev/ttyUSB0 …")
        self.camera_combo.setLineEdit(uri_edit)
        self.camera_combo.setMinimumWidth(220)
        self.camera_combo.setToolTip(
            "Pick a camera found on this computer, or type a URI: sim:// (the simulated rig),"
            " gphoto2://, ptp://, serial:///dev/ttyUSB0?mode=rts, folder:///path"
        )
        refresh = QPushButton("Refresh list")
        form.addRow("Camera:", self.camera_combo)
        self.found_label = QLabel("")
        self.found_label.setWordWrap(True)
        form.addRow("", self.found_label)
        self.connect_button = QPushButton("Connect")
        self.connect_button.setDefault(True)
        buttons = QHBoxLayout()
        buttons.addWidget(self.connect_button, 2)
        buttons.addWidget(refresh, 1)
        form.addRow("", buttons)
        self.state_label = QLabel("not connected")
        form.addRow("State:", self.state_label)
        self.describe_label = QLabel("")
        self.describe_label.setWordWrap(True)
        form.addRow("", self.describe_label)
        self.test_button = QPushButton("Take a test shot")
        self.test_button.setEnabled(False)
        form.addRow("", self.test_button)
        side.addWidget(cam)
        self.settings_panel = CameraSettingsPanel(state.camera, self.error)
        side.addWidget(self.settings_panel)
        side.addStretch(1)

        self.tabs = QTabWidget()
        self._shooting = False
        self.live = LiveViewPanel(
            lambda: self.state.camera.camera,
            self.state.marks_and_photo_size,
            hold=lambda: self._shooting or self.state.capture.running,
        )
        self.live.stopped.connect(self._live_stopped)
        self.photo = ImageView(
            placeholder="Connect a camera, then take a test shot.\n"
            "The test shot is kept as the photo you mark the"
            " target on."
        )
        self.tabs.addTab(self.live, "Live view")
        self.tabs.addTab(self.photo, "Test shot")
        row.addWidget(self.tabs, 1)

        refresh.clicked.connect(self.refresh_cameras)
        self.connect_button.clicked.connect(self.connect_camera)
        self.test_button.clicked.connect(self.take_test_shot)
        self.listen(AppEvent.CAMERA, self._camera_state)
        self.listen(AppEvent.SESSION, self._session_changed)
        self.refresh_cameras()
        self._session_changed(state.session)

    # -- slots: one call each into the models ---------------------------------------------
    def refresh_cameras(self) -> None:
        """List the cameras on a worker (probing USB and serial ports takes about a second)."""
        self.found_label.setText("Looking for cameras …")
        self.work(list_cameras, on_result=self._fill_cameras)

    def _fill_cameras(self, found: list) -> None:
        current = self.camera_combo.currentText()
        self.camera_combo.clear()
        for uri, desc in found:
            self.camera_combo.addItem(uri, uri)
            self.camera_combo.setItemData(self.camera_combo.count() - 1, desc, 3)  # tooltip
        if current:
            self.camera_combo.setEditText(current)
        self.found_label.setText(
            "Found: " + "; ".join(desc for _, desc in found) if found else "No camera found."
        )

    def set_uri(self, uri: str) -> None:
        self.camera_combo.setEditText(uri)

    def connect_camera(self) -> None:
        uri = self.camera_combo.currentText()
        self.connect_button.setEnabled(False)
        self.work(
            self.state.camera.connect,
            uri,
            on_result=self._connected,
            busy=f"Connecting to {uri} …",
            on_finished=lambda: self.connect_button.setEnabled(True),
        )

    def take_test_shot(self) -> None:
        self.test_button.setEnabled(False)
        self._shooting = True  # live view holds while the camera shoots
        self.work(
            self._test_shot_job,
            on_result=self._shown,
            busy="Firing a test shot …",
            on_finished=self._test_shot_done,
        )

    def _test_shot_done(self) -> None:
        self._shooting = False
        self.test_button.setEnabled(self.state.camera.connected)

    def _test_shot_job(self):
        data, name = self.state.camera.test_shot()
        rgb = decode_photo(data, name)
        kept = None
        if self.state.session is not None:
            kept = self.state.keep_reference_photo(data, name)
        return rgb, name, kept

    # -- views ----------------------------------------------------------------------------
    def _live_stopped(self, message: str, kind: str) -> None:
        if kind != "info":
            self.info(message, kind)

    def _connected(self, desc: dict) -> None:
        self.describe_label.setText(
            " · ".join(str(desc[k]) for k in ("model", "backend") if desc.get(k))
        )
        self.describe_label.setToolTip(str(desc.get("uri", "")))
        self.info(
            "Camera connected. Set the exposure, frame and focus in live view, then take a "
            "test shot.",
            "ok",
        )
        self.settings_panel.refresh()
        self.connected.emit(desc)

    def _shown(self, result) -> None:
        rgb, name, kept = result
        self.photo.set_image(rgb)
        self.tabs.setCurrentWidget(self.photo)
        h, w = rgb.shape[:2]
        where = (
            "kept as the reference photo for the Target page"
            if kept
            else ("open a session to keep it as the reference photo")
        )
        self.info(f"Test shot {name} ({w}×{h}): {where}.", "ok")
        self.test_shot_taken.emit(name)
        self._update_hint()

    def _camera_state(self, text: str) -> None:
        self.state_label.setText(text)
        if not self.state.camera.connected:
            self.live.set_running(False)
            self.settings_panel.clear()
        self.test_button.setEnabled(self.state.camera.connected)
        self._update_hint()

    def _session_changed(self, session) -> None:
        self.session_label.setText(
            f"{session.path}\n{len(session.shots)} shots"
            if session is not None
            else "No session open. Create one for this capture, or open an earlier one."
        )
        self._update_hint()

    def _update_hint(self) -> None:
        if self.state.session is None:
            self.set_hint("1. Create or open a session.  2. Connect the camera.  3. Test shot.")
        elif not self.state.camera.connected:
            self.set_hint("Pick or type the camera, then press Connect.")
        elif self.photo.image is None:
            self.set_hint("Take a test shot: check the whole target is in frame and sharp.")
        else:
            self.set_hint("Camera ready. Next: Calibrate (sidebar).")
