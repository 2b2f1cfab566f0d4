"""The camera protocol every backend satisfies, its typed errors and the ``Status`` handle.

A camera is fired with :meth:`Camera.fire`, which returns at once with a :class:`Status`: a handle
the caller waits on with a timeout or attaches a callback to. The photo the camera delivers is
picked up with :meth:`Camera.receive`, also with a timeout. Deliveries are not paired with fires by
the protocol: a camera may deliver nothing (a misfire), late, or twice; each :class:`Delivery`
carries a ``source_id`` that is the same every time the same file is delivered, so the store can
keep it once (see :meth:`processing.store.session.Session.add_shot`).

Nothing here waits without a timeout.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from processing.core.errors import BtfcapError

if TYPE_CHECKING:
    from rig.controls import CameraSetting, CameraState, PreviewFrame

__all__ = [
    "Camera",
    "CameraBusy",
    "CameraDisconnected",
    "CameraError",
    "CameraTimeout",
    "Delivery",
    "PhotoNotDownloaded",
    "DeliveryQueue",
    "Status",
]


class CameraError(BtfcapError):
    """A camera or trigger failed (a refused command, a misfire the device reported)."""


class CameraTimeout(CameraError, TimeoutError):
    """A camera did not answer within the time allowed."""


class CameraDisconnected(CameraError, ConnectionError):
    """The camera or trigger is gone (unplugged, powered off, port closed)."""


class CameraBusy(CameraError):
    """The camera refused a command because it is still busy with the previous one."""


class PhotoNotDownloaded(CameraError):
    """A photo the camera took could not be fetched from it; the message names the camera and
    the file, and says where the photo is (on the camera's card, or gone with its memory).
    Raised by :meth:`Camera.receive` in the place of that photo's delivery."""


@dataclass(frozen=True)
class Delivery:
    """One file a camera delivered.

    Attributes
    ----------
    data : bytes or Path
        The file's content, or the path of a complete file on disk (never modified).
    name : str
        The camera's file name, e.g. ``DSC_0042.JPG``.
    camera_time : float or None
        When the camera says it took the photo, seconds since the epoch; None if unknown.
    source_id : str or None
        Identifies the file at its source; the same file delivered twice has the same id.
    meta : dict
        Backend-specific facts (the sim's ground truth, the PTP object handle ...).
    """

    data: bytes | Path
    name: str
    camera_time: float | None = None
    source_id: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def read_bytes(self) -> bytes:
        """The file's content (reads the file when ``data`` is a path)."""
        return self.data if isinstance(self.data, bytes) else Path(self.data).read_bytes()


class Status:
    """A handle on work a device is doing (ophyd's ``Status``): wait on it or attach a callback.

    The device calls :meth:`set_finished` or :meth:`set_exception` exactly once; later calls are
    ignored (a late answer after a timeout must not crash the device's thread).
    """

    def __init__(self, what: str = "") -> None:
        self.what = what
        self._event = threading.Event()
        self._lock = threading.Lock()
        self._exception: BaseException | None = None
        self._callbacks: list[Callable[[Status], None]] = []
        self.started = time.monotonic()
        self.finished_at: float | None = None

    @property
    def done(self) -> bool:
        """True once the work has finished, successfully or not."""
        return self._event.is_set()

    @property
    def success(self) -> bool:
        """True once the work has finished without an exception."""
        return self._event.is_set() and self._exception is None

    @property
    def exception(self) -> BaseException | None:
        """The exception the work failed with, or None."""
        return self._exception

    def _finish(self, exc: BaseException | None) -> bool:
        with self._lock:
            if self._event.is_set():
                return False
            self._exception = exc
            self.finished_at = time.monotonic()
            self._event.set()
            callbacks, self._callbacks = self._callbacks, []
        for cb in callbacks:
            cb(self)
        return True

    def set_finished(self) -> bool:
        """Mark the work done; returns False if it was already finished."""
        return self._finish(None)

    def set_exception(self, exc: BaseException) -> bool:
        """Mark the work failed with ``exc``; returns False if it was already finished."""
        return self._finish(exc)

    def add_callback(self, callback: Callable[[Status], None]) -> None:
        """Call ``callback(status)`` once the work finishes (at once if it has)."""
        with self._lock:
            if not self._event.is_set():
                self._callbacks.append(callback)
                return
        callback(self)

    def wait(self, timeout_s: float) -> None:
        """Block until done, at most ``timeout_s`` seconds.

        Raises
        ------
        CameraTimeout
            The work did not finish in time.
        Exception
            The exception the work failed with.
        """
        if timeout_s is None or timeout_s < 0:
            raise ValueError(f"timeout_s must be a number >= 0, got {timeout_s!r}")
        if not self._event.wait(timeout_s):
            raise CameraTimeout(f"{self.what or 'camera'}: no answer within {timeout_s:g} s")
        if self._exception is not None:
            raise self._exception

    @classmethod
    def finished(cls, what: str = "") -> Status:
        st = cls(what)
        st.set_finished()
        return st

    @classmethod
    def failed(cls, exc: BaseException, what: str = "") -> Status:
        st = cls(what)
        st.set_exception(exc)
        return st

    def __repr__(self) -> str:
        state = "pending" if not self.done else ("done" if self.success else "failed")
        return f"Status({self.what!r}, {state})"


@runtime_checkable
class Camera(Protocol):
    """What every camera backend offers (sim, serial triggers, gphoto2, PTP, folder)."""

    uri: str

    def connect(self, timeout_s: float = 5.0) -> None:
        """Open the device; raises :class:`CameraDisconnected` if it is not there,
        :class:`CameraTimeout` if it does not answer. Calling it again after a disconnect
        reconnects."""

    def close(self) -> None:
        """Release the device. Safe to call twice, and after a disconnect."""

    def fire(self, press_s: float = 0.1) -> Status:
        """Release the shutter (holding the release ``press_s`` seconds where the device has a
        button to hold). Returns at once; the status finishes once the camera has taken the
        photo (or the trigger has released), or fails with a :class:`CameraError`."""

    def receive(self, timeout_s: float) -> Delivery:
        """The next delivered file, waiting at most ``timeout_s`` seconds.

        Raises :class:`CameraTimeout` when nothing arrived in time,
        :class:`CameraDisconnected` as soon as the device is gone (within the timeout), and
        :class:`PhotoNotDownloaded` in the place of a photo the camera took but would not hand
        over (the next call goes on with the photos after it)."""

    def describe(self) -> dict[str, Any]:
        """A JSON-able description: backend, URI, model, connection state, settings."""

    # The operator's controls (rig.controls). A backend that cannot do one says so: it raises
    # SettingUnsupported / LiveViewUnsupported, or reports the setting as unsupported.
    def settings(self) -> dict[str, CameraSetting]:
        """The exposure settings (``rig.controls.SETTING_NAMES``) with the values the camera
        allows; raises :class:`CameraDisconnected` when the camera is gone."""

    def set_setting(self, name: str, value: str) -> None:
        """Set one setting to one of its allowed values; raises ``SettingRefused`` for a value
        the camera does not allow or refuses, ``SettingUnsupported`` where it cannot."""

    def live_view(self) -> PreviewFrame:
        """One live-view frame (JPEG); raises ``LiveViewUnsupported`` where there is none and
        :class:`CameraDisconnected` when the camera is gone."""

    def camera_state(self) -> CameraState:
        """Battery level and free space on the card, where the camera reports them."""


class DeliveryQueue:
    """A thread-safe FIFO of deliveries whose ``get`` raises the camera's errors.

    Backends put deliveries from their I/O thread and call :meth:`disconnect` when the device is
    gone: a waiting ``get`` then raises :class:`CameraDisconnected` at once (deliveries already
    queued are still handed out first, so nothing received before a fault is lost).
    """

    def __init__(self, what: str) -> None:
        self.what = what
        self._items: list[Delivery | PhotoNotDownloaded] = []
        self._cond = threading.Condition()
        self._gone: str | None = None

    def put(self, delivery: Delivery) -> None:
        with self._cond:
            self._items.append(delivery)
            self._cond.notify_all()

    def fail(self, error: PhotoNotDownloaded) -> None:
        """Queue a photo that could not be fetched: ``get`` raises ``error`` in its turn."""
        with self._cond:
            self._items.append(error)
            self._cond.notify_all()

    def disconnect(self, reason: str) -> None:
        with self._cond:
            self._gone = reason
            self._cond.notify_all()

    def reconnect(self) -> None:
        with self._cond:
            self._gone = None

    @property
    def disconnected(self) -> str | None:
        return self._gone

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def get(self, timeout_s: float) -> Delivery:
        if timeout_s is None or timeout_s < 0:
            raise ValueError(f"timeout_s must be a number >= 0, got {timeout_s!r}")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._items:
                    item = self._items.pop(0)
                    if isinstance(item, PhotoNotDownloaded):
                        raise item
                    return item
                if self._gone is not None:
                    raise CameraDisconnected(f"{self.what}: {self._gone}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CameraTimeout(f"{self.what}: no file within {timeout_s:g} s")
                self._cond.wait(left)
