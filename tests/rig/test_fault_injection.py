"""Fault injection, measured: random disconnects, late and dropped files, duplicate deliveries,
short USB packets, stalls, unplugs mid-transfer, and SIGKILL of a shooting process.

The invariant every test checks: every file the camera delivered is in the session exactly once,
and the run resumes after each reconnect. Each test prints its figures (``pytest -s``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from rig_benches import write_atomically
from rig_helpers import make_session, open_session, tiny_jpeg, tiny_renderer

from app.runner import CaptureRunner, RunState
from rig.firmware_emulator import FirmwareEmulator
from rig.ptp.camera import PtpCamera
from rig.serial import open_serial_camera
from rig.sim import SimCamera
from rig.testing.ptp_responder import PtpResponder, ResponderFaults

REPO = Path(__file__).resolve().parents[2]


def recording(camera):
    """Wrap camera.receive to keep every delivery's source id (what the camera delivered)."""
    delivered: list[str] = []
    real = camera.receive

    def receive(timeout_s):
        d = real(timeout_s)
        delivered.append(d.source_id or d.name)
        return d

    camera.receive = receive
    return delivered


def figures(name: str, **values) -> None:
    print(f"\nFAULTS {name}: " + json.dumps(values, sort_keys=True))


def test_sim_200_shots_with_disconnects_delays_drops_and_duplicates(tmp_path):
    cam = SimCamera(
        "sim://?trigger_ms=1&download_ms=3&misfire=0.03&drop=0.03&duplicate=0.15&late=0.08"
        "&late_ms=80&disconnect=0.04&unplug_s=0.03&fault_seed=7",
        renderer=tiny_renderer,
    )
    delivered = recording(cam)
    unplug_times: list[float] = []
    real_unplug = cam.unplug

    def unplug(for_s=None):
        unplug_times.append(time.monotonic())
        real_unplug(for_s)

    cam.unplug = unplug
    session = make_session(tmp_path / "s")
    events = []
    runner = CaptureRunner(
        cam, session, count=200, press_s=0.001, receive_timeout_s=0.05, drain_s=0.3,
        max_missing=10, reconnect_interval_s=0.01,
    )  # fmt: skip
    runner.subscribe(lambda e: events.append((time.monotonic(), e)))
    report = runner.run()
    cam.close()

    names = Counter(s.name for s in session.shots)
    assert report.stopped is RunState.DONE, report.reason
    assert set(names.values()) == {1}  # nothing twice
    assert set(names) == {f"SIM_{int(sid.split(':')[-1]):04d}.JPG" for sid in delivered}
    assert len(session.shots) == len(set(delivered)) == report.stored
    # every photo the camera took and did not drop was delivered (the card kept them)
    assert report.stored == cam.counters["taken"] - cam.counters["dropped"]
    paused = [t for t, e in events if e.kind == "paused"]
    resumed = [e for _, e in events if e.kind == "resumed"]
    assert cam.counters["disconnects"] >= 3 and len(paused) == len(resumed) >= 3
    latency = [min(p - u for p in paused if p >= u) for u in unplug_times]
    figures(
        "sim", fired=report.fired, stored=report.stored, delivered=len(delivered),
        duplicates_delivered=len(delivered) - len(set(delivered)),
        duplicates_ignored=report.duplicates, late=report.late, missing=report.missing,
        misfired=cam.counters["misfired"], dropped=cam.counters["dropped"],
        disconnects=report.disconnects, resumed=len(resumed),
        pause_latency_max_s=round(max(latency), 3), elapsed_s=round(report.elapsed_s, 2),
    )  # fmt: skip


@pytest.mark.parametrize("personality", ["generic", "nikon"])
def test_ptp_short_packets_stalls_unplugs_and_repeated_events(tmp_path, personality):
    faults = ResponderFaults(
        short_packet=0.3, stall=0.04, unplug_mid_transfer=0.06, duplicate_event=0.15, seed=11
    )
    responder = PtpResponder(
        personality, photo=lambda n: tiny_jpeg(n, (160, 120)), faults=faults,
        replug_after_s=0.05, preload=3,
    )  # fmt: skip
    cam = PtpCamera("ptp://?event_ms=10", backend=responder)
    delivered = recording(cam)
    unplugged_at: list[float] = []
    real_unplug = responder.unplug

    def unplug():
        unplugged_at.append(time.monotonic())
        real_unplug()

    responder.unplug = unplug
    session = make_session(tmp_path / "s")
    n = 60
    runner = CaptureRunner(
        cam, session, count=n, press_s=0.001, receive_timeout_s=3.0, drain_s=0.5,
        reconnect_interval_s=0.02, max_missing=10,
    )  # fmt: skip
    paused_at: list[float] = []
    runner.subscribe(lambda e: e.kind == "paused" and paused_at.append(time.monotonic()))
    report = runner.run()
    cam.close()
    names = Counter(s.name for s in session.shots)
    assert report.stopped is RunState.DONE, report.reason
    assert set(names.values()) == {1}
    # every photo the camera took is in the session once: none lost to a stall or an unplug
    assert sorted(names) == sorted(responder.taken[3:])  # the 3 preloaded were there before
    for shot in session.shots:
        k = int(shot.name.split("_")[1].split(".")[0])
        assert shot.path.read_bytes() == tiny_jpeg(k, (160, 120))  # whole, byte for byte
    assert responder.stats["unplugs"] >= 1 and responder.stats["stalls"] >= 1
    assert responder.stats["short_reads"] > 50
    figures(
        f"ptp-{personality}", fired=report.fired, stored=report.stored,
        taken=len(responder.taken) - 3, delivered=len(delivered),
        duplicates_ignored=report.duplicates, late=report.late, missing=report.missing,
        disconnects=report.disconnects, **responder.stats, host=cam.stats,
        pause_latency_max_s=round(max(min(p - u for p in paused_at if p >= u)
                                      for u in unplugged_at), 3),
        elapsed_s=round(report.elapsed_s, 2),
    )  # fmt: skip


