"""Live view's Qt-free model: focus peaking against the closed form of a step edge, the marks
scaled onto the frame, and the stream's thread (frames, pacing, stop, a camera that drops)."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from app.models.live_view import (
    PEAKING_THRESHOLD,
    LiveView,
    board_outlines,
    focus_peaking,
)
from rig.camera import CameraDisconnected
from rig.controls import LiveViewUnsupported, PreviewFrame


def step_edge(contrast: float, sigma_px: float = 0.0, size: int = 64) -> np.ndarray:
    """A vertical edge from 0.2 to 0.2 + contrast, blurred by a Gaussian of ``sigma_px``."""
    img = np.full((size, size), 0.2, np.float64)
    img[:, size // 2 :] += contrast
    if sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma_px)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def test_peaking_marks_a_sharp_edge_and_not_a_blurred_one():
    # a sharp step of contrast c has a Laplacian of c at the edge: marked for c >= threshold
    assert focus_peaking(step_edge(0.5)).any()
    assert focus_peaking(step_edge(PEAKING_THRESHOLD + 0.02)).any()
    assert not focus_peaking(step_edge(PEAKING_THRESHOLD - 0.02)).any()
    # blurred by sigma, its Laplacian peaks at 0.242 c / sigma^2: 0.6 * 0.242 / 4 = 0.036 < 0.12
    assert not focus_peaking(step_edge(0.6, sigma_px=2.0)).any()
    # and only at the edge: the flat parts are never marked
    cols = np.nonzero(focus_peaking(step_edge(0.5)).any(axis=0))[0]
    assert set(cols) <= {31, 32}


def test_peaking_ignores_sensor_noise_but_not_the_edge():
    rng = np.random.default_rng(0)
    noisy = step_edge(0.5).astype(np.float64) + rng.normal(0, 4.0, (64, 64))  # 1.6 % noise
    noisy8 = np.clip(noisy, 0, 255).astype(np.uint8)
    raw = np.abs(cv2.Laplacian(noisy8.astype(np.float32) / 255, cv2.CV_32F, ksize=1))
    assert (raw >= PEAKING_THRESHOLD).mean() > 0.1  # the fixed threshold alone marks noise
    mask = focus_peaking(noisy8)
    assert mask[:, 31:33].any(axis=1).all()  # every row of the edge
    flat = np.ones(64, bool)
    flat[29:35] = False
    assert mask[:, flat].mean() < 0.005


def test_peaking_rejects_what_is_not_an_image():
    with pytest.raises(ValueError, match="uint8"):
        focus_peaking(np.zeros((4, 4, 3), np.float32))


def test_board_outlines_scale_the_marks_onto_the_frame():
    target = {"boards": [
        {"id": "T", "corners_px": [[100, 50], [300, 50], [300, 250], [100, 250]]},
        {"id": "N", "corners_px": None},
    ]}  # fmt: skip
    out = board_outlines(target, (1200, 800), (600, 400))
    assert out == [("T", [(50.0, 25.0), (150.0, 25.0), (150.0, 125.0), (50.0, 125.0)])]
    assert board_outlines(target, None, (600, 400)) == []
    assert board_outlines(None, (1200, 800), (600, 400)) == []


class FakeCamera:
    """Frames until ``fail_after``, then the given error."""

    def __init__(self, fail_after: int | None, error: Exception) -> None:
        self.calls = 0
        self.fail_after, self.error = fail_after, error
        ok, buf = cv2.imencode(".jpg", np.full((30, 40, 3), 128, np.uint8))
        self.jpeg = buf.tobytes()

    def live_view(self) -> PreviewFrame:
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise self.error
        return PreviewFrame(self.jpeg)


def run_stream(camera, fps=30.0, stop_after=None):
    frames, stopped = [], []
    done = threading.Event()
    lv = LiveView(frames.append, lambda m, k: (stopped.append((m, k)), done.set()))

    def on_frame(f):
        frames.append(f)
        if stop_after is not None and len(frames) >= stop_after:
            lv.stop()

    lv.on_frame = on_frame
    lv.start(camera, fps=fps)
    assert done.wait(10.0)
    return frames, stopped


def test_a_camera_that_drops_ends_the_stream_with_a_message():
    frames, stopped = run_stream(FakeCamera(4, CameraDisconnected("cam: unplugged")))
    assert [f.index for f in frames] == [1, 2, 3, 4] and frames[0].size == (40, 30)
    assert stopped == [("The camera went away during live view: cam: unplugged. Reconnect it.",
                        "error")]  # fmt: skip


def test_no_live_view_is_said_plainly():
    _, stopped = run_stream(FakeCamera(0, LiveViewUnsupported("cam: none")))
    assert stopped == [("This camera has no live view (cam: none).", "warn")]


def test_stop_ends_the_stream_and_it_is_paced():
    frames, stopped = run_stream(FakeCamera(None, RuntimeError()), fps=20.0, stop_after=6)
    assert len(frames) == 6 and stopped == [("Live view stopped.", "info")]
    assert 5.0 < frames[-1].fps < 30.0  # about 20 frames a second, not as fast as it can


def test_the_stream_holds_while_the_camera_shoots():
    camera = FakeCamera(None, RuntimeError())
    holding = threading.Event()
    holding.set()
    got = threading.Event()
    lv = LiveView(lambda f: got.set(), lambda m, k: None, hold=holding.is_set)
    lv.start(camera, fps=30.0)
    assert not got.wait(0.3) and camera.calls == 0  # nothing asked of the camera
    holding.clear()
    assert got.wait(5.0) and camera.calls >= 1
    lv.stop()
    assert lv.wait_stopped(5.0)
