"""``sim://``: the virtual rig as a camera, with realistic latency and injectable faults.

Each fire takes shot ``k`` of the virtual operator's flash path (:class:`processing.synth.rig.
VirtualRig`), counting from ``start``. Query parameters (all optional):

=============== ======= =====================================================================
``material``    knit    virtual material (processing.synth.materials)
``seed``        0       virtual rig seed (scene, flash path)
``size``        auto    photo size in pixels, ``WxH`` (default: matched to ``texture``)
``texture``     128     material texture size of the renderer, pixels
``start``       0       index of the first shot of the flash path
``trigger_ms``  150     shutter lag: fire -> exposure
``download_ms`` 400     exposure -> file delivered
``misfire``     0       probability that a fire takes no photo
``drop``        0       probability that a taken photo is never delivered
``duplicate``   0       probability that a photo is delivered twice
``late``        0       probability that a delivery takes ``late_ms`` longer
``late_ms``     3000    extra download latency of a late delivery
``disconnect``  0       probability that the camera unplugs while downloading a shot
``unplug_s``    1.0     how long an unplug lasts before the camera is back
``fault_seed``  0       seed of the fault draws (deterministic per fire)
``card_shots``  2000    photos the virtual card holds; a fire on a full card fails
``battery``     100     battery level at connect, percent (drains 0.05 a shot)
=============== ======= =====================================================================

Settings (:mod:`rig.controls`): ISO, shutter speed, aperture, white balance, image format and
focus mode with a real camera's choices; the virtual rig's photos carry the settings in their
EXIF as a real camera's do (an injected renderer's bytes are delivered as they are, the settings
in ``Delivery.meta["exposure"]``). The pixels are rendered at the rig's fixed exposure: the
settings change what the EXIF and the live view say, not the rendered shot. Live view: the
photo of the next shot, downscaled to 640 px, re-exposed by the settings with a frame's fresh
noise of one level.

A photo taken before an unplug but not yet downloaded stays on the virtual card and is delivered
after the camera is reconnected (as a real camera's card keeps it), so a disconnect loses nothing.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from processing.core.errors import UsageError
from processing.formats.tiff import ASCII, RATIONAL, SHORT, Tags, jpeg_with_exif
from rig.camera import (
    CameraBusy,
    CameraDisconnected,
    CameraError,
    Delivery,
    DeliveryQueue,
    Status,
)
from rig.controls import (
    SETTING_NAMES,
    CameraSetting,
    CameraState,
    PreviewFrame,
    SettingUnsupported,
    check_value,
    exposure_numbers,
)
from rig.uri import CameraUri, parse_camera_uri

Renderer = Callable[[int], tuple[bytes, dict[str, Any]]]


class _Timeline:
    """Run callables at given monotonic times on one daemon thread."""

    def __init__(self, name: str) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._count = itertools.count()
        self._cond = threading.Condition()
        self._stopped = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def at(self, when: float, fn: Callable[[], None]) -> None:
        with self._cond:
            heapq.heappush(self._heap, (when, next(self._count), fn))
            self._cond.notify_all()

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._heap.clear()
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._stopped and (not self._heap or self._heap[0][0] > time.monotonic()):
                    wait = None if not self._heap else self._heap[0][0] - time.monotonic()
                    self._cond.wait(timeout=0.5 if wait is None else max(0.0, min(wait, 0.5)))
                if self._stopped:
                    return
                _, _, fn = heapq.heappop(self._heap)
            fn()


def virtual_rig_renderer(
    material: str, seed: int, image_size: tuple[int, int] | None, texture_size: int
) -> Renderer:
    """The default renderer: shot ``k`` of :class:`processing.synth.rig.VirtualRig`."""
    try:
        from processing.synth.rig import VirtualRig, image_size_for_texture
    except ImportError as exc:  # the virtual rig is part of processing; say what is missing
        raise CameraError(f"sim://: the virtual rig is not available ({exc})") from exc
    if image_size is None:
        image_size = image_size_for_texture(texture_size)
    return _RigRenderer(
        VirtualRig(material, seed=seed, image_size=image_size, texture_size=texture_size)
    )


# Query parameters of sim:// and the range of each (None: not a number).
SIM_PARAMS: dict[str, tuple[float, float] | None] = {
    "material": None, "size": None, "seed": (0, 2**32 - 1), "texture": (8, 4096),
    "start": (0, 10**9), "trigger_ms": (0, 60_000), "download_ms": (0, 600_000),
    "misfire": (0, 1), "drop": (0, 1), "duplicate": (0, 1), "late": (0, 1),
    "late_ms": (0, 600_000), "disconnect": (0, 1), "unplug_s": (0, 3600),
    "fault_seed": (0, 2**32 - 1), "card_shots": (0, 10**7), "battery": (0, 100),
}  # fmt: skip


def _check_sim_params(u: CameraUri) -> None:
    """Every query parameter known and within its range: junk in a URI is refused (bad
    usage), never silently ignored."""
    unknown = sorted(set(u.params) - set(SIM_PARAMS))
    if unknown:
        raise UsageError(
            f"camera URI {u.text!r}: unknown parameter(s) {', '.join(unknown)} "
            f"(known: {', '.join(SIM_PARAMS)})"
        )
    material = u.params.get("material")
    if material is not None:
        try:
            from processing.synth.materials import MATERIALS
        except ImportError:
            MATERIALS = ()
        if MATERIALS and material not in MATERIALS:
            raise UsageError(
                f"camera URI {u.text!r}: unknown material {material!r} "
                f"(known: {', '.join(MATERIALS)})"
            )
    size = u.params.get("size")
    if size:
        w, _, h = size.partition("x")
        if not (w.isdigit() and h.isdigit() and 16 <= int(w) <= 20_000 and 16 <= int(h) <= 20_000):
            raise UsageError(f"camera URI {u.text!r}: size must be WxH within 16..20000 px")
    for key, span in SIM_PARAMS.items():
        if span is None or key not in u.params:
            continue
        if span == (0, 1):
            continue  # probabilities: checked with their own message below
        try:
            v = float(u.params[key])
        except ValueError:
            continue  # "not a number", from CameraUri.get_float
        if not span[0] <= v <= span[1]:  # NaN fails too
            raise UsageError(
                f"camera URI {u.text!r}: {key}={u.params[key]!r} must be a number within "
                f"{span[0]:g}..{span[1]:g}"
            )


class _RigRenderer:
    """Shot ``k`` of a virtual rig (one render at a time); ``.rig`` is the rig itself."""

    def __init__(self, rig: Any) -> None:
        self.rig = rig
        self._lock = threading.Lock()

    def __call__(self, k: int) -> tuple[bytes, dict[str, Any]]:
        with self._lock:
            return self.rig.capture(k, fmt="jpeg")


# The virtual camera's settings: (choices, the value at power-on). The virtual rig's photos are
# rendered at ISO 100, 1/200 s, f/8 (the EXIF of processing.synth.rig).
SIM_SETTINGS: dict[str, tuple[tuple[str, ...], str]] = {
    "iso": (("100", "200", "400", "800", "1600", "3200"), "100"),
    "shutterspeed": (("1/30", "1/60", "1/125", "1/200", "1/250", "1/500", "1/1000"), "1/200"),
    "aperture": (("f/4", "f/5.6", "f/8", "f/11", "f/16"), "f/8"),
    "whitebalance": (("Auto", "Daylight", "Flash", "Cloudy", "Tungsten"), "Flash"),
    "imageformat": (("JPEG",), "JPEG"),
    "focusmode": (("Manual", "AF-S"), "Manual"),
}
SIM_REFERENCE_EXPOSURE = {"iso": 100.0, "shutterspeed": 1 / 200, "aperture": 8.0}
LIVE_VIEW_WIDTH = 640
SIM_SHOT_BYTES = 400_000  # what a photo takes on the virtual card


def exposure_gain(values: dict[str, str]) -> float:
    """Image brightness relative to ISO 100, 1/200 s, f/8 (ISO x time / N^2)."""
    num = exposure_numbers(values)
    ref = SIM_REFERENCE_EXPOSURE
    gain = 1.0
    if isinstance(num.get("iso"), float):
        gain *= float(num["iso"]) / ref["iso"]
    if isinstance(num.get("shutterspeed"), float):
        gain *= float(num["shutterspeed"]) / ref["shutterspeed"]
    if isinstance(num.get("aperture"), float):
        gain *= (ref["aperture"] / float(num["aperture"])) ** 2
    return gain


def jpeg_with_exposure_exif(
    jpeg: bytes, exposure_time_s: float, f_number: float, iso: int
) -> bytes:
    """The JPEG with its EXIF APP1 segment replaced by one naming this exposure (TIFF big-endian:
    make, model, ExposureTime, FNumber, ISOSpeedRatings), as a camera writes it."""
    t = float(exposure_time_s)
    t_rat = (1, max(1, round(1 / t))) if t < 1 else (max(1, round(t * 10)), 10)
    n_rat = (max(1, round(f_number * 10)), 10)
    exposure: Tags = {
        0x829A: (RATIONAL, [t_rat]),  # ExposureTime
        0x829D: (RATIONAL, [n_rat]),  # FNumber
        0x8827: (SHORT, [int(iso)]),  # ISOSpeedRatings
    }
    return jpeg_with_exif(jpeg, _EXIF_MAKE_MODEL, exposure)


_EXIF_MAKE_MODEL: Tags = {0x010F: (ASCII, ["btfcap"]), 0x0110: (ASCII, ["virtual rig"])}


class SimCamera:
    """The virtual rig behind the :class:`rig.camera.Camera` protocol.

    Parameters
    ----------
    uri : CameraUri or str
        ``sim://?material=knit&seed=0&...`` (see the module docstring).
    renderer : callable, optional
        ``renderer(k) -> (jpeg bytes, truth dict)``; default: the virtual rig.
    """

    def __init__(self, uri: CameraUri | str = "sim://", *, renderer: Renderer | None = None):
        self._uri = parse_camera_uri(uri) if isinstance(uri, str) else uri
        u = self._uri
        _check_sim_params(u)
        self.uri = u.text
        self.material = u.params.get("material", "knit")
        self.seed = u.get_int("seed", 0)
        self.texture_size = u.get_int("texture", 128)
        self.image_size: tuple[int, int] | None
        size = u.params.get("size", "")
        if size:
            w, _, h = size.partition("x")
            try:
                self.image_size = (int(w), int(h))
            except ValueError:
                raise CameraError(f"{self.uri}: size must be WxH, got {size!r}") from None
        else:  # the virtual rig picks the size at which the top board fills the texture
            self.image_size = None
        self.next_k = u.get_int("start", 0)
        self.trigger_s = u.get_float("trigger_ms", 150.0) / 1000.0
        self.download_s = u.get_float("download_ms", 400.0) / 1000.0
        self.p_misfire = u.get_float("misfire", 0.0)
        self.p_drop = u.get_float("drop", 0.0)
        self.p_duplicate = u.get_float("duplicate", 0.0)
        self.p_late = u.get_float("late", 0.0)
        self.late_s = u.get_float("late_ms", 3000.0) / 1000.0
        self.p_disconnect = u.get_float("disconnect", 0.0)
        self.unplug_s = u.get_float("unplug_s", 1.0)
        self.fault_seed = u.get_int("fault_seed", 0)
        self.card_shots = u.get_int("card_shots", 2000)
        self.battery_percent = u.get_float("battery", 100.0)
        self._settings = {name: default for name, (_, default) in SIM_SETTINGS.items()}
        self._live_base: tuple[int, np.ndarray] | None = None  # (shot k, 8-bit BGR frame)
        self._live_rng = np.random.default_rng([self.seed, 97])
        for key in ("misfire", "drop", "duplicate", "late", "disconnect"):
            p = u.get_float(key, 0.0)
            if not 0.0 <= p <= 1.0:
                raise CameraError(f"{self.uri}: {key}={p} is not a probability in [0, 1]")
        self._renderer = renderer
        self._lock = threading.RLock()
        self._queue = DeliveryQueue(self.uri)
        self._timeline: _Timeline | None = None
        self._connected = False
        self._unplugged_until: float | None = None
        self._card: list[Delivery] = []  # taken, not yet downloaded (survives an unplug)
        self._busy_until = 0.0
        self.counters = {"fired": 0, "taken": 0, "misfired": 0, "dropped": 0, "duplicated": 0,
                         "late": 0, "disconnects": 0, "delivered": 0}  # fmt: skip

    # -- protocol ---------------------------------------------------------------------------
    def connect(self, timeout_s: float = 5.0) -> None:
        with self._lock:
            if self._unplugged_until is not None and time.monotonic() < self._unplugged_until:
                raise CameraDisconnected(f"{self.uri}: the camera is unplugged")
            self._unplugged_until = None
            if self._renderer is None:
                self._renderer = virtual_rig_renderer(
                    self.material, self.seed, self.image_size, self.texture_size
                )
            if self._timeline is None:
                self._timeline = _Timeline(f"sim-camera-{id(self):x}")
            self._connected = True
            self._queue.reconnect()
            # photos that were taken while the link was down are downloaded now
            card, self._card = self._card, []
            for i, d in enumerate(card):
                self._timeline.at(
                    time.monotonic() + self.download_s * (i + 1),
                    functools.partial(self._deliver, d),
                )

    def close(self) -> None:
        with self._lock:
            self._connected = False
            timeline, self._timeline = self._timeline, None
        if timeline is not None:
            timeline.stop()
        self._queue.disconnect("closed")

    def fire(self, press_s: float = 0.1) -> Status:
        if press_s < 0:
            raise ValueError(f"press_s must be >= 0, got {press_s}")
        with self._lock:
            status = Status(f"{self.uri} fire")
            if not self._connected or self._timeline is None:
                status.set_exception(CameraDisconnected(f"{self.uri}: not connected"))
                return status
            now = time.monotonic()
            if now < self._busy_until:
                status.set_exception(CameraBusy(f"{self.uri}: still taking the previous photo"))
                return status
            if self.counters["taken"] >= self.card_shots:
                status.set_exception(CameraError(f"{self.uri}: the camera's card is full"))
                return status
            k = self.next_k
            self.next_k += 1
            self.counters["fired"] += 1
            draw = np.random.default_rng([self.fault_seed, self.seed, k]).random(6)
            exposure_at = now + self.trigger_s + press_s
            self._busy_until = exposure_at
            self._timeline.at(exposure_at, lambda: self._expose(k, draw, status))
            return status

    def receive(self, timeout_s: float) -> Delivery:
        return self._queue.get(timeout_s)

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "sim",
            "uri": self.uri,
            "model": "btfcap virtual rig",
            "connected": self._connected,
            "material": self.material,
            "seed": self.seed,
            "image_size": list(self.image_size) if self.image_size else "auto",
            "next_shot": self.next_k,
            "latency_s": {"trigger": self.trigger_s, "download": self.download_s},
            "faults": {
                "misfire": self.p_misfire,
                "drop": self.p_drop,
                "duplicate": self.p_duplicate,
                "late": self.p_late,
                "disconnect": self.p_disconnect,
            },  # fmt: skip
            "counters": dict(self.counters),
            "settings": dict(self._settings),
        }

    # -- controls ---------------------------------------------------------------------------
    def settings(self) -> dict[str, CameraSetting]:
        with self._lock:
            if not self._connected:
                raise CameraDisconnected(f"{self.uri}: not connected")
            return {
                name: CameraSetting(name, self._settings[name], SIM_SETTINGS[name][0])
                for name in SETTING_NAMES
            }

    def set_setting(self, name: str, value: str) -> None:
        if name not in SETTING_NAMES:
            raise SettingUnsupported(
                f"{self.uri}: unknown setting {name!r}; known: {', '.join(SETTING_NAMES)}"
            )
        current = self.settings()[name]
        choice = check_value(current, value, self.uri)
        with self._lock:
            self._settings[name] = choice

    def live_view(self) -> PreviewFrame:
        with self._lock:
            if not self._connected:
                raise CameraDisconnected(f"{self.uri}: not connected")
            k = self.next_k
            cached = self._live_base
            gain = exposure_gain(self._settings)
        if cached is None or cached[0] != k:
            assert self._renderer is not None
            data, _ = self._renderer(k)
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise CameraError(f"{self.uri}: the virtual rig's photo cannot be decoded")
            h, w = bgr.shape[:2]
            if w > LIVE_VIEW_WIDTH:
                size = (LIVE_VIEW_WIDTH, max(1, round(h * LIVE_VIEW_WIDTH / w)))
                bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
            cached = (k, bgr)
            with self._lock:
                self._live_base = cached
        # re-exposed through a lookup table (sRGB ~ linear ** (1 / 2.2)), then fresh noise a
        # frame: a few milliseconds, so the stream keeps up with 10 frames a second
        levels = np.arange(256, dtype=np.float32) / 255.0
        lut = np.clip((levels**2.2 * np.float32(gain)) ** (1 / 2.2) * 255.0 + 0.5, 0, 255)
        frame = cv2.LUT(cached[1], lut.astype(np.uint8))
        noise = self._live_rng.integers(-1, 2, size=frame.shape, dtype=np.int16)
        srgb8 = np.clip(frame.astype(np.int16) + noise, 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", srgb8, [cv2.IMWRITE_JPEG_QUALITY, 80])
        if not ok:
            raise CameraError(f"{self.uri}: live-view frame could not be encoded")
        return PreviewFrame(buf.tobytes())

    def camera_state(self) -> CameraState:
        with self._lock:
            if not self._connected:
                raise CameraDisconnected(f"{self.uri}: not connected")
            free = max(0, self.card_shots - self.counters["taken"])
            battery = max(0.0, self.battery_percent - 0.05 * self.counters["taken"])
            return CameraState(
                battery_percent=round(battery, 1),
                free_bytes=free * SIM_SHOT_BYTES,
                capacity_bytes=self.card_shots * SIM_SHOT_BYTES,
                free_shots=free,
            )

    @property
    def virtual_rig(self) -> Any:
        """The :class:`processing.synth.rig.VirtualRig` behind the default renderer (after
        connect), for what the virtual operator does besides shooting: clicking the target's
        marks, photographing the checkerboard. None with an injected renderer."""
        return getattr(self._renderer, "rig", None)

    # -- fault control (tests, the demo) ----------------------------------------------------
    def unplug(self, for_s: float | None = None) -> None:
        """Pull the virtual cable: receive() raises CameraDisconnected until reconnected;
        connect() fails for ``for_s`` seconds (default ``unplug_s``)."""
        with self._lock:
            self.counters["disconnects"] += 1
            self._connected = False
            self._unplugged_until = time.monotonic() + (self.unplug_s if for_s is None else for_s)
        self._queue.disconnect("the camera was unplugged")

    def replug(self) -> None:
        """Put the virtual cable back: connect() works again at once."""
        with self._lock:
            self._unplugged_until = None

    # -- internals --------------------------------------------------------------------------
    def _expose(self, k: int, draw: np.ndarray, status: Status) -> None:
        with self._lock:
            if not self._connected:
                status.set_exception(CameraDisconnected(f"{self.uri}: unplugged before exposure"))
                return
            camera_time = time.time()
            status.set_finished()  # the shutter has released; what follows is the download
            if draw[0] < self.p_misfire:
                self.counters["misfired"] += 1  # the release happened; no photo was taken
                return
            exposure = dict(self._settings)
        assert self._renderer is not None
        data, truth = self._renderer(k)  # rendering is part of the download latency
        num = exposure_numbers(exposure)
        if isinstance(self._renderer, _RigRenderer) and any(
            num[k] != v for k, v in SIM_REFERENCE_EXPOSURE.items()
        ):  # the rig's own EXIF says ISO 100, 1/200 s, f/8: rewritten only when that is wrong
            data = jpeg_with_exposure_exif(
                data, float(num["shutterspeed"]), float(num["aperture"]), int(num["iso"])
            )
        delivery = Delivery(
            data=data,
            name=f"SIM_{k:04d}.JPG",
            camera_time=camera_time,
            source_id=f"sim:{self.material}:{self.seed}:{k}",
            meta={"shot_k": k, "truth": truth, "exposure": exposure},
        )
        with self._lock:
            self.counters["taken"] += 1
            if draw[1] < self.p_drop:
                self.counters["dropped"] += 1
                return
            delay = self.download_s
            if draw[3] < self.p_late:
                self.counters["late"] += 1
                delay += self.late_s
            if draw[4] < self.p_disconnect:
                # the cable goes while this photo downloads: it stays on the card
                self._card.append(delivery)
                self.unplug()
                return
            timeline = self._timeline
            if timeline is None:
                self._card.append(delivery)
                return
            timeline.at(time.monotonic() + delay, lambda: self._deliver(delivery))
            if draw[2] < self.p_duplicate:
                self.counters["duplicated"] += 1
                timeline.at(time.monotonic() + delay * 1.5, lambda: self._deliver(delivery))

    def _deliver(self, delivery: Delivery) -> None:
        with self._lock:
            if not self._connected:
                self._card.append(delivery)
                return
            self.counters["delivered"] += 1
        self._queue.put(delivery)
