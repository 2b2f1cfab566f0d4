"""The capture runner over the simulated camera: states, storage, faults, report."""

from __future__ import annotations

import threading
from collections import Counter

import pytest
from rig_helpers import make_session, tiny_renderer
from rig_helpers import run_capture as run

from app.runner import MAX_POLL_S, CaptureRunner, RunState
from rig.camera import CameraDisconnected
from rig.sim import SimCamera

FAST = "trigger_ms=2&download_ms=5"


def sim(query: str = "") -> SimCamera:
    return SimCamera(f"sim://?{FAST}&{query}", renderer=tiny_renderer)


def names(session) -> Counter:
    return Counter(s.name for s in session.shots)


def test_run_stores_count_shots_in_order_and_reports(tmp_path):
    session = make_session(tmp_path / "s")
    runner, report, events = run(sim(), session, count=6)
    assert report.stopped is RunState.DONE
    assert report.stored == 6 and report.fired == 6 and report.missing == 0
    assert [s.name for s in session.shots] == [f"SIM_{k:04d}.JPG" for k in range(6)]
    assert all(s.path.read_bytes() == tiny_renderer(k)[0] for k, s in enumerate(session.shots))
    states = [e.status.state for e in events if e.kind == "state"]
    # the explicit cycle: arming -> firing -> receiving -> storing, then done
    assert states[:4] == [RunState.ARMING, RunState.FIRING, RunState.RECEIVING, RunState.STORING]
    assert states[-1] is RunState.DONE
    assert runner.status().state is RunState.DONE


def test_shot_is_reported_only_after_it_is_stored(tmp_path):
    session = make_session(tmp_path / "s")
    seen = []

    def check(event):
        if event.kind == "shot":
            # the file is on disk and in the session when the observer hears of it
            assert event.shot is not None
            seen.append(any(str(s.id) == event.shot.shot_id for s in session.shots))

    runner = CaptureRunner(sim(), session, count=3, drain_s=0.02)
    runner.subscribe(check)
    runner.run()
    assert seen == [True, True, True]


def test_duplicates_are_stored_once(tmp_path):
    session = make_session(tmp_path / "s")
    _, report, _ = run(sim("duplicate=1"), session, count=5, drain_s=0.2)
    assert report.stored == 5
    assert set(names(session).values()) == {1}
    assert report.duplicates >= 4  # each shot's copy arrives (the last may arrive in the drain)


def test_misfires_and_drops_count_missing_and_the_run_still_fills(tmp_path):
    session = make_session(tmp_path / "s")
    cam = sim("misfire=0.3&drop=0.2&fault_seed=3")
    _, report, _ = run(cam, session, count=8, receive_timeout_s=0.1, max_missing=10)
    assert report.stopped is RunState.DONE and report.stored == 8
    lost = cam.counters["misfired"] + cam.counters["dropped"]
    assert lost > 0 and report.missing == lost
    assert report.fired == 8 + lost
    assert set(names(session).values()) == {1}


def test_late_file_is_stored_once_not_lost(tmp_path):
    session = make_session(tmp_path / "s")
    cam = sim("late=0.5&late_ms=150&fault_seed=1")
    _, report, _ = run(cam, session, count=6, receive_timeout_s=0.05, drain_s=0.4)
    assert cam.counters["late"] > 0
    delivered = cam.counters["delivered"]
    assert len(session.shots) == delivered  # every delivered file, each once
    assert set(names(session).values()) == {1}
    assert report.late > 0 and report.stored == delivered


def test_the_drain_waits_for_a_slow_cameras_last_photo(tmp_path):
    # Every download takes 0.7 s, longer than the 0.5 s a fire is given: each fire counts as
    # missing once, the run fires again, and the last photo comes after the run has its count.
    # The drain (0.02 s) must wait for that photo rather than leave it on the camera's card.
    session = make_session(tmp_path / "s")
    cam = sim("late=1&late_ms=700")
    _, report, _ = run(cam, session, count=2, receive_timeout_s=0.5, drain_s=0.02)
    assert report.stopped is RunState.DONE, report.reason
    assert cam.counters["taken"] == report.fired > 2
    assert len(session.shots) == cam.counters["taken"]  # every photo taken is in the session
    assert set(names(session).values()) == {1}
    assert report.missing == 0  # each fire counted missing had its file after all


def test_a_camera_that_takes_nothing_fails_the_run_clearly(tmp_path):
    session = make_session(tmp_path / "s")
    _, report, _ = run(sim("misfire=1"), session, count=3, receive_timeout_s=0.02, max_missing=3)
    assert report.stopped is RunState.FAILED
    assert "no photo for 3 fires" in report.reason
    assert report.stored == 0


def test_disconnect_pauses_with_a_message_and_reconnect_resumes(tmp_path):
    session = make_session(tmp_path / "s")
    cam = sim("disconnect=0.3&unplug_s=0.05&fault_seed=2")
    _, report, events = run(cam, session, count=10)
    assert cam.counters["disconnects"] > 0
    paused = [e for e in events if e.kind == "paused"]
    assert paused and "camera disconnected" in paused[0].message
    assert "check the cable" in paused[0].message
    assert paused[0].status.state is RunState.PAUSED
    assert sum(e.kind == "resumed" for e in events) == len(paused)
    assert report.stopped is RunState.DONE and report.stored == 10
    assert report.disconnects == cam.counters["disconnects"]
    # the photo that was downloading when the cable went came after the reconnect
    assert sorted(names(session)) == [f"SIM_{k:04d}.JPG" for k in range(10)]


