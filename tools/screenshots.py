"""Screenshots of every page of the application in a real X window (``make screenshots``).

Starts its own X server (``Xvfb :99 -screen 0 1600x1000x24``), runs btfcap's window on it with
the xcb platform and walks through a whole capture with the simulated rig: Setup (empty, then
connected with a test shot), Calibrate (simulated checkerboards, calibrated), Target (half
marked with the loupe, a wrongly ordered board, all marked), Capture (after a series), the session
pages, and the Capture page in the dark palette. Each PNG is the window as ``QWidget.grab()``
renders it.

Usage: ``python tools/screenshots.py --out screenshots [--shots 16] [--keep-session]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DISPLAY = os.environ.get("BTFCAP_SCREENSHOT_DISPLAY", ":99")
SIM = "sim://?material=knit&seed=2&size=1200x800&texture=48&trigger_ms=50&download_ms=100"


def start_xvfb(display: str = DISPLAY) -> subprocess.Popen:
    """Start Xvfb on ``display`` and wait for its socket (exit with the reason if it fails)."""
    if shutil.which("Xvfb") is None:
        sys.exit("screenshots: Xvfb is not installed (apt-get install xvfb)")
    proc = subprocess.Popen(
        ["Xvfb", display, "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    sock = Path(f"/tmp/.X11-unix/X{display[1:]}")
    for _ in range(100):
        if sock.exists():
            return proc
        if proc.poll() is not None:
            sys.exit(f"screenshots: Xvfb {display} did not start (is the display taken?)")
        time.sleep(0.05)
    proc.terminate()
    sys.exit(f"screenshots: Xvfb {display} did not come up")


def walk(out: Path, shots: int, session_dir: Path) -> list[Path]:
    """Drive the window through every page; returns the PNGs written."""
    sys.path.insert(0, str(REPO))
    import numpy as np
    from PySide6.QtCore import QEventLoop, QPoint, QSettings, QTimer
    from PySide6.QtTest import QTest
    from PySide6.QtWidgets import QApplication

    from app.gui import theme
    from app.gui.main_window import MainWindow
    from app.gui.workers import wait_all

    app = QApplication([sys.argv[0]])
    theme.apply(app, dark=False)
    settings = QSettings(str(session_dir.parent / "screenshots.ini"), QSettings.Format.IniFormat)
    settings.clear()
    w = MainWindow(settings=settings)
    w.resize(1560, 960)
    w.move(20, 20)
    w.show()
    written: list[Path] = []

    def settle(ms: int = 300) -> None:
        loop = QEventLoop()
        QTimer.singleShot(ms, loop.quit)
        loop.exec()

    def wait(pred, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > end:
                raise SystemExit(f"screenshots: timed out waiting for {what}")
            settle(50)

    def shot(name: str) -> None:
        settle(250)
        path = out / f"{len(written) + 1:02d}_{name}.png"
        w.grab().save(str(path))
        written.append(path)
        print(f"  {path.name}", flush=True)

    settle(500)
    shot("setup_start")

    # Setup: session, camera, test shot
    w.create_session(str(session_dir))
    w.setup_page.set_uri(SIM)
    w.setup_page.connect_button.click()
    wait(lambda: w.state.camera.connected, 120, "the camera")
    # live view with focus peaking, and the settings panel read from the camera
    sp = w.setup_page
    wait(lambda: bool(sp.settings_panel.settings), 60, "the camera's settings")
    sp.live.peaking_box.setChecked(True)
    sp.live.start_button.click()
    wait(lambda: sp.live.last_frame is not None and sp.live.last_frame.index >= 5, 60, "frames")
    shot("setup_live_view_settings")
    sp.live.actual_button.click()
    settle(400)
    shot("setup_live_view_100_percent")
    sp.live.actual_button.click()
    sp.live.set_running(False)
    w.setup_page.test_button.click()
    wait(lambda: w.setup_page.photo.image is not None, 120, "the test shot")
    shot("setup_test_shot")

    # Calibrate
    w.go_to(1)
    cal = w.calibrate_page
    cal.sim_button.click()
    wait(lambda: cal._worker is None and len(w.state.calibration.photos) >= 8, 300, "photos")
    shot("calibrate_photos")
    cal.calibrate_button.click()
    wait(lambda: cal._worker is None and w.state.calibration.result is not None, 120, "calib")
    cal.photo_list.setCurrentRow(2)
    shot("calibrate_result")
    cal.save_button.click()

    # Target
    w.go_to(2)
    tp = w.target_page
    tp.load_button.click()
    wait(lambda: w.state.marking is not None and tp.view.image is not None, 60, "the photo")
    shot("target_start")
    from processing.synth.rig import VirtualRig

    rig = VirtualRig("knit", seed=2, image_size=(1200, 800), texture_size=8)
    clicks = rig.clicked_target(click_noise_px=0.5)
    m = w.state.marking

    def click(x: float, y: float) -> None:
        tp.press(x, y)
        tp.release(x, y)

    for b in clicks["boards"][:6]:
        m.select(b["id"])
        for x, y in b["corners_px"]:
            click(x, y)
    # a board clicked clockwise: the warning shows at once
    b = clicks["boards"][6]
    m.select(b["id"])
    for x, y in b["corners_px"][::-1]:
        click(x, y)
    # two corners of the next board, with the loupe at the cursor
    b = clicks["boards"][7]
    m.select(b["id"])
    for x, y in b["corners_px"][:2]:
        click(x, y)
    tp.view.zoom_by(1.6, tp.view.to_widget(*b["corners_px"][2]))
    cursor = tp.view.to_widget(*b["corners_px"][2])
    QTest.mouseMove(tp.view, QPoint(int(cursor.x()), int(cursor.y())))
    settle(200)
    shot("target_marking_loupe_warning")
    tp.view.reset_view()
    m.clear(clicks["boards"][6]["id"])
    for b in clicks["boards"][6:]:
        m.select(b["id"])
        for x, y in b["corners_px"]:
            click(x, y)
    for c in clicks["gray_cards"]:
        m.select(c["id"])
        for x, y in c["corners_px"]:
            click(x, y)
    for s in clicks["spheres"]:
        m.select(s["id"])
        cx, cy, r = s["circle_px"]
        for a in (0.3, 2.3, 4.3):
            click(cx + r * np.cos(a), cy + r * np.sin(a))
    tp.save_button.click()
    QTest.mouseMove(w.sidebar, QPoint(5, 5))
    tp.view._cursor = None  # the pointer has left the photo: no loupe
    shot("target_done")
    # live view with the saved marks drawn over it (has the target moved?)
    tp.tabs.setCurrentWidget(tp.live)
    tp.live.start_button.click()
    wait(lambda: tp.live.last_frame is not None and tp.live.last_frame.index >= 3, 60, "frames")
    shot("target_live_view_marks")
    tp.live.set_running(False)
    tp.tabs.setCurrentWidget(tp.view)

    # Capture
    w.go_to(3)
    cp = w.capture_page
    wait(lambda: w.state.capture.coverage.boards, 60, "the boards' poses")
    cp.series_count.setValue(shots)
    cp.series_interval.setValue(0.0)
    cp.series_button.click()
    wait(lambda: len(w.state.capture.results) >= max(1, shots // 2), 600, "half the shots")
    shot("capture_running")
    wait(lambda: not w.state.capture.running, 600, "the series")
    settle(800)
    shot("capture_done")
    flagged = [sid for sid, r in w.state.capture.results.items() if r.flags]
    if flagged:
        for i in range(cp.shot_list.count()):
            if cp.shot_list.item(i).data(0x0100) == flagged[0]:
                cp.shot_list.setCurrentRow(i)
        settle(800)
        shot("capture_flagged_shot")

    # the exposure lock: one shot at another ISO is flagged live
    w.state.camera.set_setting("iso", "400")
    done = len(w.state.capture.results) + 1
    cp.fire()
    wait(lambda: len(w.state.capture.results) >= done and not w.state.capture.running, 120,
         "the shot at ISO 400")  # fmt: skip
    settle(800)
    shot("capture_exposure_changed")
    w.state.camera.set_setting("iso", "100")

    for i, name in zip(range(4, 8), ("review", "process", "preview", "export"), strict=True):
        w.go_to(i)
        shot(f"{name}_empty")

    theme.apply(app, dark=True)
    w.go_to(3)
    for x in app.allWidgets():
        x.update()
    settle(800)
    shot("capture_dark")
    w.go_to(2)
    shot("target_dark")

    w.close()
    wait_all(10000)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "screenshots")
    ap.add_argument("--shots", type=int, default=16)
    ap.add_argument("--keep-session", action="store_true", help="keep the simulated session")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.inside:  # the child, on the X server
        work = Path(tempfile.mkdtemp(prefix="btfcap-screens-"))
        try:
            files = walk(args.out, args.shots, work / "session")
        finally:
            if not args.keep_session:
                shutil.rmtree(work, ignore_errors=True)
            else:
                print(f"session kept in {work / 'session'}")
        print(f"{len(files)} screenshots in {args.out}")
        return 0
    xvfb = start_xvfb()
    try:
        env = dict(os.environ, DISPLAY=DISPLAY, QT_QPA_PLATFORM="xcb")
        cmd = [sys.executable, __file__, "--inside", "--out", str(args.out)]
        cmd += ["--shots", str(args.shots)] + (["--keep-session"] if args.keep_session else [])
        return subprocess.call(cmd, env=env)
    finally:
        xvfb.terminate()
        try:
            xvfb.wait(5)
        except subprocess.TimeoutExpired:
            xvfb.kill()


if __name__ == "__main__":
    sys.exit(main())