def test_serial_trigger_unplugged_during_the_run(tmp_path):
    ingest = tmp_path / "tether"
    ingest.mkdir()

    def on_fire(seq, press_s):
        write_atomically(ingest, f"IMG_{seq:04d}.JPG", tiny_jpeg(seq))

    emu = FirmwareEmulator(link=tmp_path / "tty", focus_lead_s=0.001, on_fire=on_fire).start()
    cam = open_serial_camera(
        f"serial://{emu.path}?mode=command&ingest={ingest}&poll_ms=5&heartbeat_ms=100"
    )
    delivered = recording(cam)
    session = make_session(tmp_path / "s")
    runner = CaptureRunner(
        cam, session, count=30, press_s=0.002, receive_timeout_s=1.0, drain_s=0.2,
        reconnect_interval_s=0.02,
    )  # fmt: skip
    unplugs: list[float] = []
    paused_at: list[float] = []

    def on_event(e):
        if e.kind == "paused":
            paused_at.append(time.monotonic())
        if e.kind == "shot" and e.status.stored % 7 == 0:
            unplugs.append(time.monotonic())
            emu.unplug()
            threading.Timer(0.1, emu.replug).start()

    runner.subscribe(on_event)
    try:
        report = runner.run()
    finally:
        cam.close()
        emu.stop()
    names = Counter(s.name for s in session.shots)
    assert report.stopped is RunState.DONE, report.reason
    assert set(names.values()) == {1} and len(names) == 30
    assert report.disconnects == len(unplugs) >= 4
    assert len(delivered) == len(set(delivered)) == 30
    latency = max(min(p - u for p in paused_at if p >= u) for u in unplugs)
    figures("serial-command", fired=report.fired, stored=report.stored,
            disconnects=report.disconnects, missing=report.missing,
            pause_latency_max_s=round(latency, 3))  # fmt: skip


SHOOTER = r"""
import sys
from pathlib import Path
sys.path.insert(0, {repo!r})
from app.runner import CaptureRunner
from rig.sim import SimCamera
from tests.rig.rig_helpers import open_session, make_session, tiny_renderer
path = Path({session!r})
session = open_session(path) if (path / "session.json").exists() else make_session(path)
start = max(0, len(session.shots) - 2)  # re-fire the last two: they come back as duplicates
cam = SimCamera("sim://?trigger_ms=1&download_ms=20&duplicate=0.2&fault_seed=%d" % start
                + "&start=%d" % start, renderer=tiny_renderer)
# a re-fired shot's file is a duplicate: its fire then times out quickly and counts missing
runner = CaptureRunner(cam, session, count={count}, press_s=0.001, drain_s=0.1,
                       receive_timeout_s=0.3)
runner.subscribe(lambda e: e.kind == "shot" and print("STORED", e.shot.name, flush=True))
runner.run()
print("DONE", flush=True)
"""


@pytest.mark.slow
def test_sigkill_while_shooting_loses_and_duplicates_nothing(tmp_path):
    session_path = tmp_path / "s"
    acknowledged: list[str] = []
    kills = 0
    fired_total = 0
    for kill_after in [6, 9, 7, None]:
        script = SHOOTER.format(repo=str(REPO), session=str(session_path), count=15)
        proc = subprocess.Popen(
            [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=REPO,
            env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
        )  # fmt: skip
        assert proc.stdout is not None
        seen = 0
        for line in proc.stdout:
            if line.startswith("STORED"):
                acknowledged.append(line.split()[1])
                seen += 1
                fired_total += 1
                if kill_after is not None and seen >= kill_after:
                    proc.send_signal(signal.SIGKILL)
                    kills += 1
                    break
        proc.stdout.close()
        proc.wait(timeout=60)
        if kill_after is None:
            assert proc.returncode == 0
        else:
            assert proc.returncode == -signal.SIGKILL
        # reopen as the next run would: every acknowledged shot is there exactly once
        session = open_session(session_path)
        names = Counter(s.name for s in session.shots)
        assert set(names.values()) == {1}, names
        assert set(acknowledged) <= set(names)
        for s in session.shots:
            k = int(s.name.split("_")[1].split(".")[0])
            assert s.path.read_bytes() == tiny_renderer(k)[0]
        close = getattr(session, "close", None)
        if close:
            close()
    # the last (uninterrupted) round filled the session; the flash path has no gap
    assert sorted(names) == [f"SIM_{k:04d}.JPG" for k in range(len(names))]
    assert kills == 3
    figures("sigkill", rounds=4, kills=kills, shots_in_session=len(names),
            acknowledged=len(acknowledged))  # fmt: skip
