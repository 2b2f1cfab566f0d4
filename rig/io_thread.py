"""What the USB cameras share: one I/O thread owns the device, the public calls queue commands.

libgphoto2 and a PTP transport are not safe to use from several threads, and a capture, a
setting or a live-view frame must never interleave with the polling for new files. So each USB
camera (:class:`rig.gphoto2_camera.Gphoto2Camera`, :class:`rig.ptp.camera.PtpCamera`) runs one
I/O thread: the public calls put a command and a handle (:class:`rig.camera.Status` for a
capture, :class:`rig.controls.ControlCall` for a control) on a queue and return or wait on the
handle; the thread runs them between polls and puts the photos it downloads on a
:class:`rig.camera.DeliveryQueue`. :class:`IoThreadCamera` is that half, written once.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

from rig.camera import CameraDisconnected, Delivery, DeliveryQueue, Status
from rig.controls import SETTING_NAMES, CameraSetting, CameraState, ControlCall, SettingUnsupported


class IoThreadCamera:
    """The command queue, capture, controls and loss handling of a camera run by an I/O thread.

    A subclass calls :meth:`_init_io` in its ``__init__``, starts :attr:`_thread` in
    ``connect`` (clearing :attr:`_gone`), runs the queued commands on it and implements
    :meth:`_release_device` (what :meth:`_lost` lets go of).
    """

    uri: str
    _queue: DeliveryQueue
    _commands: queue.Queue[tuple[str, Any]]
    _thread: threading.Thread | None
    _stop: threading.Event
    _gone: str | None  # why there is no camera (None: connected)

    def _init_io(self, uri: str) -> None:
        self.uri = uri
        self._queue = DeliveryQueue(uri)
        self._queue.disconnect("not connected")
        self._commands = queue.Queue()
        self._thread = None
        self._stop = threading.Event()
        self._gone = "not connected"

    # -- the protocol's capture half ---------------------------------------------------------
    def fire(self, press_s: float = 0.1) -> Status:
        if press_s < 0:
            raise ValueError(f"press_s must be >= 0, got {press_s}")
        status = Status(f"{self.uri} capture")
        if self._gone is not None:
            status.set_exception(CameraDisconnected(f"{self.uri}: {self._gone}"))
            return status
        self._commands.put(("fire", status))
        return status

    def receive(self, timeout_s: float) -> Delivery:
        return self._queue.get(timeout_s)

    # -- controls (run on the I/O thread) -----------------------------------------------------
    def _call_timeout_s(self) -> float:
        """How long a control call waits for the I/O thread by default."""
        return 15.0

    def _call(self, name: str, *args: Any, timeout_s: float | None = None) -> Any:
        if self._gone is not None:
            raise CameraDisconnected(f"{self.uri}: {self._gone}")
        call = ControlCall(f"{self.uri} {name}", args)
        self._commands.put((name, call))
        call.wait(timeout_s=self._call_timeout_s() if timeout_s is None else timeout_s)
        return call.result

    def settings(self) -> dict[str, CameraSetting]:
        return dict(self._call("settings"))

    def set_setting(self, name: str, value: str) -> None:
        if name not in SETTING_NAMES:
            raise SettingUnsupported(
                f"{self.uri}: unknown setting {name!r}; known: {', '.join(SETTING_NAMES)}"
            )
        self._call("set", name, value)

    def camera_state(self) -> CameraState:
        return self._call("state")  # type: ignore[no-any-return]

    # -- the end of a connection ------------------------------------------------------------
    def _fail_commands(self, exc: BaseException) -> None:
        """Fail every command still queued with ``exc`` (nobody will run them)."""
        while True:
            try:
                _, pending = self._commands.get_nowait()
            except queue.Empty:
                return
            pending.set_exception(exc)

    def _release_device(self) -> None:
        """Let go of the device (the camera object, the USB transport); never raises."""
        raise NotImplementedError

    def _lost(self, reason: str, status: Status | None) -> None:
        """The camera went (on the I/O thread): fail ``status`` and the queued commands, tell
        the receivers, release the device."""
        self._gone = reason
        exc = CameraDisconnected(f"{self.uri}: {reason}")
        if status is not None:
            status.set_exception(exc)
        self._fail_commands(exc)
        self._queue.disconnect(reason)
        self._release_device()

    def _stop_thread(self, join_s: float) -> None:
        """Stop the I/O thread and wait up to ``join_s`` for it (not when called from it)."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=join_s)
        self._thread = None
