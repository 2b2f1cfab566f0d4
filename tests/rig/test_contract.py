"""The Camera contract, run on every backend against its emulated hardware."""

from __future__ import annotations

import json

import pytest
from rig_benches import BENCHES
from rig_helpers import make_session

from app.runner import CaptureRunner, RunState
from rig.camera import Camera, CameraDisconnected, CameraTimeout, Delivery, Status


@pytest.fixture(params=sorted(BENCHES))
def bench(request, tmp_path):
    if request.param == "gphoto2":
        request.getfixturevalue("gphoto2_virtual_camera")
    b = BENCHES[request.param](tmp_path)
    yield b
    b.close()


def fire_and_receive(camera, timeout_s=5.0) -> Delivery:
    status = camera.fire(press_s=0.005)
    assert isinstance(status, Status)
    status.wait(timeout_s)
    assert status.done and status.success
    return camera.receive(timeout_s)


def test_satisfies_the_protocol_and_describes_itself(bench):
    cam = bench.camera
    assert isinstance(cam, Camera)
    cam.connect(timeout_s=5)
    info = cam.describe()
    json.dumps(info)  # JSON-able
    assert info["uri"] == cam.uri and info["connected"] is True and info["backend"]


def test_fire_delivers_the_photo_the_camera_made(bench):
    bench.camera.connect(timeout_s=5)
    deliveries = [fire_and_receive(bench.camera) for _ in range(3)]
    for d in deliveries:
        data = d.read_bytes()
        assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"  # a whole JPEG
        assert data in bench.produced
        assert d.name and d.source_id
    assert len({d.source_id for d in deliveries}) == 3
    if not isinstance(bench, BENCHES["gphoto2"]):  # the virtual camera reuses its 3 files
        assert [d.read_bytes() for d in deliveries] == bench.produced[-3:]


def test_receive_without_a_photo_times_out(bench):
    bench.camera.connect(timeout_s=5)
    with pytest.raises(CameraTimeout):
        bench.camera.receive(timeout_s=0.1)


def test_unplug_is_noticed_and_reconnect_resumes(bench):
    cam = bench.camera
    cam.connect(timeout_s=5)
    fire_and_receive(cam)
    bench.unplug()
    # noticed within the 2 s the runner promises (else this is a CameraTimeout)
    with pytest.raises(CameraDisconnected):
        cam.receive(timeout_s=2.0)
    with pytest.raises(CameraDisconnected):
        cam.fire(press_s=0.005).wait(2.0)
    with pytest.raises(CameraDisconnected):
        cam.connect(timeout_s=0.5)
    bench.replug()
    cam.connect(timeout_s=5)
    d = fire_and_receive(cam)
    assert d.read_bytes() in bench.produced


def test_close_is_idempotent_and_fire_after_close_fails(bench):
    cam = bench.camera
    cam.connect(timeout_s=5)
    cam.close()
    cam.close()
    with pytest.raises(CameraDisconnected):
        cam.fire(press_s=0.005).wait(1.0)


def test_runner_stores_every_shot_once(bench, tmp_path):
    session = make_session(tmp_path / "session")
    runner = CaptureRunner(
        bench.camera, session, count=4, press_s=0.005, drain_s=0.1, receive_timeout_s=5,
        reconnect_interval_s=0.05,
    )  # fmt: skip
    report = runner.run()
    assert report.stopped is RunState.DONE, report.reason
    stored = [s.path.read_bytes() for s in session.shots]
    assert len(stored) == 4 == report.stored
    assert len(set(stored)) == 4 or isinstance(bench, BENCHES["gphoto2"])
    assert all(b in bench.produced for b in stored)
