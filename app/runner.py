"""The capture runner: fire, receive, store, report. Qt-free; the GUI and the CLI both drive it.

An explicit state machine (pymmcore-plus ``MDARunner``)::

    IDLE -> ARMING -> FIRING -> RECEIVING -> STORING -> ARMING ... -> DONE
                 \\-> PAUSED (camera gone; retried until it is back) -> where it was
    any -> CANCELLED (cancel(), honoured between shots and while waiting)
    any -> FAILED    (the session cannot store, or the camera keeps delivering nothing)

Every delivered file is stored through :meth:`processing.store.session.Session.add_shot` (fsync'd
and journalled) *before* the shot is reported, with the delivery's ``source_id`` so a file delivered
twice is stored once. Deliveries are not paired with fires one to one: a file that arrives after
its fire timed out is stored when it arrives (while waiting for a later shot, or in the drain at
the end of the run), so a late file is neither lost nor counted twice.

A disconnect is noticed within ``poll_s`` (0.25 s by default, never more than 0.5 s): the runner
never waits on the camera longer than that in one call, and a backend's ``receive`` raises
:class:`rig.camera.CameraDisconnected` as soon as it knows. The run then pauses with a clear
message and retries ``connect()`` every ``reconnect_interval_s`` until the camera is back
(or ``max_pause_s`` passes, or the user cancels), and resumes where it was.

The exposure lock (:mod:`app.exposure_lock`) compares every stored shot with the session's first
and flags one whose exposure changed. The camera's battery and card are read at the start and
every ``state_every_s`` while shooting: a ``warning`` event says so before the card fills (room
for fewer photos than the run still needs) or the battery runs low; a warning never stops a run.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.exposure_lock import FLAG as EXPOSURE_FLAG
from app.exposure_lock import ExposureLock
from processing.core.errors import BtfcapError
from rig.camera import (
    Camera,
    CameraBusy,
    CameraDisconnected,
    CameraError,
    CameraTimeout,
    Delivery,
    PhotoNotDownloaded,
)

MAX_POLL_S = 0.5  # the longest the runner waits on the camera in one call (disconnect latency)
CARD_MARGIN_SHOTS = 5  # warn when the card has room for fewer than the shots left plus this
LOW_BATTERY_PERCENT = 15.0


class RunState(enum.Enum):
    IDLE = "idle"
    ARMING = "arming"
    FIRING = "firing"
    RECEIVING = "receiving"
    STORING = "storing"
    PAUSED = "paused"
    FAILED = "failed"
    DONE = "done"
    CANCELLED = "cancelled"


FINAL_STATES = (RunState.DONE, RunState.CANCELLED, RunState.FAILED)


@dataclass(frozen=True)
class ShotRecord:
    """A shot this run stored."""

    shot_id: str
    filename: str
    path: str
    name: str
    source_id: str | None
    fire_index: int | None  # the fire that produced it, when known (None: arrived late)
    flags: dict[str, str] = field(default_factory=dict)
    estimate: dict[str, Any] | None = None


@dataclass(frozen=True)
class RunStatus:
    """A frozen snapshot of the runner."""

    state: RunState
    target: int
    stored: int
    flagged: int
    fired: int
    missing: int
    duplicates: int
    disconnects: int
    message: str
    elapsed_s: float

    @property
    def fraction(self) -> float:
        return min(1.0, self.stored / self.target) if self.target else 1.0


class RunEventKind(enum.StrEnum):
    """The kinds of :class:`RunEvent` (string-valued, so ``kind == "shot"`` still holds)."""

    STATE = "state"  # the state changed
    SHOT = "shot"  # a shot was stored; ``shot`` set
    DUPLICATE = "duplicate"  # a file already stored came again
    MISSING = "missing"  # a fire delivered no file in time
    PAUSED = "paused"
    RESUMED = "resumed"
    FINISHED = "finished"  # ``report`` set
    WARNING = "warning"  # the card is filling or the battery runs low; the run goes on
    CAMERA = "camera"  # the camera's battery and card, as it reports them (``message``)


@dataclass(frozen=True)
class RunEvent:
    """What the runner tells its observers; ``kind`` says which (:class:`RunEventKind`)."""

    kind: RunEventKind
    status: RunStatus
    message: str = ""
    shot: ShotRecord | None = None
    report: RunReport | None = None


@dataclass(frozen=True)
class RunReport:
    """How a run ended: what it stored, what it flagged and why it stopped."""

    stopped: RunState  # DONE, CANCELLED or FAILED
    reason: str
    target: int
    stored: int
    flagged: int
    fired: int
    missing: int
    duplicates: int
    late: int
    disconnects: int
    elapsed_s: float
    shots: tuple[ShotRecord, ...]
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "stopped": self.stopped.value,
            "reason": self.reason,
            "target": self.target,
            "stored": self.stored,
            "flagged": self.flagged,
            "fired": self.fired,
            "missing": self.missing,
            "duplicates": self.duplicates,
            "late": self.late,
            "disconnects": self.disconnects,
            "elapsed_s": round(self.elapsed_s, 3),
            "warnings": list(self.warnings),
            "shots": [
                {
                    "shot_id": s.shot_id,
                    "filename": s.filename,
                    "name": s.name,
                    "source_id": s.source_id,
                    "flags": dict(s.flags),
                    "estimate": s.estimate,
                }
                for s in self.shots
            ],
        }


Observer = Callable[[RunEvent], None]
Estimator = Callable[[Path], dict[str, Any]]


class _Stop(Exception):
    def __init__(self, state: RunState, reason: str) -> None:
        super().__init__(reason)
        self.state = state
        self.reason = reason


class CaptureRunner:
    """Fire ``camera`` until ``count`` shots are stored in ``session``.

    Parameters
    ----------
    camera : rig.camera.Camera
        Connected or not (the runner connects it if ``describe()["connected"]`` is not True);
        the runner leaves it connected at the end: closing it is the caller's business.
    session : processing.store.session.Session
        Where shots go (``add_shot``, ``flag_shot``, ``shots``).
    count : int
        Shots to store (>= 1).
    interval_s : float
        Pause between a stored shot and the next fire, seconds (the operator moves the flash).
    press_s : float
        How long the release is held, seconds.
    fire_timeout_s, receive_timeout_s : float
        How long a fire may take to finish, and how long after it the file may take to arrive
        before the fire counts as missing (a file that comes later is still stored).
    drain_s : float
        After the last shot, how long late or duplicate files are still awaited, seconds.
    max_missing : int
        Consecutive fires without a file after which the run fails (the camera is not taking
        photos: out of focus, card full, wrong mode).
    reconnect_interval_s : float
        How often a paused run tries to reconnect, seconds.
    max_pause_s : float or None
        Give up (FAILED) when the camera has been gone this long; None waits for the user.
    connect_timeout_s : float or None
        Give up (FAILED) when a camera that was never connected in this run has not connected
        within this long (default 60 s; ``max_pause_s`` when that is shorter): a camera that
        is not there ends the run with a clear message instead of a wait without end.
    estimate : callable, optional
        ``estimate(shot_path) -> dict``, the fast per-shot light estimate; a ``"flags"`` entry
        ``{flag: reason}`` in its result flags the shot; an exception flags it
        ``light_estimate``. The caller passes it only when the target is marked.
    poll_s : float
        Longest single wait on the camera (<= 0.5 s): bounds the disconnect latency.
    exposure_lock : bool
        Flag ``exposure_changed`` a shot whose exposure differs from the session's first.
    state_every_s : float
        How often the camera's battery and card are read while shooting, seconds.
    """

    def __init__(
        self,
        camera: Camera,
        session: Any,
        *,
        count: int,
        interval_s: float = 0.0,
        press_s: float = 0.1,
        fire_timeout_s: float = 5.0,
        receive_timeout_s: float = 10.0,
        drain_s: float = 2.0,
        max_missing: int = 5,
        reconnect_interval_s: float = 0.5,
        max_pause_s: float | None = None,
        connect_timeout_s: float | None = 60.0,
        estimate: Estimator | None = None,
        poll_s: float = 0.25,
        exposure_lock: bool = True,
        state_every_s: float = 10.0,
    ) -> None:
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        for name, value in (
            ("interval_s", interval_s),
            ("press_s", press_s),
            ("fire_timeout_s", fire_timeout_s),
            ("receive_timeout_s", receive_timeout_s),
            ("drain_s", drain_s),
            ("reconnect_interval_s", reconnect_interval_s),
        ):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not 0 < poll_s <= MAX_POLL_S:
            raise ValueError(f"poll_s must be in (0, {MAX_POLL_S}], got {poll_s}")
        self.camera = camera
        self.session = session
        self.count = count
        self.interval_s = interval_s
        self.press_s = press_s
        self.fire_timeout_s = fire_timeout_s
        self.receive_timeout_s = receive_timeout_s
        self.drain_s = drain_s
        self.max_missing = max_missing
        self.reconnect_interval_s = reconnect_interval_s
        self.max_pause_s = max_pause_s
        self.connect_timeout_s = connect_timeout_s
        self.estimate = estimate
        self.poll_s = poll_s
        self.exposure_lock = ExposureLock(session) if exposure_lock else None
        self.state_every_s = state_every_s
        self._state_checked_at: float | None = None
        self._warned: set[str] = set()
        self._warnings: list[str] = []

        self._lock = threading.RLock()
        self._observers: list[Observer] = []
        self._cancel = threading.Event()
        self._pause_request = threading.Event()
        self._state = RunState.IDLE
        self._message = ""
        self._started_at: float | None = None
        self._thread: threading.Thread | None = None
        self._report: RunReport | None = None
        self._done = threading.Event()
        self.observer_errors: list[BaseException] = []
        # counters
        self._shots: list[ShotRecord] = []
        self._flagged = 0
        self._fired = 0
        self._missing = 0
        self._duplicates = 0
        self._late = 0
        self._disconnects = 0
        self._known_shot_ids: set[str] = set()
        self._awaiting_fire: int | None = None  # fire index whose file has not come yet
        self._overdue: set[int] = set()  # fires that timed out (their file may still come)
        self._given_up: set[int] = set()  # fires whose photo the camera would not hand over
        self._last_fire_at = float("-inf")  # monotonic time of the last fire that went off
        self._missing_in_a_row = 0

    # -- observers and control ----------------------------------------------------------------
    def subscribe(self, observer: Observer) -> Callable[[], None]:
        """Call ``observer(event)`` for every :class:`RunEvent`; returns the unsubscribe."""
        with self._lock:
            self._observers.append(observer)

        def unsubscribe() -> None:
            with self._lock:
                if observer in self._observers:
                    self._observers.remove(observer)

        return unsubscribe

    def cancel(self) -> None:
        """Stop at the next safe point (between shots, or while waiting); a file being stored is
        stored first."""
        self._cancel.set()

    def pause(self) -> None:
        """Hold before the next fire (the operator needs a moment)."""
        self._pause_request.set()

    def resume(self) -> None:
        """Undo :meth:`pause`."""
        self._pause_request.clear()

    @property
    def state(self) -> RunState:
        return self._state

    def status(self) -> RunStatus:
        """A frozen snapshot of where the run is."""
        with self._lock:
            elapsed = 0.0 if self._started_at is None else time.monotonic() - self._started_at
            return RunStatus(
                state=self._state,
                target=self.count,
                stored=len(self._shots),
                flagged=self._flagged,
                fired=self._fired,
                missing=self._missing,
                duplicates=self._duplicates,
                disconnects=self._disconnects,
                message=self._message,
                elapsed_s=elapsed,
            )

    @property
    def report(self) -> RunReport | None:
        return self._report

    def start(self) -> threading.Thread:
        """Run on a daemon thread (the GUI's way); :meth:`wait` for the report."""
        with self._lock:
            if self._thread is not None or self._state is not RunState.IDLE:
                raise RuntimeError("a runner runs once; make a new one")
            self._thread = threading.Thread(target=self.run, name="capture-runner", daemon=True)
            self._thread.start()
            return self._thread

    def wait(self, timeout_s: float) -> RunReport:
        """The report, waiting at most ``timeout_s`` seconds for the run to end."""
        if not self._done.wait(timeout_s):
            raise TimeoutError(f"the capture run did not finish within {timeout_s:g} s")
        assert self._report is not None
        return self._report

    # -- the run --------------------------------------------------------------------------------
    def run(self) -> RunReport:
        """Run to the end in this thread and return the report."""
        with self._lock:
            if self._state is not RunState.IDLE:
                raise RuntimeError("a runner runs once; make a new one")
            self._started_at = time.monotonic()
            self._known_shot_ids = {str(s.id) for s in self.session.shots}
        stopped, reason = RunState.DONE, ""
        try:
            self._set_state(RunState.ARMING, "connecting to the camera")
            self._connect_or_pause()
            self._check_camera_state(force=True)
            while len(self._shots) < self.count:
                self._between_shots()
                self._one_shot()
            self._drain()
            reason = f"{len(self._shots)} of {self.count} shots stored"
        except _Stop as stop:
            stopped, reason = stop.state, stop.reason
            if stopped is RunState.CANCELLED:
                self._drain(cancelled=True)
        except (BtfcapError, OSError) as exc:
            stopped, reason = RunState.FAILED, str(exc)
        # the camera stays connected: it belongs to the caller (the GUI keeps it for test shots)
        return self._finish(stopped, reason)

    def _finish(self, stopped: RunState, reason: str) -> RunReport:
        with self._lock:
            elapsed = time.monotonic() - (self._started_at or time.monotonic())
            report = RunReport(
                stopped=stopped,
                reason=reason,
                target=self.count,
                stored=len(self._shots),
                flagged=self._flagged,
                fired=self._fired,
                missing=self._missing,
                duplicates=self._duplicates,
                late=self._late,
                disconnects=self._disconnects,
                elapsed_s=elapsed,
                shots=tuple(self._shots),
                warnings=tuple(self._warnings),
            )
            self._report = report
        self._set_state(stopped, reason)
        self._emit(RunEventKind.FINISHED, reason, report=report)
        self._done.set()
        return report

    # -- steps ----------------------------------------------------------------------------------
    def _check_cancel(self) -> None:
        if self._cancel.is_set():
            raise _Stop(RunState.CANCELLED, f"cancelled after {len(self._shots)} shots")

    def _between_shots(self) -> None:
        """ARMING: honour cancel and pause, wait the interval (storing late files meanwhile)."""
        self._check_cancel()
        self._set_state(RunState.ARMING, f"shot {len(self._shots) + 1} of {self.count}")
        if self._pause_request.is_set():
            self._set_state(RunState.PAUSED, "paused by the user")
            self._emit(RunEventKind.PAUSED, "paused by the user")
            while self._pause_request.is_set():
                self._check_cancel()
                self._listen(self.poll_s)
            self._emit(RunEventKind.RESUMED, "resumed")
            self._set_state(RunState.ARMING, f"shot {len(self._shots) + 1} of {self.count}")
        deadline = time.monotonic() + self.interval_s
        while (left := deadline - time.monotonic()) > 0:
            self._check_cancel()
            self._listen(min(self.poll_s, left))
            if len(self._shots) >= self.count:
                return

    def _one_shot(self) -> None:
        if len(self._shots) >= self.count:
            return
        self._check_cancel()
        before = len(self._shots)
        # FIRING
        while True:
            self._set_state(RunState.FIRING, f"firing shot {before + 1}")
            fire_index = self._fired + 1
            # a fast camera may deliver while the fire is still finishing: that file is this one
            self._awaiting_fire = fire_index
            try:
                status = self.camera.fire(press_s=self.press_s)
                with self._lock:
                    self._fired = fire_index
                    self._last_fire_at = time.monotonic()
                self._wait_status(status)
                break
            except CameraDisconnected as exc:
                # the release did not happen (the camera was gone): fire again once it is back
                self._awaiting_fire = None
                if self.camera.describe().get("connected") is not True:
                    self._pause_for(exc)
            except CameraBusy:
                self._awaiting_fire = None
                self._listen(self.poll_s)
            except CameraError as exc:  # a timeout or a refusal: the photo may still come
                self._awaiting_fire = None
                if len(self._shots) > before:
                    return  # it already did
                self._overdue.add(fire_index)
                what = "did not finish" if isinstance(exc, CameraTimeout) else "failed"
                self._count_missing(fire_index, f"the fire {what}: {exc}")
                return
            if len(self._shots) > before:
                return
        if len(self._shots) > before:  # delivered while the fire finished
            with self._lock:
                self._missing_in_a_row = 0
            return
        # RECEIVING
        self._set_state(RunState.RECEIVING, f"waiting for the file of shot {fire_index}")
        self._awaiting_fire = fire_index
        deadline = time.monotonic() + self.receive_timeout_s
        while len(self._shots) == before:
            self._check_cancel()
            if fire_index in self._given_up:
                return  # counted missing, with the camera's reason
            left = deadline - time.monotonic()
            if left <= 0:
                self._awaiting_fire = None
                self._overdue.add(fire_index)
                self._count_missing(
                    fire_index, f"no file within {self.receive_timeout_s:g} s of fire {fire_index}"
                )
                return
            paused = self._listen(min(self.poll_s, left))
            if paused:  # the camera came back: give the file its full time again
                deadline = time.monotonic() + self.receive_timeout_s
        with self._lock:
            self._missing_in_a_row = 0

    def _wait_status(self, status: Any) -> None:
        deadline = time.monotonic() + self.fire_timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                status.wait(timeout_s=max(0.0, min(self.poll_s, left)))
                return
            except CameraTimeout:
                if left <= self.poll_s:
                    raise
                self._check_cancel()
                # a file may arrive while the fire finishes (fast cameras); keep it
                self._listen(0.0)

    def _count_missing(self, fire_index: int, message: str) -> None:
        with self._lock:
            self._missing += 1
            self._missing_in_a_row += 1
            in_a_row = self._missing_in_a_row
        self._emit(RunEventKind.MISSING, message)
        if in_a_row >= self.max_missing:
            raise _Stop(
                RunState.FAILED,
                f"the camera delivered no photo for {in_a_row} fires in a row "
                "(is it in focus, in the right mode, with room on the card?)",
            )

    def _listen(self, timeout_s: float) -> bool:
        """Receive for at most ``timeout_s`` (<= poll_s); store what arrives. Returns True if
        the run was paused for a disconnect and resumed."""
        try:
            delivery = self.camera.receive(timeout_s=min(timeout_s, self.poll_s))
        except CameraTimeout:
            return False
        except CameraDisconnected as exc:
            self._pause_for(exc)
            return True
        except PhotoNotDownloaded as exc:
            self._not_downloaded(exc)
            return False
        self._store(delivery)
        return False

    def _not_downloaded(self, exc: PhotoNotDownloaded) -> None:
        """A photo the camera would not hand over: the fire it belongs to delivers nothing.

        As a late file does, it belongs to the oldest fire that timed out (already counted
        missing: its photo is no longer waited for), else to the fire being waited for, which
        counts missing now, with the camera's reason, instead of at its timeout."""
        with self._lock:
            overdue = min(self._overdue) if self._overdue else None
            if overdue is not None:
                self._overdue.discard(overdue)
        if overdue is not None:
            self._emit(RunEventKind.MISSING, str(exc))
            return
        fire_index = self._awaiting_fire
        if fire_index is None:  # no fire of this run: a photo taken before it
            self._emit(RunEventKind.MISSING, str(exc))
            return
        self._awaiting_fire = None
        self._given_up.add(fire_index)
        self._count_missing(fire_index, str(exc))

    def _store(self, delivery: Delivery) -> None:
        previous = self._state
        self._set_state(RunState.STORING, f"storing {delivery.name}")
        meta = {"camera": getattr(self.camera, "uri", ""), "received_at": time.time()}
        if "shot_k" in delivery.meta:
            meta["sim_shot_k"] = delivery.meta["shot_k"]
        shot = self.session.add_shot(
            delivery.data,
            delivery.name,
            camera_time=delivery.camera_time,
            meta=meta,
            source_id=delivery.source_id,
        )
        shot_id = str(shot.id)
        if shot_id in self._known_shot_ids:
            with self._lock:
                self._duplicates += 1
            self._set_state(previous, self._message)
            self._emit(
                RunEventKind.DUPLICATE, f"{delivery.name} came again; already stored as {shot_id}"
            )
            return
        self._known_shot_ids.add(shot_id)
        fire_index = self._awaiting_fire
        late = fire_index is None
        if late:
            with self._lock:
                self._late += 1
                if self._overdue:
                    self._missing -= 1  # the file of an overdue fire did come after all
                    self._overdue.discard(min(self._overdue))
        self._awaiting_fire = None
        flags: dict[str, str] = {}
        if self.exposure_lock is not None:
            try:
                changed = self.exposure_lock.check(
                    shot_id, Path(shot.path), delivery.meta.get("exposure")
                )
            except (OSError, ValueError):  # advisory: an unreadable EXIF loses no shot
                changed = None
            if changed:
                flags[EXPOSURE_FLAG] = changed
        estimate_result: dict[str, Any] | None = None
        if self.estimate is not None:
            try:
                estimate_result = dict(self.estimate(Path(shot.path)))
                flags.update({str(k): str(v) for k, v in estimate_result.pop("flags", {}).items()})
            except Exception as exc:  # the estimate is advisory: flag the shot, keep it
                flags["light_estimate"] = f"{type(exc).__name__}: {exc}"
        for flag, reason in flags.items():
            self.session.flag_shot(shot.id, flag, reason)
        record = ShotRecord(
            shot_id=shot_id,
            filename=str(getattr(shot, "filename", Path(shot.path).name)),
            path=str(shot.path),
            name=delivery.name,
            source_id=delivery.source_id,
            fire_index=fire_index,
            flags=flags,
            estimate=estimate_result,
        )
        with self._lock:
            self._shots.append(record)
            if flags:
                self._flagged += 1
        self._set_state(previous if previous is not RunState.STORING else RunState.RECEIVING, "")
        self._emit(
            RunEventKind.SHOT,
            f"stored {record.filename}" + (" (late)" if late else ""),
            shot=record,
        )
        self._check_camera_state()

    def _check_camera_state(self, force: bool = False) -> None:
        """Warn (once each) before the card fills and when the battery runs low."""
        now = time.monotonic()
        last = self._state_checked_at
        if not force and last is not None and now - last < self.state_every_s:
            return
        self._state_checked_at = now
        reader = getattr(self.camera, "camera_state", None)
        if reader is None:
            return
        try:
            state = reader()
        except CameraError:
            return  # a camera that cannot say, or went: the run finds out when it fires
        if state.battery_percent is not None or state.free_bytes is not None:
            self._emit(RunEventKind.CAMERA, state.summary())
        left = self.count - len(self._shots)
        free = state.free_shots
        if free is None and state.free_bytes is not None and self._shots:
            sizes = [Path(s.path).stat().st_size for s in self._shots[-5:]]
            free = int(state.free_bytes // max(1, sum(sizes) // len(sizes)))
        if free is not None and free < left + CARD_MARGIN_SHOTS:
            self._warn(
                "card",
                f"the camera's card has room for about {free} more photos and this run needs "
                f"{left}: change or empty the card before it fills",
            )
        battery = state.battery_percent
        if battery is not None and battery <= LOW_BATTERY_PERCENT:
            self._warn("battery", f"the camera's battery is at {battery:g} %: charge or change it")

    def _warn(self, key: str, message: str) -> None:
        if key in self._warned:
            return
        self._warned.add(key)
        with self._lock:
            self._warnings.append(message)
        self._emit(RunEventKind.WARNING, message)

    def _drain(self, cancelled: bool = False) -> None:
        """Store late and duplicate files for ``drain_s`` after the last shot (``poll_s`` after a
        cancel). While a fire that timed out has still delivered nothing, the drain waits for it
        until twice ``receive_timeout_s`` after the last fire: a slow camera's last photos are
        downloaded, not left on its card. A disconnect ends the drain: what is on the camera's
        card stays there."""
        start = time.monotonic()
        deadline = start + (min(self.poll_s, self.drain_s) if cancelled else self.drain_s)
        # Which fire a late file belongs to is not known (files carry no fire number), so the
        # file still owed may be the last fire's: it gets as long again as it had before a fire
        # counts as missing.
        overdue_deadline = max(deadline, self._last_fire_at + 2 * self.receive_timeout_s)
        self._set_state(RunState.RECEIVING, "collecting late files")
        while True:
            now = time.monotonic()
            with self._lock:
                waiting = bool(self._overdue) and not cancelled
            left = (overdue_deadline if waiting else deadline) - now
            if left <= 0:
                return
            try:
                delivery = self.camera.receive(timeout_s=min(self.poll_s, left))
            except CameraTimeout:
                continue
            except CameraDisconnected:
                return
            except PhotoNotDownloaded as exc:
                self._not_downloaded(exc)
                continue
            self._store(delivery)

    def _connect_or_pause(self) -> None:
        try:
            if self.camera.describe().get("connected") is True:
                return  # the caller connected it (the GUI's Setup page)
            self.camera.connect(timeout_s=2.0)
        except (CameraDisconnected, CameraTimeout) as exc:
            limits = [t for t in (self.max_pause_s, self.connect_timeout_s) if t is not None]
            self._pause_for(exc, count=False, limit_s=min(limits) if limits else None, first=True)

    def _pause_for(
        self,
        exc: BaseException,
        count: bool = True,
        limit_s: float | None = None,
        first: bool = False,
    ) -> None:
        """PAUSED until the camera reconnects (or cancel, or ``limit_s``, else ``max_pause_s``)."""
        if not first:
            limit_s = self.max_pause_s
        resume_state = self._state if self._state is not RunState.PAUSED else RunState.ARMING
        with self._lock:
            if count:
                self._disconnects += 1
        message = (
            f"camera disconnected: {exc}. Waiting for it to come back "
            "(check the cable and that the camera is on); cancel to stop."
        )
        self._set_state(RunState.PAUSED, message)
        self._emit(RunEventKind.PAUSED, message)
        since = time.monotonic()
        while True:
            if self._cancel.wait(self.reconnect_interval_s):
                raise _Stop(RunState.CANCELLED, f"cancelled while the camera was gone ({exc})")
            if limit_s is not None and time.monotonic() - since > limit_s:
                if first:
                    raise _Stop(
                        RunState.FAILED,
                        f"the camera did not connect within {limit_s:g} s ({exc}); check the "
                        "cable, that the camera is on, and the URI",
                    )
                raise _Stop(
                    RunState.FAILED,
                    f"the camera did not come back within {limit_s:g} s ({exc})",
                )
            try:
                self.camera.connect(timeout_s=2.0)
            except (CameraDisconnected, CameraTimeout):
                continue
            break
        self._emit(RunEventKind.RESUMED, "camera reconnected; resuming")
        self._set_state(resume_state, "resumed")

    # -- plumbing -------------------------------------------------------------------------------
    def _set_state(self, state: RunState, message: str) -> None:
        with self._lock:
            changed = state is not self._state
            self._state = state
            self._message = message
        if changed:
            self._emit(RunEventKind.STATE, message)

    def _emit(self, kind: RunEventKind, message: str = "", **kw: Any) -> None:
        event = RunEvent(kind=RunEventKind(kind), status=self.status(), message=message, **kw)
        with self._lock:
            observers = list(self._observers)
        for observer in observers:
            try:
                observer(event)
            except Exception as exc:  # a broken display must not lose shots
                self.observer_errors.append(exc)
