"""btfcap shoot: fire a camera and store every photo it delivers in a session.

Each photo is stored (fsync'd and journalled) before it is counted; a file delivered twice is
stored once; a disconnect pauses the run until the camera is back (Ctrl-C stops it cleanly).
The session is created if it does not exist. With ``sim://`` the virtual operator's flash path
continues where the session's last shot left off, and on a new session the virtual operator
first marks the target and photographs the checkerboard (as ``btfcap simulate`` does), so the
session can then be calibrated and processed. In a calibrated session with the spheres marked,
each shot gets the fast light estimate as it is stored (shots without a flash are flagged).
``--set NAME=VALUE`` (repeatable) sets a camera setting before the first shot, before the session
is touched: a value the camera does not allow stops with the allowed ones and changes nothing.
Every shot is compared with the session's first (the exposure lock): one at another exposure is
flagged "exposure changed"; a warning comes before the card fills or when the battery is low.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from app.commands import _checks
from app.progress import TerminalProgress
from app.runner import CaptureRunner, RunEvent, RunEventKind, RunState
from processing.core.errors import BtfcapError, InputError, SessionError, UsageError
from processing.core.progress import Progress
from rig.controls import SETTING_NAMES
from rig.uri import open_camera, parse_camera_uri


def setting_argument(text: str) -> tuple[str, str]:
    """``NAME=VALUE`` for ``--set`` (argparse exits 2 with this message otherwise)."""
    name, sep, value = text.partition("=")
    name, value = name.strip().lower(), value.strip()
    if not sep or not value:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, e.g. iso=100, got {text!r}")
    if name not in SETTING_NAMES:
        raise argparse.ArgumentTypeError(
            f"unknown setting {name!r}; known: {', '.join(SETTING_NAMES)}"
        )
    return name, value


def apply_settings(camera: Any, pairs: list[tuple[str, str]], timeout_s: float = 60.0) -> None:
    """Connect and set each setting, reading it back; raises the camera's one-line error
    (a value it does not allow lists the allowed ones)."""
    camera.connect(timeout_s=timeout_s)
    for name, value in pairs:
        camera.set_setting(name, value)
        now = camera.settings()[name].value
        print(f"btfcap shoot: {name} = {now}", file=sys.stderr, flush=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--camera",
        required=True,
        metavar="URI",
        help="camera URI: sim://, serial://PORT?mode=command&ingest=DIR, "
        "serial://PORT?mode=rts&ingest=DIR, gphoto2://, ptp://, folder:///DIR",
    )
    parser.add_argument("--session", required=True, type=Path, help="session folder")
    parser.add_argument("--count", type=int, default=100, help="shots to store (default 100)")
    parser.add_argument(
        "--interval",
        type=float,
        default=0.0,
        metavar="S",
        help="seconds between a stored shot and the next fire (default 0)",
    )
    parser.add_argument(
        "--press",
        type=float,
        default=0.1,
        metavar="S",
        help="seconds the release is held (default 0.1)",
    )
    parser.add_argument(
        "--receive-timeout",
        type=float,
        default=20.0,
        metavar="S",
        help="seconds a photo may take to arrive after its fire (default 20)",
    )
    parser.add_argument(
        "--drain",
        type=float,
        default=2.0,
        metavar="S",
        help="seconds to wait for late files after the last shot (default 2)",
    )
    parser.add_argument(
        "--max-pause",
        type=float,
        default=600.0,
        metavar="S",
        help="give up when the camera has been gone this long: time to change a battery or "
        "re-plug a cable, not a run left waiting for nobody (default 600)",
    )
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="give up when the camera has not connected within this long (default 60)",
    )
    parser.add_argument(
        "--checkerboard-photos",
        type=int,
        default=15,
        metavar="N",
        help="sim:// on a new session: checkerboard photos the virtual operator takes first, "
        "with the target's marks, so that the session can be calibrated and processed "
        "(default 15; 0 to skip)",
    )
    parser.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        type=setting_argument,
        metavar="NAME=VALUE",
        help="set a camera setting before the first shot (repeatable): "
        + ", ".join(SETTING_NAMES)
        + "; e.g. --set iso=100 --set shutterspeed=1/200 (btfcap devices --settings URI "
        "lists the values the camera allows)",
    )
    parser.add_argument("--json", action="store_true", help="print the run report as JSON")


def _open_session(path: Path, camera_uri: str) -> Any:
    from processing.store.session import Session

    if (path / "session.json").is_file():
        session = Session.open(path)
        _checks.report_reconcile(session, "shoot")  # what was damaged or missing before this run
        return session
    return Session.create(path, camera=camera_uri)


def _prepare_sim_session(session: Any, camera: Any, bar: TerminalProgress, photos: int) -> None:
    """What the virtual operator does before shooting: click the target's marks and photograph
    the checkerboard, so that the session can be calibrated and processed like a real one."""
    camera.connect(timeout_s=60.0)
    rig = camera.virtual_rig
    if rig is None:
        return
    session.set_target(rig.clicked_target())
    for key, value in (("simulated", True), ("material", camera.material),
                       ("seed", camera.seed), ("texture_size", camera.texture_size)):  # fmt: skip
        session.set_setting(key, value)
    for j in range(photos):
        bar(Progress("checkerboard", j, photos, "the virtual operator photographs it"))
        session.add_calibration_photo(rig.calibration_photo(j), f"checker_{j + 1:02d}.jpg")
    bar(Progress("checkerboard", photos, photos, "done"))


def _remove_empty_session(path: Path, existed: bool) -> None:
    """Remove what Session.create made for a run that stored nothing (no photo, no journal
    line): a failed first connection leaves no empty session behind. Anything else is kept."""
    made = ("session.json", "journal.jsonl", ".lock", "shots", "calibration", "derived", "export")
    try:
        entries = {p.name: p for p in path.iterdir()}
        if set(entries) - set(made) or (path / "journal.jsonl").stat().st_size:
            return
        if any(any(entries[d].iterdir()) for d in made[3:] if d in entries):
            return
        for name in made[:3]:
            (path / name).unlink(missing_ok=True)
        for name in made[3:]:
            if name in entries:
                entries[name].rmdir()
        if not existed:
            path.rmdir()
    except OSError:
        pass  # something appeared meanwhile: keep it


def light_estimator(session: Any) -> Any:
    """The fast per-shot light estimate, or None while the session cannot have one.

    Needs a calibrated session with at least two spheres marked: each shot's flash position
    (camera frame, mm) then comes from the mirror highlights on the spheres
    (:func:`processing.acquire.lights.estimate_flash`); a shot without one is flagged ``no_flash``
    (a misfire, or the flash hidden from the spheres).
    """
    calibration = session.calibration
    target = session.target or {}
    marked = [sp for sp in target.get("spheres", []) if sp.get("circle_px")]
    if not calibration or len(marked) < 2:
        return None
    from processing.store.records import Calibration, Target

    manifest = Path(session.path) / "session.json"
    try:  # a damaged record names its field; the photos are still stored, unestimated
        Calibration.read(calibration, manifest)
        typed = Target.read(target, manifest)
    except SessionError as exc:
        print(f"btfcap shoot: no live light estimate: {exc}", file=sys.stderr)
        return None
    from processing.acquire.calibration import intrinsics_from_dict
    from processing.acquire.lights import (
        SphereGeometry,
        circle_rim,
        estimate_flash,
        sphere_center_from_rim,
    )
    from processing.formats.photos import read_photo

    K, dist, _ = intrinsics_from_dict(calibration)
    spheres = []
    for sp in typed.spheres:
        # Target.read (not partial) has made sure a marked sphere has its diameter
        if sp.circle_px is None or sp.diameter_mm is None:
            continue
        centre = sphere_center_from_rim(circle_rim(sp.circle_px), sp.diameter_mm, K, dist)
        spheres.append(SphereGeometry(sp.id, sp.circle_px, centre, 0.5 * sp.diameter_mm))

    def estimate(shot_path: Path) -> dict[str, Any]:
        est = estimate_flash(read_photo(shot_path).pixels, spheres, K, dist)
        if est.position_mm is None:
            return {"flags": {"no_flash": est.reason or "no highlight on the spheres"}}
        return {
            "flash_camera_mm": [round(float(v), 2) for v in est.position_mm],
            "residual_mm": round(float(est.residual_mm), 2),
        }

    return estimate


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.count <= 100_000:
        raise UsageError(f"--count must be within 1..100000, got {args.count}")
    times = (args.interval, args.press, args.drain, args.receive_timeout, args.connect_timeout,
             args.max_pause)  # fmt: skip
    if not all(math.isfinite(t) and 0 <= t <= 86_400 for t in times) or not (
        args.receive_timeout > 0 and args.connect_timeout > 0
    ):
        raise UsageError(
            "--interval, --press, --drain and --max-pause must be within 0..86400 s, "
            "--receive-timeout and --connect-timeout above 0"
        )
    uri = parse_camera_uri(args.camera)
    if uri.scheme == "serial" and not uri.params.get("ingest"):
        raise InputError(
            f"camera URI {args.camera!r}: a serial trigger only presses the shutter; add "
            "&ingest=/path/to/folder (where the camera's tethering software writes the photos)"
        )
    camera = open_camera(args.camera)
    if args.settings:  # before the session is opened: a refused value changes nothing
        try:
            apply_settings(camera, args.settings)
        except BaseException:
            camera.close()
            raise
    fresh = not (args.session / "session.json").is_file()
    existed = args.session.exists()
    session = _open_session(args.session, args.camera)
    bar = TerminalProgress()
    if uri.scheme == "sim":
        if "start" not in uri.params:
            camera.next_k = len(session.shots)  # resume the operator's flash path
        if fresh and args.checkerboard_photos:
            _prepare_sim_session(session, camera, bar, args.checkerboard_photos)
    runner = CaptureRunner(
        camera,
        session,
        count=args.count,
        interval_s=args.interval,
        press_s=args.press,
        receive_timeout_s=args.receive_timeout,
        drain_s=args.drain,
        max_pause_s=args.max_pause,
        connect_timeout_s=args.connect_timeout,
        estimate=light_estimator(session),
    )

    def on_event(event: RunEvent) -> None:
        st = event.status
        if event.kind is RunEventKind.SHOT:
            bar(Progress("shoot", st.stored, st.target, event.message))
            shot = event.shot
            changed = shot.flags.get("exposure_changed") if shot is not None else None
            if shot is not None and changed:
                bar.close()
                print(f"btfcap shoot: {shot.filename}: exposure changed: {changed}",
                      file=sys.stderr, flush=True)  # fmt: skip
        elif event.kind in (
            RunEventKind.PAUSED, RunEventKind.RESUMED, RunEventKind.MISSING, RunEventKind.WARNING
        ):
            bar.close()
            print(f"btfcap shoot: {event.message}", file=sys.stderr, flush=True)
        elif event.kind is RunEventKind.STATE and st.state is RunState.ARMING and st.stored == 0:
            bar(Progress("shoot", 0, st.target, "connecting"))

    runner.subscribe(on_event)
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, lambda *_: runner.cancel())
    try:
        report = runner.run()
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, previous)
        bar.close()
        camera.close()
        close = getattr(session, "close", None)
        if close is not None:
            close()
        if fresh and not session.shots and not session.calibration_photos:
            _remove_empty_session(args.session, existed)
    if args.json:
        json.dump(report.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(
            f"{report.stopped.value}: {report.reason}; stored {report.stored}, flagged "
            f"{report.flagged}, fired {report.fired}, missing {report.missing}, duplicates "
            f"ignored {report.duplicates}, disconnects {report.disconnects} -> {args.session}",
            file=sys.stderr,
        )
    if report.stopped is RunState.FAILED:
        raise BtfcapError(report.reason, args.session)
    if report.stopped is RunState.CANCELLED:
        return 130
    return 0
