"""Live view (Qt-free): frames from the camera on a thread of their own, focus peaking, and the
target's marks scaled onto the frame.

:class:`LiveView` asks the camera for a frame (``Camera.live_view``) ``fps`` times a second on a
daemon thread, decodes it, paints focus peaking over it when asked, and hands each
:class:`LiveFrame` to its listener; the GUI forwards them to its thread through a signal, so the
GUI thread never waits on the camera. It stops by itself, with a message for the operator, when
the camera has no live view or goes away; ``stop()`` only sets a flag.

Focus peaking marks the pixels whose luminance Laplacian is at least ``threshold`` (on sRGB
values in [0, 1]). An ideal step edge of contrast ``c`` has a discrete Laplacian of ``c`` at the
edge; the same edge blurred by a Gaussian of ``sigma`` pixels peaks at about
``0.24 c / sigma**2``. The default 0.12 marks a sharp edge of 12 % contrast and no longer marks a
full-contrast edge blurred beyond 1.4 px: the parts of the target in focus light up. In a noisy
frame the threshold rises to four robust deviations of the frame's median Laplacian (most pixels
are flat, so that median is the noise's), so sensor noise does not light up.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.store.records import Target
from rig.camera import CameraDisconnected, CameraError
from rig.controls import LiveViewUnsupported

PEAKING_THRESHOLD = 0.12
NOISE_SIGMAS = 4.0
PEAKING_RGB = (255, 32, 32)
DEFAULT_FPS = 8.0
MAX_ERRORS_IN_A_ROW = 3


def focus_peaking(rgb: np.ndarray, threshold: float = PEAKING_THRESHOLD) -> np.ndarray:
    """Where the image is in focus: ``|Laplacian(luminance)| >= threshold``.

    Parameters
    ----------
    rgb : ndarray, (H, W, 3) uint8 or (H, W) uint8
        The frame (sRGB).
    threshold : float
        Laplacian magnitude on values scaled to [0, 1] (see the module docstring).

    Returns
    -------
    ndarray, (H, W) bool
    """
    if rgb.ndim not in (2, 3) or rgb.dtype != np.uint8:
        raise ValueError(f"expected an (H, W[, 3]) uint8 image, got {rgb.shape} {rgb.dtype}")
    gray = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    lap = np.abs(cv2.Laplacian(gray.astype(np.float32) * np.float32(1 / 255), cv2.CV_32F, ksize=1))
    # sensor noise also has a Laplacian: most pixels of a frame are flat, so the median is the
    # noise's; edges must stand NOISE_SIGMAS robust deviations above it
    noise = float(np.median(lap)) * 1.4826
    return lap >= max(threshold, NOISE_SIGMAS * noise)


def paint_mask(rgb: np.ndarray, mask: np.ndarray, color=PEAKING_RGB) -> np.ndarray:
    """A copy of ``rgb`` with the ``mask`` pixels in ``color``."""
    out = rgb.copy()
    out[mask] = color
    return out


def board_outlines(
    target: dict[str, Any] | None, photo_size: tuple[int, int] | None, frame_size: tuple[int, int]
) -> list[tuple[str, list[tuple[float, float]]]]:
    """The marked boards' corners in frame pixels: ``[(board id, [(x, y) * 4])]``.

    The marks are clicked on a full-size photo (``photo_size`` = (width, height)); the live view
    shows the same field at ``frame_size``. Nothing without marks or without the photo's size.
    """
    if not target or not photo_size or photo_size[0] <= 0 or photo_size[1] <= 0:
        return []
    sx = frame_size[0] / photo_size[0]
    sy = frame_size[1] / photo_size[1]
    out = []
    for board in Target.read(target, partial=True).boards:
        if board.corners_px is not None:
            out.append((board.id, [(x * sx, y * sy) for x, y in board.corners_px]))
    return out


def photo_size_of(path: Path | None) -> tuple[int, int] | None:
    """(width, height) of a photo from its header, or None."""
    if path is None:
        return None
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError:  # Pillow is optional: decode the photo instead (once per photo)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        return None if img is None else (int(img.shape[1]), int(img.shape[0]))
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (OSError, UnidentifiedImageError, ValueError):
        return None


@dataclass(frozen=True)
class LiveFrame:
    """One decoded live-view frame, ready to show."""

    rgb: np.ndarray  # (H, W, 3) uint8, with focus peaking painted when it is on
    index: int
    fps: float  # measured over the last frames
    peaking_fraction: float  # share of pixels marked in focus (0 when peaking is off)

    @property
    def size(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


FrameListener = Callable[[LiveFrame], None]
StopListener = Callable[[str, str], None]  # (message, kind: "info" | "warn" | "error")


class LiveView:
    """Frames from a camera at ``fps`` per second on a daemon thread.

    Parameters
    ----------
    on_frame : callable
        ``on_frame(LiveFrame)`` for each frame (on the live-view thread).
    on_stopped : callable
        ``on_stopped(message, kind)`` once the stream has ended (on the live-view thread).
    hold : callable, optional
        ``hold() -> bool``: while True (a test shot, a capture run) the stream asks the camera
        for nothing, so a body that leaves live view to shoot is not pulled back into it.
    """

    def __init__(
        self,
        on_frame: FrameListener,
        on_stopped: StopListener,
        hold: Callable[[], bool] | None = None,
    ) -> None:
        self.on_frame = on_frame
        self.on_stopped = on_stopped
        self.hold = hold  # True while the camera shoots: no frame is asked for meanwhile
        self.peaking = False
        self.peaking_threshold = PEAKING_THRESHOLD
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._done = threading.Event()
        self._done.set()

    @property
    def running(self) -> bool:
        return not self._done.is_set()

    def start(self, camera: Any, fps: float = DEFAULT_FPS) -> None:
        """Start streaming (a running stream is stopped first, without waiting for it)."""
        if camera is None:
            raise CameraError("connect a camera first")
        if not 0 < fps <= 30:
            raise ValueError(f"fps must be in (0, 30], got {fps}")
        self.stop()
        stop = threading.Event()
        done = threading.Event()
        self._stop, self._done = stop, done
        self._thread = threading.Thread(
            target=self._loop, args=(camera, 1.0 / fps, stop, done), name="live-view", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Ask the stream to end after the frame in progress (returns at once)."""
        self._stop.set()

    def wait_stopped(self, timeout_s: float) -> bool:
        """Wait for the stream's thread to end (tests, closing the window)."""
        return self._done.wait(timeout_s)

    def _loop(
        self, camera: Any, period_s: float, stop: threading.Event, done: threading.Event
    ) -> None:
        index, errors = 0, 0
        stamps: list[float] = []
        message, kind = "Live view stopped.", "info"
        next_at = time.monotonic()
        try:
            while not stop.is_set():
                if self.hold is not None and self.hold():
                    stop.wait(period_s)
                    continue
                try:
                    frame = camera.live_view()
                except LiveViewUnsupported as exc:
                    message, kind = f"This camera has no live view ({exc}).", "warn"
                    return
                except CameraDisconnected as exc:
                    message = f"The camera went away during live view: {exc}. Reconnect it."
                    kind = "error"
                    return
                except CameraError as exc:  # a refused or garbled frame: try again, then stop
                    errors += 1
                    if errors >= MAX_ERRORS_IN_A_ROW:
                        message, kind = f"Live view stopped: {exc}", "error"
                        return
                    stop.wait(period_s)
                    continue
                bgr = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None:
                    errors += 1
                    if errors >= MAX_ERRORS_IN_A_ROW:
                        message, kind = "Live view stopped: the camera sends no JPEG.", "error"
                        return
                    continue
                errors = 0
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                fraction = 0.0
                if self.peaking:
                    mask = focus_peaking(rgb, self.peaking_threshold)
                    fraction = float(mask.mean())
                    rgb = paint_mask(rgb, mask)
                now = time.monotonic()
                stamps = [*stamps[-9:], now]
                fps = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
                index += 1
                if stop.is_set():
                    return
                self.on_frame(LiveFrame(rgb, index, fps, fraction))
                next_at = max(next_at + period_s, time.monotonic())  # no catch-up bursts
                stop.wait(max(0.0, next_at - time.monotonic()))
        finally:
            done.set()
            if self._stop is stop:  # not a stream that a newer one replaced
                self.on_stopped(message, kind)