def test_camera_gone_for_good_fails_after_max_pause(tmp_path):
    session = make_session(tmp_path / "s")
    cam = sim("disconnect=1&unplug_s=100")
    _, report, _ = run(cam, session, count=3, max_pause_s=0.1)
    assert report.stopped is RunState.FAILED
    assert "did not come back" in report.reason
    # the shot taken before the unplug is on the card; nothing stored was lost
    assert report.stored == 0 and len(cam._card) == 1


def test_runner_leaves_the_callers_camera_connected(tmp_path):
    cam = sim()
    cam.connect()
    session = make_session(tmp_path / "s")
    report = CaptureRunner(cam, session, count=2, press_s=0.001, drain_s=0.02).run()
    assert report.stored == 2 and cam.describe()["connected"] is True
    cam.fire(press_s=0).wait(1)  # a test shot after the run still works
    cam.close()


def test_cancel_is_honoured_between_shots(tmp_path):
    session = make_session(tmp_path / "s")
    cam = sim()
    runner = CaptureRunner(cam, session, count=1000, drain_s=0.05)

    def on_event(event):
        if event.kind == "shot" and event.status.stored == 3:
            runner.cancel()

    runner.subscribe(on_event)
    runner.start()
    report = runner.wait(timeout_s=20)
    assert report.stopped is RunState.CANCELLED
    assert 3 <= report.stored <= 4
    assert len(session.shots) == report.stored
    assert "cancelled" in report.reason


def test_cancel_while_paused_stops(tmp_path):
    session = make_session(tmp_path / "s")
    cam = sim("disconnect=1&unplug_s=100")
    runner = CaptureRunner(cam, session, count=3, reconnect_interval_s=0.01)
    runner.subscribe(lambda e: runner.cancel() if e.kind == "paused" else None)
    report = runner.run()
    assert report.stopped is RunState.CANCELLED


def test_estimate_hook_flags_shots(tmp_path):
    session = make_session(tmp_path / "s")
    seen_paths = []

    def estimate(path):
        seen_paths.append(path)
        assert path.is_file()
        k = int(path.name.split("_")[-1].split(".")[0])
        if k == 1:
            raise RuntimeError("no highlight")
        return {"flash_mm": [k, 0, 0], "flags": {"dark": "no flash"} if k == 2 else {}}

    _, report, _ = run(sim(), session, count=4, estimate=estimate)
    assert len(seen_paths) == 4
    assert report.flagged == 2
    flags = {s.name: s.flags for s in report.shots}
    assert "light_estimate" in flags["SIM_0001.JPG"]
    assert flags["SIM_0002.JPG"] == {"dark": "no flash"}
    assert report.shots[0].estimate == {"flash_mm": [0, 0, 0]}


def test_runner_never_waits_on_the_camera_longer_than_max_poll(tmp_path):
    """The structural half of "a disconnect is noticed within 2 s"."""
    session = make_session(tmp_path / "s")
    cam = sim("late=0.5&late_ms=100")
    waits = []
    real_receive = cam.receive

    def spy(timeout_s):
        waits.append(timeout_s)
        return real_receive(timeout_s)

    cam.receive = spy  # type: ignore[method-assign]
    run(cam, session, count=4, interval_s=0.2, receive_timeout_s=3)
    assert waits and max(waits) <= MAX_POLL_S


def test_disconnect_while_waiting_is_noticed_and_paused(tmp_path):
    session = make_session(tmp_path / "s")
    cam = sim("download_ms=5000")  # the file takes long: the runner sits in RECEIVING
    runner = CaptureRunner(cam, session, count=1, reconnect_interval_s=0.01, max_pause_s=0.05)
    unplugged = threading.Event()

    def on_event(event):
        if event.kind == "state" and event.status.state is RunState.RECEIVING:
            if not unplugged.is_set():
                unplugged.set()
                cam.unplug(for_s=100)

    runner.subscribe(on_event)
    report = runner.run()
    assert unplugged.is_set()
    assert report.disconnects == 1 and report.stopped is RunState.FAILED


def test_bad_arguments():
    with pytest.raises(ValueError, match="count"):
        CaptureRunner(sim(), None, count=0)
    with pytest.raises(ValueError, match="poll_s"):
        CaptureRunner(sim(), None, count=1, poll_s=2.0)


def test_fire_without_connect_fails_with_disconnected():
    cam = sim()
    st = cam.fire()
    with pytest.raises(CameraDisconnected):
        st.wait(1.0)


def test_a_failing_store_stops_the_run_and_keeps_what_was_stored(tmp_path):
    import errno

    session = make_session(tmp_path / "s")
    real_add = session.add_shot
    calls = []

    def add_shot(*a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "s"))
        return real_add(*a, **kw)

    session.add_shot = add_shot
    _, report, events = run(sim(), session, count=5)
    assert report.stopped is RunState.FAILED and "No space left" in report.reason
    assert report.stored == 2 == len(session.shots)
    assert [e.kind for e in events].count("shot") == 2  # the failed one was never reported
