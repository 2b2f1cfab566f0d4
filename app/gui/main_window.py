"""The main window: the workflow sidebar, the pages, the status bar, sessions, settings, keys."""

from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path

from PySide6.QtCore import QSettings, QSize, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QCloseEvent, QFont, QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QApplication,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QMainWindow,
    QMessageBox,
    QStackedWidget,
    QWidget,
)

from app.gui import theme
from app.gui.pages.calibrate import CalibratePage
from app.gui.pages.capture import CapturePage
from app.gui.pages.export import ExportPage
from app.gui.pages.preview import PreviewPage
from app.gui.pages.process import ProcessPage
from app.gui.pages.review import ReviewPage
from app.gui.pages.setup import SetupPage
from app.gui.pages.target import TargetPage
from app.gui.workers import run_worker, wait_all
from app.models.app_state import AppEvent, AppState

STEPS = ("Setup", "Calibrate", "Target", "Capture", "Review", "Process", "Preview", "Export")
MAX_RECENT = 8


class MainWindow(QMainWindow):
    """btfcap's window. ``settings`` defaults to the user's QSettings (tests pass their own)."""

    session_opened = Signal(str)

    def __init__(self, state: AppState | None = None, settings: QSettings | None = None) -> None:
        super().__init__()
        self.state = state or AppState()
        self.settings = settings or QSettings("btfcap", "btfcap")
        self.setWindowTitle("btfcap")
        self._closing = False
        self._unsub: list = []

        central = QWidget()
        lay = QHBoxLayout(central)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(0)
        self.sidebar = QListWidget()
        self.sidebar.setFixedWidth(170)
        f = QFont(self.font())
        f.setPointSizeF(f.pointSizeF() * 1.25)
        self.sidebar.setFont(f)
        self.sidebar.setSpacing(2)
        self.stack = QStackedWidget()
        self.setup_page = SetupPage(self.state)
        self.calibrate_page = CalibratePage(self.state)
        self.target_page = TargetPage(self.state)
        self.capture_page = CapturePage(self.state)
        self.pages = [self.setup_page, self.calibrate_page, self.target_page, self.capture_page]
        self.review_page = ReviewPage(self.state)
        self.process_page = ProcessPage(self.state)
        self.preview_page = PreviewPage(self.state)
        self.export_page = ExportPage(self.state)
        self.pages += [self.review_page, self.process_page, self.preview_page, self.export_page]
        for i, (title, page) in enumerate(zip(STEPS, self.pages, strict=True)):
            item = QListWidgetItem(f"{i + 1}  {title}")
            item.setSizeHint(QSize(160, 44))
            self.sidebar.addItem(item)
            self.stack.addWidget(page)
        lay.addWidget(self.sidebar)
        lay.addWidget(self.stack, 1)
        self.setCentralWidget(central)
        self.sidebar.currentRowChanged.connect(self.go_to)

        # status bar: camera state, session, shots
        self.camera_status = QLabel("Camera: not connected")
        self.session_status = QLabel("No session")
        self.shots_status = QLabel("")
        sb = self.statusBar()
        sb.addWidget(self.camera_status)
        sb.addWidget(QLabel(" | "))
        sb.addWidget(self.session_status, 1)
        sb.addPermanentWidget(self.shots_status)

        self._menus()
        self._keys()
        self._relay(AppEvent.CAMERA, self._camera_changed)
        self._relay(AppEvent.SESSION, lambda _s: self._session_changed())
        self._relay(AppEvent.SHOT, lambda _s: self._update_shots())
        self.capture_page.run_finished.connect(self._run_finished)
        self.setup_page.new_button.clicked.connect(self.new_session)
        self.setup_page.open_button.clicked.connect(self.open_session_dialog)
        self.setup_page.connected.connect(
            lambda _d: self.settings.setValue("camera_uri", self.state.camera.uri)
        )

        uri = self.settings.value("camera_uri", "sim://")
        self.setup_page.set_uri(str(uri))
        geo = self.settings.value("geometry")
        if geo is not None:
            self.restoreGeometry(geo)
        else:
            self.resize(1500, 940)
        self.sidebar.setCurrentRow(0)
        self._session_changed()

    # -- events from the models (any thread) → GUI thread ---------------------------------------
    def _relay(self, name: AppEvent, slot) -> None:
        from app.gui.pages.base import Relay

        r = Relay(self)
        r.fired.connect(slot)
        self._unsub.append(self.state.events.subscribe(name, r.fired.emit))

    def _camera_changed(self, text: str) -> None:
        cam = self.state.camera
        name = cam.uri.split("?", 1)[0] if cam.uri else ""
        self.camera_status.setText(f"Camera: {name} — {text}" if name else f"Camera: {text}")
        self.camera_status.setToolTip(cam.uri)

    # -- menus and keys ---------------------------------------------------------------------
    def _menus(self) -> None:
        m = self.menuBar().addMenu("&File")
        a = QAction("&New session…", self)
        a.setShortcut(QKeySequence.StandardKey.New)
        a.triggered.connect(self.new_session)
        m.addAction(a)
        a = QAction("&Open session…", self)
        a.setShortcut(QKeySequence.StandardKey.Open)
        a.triggered.connect(self.open_session_dialog)
        m.addAction(a)
        self.recent_menu = m.addMenu("Open &recent")
        m.addSeparator()
        a = QAction("&Quit", self)
        a.setShortcut(QKeySequence.StandardKey.Quit)
        a.triggered.connect(self.close)
        m.addAction(a)
        v = self.menuBar().addMenu("&View")
        for label, dark in (("Follow the system", None), ("Dark", True), ("Light", False)):
            a = QAction(label, self)
            a.triggered.connect(lambda _=False, d=dark: self.set_theme(d))
            v.addAction(a)
        self._fill_recent()

    def _keys(self) -> None:
        for i in range(len(STEPS)):
            QShortcut(QKeySequence(f"Ctrl+{i + 1}"), self, lambda i=i: self.go_to(i))
        # The space bar fires on the Capture page; a foot pedal that types a space does too.
        self.fire_shortcut = QShortcut(QKeySequence(Qt.Key.Key_Space), self, self._space)
        self.fire_shortcut.setContext(Qt.ShortcutContext.WindowShortcut)

    def _space(self) -> None:
        if self.stack.currentWidget() is self.capture_page:
            self.capture_page.fire()

    def set_theme(self, dark: bool | None) -> None:
        app = QApplication.instance()
        if isinstance(app, QApplication):  # always, while there are widgets
            theme.apply(app, dark)
        self.settings.setValue("theme", "system" if dark is None else ("dark" if dark else "light"))
        for w in QApplication.allWidgets():
            w.update()

    def go_to(self, index: int) -> None:
        if not 0 <= index < len(self.pages):
            return
        if self.sidebar.currentRow() != index:
            self.sidebar.setCurrentRow(index)
            return
        self.stack.setCurrentIndex(index)
        self.pages[index].on_show()

    # -- sessions ---------------------------------------------------------------------------
    def recent_sessions(self) -> list[str]:
        v = self.settings.value("recent_sessions", [])
        if isinstance(v, str):  # QSettings hands back a one-item list as the item
            return [v]
        if not isinstance(v, list):  # none saved, or a settings file edited by hand
            return []
        return [str(p) for p in v]

    def _remember(self, path: str) -> None:
        recent = [p for p in self.recent_sessions() if p != path]
        self.settings.setValue("recent_sessions", ([path] + recent)[:MAX_RECENT])
        self._fill_recent()

    def _fill_recent(self) -> None:
        self.recent_menu.clear()
        recent = self.recent_sessions()
        for p in recent:
            a = QAction(p, self)
            a.triggered.connect(lambda _=False, p=p: self.open_session(p))
            self.recent_menu.addAction(a)
        self.recent_menu.setEnabled(bool(recent))

    def new_session(self) -> None:
        base = Path(str(self.settings.value("session_dir", str(Path.home()))))
        name = _dt.datetime.now().strftime("session-%Y%m%d-%H%M")
        path, _ = QFileDialog.getSaveFileName(self, "New session folder", str(base / name))
        if path:
            self.create_session(path)

    def create_session(self, path: str) -> bool:
        try:
            self.state.new_session(path)
        except Exception as exc:
            self.setup_page.error(str(exc))
            return False
        self.settings.setValue("session_dir", str(Path(path).parent))
        self._remember(str(Path(path)))
        self.setup_page.info(f"New session {path}.", "ok")
        self.session_opened.emit(str(path))
        return True

    def open_session_dialog(self) -> None:
        path = QFileDialog.getExistingDirectory(
            self, "Open a session folder", str(self.settings.value("session_dir", ""))
        )
        if path:
            self.open_session(path)

    def open_session(self, path: str) -> bool:
        try:
            s = self.state.open_session(path)
        except Exception as exc:
            self.setup_page.error(str(exc))
            self.go_to(0)
            return False
        self._remember(str(Path(path)))
        rep = getattr(s, "reconcile_report", None)
        note = ""
        if rep is not None and not getattr(rep, "clean", True):
            # what reconcile found, each finding naming its file (the first few; the count)
            lines = rep.details(s)
            more = f"\n… and {len(lines) - 6} more" if len(lines) > 6 else ""
            note = f" {rep.summary()}:\n" + "\n".join(lines[:6]) + more
        self.setup_page.info(
            f"Opened {path}: {len(s.shots)} shots.{note}", "warn" if note else "ok"
        )
        if note:  # the shots' page says it too: that is where the photos are reviewed
            self.review_page.info(f"When {path} was opened:{note}", "warn")
        self.session_opened.emit(str(path))
        return True

    def _session_changed(self) -> None:
        s = self.state.session
        self.session_status.setText(f"Session: {s.path}" if s is not None else "No session open")
        self.setWindowTitle(f"btfcap — {Path(s.path).name}" if s is not None else "btfcap")
        self._update_shots()

    def _update_shots(self) -> None:
        s = self.state.session
        if s is None:
            self.shots_status.setText("")
            return
        shots = s.shots
        kept = sum(1 for x in shots if not x.rejected)
        flagged = sum(1 for x in shots if x.flags and not x.rejected)
        self.shots_status.setText(f"Shots: {kept}  ({flagged} flagged)")

    # -- closing ----------------------------------------------------------------------------
    def ask(self, title: str, text: str) -> bool:
        """Ask a yes/no question (tests replace this)."""
        return QMessageBox.question(self, title, text) == QMessageBox.StandardButton.Yes

    def closeEvent(self, e: QCloseEvent) -> None:  # noqa: N802
        cap = self.state.capture
        if cap.running:
            if self._closing:
                e.ignore()
                return
            if not self.ask(
                "A capture is running",
                "Stop the capture and quit? Every shot stored so far is kept.",
            ):
                e.ignore()
                return
            self._closing = True
            self.capture_page.stop()
            e.ignore()  # close once the runner has stopped (see _run_finished)
            return
        self.settings.setValue("geometry", self.saveGeometry())
        for u in self._unsub:
            u()
        self._unsub.clear()
        for page in self.pages:
            page._disconnect_all()
        # the camera is closed off the GUI thread; then wait for the pool
        if self.state.camera.connected:
            run_worker(self.state.camera.disconnect)
        wait_all(5000)
        if self.state.session is not None:
            self.state.close_session()
        super().closeEvent(e)

    def _run_finished(self, _report) -> None:
        self._update_shots()
        if self._closing:
            self._closing = False
            QTimer.singleShot(0, self.close)


def run_app(session: str | None = None, camera: str | None = None, argv=None) -> int:
    """Start the application (``btfcap gui``)."""
    existing = QApplication.instance()
    if existing is None:
        app = QApplication(list(argv or sys.argv[:1]))
    elif isinstance(existing, QApplication):
        app = existing
    else:  # a QCoreApplication cannot show windows
        raise RuntimeError("btfcap gui: a non-GUI Qt application is already running")
    app.setApplicationName("btfcap")
    app.setOrganizationName("btfcap")
    w = MainWindow()
    pref = str(w.settings.value("theme", "system"))
    theme.apply(app, None if pref == "system" else pref == "dark")
    theme.follow_system(app, on_change=lambda: [x.update() for x in app.allWidgets()])
    if camera:
        w.setup_page.set_uri(camera)
    if session:
        if Path(session, "session.json").is_file():
            w.open_session(session)
        else:
            w.create_session(session)
    w.show()
    return app.exec()
