"""``btfcap shoot`` and ``btfcap devices``."""

from __future__ import annotations

import json
import os
import sys

import pytest
from rig_helpers import open_session, tiny_renderer

import rig.sim
from app.cli import main
from rig.discovery import discover
from rig.testing.ptp_responder import PtpResponder

FAST = "sim://?trigger_ms=1&download_ms=2"


@pytest.fixture
def fast_sim(monkeypatch):
    """The virtual rig takes seconds a photo; the CLI's behaviour does not depend on it."""
    monkeypatch.setattr(rig.sim, "virtual_rig_renderer", lambda *a: tiny_renderer)


def test_shoot_creates_the_session_and_resumes_the_flash_path(tmp_path, capsys, fast_sim):
    session = tmp_path / "new"
    assert main(["shoot", "--camera", FAST, "--session", str(session), "--count", "3",
                 "--press", "0", "--drain", "0.05", "--json"]) == 0  # fmt: skip
    out = capsys.readouterr()
    report = json.loads(out.out)
    assert report["stopped"] == "done" and report["stored"] == 3
    assert "shoot" in out.err and "3/3" in out.err  # the progress bar
    assert main(["shoot", "--camera", FAST, "--session", str(session), "--count", "2",
                 "--press", "0", "--drain", "0.05"]) == 0  # fmt: skip
    assert "done: 2 of 2 shots stored" in capsys.readouterr().err
    s = open_session(session)
    assert [x.name for x in s.shots] == [f"SIM_{k:04d}.JPG" for k in range(5)]
    assert all(x.path.read_bytes() == tiny_renderer(k)[0] for k, x in enumerate(s.shots))


