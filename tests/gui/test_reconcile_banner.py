"""The application says what opening a session found damaged, as the command line does."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from processing.store.session import Session

pytestmark = pytest.mark.gui
SHOTS_OUT = os.environ.get("BTFCAP_SCREENSHOTS")  # a folder: the test saves what it shows


def test_a_damaged_session_is_reported_on_the_setup_and_review_pages(make_window, tmp_path):
    s = Session.create(tmp_path / "S", camera="sim://")
    for k in range(3):
        img = np.full((24, 32, 3), 60 + 40 * k, np.uint8)
        s.add_shot(cv2.imencode(".jpg", img)[1].tobytes(), f"IMG_{k:04d}.JPG")
    gone, truncated = s.shots[0].path, s.shots[1].path
    s.close()
    gone.unlink()
    truncated.write_bytes(truncated.read_bytes()[:50])
    with open(tmp_path / "S" / "journal.jsonl", "ab") as f:
        f.write(b"garbage\n")
    w = make_window()
    assert w.open_session(str(tmp_path / "S"))
    setup = w.setup_page.banner
    assert setup.kind == "warn" and setup.isVisible()
    text = setup.text()
    assert f"{gone}: missing" in text and f"{truncated}: changed on disk" in text
    assert "journal.jsonl: line 4: not valid JSON" in text
    w.go_to(w.pages.index(w.review_page))
    review = w.review_page.banner
    assert review.isVisible() and f"{gone}: missing" in review.text()
    if SHOTS_OUT:
        w.grab().save(str(Path(SHOTS_OUT) / "review_reconcile.png"))
        w.go_to(0)
        w.grab().save(str(Path(SHOTS_OUT) / "setup_reconcile.png"))
