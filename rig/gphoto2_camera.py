"""``gphoto2://`` or ``gphoto2://usb:001,004``: any camera libgphoto2 drives (python-gphoto2).

One I/O thread owns the libgphoto2 camera (libgphoto2 is not thread safe per camera): it runs
fires (``capture``, then ``file_get``) and, between them, ``wait_for_event`` with a 100 ms
timeout, which also picks up photos taken with the camera's own button (``FILE_ADDED``) and is
the disconnect heartbeat: an I/O error from any call marks the camera gone, so ``receive`` raises
:class:`rig.camera.CameraDisconnected` within ~0.1 s. ``connect()`` again re-initialises it.

Controls (:mod:`rig.controls`): the settings are libgphoto2's config widgets (``iso``,
``shutterspeed``, ``aperture`` or ``f-number``, ``whitebalance``, ``imageformat`` or
``imagequality``, ``focusmode``), their choices the camera's own; each set is read back.
Live view is ``capture_preview`` (a camera without one answers "unsupported"); battery is the
``batterylevel`` widget and free space ``get_storageinfo``. The widgets' values are read just
before each capture and travel with the photo (``Delivery.meta["exposure"]``).

Query parameters: ``delete`` (0: keep the files on the card; 1: delete each once downloaded),
``event_ms`` (100: the event-wait slice).

Tests run it for real against libgphoto2's virtual camera that python-gphoto2's wheel ships:
``IOLIBS=<site-packages>/gphoto2/libgphoto2/vusb`` and ``VCAMERADIR=<folder of JPEGs>`` set
before the library loads (see tests/rig/conftest.py).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

from rig.camera import (
    CameraDisconnected,
    CameraError,
    Delivery,
    PhotoNotDownloaded,
    Status,
)
from rig.controls import (
    SETTING_NAMES,
    CameraSetting,
    CameraState,
    ControlCall,
    LiveViewUnsupported,
    PreviewFrame,
    SettingRefused,
    check_value,
)
from rig.io_thread import IoThreadCamera
from rig.uri import CameraUri, parse_camera_uri

# libgphoto2's widget names for each setting, the commonest first (drivers differ)
WIDGET_NAMES = {
    "iso": ("iso", "isospeed"),
    "shutterspeed": ("shutterspeed", "shutterspeed2", "eos-shutterspeed"),
    "aperture": ("aperture", "f-number", "fnumber"),
    "whitebalance": ("whitebalance",),
    "imageformat": ("imageformat", "imagequality"),
    "focusmode": ("focusmode", "focusmode2"),
}
GP_ERROR_NOT_SUPPORTED = -6

# libgphoto2 result codes that mean the camera is gone, not that a command failed
_GONE_CODES = {
    -7,  # GP_ERROR_IO
    -34,  # GP_ERROR_IO_READ
    -35,  # GP_ERROR_IO_WRITE
    -52,  # GP_ERROR_IO_USB_FIND
    -53,  # GP_ERROR_IO_USB_CLAIM
    -105,  # GP_ERROR_MODEL_NOT_FOUND
}


def import_gphoto2() -> Any:
    """python-gphoto2, or a :class:`CameraError` saying how to get it."""
    try:
        import gphoto2 as gp
    except ImportError as exc:
        raise CameraError(
            f"gphoto2://: python-gphoto2 is not installed ({exc}); pip install 'btfcap[gphoto2]'"
        ) from exc
    return gp


def list_gphoto2_cameras() -> list[dict[str, str]]:
    """The cameras libgphoto2 autodetects: ``[{"model": ..., "port": ..., "uri": ...}]``."""
    gp = import_gphoto2()
    found = gp.Camera.autodetect()
    out = []
    for i in range(found.count()):
        name, addr = found.get_name(i), found.get_value(i)
        out.append({"model": name, "port": addr, "uri": f"gphoto2://{addr}"})
    return out


class Gphoto2Camera(IoThreadCamera):
    """A libgphoto2 camera behind the :class:`rig.camera.Camera` protocol."""

    def __init__(self, uri: CameraUri | str = "gphoto2://") -> None:
        self._u = parse_camera_uri(uri) if isinstance(uri, str) else uri
        self._init_io(self._u.text)
        self.port = self._u.location or None
        self.delete = self._u.get_int("delete", 0) == 1
        self.event_s = self._u.get_float("event_ms", 100.0) / 1000.0
        self._gp: Any = None
        self._gp_camera: Any = None
        self._downloaded: set[str] = set()
        self.model = ""
        self.summary = ""
        self._widgets: dict[str, str] | None = None  # setting -> this camera's widget name
        self._exposure: dict[str, str] = {}
        self._no_preview: str | None = None

    # -- protocol ---------------------------------------------------------------------------
    def connect(self, timeout_s: float = 5.0) -> None:
        self._shutdown()
        gp = self._gp = import_gphoto2()
        try:
            camera = self._make_camera(gp)
            if self.port:
                ports = gp.PortInfoList()
                ports.load()
                idx = ports.lookup_path(self.port)
                camera.set_port_info(ports[idx])
            camera.init()
        except gp.GPhoto2Error as exc:
            if exc.code in _GONE_CODES or exc.code == -6:  # -6 GP_ERROR_NOT_SUPPORTED: no port
                raise CameraDisconnected(
                    f"{self.uri}: no camera found ({exc}); is it on, in PTP/PC mode, and not "
                    "mounted by the desktop (gvfs)?"
                ) from exc
            raise CameraError(f"{self.uri}: cannot open the camera: {exc}") from exc
        try:
            abilities = camera.get_abilities()
            self.model = str(abilities.model)
        except gp.GPhoto2Error:
            self.model = ""
        self._gp_camera = camera
        self._widgets = None
        self._no_preview = None
        self._downloaded.clear()
        self._gone = None
        self._queue.reconnect()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="gphoto2-io", daemon=True)
        self._thread.start()

    def _make_camera(self, gp: Any) -> Any:
        """A fresh libgphoto2 camera object (a seam for tests that inject USB faults)."""
        return gp.Camera()

    def close(self) -> None:
        self._shutdown()
        self._queue.disconnect("closed")
        self._gone = "closed"

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "gphoto2",
            "uri": self.uri,
            "port": self.port or "autodetect",
            "model": self.model,
            "connected": self._gone is None,
            "delete_after_download": self.delete,
        }

    # -- controls (run on the I/O thread) -----------------------------------------------------
    def live_view(self) -> PreviewFrame:
        if self._no_preview is not None:
            raise LiveViewUnsupported(self._no_preview)
        return PreviewFrame(self._call("live_view", timeout_s=5.0))

    def _resolve_widgets(self, camera: Any) -> tuple[Any, dict[str, str]]:
        config = camera.get_config()
        if self._widgets is None:
            found: dict[str, str] = {}
            for name, candidates in WIDGET_NAMES.items():
                for widget_name in candidates:
                    try:
                        config.get_child_by_name(widget_name)
                    except self._gp.GPhoto2Error:
                        continue
                    found[name] = widget_name
                    break
            self._widgets = found
        return config, self._widgets

    def _setting_of(self, gp: Any, name: str, widget: Any) -> CameraSetting:
        kind = widget.get_type()
        value = widget.get_value()
        choices: tuple[str, ...] = ()
        if kind in (gp.GP_WIDGET_RADIO, gp.GP_WIDGET_MENU):
            choices = tuple(str(widget.get_choice(i)) for i in range(widget.count_choices()))
        elif kind == gp.GP_WIDGET_TOGGLE:
            choices = ("0", "1")
        elif kind == gp.GP_WIDGET_RANGE:
            lo, hi, step = widget.get_range()
            if step > 0 and (hi - lo) / step <= 200:
                choices = tuple(f"{lo + i * step:g}" for i in range(int((hi - lo) / step) + 1))
        readonly = bool(widget.get_readonly())
        return CameraSetting(
            name,
            f"{value:g}" if isinstance(value, float) else str(value),
            choices,
            not readonly,
            True,
            "the camera's mode decides it" if readonly else "",
        )

    def _read_settings(self, gp: Any, camera: Any) -> dict[str, CameraSetting]:
        config, widgets = self._resolve_widgets(camera)
        out: dict[str, CameraSetting] = {}
        for name in SETTING_NAMES:
            widget_name = widgets.get(name)
            if widget_name is None:
                out[name] = CameraSetting(
                    name, None, (), False, False,
                    "the camera has no config widget for it ("
                    + " or ".join(WIDGET_NAMES[name]) + ")",
                )  # fmt: skip
                continue
            out[name] = self._setting_of(gp, name, config.get_child_by_name(widget_name))
        return out

    def _widget(self, gp: Any, camera: Any, widget_name: str) -> Any:
        """One config widget, read alone where the driver can (a whole config takes up to a
        second on some bodies)."""
        try:
            return camera.get_single_config(widget_name)
        except gp.GPhoto2Error as exc:
            if exc.code in _GONE_CODES:
                raise
            return camera.get_config().get_child_by_name(widget_name)

    def _store_widget(self, gp: Any, camera: Any, widget_name: str, widget: Any) -> None:
        try:
            camera.set_single_config(widget_name, widget)
        except gp.GPhoto2Error as exc:
            if exc.code != GP_ERROR_NOT_SUPPORTED:
                raise
            config = camera.get_config()  # a driver without single-widget writes
            config.get_child_by_name(widget_name).set_value(widget.get_value())
            camera.set_config(config)

    def _write_setting(self, gp: Any, camera: Any, name: str, value: str) -> None:
        setting = self._read_settings(gp, camera)[name]
        choice = check_value(setting, value, self.uri)
        assert self._widgets is not None
        widget_name = self._widgets[name]
        widget = self._widget(gp, camera, widget_name)
        try:
            widget.set_value(float(choice) if widget.get_type() == gp.GP_WIDGET_RANGE else choice)
            self._store_widget(gp, camera, widget_name, widget)
        except gp.GPhoto2Error as exc:
            if exc.code in _GONE_CODES:
                raise
            raise SettingRefused(
                f"{self.uri}: the camera refused {name}={choice} ({exc}); "
                f"it stays at {setting.value}"
            ) from exc
        now = self._setting_of(gp, name, self._widget(gp, camera, widget_name))
        if now.value != choice:
            raise SettingRefused(
                f"{self.uri}: the camera accepted {name}={choice} but reports {now.value}"
            )

    def _read_exposure(self, gp: Any, camera: Any) -> dict[str, str]:
        if self._widgets is None:
            self._resolve_widgets(camera)
        assert self._widgets is not None
        return {
            name: str(self._widget(gp, camera, widget_name).get_value())
            for name, widget_name in self._widgets.items()
        }

    def _preview(self, gp: Any, camera: Any) -> bytes:
        try:
            camera_file = camera.capture_preview()
        except gp.GPhoto2Error as exc:
            if exc.code == GP_ERROR_NOT_SUPPORTED:
                self._no_preview = f"{self.uri}: this camera has no live view (libgphoto2: {exc})"
                raise LiveViewUnsupported(self._no_preview) from exc
            raise
        return bytes(memoryview(camera_file.get_data_and_size()))

    def _read_state(self, gp: Any, camera: Any) -> CameraState:
        battery: float | None = None
        try:
            text = str(camera.get_config().get_child_by_name("batterylevel").get_value())
            digits = "".join(ch for ch in text if ch.isdigit() or ch == ".")
            battery = float(digits) if digits else None
        except (gp.GPhoto2Error, ValueError):
            battery = None
        try:
            stores = camera.get_storageinfo()
        except gp.GPhoto2Error as exc:
            if exc.code in _GONE_CODES:
                raise
            return CameraState(battery_percent=battery, reason=f"no storage information ({exc})")
        if not stores:
            return CameraState(battery_percent=battery, reason="no card in the camera")
        st = stores[0]
        fields = st.fields
        return CameraState(
            battery_percent=battery,
            free_bytes=int(st.freekbytes) * 1024
            if fields & gp.GP_STORAGEINFO_FREESPACEKBYTES else None,
            capacity_bytes=int(st.capacitykbytes) * 1024
            if fields & gp.GP_STORAGEINFO_MAXCAPACITY else None,
            free_shots=int(st.freeimages)
            if fields & gp.GP_STORAGEINFO_FREESPACEIMAGES else None,
        )  # fmt: skip

    def _run_call(self, gp: Any, camera: Any, cmd: str, call: ControlCall) -> None:
        if cmd == "settings":
            call.result = self._read_settings(gp, camera)
        elif cmd == "set":
            self._write_setting(gp, camera, *call.args)
        elif cmd == "live_view":
            call.result = self._preview(gp, camera)
        elif cmd == "state":
            call.result = self._read_state(gp, camera)
        call.set_finished()

    # -- the I/O thread ---------------------------------------------------------------------
    def _loop(self) -> None:
        gp, camera = self._gp, self._gp_camera
        while not self._stop.is_set():
            try:
                cmd, status = self._commands.get_nowait()
            except queue.Empty:
                cmd, status = "", None
            try:
                if cmd == "fire":
                    self._capture(gp, camera, status)
                elif isinstance(status, ControlCall):
                    self._run_call(gp, camera, cmd, status)
                else:
                    self._poll_event(gp, camera)
            except gp.GPhoto2Error as exc:
                if exc.code in _GONE_CODES:
                    self._lost(f"the camera is gone ({exc})", status)
                    return
                if status is not None:
                    status.set_exception(CameraError(f"{self.uri}: {exc}"))
            except CameraError as exc:  # a refused setting, no live view
                if status is not None:
                    status.set_exception(exc)

    def _capture(self, gp: Any, camera: Any, status: Status) -> None:
        try:
            self._exposure = self._read_exposure(gp, camera)
        except gp.GPhoto2Error as exc:
            if exc.code in _GONE_CODES:
                raise
            self._exposure = {}
        path = camera.capture(gp.GP_CAPTURE_IMAGE)
        status.set_finished()
        self._download(gp, camera, path.folder, path.name, announced=False)

    def _poll_event(self, gp: Any, camera: Any) -> None:
        event, data = camera.wait_for_event(int(self.event_s * 1000))
        if event == gp.GP_EVENT_FILE_ADDED:
            self._download(gp, camera, data.folder, data.name, announced=True)

    def _download(self, gp: Any, camera: Any, folder: str, name: str, announced: bool) -> None:
        """Fetch a file: always what ``capture`` returned; an announced (FILE_ADDED) file only
        if this connection has not fetched it already (cameras announce their own captures)."""
        key = f"{folder.rstrip('/')}/{name}"
        if announced and key in self._downloaded:
            return
        try:
            camera_file = camera.file_get(folder, name, gp.GP_FILE_TYPE_NORMAL)
            data = bytes(memoryview(camera_file.get_data_and_size()))
        except gp.GPhoto2Error as exc:
            if exc.code in _GONE_CODES:
                raise  # the camera is gone: its photos are fetched again once it is back
            # the camera keeps it (nothing is deleted): receive says so in the photo's turn
            self._downloaded.add(key)
            self._queue.fail(
                PhotoNotDownloaded(
                    f"{self.uri}: {key} could not be downloaded ({exc}); it stays on the "
                    "camera's card: copy it from there"
                )
            )
            return
        camera_time = None
        try:
            info = camera.file_get_info(folder, name)
            if info.file.fields & gp.GP_FILE_INFO_MTIME and info.file.mtime:
                camera_time = float(info.file.mtime)
        except gp.GPhoto2Error:
            pass
        self._downloaded.add(key)
        self._queue.put(
            Delivery(
                data=data,
                name=name,
                camera_time=camera_time if camera_time else time.time(),
                source_id=f"gphoto2:{self.port or 'auto'}:{key}:{len(data)}:{camera_time or '?'}",
                meta={"camera_path": key, "exposure": dict(self._exposure)},
            )
        )
        if self.delete:
            try:
                camera.file_delete(folder, name)
            except gp.GPhoto2Error:
                pass  # the file is safe with us; a card that refuses deletes is not an error

    def _release_device(self) -> None:
        camera, self._gp_camera = self._gp_camera, None
        if camera is not None:
            try:
                camera.exit()
            except Exception:  # noqa: BLE001 - the camera is already gone
                pass

    def _shutdown(self) -> None:
        self._stop_thread(join_s=5.0)
        camera, self._gp_camera = self._gp_camera, None
        if camera is not None and self._gp is not None:
            try:
                camera.exit()
            except self._gp.GPhoto2Error:
                pass
        self._fail_commands(CameraDisconnected(f"{self.uri}: closed"))
