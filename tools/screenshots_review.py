"""Screenshots of the session pages (Review, Process, Preview, Export) on a real processed session.

Starts its own X server (``Xvfb :98``), shows each page in a window with the xcb platform, drives
it as an operator would (select a flagged shot, open the slice browser, pick directions, export
the bundle) and grabs it. The session must have been processed (``btfcap process``); a
reconstruction in derived/btf makes the Preview renders use it.

Usage: ``python tools/screenshots_review.py SESSION --out out/review [--export-sampling paper13]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from screenshots import start_xvfb  # tools/ is on the path when this script runs

REPO = Path(__file__).resolve().parents[1]
DISPLAY = os.environ.get("BTFCAP_SCREENSHOT_DISPLAY", ":98")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--out", type=Path, default=REPO / "out" / "review")
    ap.add_argument("--export-sampling", default="paper13")
    ap.add_argument("--offscreen", action="store_true", help="no X server (QT_QPA_PLATFORM)")
    args = ap.parse_args()
    xvfb = None
    if args.offscreen:
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
    else:
        xvfb = start_xvfb(DISPLAY)
        os.environ["DISPLAY"] = DISPLAY
        os.environ["QT_QPA_PLATFORM"] = "xcb"
    try:
        return walk(args)
    finally:
        if xvfb is not None:
            xvfb.terminate()
            xvfb.wait(5)


def walk(args) -> int:
    sys.path.insert(0, str(REPO))
    from PySide6.QtWidgets import QApplication

    from app.gui import theme
    from app.gui.pages.export import ExportPage
    from app.gui.pages.preview import PreviewPage
    from app.gui.pages.process import ProcessPage
    from app.gui.pages.review import ReviewPage
    from app.gui.workers import wait_all
    from app.models.app_state import AppState

    app = QApplication([sys.argv[0]])
    theme.apply(app, False)
    state = AppState()
    state.open_session(args.session)
    args.out.mkdir(parents=True, exist_ok=True)

    def pump(cond=lambda: False, timeout_s: float = 120.0) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            app.processEvents()
            if cond():
                break
            time.sleep(0.02)
        wait_all(int(timeout_s * 1000))
        for _ in range(20):
            app.processEvents()

    def grab(page, name: str) -> None:
        pump(timeout_s=0.3)
        path = args.out / f"{name}.png"
        page.grab().save(str(path))
        print(path)

    def show(page):
        page.resize(1500, 940)
        page.show()
        pump(timeout_s=0.5)
        return page

    # Review: flagged shots first, a flagged shot's photo; then the slice browser, the BRDF,
    # the coverage
    review = show(ReviewPage(state))
    review.table.horizontalHeader().sectionClicked.emit(6)
    done = []
    review.photo_shown.connect(done.append)
    review.table.selectRow(0)
    pump(lambda: done)
    grab(review, "review_photo")
    review.tabs.setCurrentIndex(1)
    boards = review.model.boards()
    if boards:
        review.board_box.setCurrentText(boards[min(5, len(boards) - 1)])
        got = []
        review.slice_shown.connect(got.append)
        review.slice_list.setCurrentRow(min(3, review.slice_list.count() - 1))
        pump(lambda: got)
    grab(review, "review_slices")
    review.tabs.setCurrentIndex(2)
    grab(review, "review_brdf")
    review.tabs.setCurrentIndex(3)
    grab(review, "review_coverage")
    review.close()

    # Process: the state of the stages
    process = show(ProcessPage(state))
    grab(process, "process")
    process.close()

    # Preview
    preview = show(PreviewPage(state))
    preview.on_show()
    ready = []
    preview.renders_ready.connect(ready.append)
    pump(lambda: ready, timeout_s=300)
    preview.light_box._picked(45.0, 60.0)
    preview.view_box._picked(60.0, 90.0)
    ready.clear()
    preview.key_box._picked(55.0, 120.0)
    pump(lambda: ready, timeout_s=300)
    grab(preview, "preview")
    preview.close()

    # Export: the bundle, into out/review/bundle
    export = show(ExportPage(state))
    export.sampling_box.setCurrentText(args.export_sampling)
    export.out_edit.setText(str(args.out / "bundle"))
    finished = []
    export.exported.connect(finished.append)
    export.export_button.click()
    pump(lambda: finished, timeout_s=600)
    grab(export, "export")
    export.close()
    state.close_session()
    return 0


if __name__ == "__main__":
    sys.exit(main())
