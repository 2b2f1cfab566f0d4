"""``btfcap devices --settings URI`` and ``btfcap shoot --set NAME=VALUE``."""

from __future__ import annotations

import json

import pytest
from rig_helpers import open_session, tiny_renderer

import rig.sim
from app.cli import main

FAST = "sim://?trigger_ms=1&download_ms=2"


@pytest.fixture
def fast_sim(monkeypatch):
    monkeypatch.setattr(rig.sim, "virtual_rig_renderer", lambda *a: tiny_renderer)


def test_devices_settings_prints_the_settings_and_allowed_values(capsys, fast_sim):
    assert main(["devices", "--settings", FAST, "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    iso = found["settings"]["iso"]
    assert iso["value"] == "100" and iso["choices"][:3] == ["100", "200", "400"]
    assert found["live_view"]["available"] is True
    assert found["state"]["free_shots"] == 2000 and found["state"]["battery_percent"] == 100
    assert main(["devices", "--settings", FAST]) == 0
    out = capsys.readouterr().out
    assert "ISO            100      allowed: 100, 200, 400, 800, 1600, 3200" in out
    assert "live view: yes" in out


def test_devices_settings_on_libgphoto2s_virtual_camera(capsys, gphoto2_virtual_camera):
    assert main(["devices", "--settings", "gphoto2://"]) == 0
    out = capsys.readouterr().out
    # the virtual camera's own widgets and values (libgphoto2's vcamera driver)
    assert "Aperture       f/2.8    allowed: f/2.8, f/3.5, f/4" in out
    assert "Shutter speed  0.0100s  allowed: 1.0000s, 0.1000s" in out
    assert "ISO            -        cannot be read here: the camera has no config widget" in out
    assert "live view: no (gphoto2://: this camera has no live view" in out
    assert "battery 50 %" in out


def test_shoot_set_applies_the_settings_before_the_first_shot(tmp_path, capsys, fast_sim):
    session = tmp_path / "s"
    argv = ["shoot", "--camera", FAST, "--session", str(session), "--count", "2", "--press",
            "0", "--drain", "0.05", "--checkerboard-photos", "0",
            "--set", "iso=400", "--set", "shutterspeed=0.002"]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "iso = 400" in err and "shutterspeed = 1/500" in err
    s = open_session(session)
    lock = s.settings["exposure_lock"]
    assert lock["iso"] == 400 and lock["shutterspeed"] == pytest.approx(1 / 500)
    assert len(s.shots) == 2 and not any(x.flags for x in s.shots)
    s.close()


def test_shoot_set_a_value_the_camera_does_not_allow(tmp_path, capsys, fast_sim):
    session = tmp_path / "s"
    argv = ["shoot", "--camera", FAST, "--session", str(session), "--set", "iso=123"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"btfcap shoot: error: {FAST}: iso='123' is not a value this camera allows; "
        "allowed: 100, 200, 400, 800, 1600, 3200"
    ]
    assert not session.exists()  # nothing was touched


@pytest.mark.parametrize("bad", ["bogus=1", "iso", "iso="])
def test_shoot_set_bad_usage_exits_2(tmp_path, capsys, bad):
    with pytest.raises(SystemExit) as exc:
        main(["shoot", "--camera", FAST, "--session", str(tmp_path / "s"), "--set", bad])
    assert exc.value.code == 2
    assert "--set" in capsys.readouterr().err


def test_shoot_set_on_libgphoto2s_virtual_camera(tmp_path, capsys, gphoto2_virtual_camera):
    """Set through the virtual camera's config widget, shoot, and the lock records it (its
    JPEGs carry no EXIF: the value is the one the camera reported at the shot)."""
    session = tmp_path / "s"
    argv = ["shoot", "--camera", "gphoto2://", "--session", str(session), "--count", "1",
            "--press", "0", "--drain", "0.05", "--set", "aperture=f/4"]  # fmt: skip
    assert main(argv) == 0
    assert "aperture = f/4" in capsys.readouterr().err
    s = open_session(session)
    lock = s.settings["exposure_lock"]
    assert lock["aperture"] == 4.0 and lock["source"] == "camera"
    assert lock["shutterspeed"] == pytest.approx(0.01)  # the virtual camera's 0.0100s
    s.close()
