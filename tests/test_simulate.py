"""btfcap simulate: a session written as a real capture would leave it, truth kept apart."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from processing.core.errors import InputError
from processing.formats.photos import read_photo
from processing.store.session import Session
from processing.synth.rig import VirtualRig, image_size_for_texture
from processing.synth.simulate import TRUTH_FILE, load_truth, simulate_session
from tests._threads import user_threads


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "S"
    seen = []
    with user_threads():  # the serial run, against the worker processes' bytes
        simulate_session(
            out, "flat", shots=4, size=40, seed=2, progress=seen.append, calibration_photos=2
        )
    assert seen[-1].done == seen[-1].total == 6
    return out


def test_session_holds_shots_checkerboards_and_clicked_target(session_dir):
    s = Session.open(session_dir, readonly=True)
    assert s.reconcile_report.clean
    assert len(s.shots) == 4
    assert [p.name for p in s.calibration_photos] == ["checker_01.jpg", "checker_02.jpg"]
    rig = VirtualRig(
        "flat", seed=2, image_size=image_size_for_texture(40), texture_size=40, path_shots=4
    )
    assert s.target == json.loads(json.dumps(rig.clicked_target(1.0)))
    assert len(s.target["boards"]) == 13 and all(b["corners_px"] for b in s.target["boards"])
    for shot in s.shots:
        photo = read_photo(shot.path)
        assert photo.pixels.shape == (*image_size_for_texture(40)[::-1], 3)
        assert photo.exposure.get("exposure_time_s") == pytest.approx(1 / 200)


def test_truth_is_beside_the_manifest_never_in_it(session_dir):
    manifest = (session_dir / "session.json").read_text()
    for word in ("flash", "power", "misfire", "sim_truth", "dist"):
        assert word not in manifest
    truth = load_truth(session_dir)
    s = Session.open(session_dir, readonly=True)
    assert [t["shot_id"] for t in truth["shots"]] == [sh.id for sh in s.shots]
    assert [t["file"] for t in truth["shots"]] == [sh.filename for sh in s.shots]
    assert len(truth["calibration_photos"]) == 2
    assert np.array(truth["rig"]["K"]).shape == (3, 3)
    assert len(truth["rig"]["boards"]) == 13
    # The truth of each shot is the rig's for that k.
    rig = VirtualRig(
        "flat", seed=2, image_size=image_size_for_texture(40), texture_size=40, path_shots=4
    )
    assert truth["shots"][3]["flash_world_mm"] == rig.shot_truth(3)["flash_world_mm"]


def test_same_seed_same_photos(session_dir, tmp_path):
    again = simulate_session(tmp_path / "T", "flat", shots=2, size=40, seed=2, calibration_photos=0)
    a = sorted((session_dir / "shots").iterdir())[:2]
    b = sorted((again / "shots").iterdir())
    # Same seed, but a path of 2 shots instead of 4: the flash path differs...
    assert a[0].read_bytes() != b[0].read_bytes()
    same = simulate_session(tmp_path / "U", "flat", shots=4, size=40, seed=2, calibration_photos=0)
    c = sorted((same / "shots").iterdir())
    # ...and with the same arguments, the very same files.
    assert [p.read_bytes() for p in c] == [
        p.read_bytes() for p in sorted((session_dir / "shots").iterdir())
    ]


def test_errors_are_clear(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        simulate_session(tmp_path / "full", "flat", shots=1, size=16)
    with pytest.raises(InputError, match="unknown material"):
        simulate_session(tmp_path / "new", "velvet", shots=1, size=16)
    assert not (tmp_path / "new").exists()
    with pytest.raises(InputError, match="size"):
        simulate_session(tmp_path / "new", "flat", shots=1, size=2)


def test_cli_writes_a_session_and_reports_bad_usage(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(
        [
            "simulate",
            "--material",
            "flat",
            "--out",
            str(out),
            "--shots",
            "2",
            "--size",
            "24",
            "--calibration-photos",
            "1",
            "--json",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["shots"] == 2 and (out / TRUTH_FILE).is_file()
    assert len(list((out / "shots").iterdir())) == 2
    # Existing non-empty folder: a failed run (1) naming the folder.
    rc = main(["simulate", "--material", "flat", "--out", str(out), "--shots", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and str(out) in err and "not empty" in err
    # Unknown material: bad usage (2), the known ones listed.
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--material", "velvet", "--out", str(tmp_path / "v")])
    assert exc.value.code == 2
    assert "flat" in capsys.readouterr().err
    rc = main(["simulate", "--material", "flat", "--out", str(tmp_path / "z"), "--shots", "0"])
    assert rc == 2


def test_tiff_shots_read_back_linear_to_16_bits(tmp_path):
    out = simulate_session(
        tmp_path / "tif", "flat", shots=1, size=16, seed=5, calibration_photos=0, fmt="tiff"
    )
    shot = Session.open(out, readonly=True).shots[0]
    assert shot.filename.endswith(".TIF")
    photo = read_photo(shot.path)
    assert photo.linear_file
    rig = VirtualRig(
        "flat", seed=5, image_size=image_size_for_texture(16), texture_size=16, path_shots=1
    )
    want, _ = rig.render_linear(0)
    np.testing.assert_allclose(photo.pixels, want, atol=1 / 65535 + 1e-6)


def test_cancel_keeps_what_was_stored(tmp_path):
    from processing.core.errors import Cancelled
    from processing.core.progress import CancelToken

    token = CancelToken()

    def progress(p):
        if p.done >= 2:  # after the first stored shot
            token.cancel()

    with pytest.raises(Cancelled):
        simulate_session(
            tmp_path / "c", "flat", shots=5, size=16, seed=1, progress=progress,
            calibration_photos=1, cancel=token,
        )  # fmt: skip
    s = Session.open(tmp_path / "c", readonly=True)
    truth = load_truth(tmp_path / "c")
    assert len(s.shots) == len(truth["shots"]) == 1
    assert s.reconcile_report.clean


def test_settings_record_the_checkerboard(session_dir):
    s = Session.open(session_dir, readonly=True)
    assert s.settings["calibration_pattern"] == {"inner_corners": [9, 6], "square_mm": 25.0}
    assert s.settings["simulated"] is True


def test_worker_processes_write_the_very_session_of_a_serial_run(tmp_path, session_dir):
    seen = []
    par = simulate_session(
        tmp_path / "P", "flat", shots=4, size=40, seed=2, progress=seen.append,
        calibration_photos=2, workers=2,
    )  # fmt: skip
    assert [p.done for p in seen if p.done] == [1, 2, 3, 4, 5, 6]
    for sub in ("shots", "calibration"):
        assert [p.read_bytes() for p in sorted((par / sub).iterdir())] == [
            p.read_bytes() for p in sorted((session_dir / sub).iterdir())
        ], sub
    a, b = load_truth(par), load_truth(session_dir)
    assert a["shots"] == b["shots"] and a["calibration_photos"] == b["calibration_photos"]
    with pytest.raises(InputError, match="workers"):
        simulate_session(tmp_path / "Q", "flat", shots=1, size=16, workers=0)


def test_cli_rejects_zero_workers(tmp_path, capsys):
    out = tmp_path / "w"
    rc = main(["simulate", "--material", "flat", "--out", str(out), "--workers", "0"])
    assert rc == 2 and "--workers" in capsys.readouterr().err
    assert not out.exists()