def test_shoot_errors(tmp_path, capsys, fast_sim):
    assert main(["shoot", "--camera", "http://x", "--session", str(tmp_path / "a")]) == 1
    assert "unknown scheme" in capsys.readouterr().err
    assert main(["shoot", "--camera", FAST, "--session", str(tmp_path / "b"), "--count", "0"]) == 2
    assert "--count" in capsys.readouterr().err
    assert main(["shoot", "--camera", "serial:///dev/ttyUSB0?mode=rts",
                 "--session", str(tmp_path / "e")]) == 1  # fmt: skip
    assert "&ingest=" in capsys.readouterr().err and not (tmp_path / "e").exists()
    port = f"serial://{tmp_path}/ttyNONE?mode=command&ingest={tmp_path}"
    code = main(["shoot", "--camera", port, "--session", str(tmp_path / "c"), "--count", "1",
                 "--max-pause", "0.2"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "did not connect within 0.2 s" in err and "camera disconnected" in err
    assert not (tmp_path / "c").exists()  # no empty session left behind
    with pytest.raises(SystemExit) as exc:
        main(["shoot", "--session", str(tmp_path / "d")])
    assert exc.value.code == 2


def test_discover_lists_an_emulated_ptp_camera():
    found = discover(ptp_backend=PtpResponder("nikon"))
    (dev,) = found["ptp"]["devices"]
    assert dev["uri"] == "ptp://04b0:0441" and "D750" in dev["name"]
    assert found["sim"]["available"] and found["folder"]["available"]
    from rig.devices import list_devices

    uris = [d["uri"] for d in list_devices(found)]
    assert uris[0] == "sim://" and "ptp://04b0:0441" in uris


def test_discover_says_why_a_backend_cannot_work(monkeypatch):
    monkeypatch.setitem(sys.modules, "gphoto2", None)  # as if python-gphoto2 were missing
    found = discover()
    assert found["gphoto2"]["available"] is False
    assert "python-gphoto2 is not installed" in found["gphoto2"]["reason"]
    import usb.backend.libusb1

    monkeypatch.setattr(usb.backend.libusb1, "get_backend", lambda *a, **k: None)
    found = discover()
    assert found["ptp"]["available"] is False and "libusb" in found["ptp"]["reason"]


def test_devices_command_finds_the_gphoto2_virtual_camera(capsys, gphoto2_virtual_camera):
    assert main(["devices", "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    assert [c["uri"] for c in found["gphoto2"]["cameras"]] == ["gphoto2://usb:001,001"]
    assert found["ptp"]["available"] in (True, False) and "serial" in found
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "gphoto2:// cameras: available" in out and "gphoto2://usb:001,001" in out
    assert "ptp:// USB devices:" in out and "serial:// ports:" in out


@pytest.mark.slow
def test_shoot_sim_prepares_a_processable_session(tmp_path, capsys):
    from processing.synth.rig import VirtualRig, image_size_for_texture

    session = tmp_path / "sim"
    uri = "sim://?material=carpet&seed=2&texture=16&trigger_ms=1&download_ms=1"
    assert main(["shoot", "--camera", uri, "--session", str(session), "--count", "2",
                 "--press", "0", "--drain", "0", "--checkerboard-photos", "2"]) == 0  # fmt: skip
    s = open_session(session)
    rig = VirtualRig("carpet", seed=2, image_size=image_size_for_texture(16), texture_size=16)
    assert [x.path.read_bytes() for x in s.shots] == [rig.capture(k)[0] for k in range(2)]
    assert len(s.calibration_photos) == 2
    assert s.calibration_photos[0].read_bytes() == rig.calibration_photo(0)
    assert s.target == rig.clicked_target()
    assert s.settings["simulated"] is True and s.settings["material"] == "carpet"


@pytest.mark.slow
def test_shoot_ctrl_c_stops_cleanly_with_a_report(tmp_path):
    import os
    import signal
    import subprocess
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    session = tmp_path / "s"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "shoot", "--camera",
         "sim://?texture=8&trigger_ms=1&download_ms=1", "--session", str(session),
         "--count", "10", "--press", "0", "--checkerboard-photos", "0", "--json"],
        cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
    )  # fmt: skip
    assert proc.stderr is not None
    for line in proc.stderr:
        if "2/10" in line:  # the bar (one line per tenth off a terminal)
            proc.send_signal(signal.SIGINT)
            break
    out, err = proc.communicate(timeout=60)
    report = json.loads(out)
    assert proc.returncode == 130 and report["stopped"] == "cancelled"
    assert 2 <= report["stored"] < 10
    assert len(open_session(session).shots) == report["stored"]


@pytest.mark.slow
def test_shoot_light_estimate_finds_the_flash(tmp_path):
    """The per-shot estimate against the virtual rig's ground truth flash position."""
    import numpy as np
    from rig_helpers import make_session

    from app.commands.shoot import light_estimator
    from processing.synth.rig import VirtualRig, image_size_for_texture

    rig = VirtualRig("knit", seed=4, image_size=image_size_for_texture(64), texture_size=64)
    session = make_session(tmp_path / "s")
    assert light_estimator(session) is None  # nothing marked, not calibrated
    session.set_target(rig.clicked_target())
    assert light_estimator(session) is None  # marked, not calibrated
    truth = rig.truth()
    session.set_calibration({"K": truth["K"], "dist": truth["dist"],
                             "image_size": truth["image_size"]})  # fmt: skip
    estimate = light_estimator(session)
    errors = []
    for k in (0, 7, 15):
        data, shot_truth = rig.capture(k)
        path = tmp_path / f"k{k}.jpg"
        path.write_bytes(data)
        est = estimate(path)
        if shot_truth["misfire"]:  # the virtual flash did not fire: flagged, no position
            assert "no_flash" in est["flags"] and "flash_camera_mm" not in est
            continue
        errors.append(np.linalg.norm(np.subtract(est["flash_camera_mm"],
                                                 shot_truth["flash_camera_mm"])))  # fmt: skip
    # a fast estimate from rim-located spheres: within 10 cm of the true flash
    print("\nlight estimate errors mm", [round(float(e), 1) for e in errors])
    assert len(errors) >= 2 and max(errors) < 100.0, errors


def test_discover_reports_a_serial_port_without_permission(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from serial.tools import list_ports

    node = tmp_path / "ttyACM0"
    node.write_bytes(b"")
    port = SimpleNamespace(device=str(node), description="Arduino Nano",
                           hwid="USB VID:PID=2341:0058", vid=0x2341, pid=0x0058)  # fmt: skip
    monkeypatch.setattr(list_ports, "comports", lambda: [port])
    monkeypatch.setattr(os, "access", lambda path, mode: path != str(node))
    (entry,) = discover()["serial"]["ports"]
    assert entry["vid"] == "2341" and "dialout" in entry["error"]
    assert entry["uri_command"].startswith(f"serial://{node}?mode=command")
    from rig.devices import list_devices

    assert all(d["backend"] != "serial" for d in list_devices(discover()))  # not offered
