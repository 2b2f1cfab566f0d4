"""The pipeline against the virtual rig's ground truth, and its behaviour on bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from processing.acquire import pipeline
from processing.core.directions import angular_distance_deg, to_vector
from processing.core.errors import SessionError
from processing.store.session import Session

SIZE = 64
SHOTS = 30
# The simulated session takes minutes on a loaded machine: the module's tests may take longer,
# and run on one xdist worker, which builds it once (pyproject.toml: --dist loadgroup).
pytestmark = [pytest.mark.timeout(1500), pytest.mark.xdist_group("pipeline-session")]


def test_process_without_calibration_says_so(tmp_path):
    s = Session.create(tmp_path / "s", target={"layout": "pyramid13", "boards": []})
    s.add_shot(b"\xff\xd8\xff\xe0 not really a jpeg", "IMG_0001.JPG")
    with pytest.raises(SessionError, match="no calibration yet.*btfcap calibrate"):
        pipeline.process(s)
    with pytest.raises(SessionError, match="no checkerboard photos"):
        pipeline.calibrate(s)
    with pytest.raises(SessionError, match="not been processed"):
        pipeline.load_measured(s)
    s.close()


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    from processing.synth.simulate import simulate_session

    root = tmp_path_factory.mktemp("pipe")
    # As a real camera, the photo resolves more than a slice keeps: boards rendered at 128
    # texels, the top board ~165 px across in a 1600 x 1072 photo, slices of 64 texels.
    path = simulate_session(
        root / "session", "knit", shots=SHOTS, size=2 * SIZE, seed=3, image_size=(1600, 1072),
    )  # fmt: skip
    truth = json.loads((path / "sim_truth.json").read_text())
    with Session.open(path) as s:
        # The lens's vignetting as its lens profile gives it (the virtual camera's: s = 0.15).
        s.set_setting("vignetting_strength", truth["rig"]["vignetting"]["s"])
        good = s.shots[0]
        # Bad input that must be flagged, not fatal: a truncated photo, one of another size.
        s.add_shot(good.path.read_bytes()[:5000], "TRUNCATED.JPG")
        import cv2

        other = cv2.imencode(".jpg", np.zeros((64, 96, 3), np.uint8))[1].tobytes()
        s.add_shot(other, "OTHER_SIZE.JPG")
        # a decompression bomb: the header declares 65500 x 65500 px (4.3 GP) in a few KB
        bomb = bytearray(other)
        sof = bomb.index(b"\xff\xc0")
        bomb[sof + 5 : sof + 9] = (65500).to_bytes(2, "big") * 2
        s.add_shot(bytes(bomb), "BOMB.JPG")
        cal = pipeline.calibrate(s)
        summary = pipeline.process(s, size=SIZE)
        flags = {sh.name: sh.flags for sh in s.shots}
    return path, truth, cal, summary, flags


def _derived(path: Path, name: str):
    return json.loads((path / "derived" / name).read_text())


@pytest.mark.slow
def test_focal_length_within_half_percent(processed):
    _, truth, cal, _, _ = processed
    K, Kt = np.array(cal["K"]), np.array(truth["rig"]["K"])
    assert abs(K[0, 0] / Kt[0, 0] - 1) < 0.005
    assert abs(K[1, 1] / Kt[1, 1] - 1) < 0.005


@pytest.mark.slow
def test_board_normals_within_half_degree_median(processed):
    path, truth, _, _, _ = processed
    tb = {b["id"]: b for b in truth["rig"]["boards"]}
    errs = [
        angular_distance_deg(np.array(b["R"])[:, 2], np.array(tb[b["id"]]["normal_camera"]))
        for b in _derived(path, "geometry.json")["boards"]
    ]
    assert np.median(errs) < 0.5


@pytest.mark.slow
def test_flash_positions_and_powers(processed):
    path, truth, _, _, _ = processed
    shots = {s["shot_id"]: s for s in truth["shots"]}
    top = np.array(next(b for b in truth["rig"]["boards"] if b["id"] == "top")["t_mm"])
    pos, pw = [], []
    for x in _derived(path, "lights.json")["shots"]:
        tr = shots.get(x["shot_id"])
        if tr is None or tr["misfire"]:
            continue
        f = np.array(tr["flash_camera_mm"])
        if x["flash_camera_mm"] is not None:
            pos.append(np.linalg.norm(np.array(x["flash_camera_mm"]) - f) / np.linalg.norm(f - top))
        if x["power"] is not None:
            pw.append(abs(x["power"] / tr["power"] - 1))
    assert len(pos) >= 0.8 * SHOTS
    assert np.median(pos) < 0.015  # of the flash's distance to the target
    assert np.median(pw) < 0.02


@pytest.mark.slow
def test_light_directions_per_board(processed):
    path, truth, _, _, _ = processed
    shots = {s["shot_id"]: s for s in truth["shots"]}
    errs = []
    for e in _derived(path, "slices/index.json")["slices"]:
        tr = shots[e["shot_id"]]["boards"][e["board"]]
        errs.append(
            angular_distance_deg(
                to_vector(e["theta_i"], e["phi_i"]), to_vector(tr["theta_i"], tr["phi_i"])
            )
        )
    assert len(errs) > 5 * SHOTS
    assert np.median(errs) < 1.0
    assert np.percentile(errs, 90) < 1.5


@pytest.mark.slow
def test_misfires_and_shadowed_cards_flagged(processed):
    path, truth, _, _, _ = processed
    lights = {x["shot_id"]: x for x in _derived(path, "lights.json")["shots"]}
    want = got = 0
    for tr in truth["shots"]:
        fl = lights[tr["shot_id"]]["flags"]
        if tr["misfire"]:
            want += 1
            got += "misfire" in fl
        elif tr["shadowed_cards"]:
            want += 1
            text = json.dumps(fl)
            got += "cards_shadowed" in fl or all(c in text for c in tr["shadowed_cards"])
    assert want > 0
    assert got >= 0.95 * want


@pytest.mark.slow
def test_top_view_slices_match_ground_truth_render(processed):
    from processing.acquire.rectify import psnr_db
    from processing.formats.btf_io import decode_exr
    from processing.synth.materials import get_material

    path, truth, _, _, _ = processed
    rig = truth["rig"]
    mat = get_material(rig["material"], seed=rig["seed"])
    shots = {s["shot_id"]: s for s in truth["shots"]}
    vals = []
    for e in _derived(path, "slices/index.json")["slices"]:
        if e["board"] != "top" or len(vals) >= 6:
            continue
        tr = shots[e["shot_id"]]["boards"]["top"]
        gt = mat.render((tr["theta_i"], tr["phi_i"]), (tr["theta_v"], tr["phi_v"]), SIZE)
        exr = path / "derived" / "slices" / f"{e['name']}.exr"
        vals.append(psnr_db(decode_exr(exr.read_bytes(), exr), gt))
    assert len(vals) >= 3
    assert np.median(vals) >= 30.0


@pytest.mark.slow
def test_bad_photos_flagged_and_processing_goes_on(processed):
    path, _, _, summary, flags = processed
    assert "unreadable" in flags["TRUNCATED.JPG"]
    assert "expected" in flags["OTHER_SIZE.JPG"]["unreadable"]
    assert "65500x65500 px" in flags["BOMB.JPG"]["unreadable"]  # flagged, not fatal
    assert summary["slices"] > 5 * SHOTS
    with Session.open(path, readonly=True) as s:
        m = pipeline.load_measured(s)
    assert len(m) == summary["slices"] and m.size == SIZE
    assert len(m.views()) == 13


@pytest.mark.slow
def test_rerun_skips_and_resumes(processed, tmp_path):
    path, _, _, summary, _ = processed
    copy = tmp_path / "copy"
    shutil.copytree(path, copy)
    slices = sorted((copy / "derived" / "slices").glob("*.exr"))
    stamp = {p: p.stat().st_mtime_ns for p in slices}
    gone = slices[3]
    gone.unlink()
    cut = slices[5]  # a derived slice cut short: recomputed, not trusted nor fatal
    cut.write_bytes(cut.read_bytes()[:1000])
    (copy / "derived" / "shots" / "000005.json").unlink()
    photo = sorted((copy / "shots").glob("000007_*"))[0]
    data = bytearray(photo.read_bytes())
    make = data.index(b"btfcap")  # the EXIF camera make: the pixels decode as before
    data[make] = ord("B")  # changed on disk, same size: only its bytes tell
    photo.write_bytes(bytes(data))
    with Session.open(copy) as s:
        again = pipeline.process(s, size=SIZE)
        assert "changed_on_disk" in s.shot("000007").flags
    assert again["slices"] == summary["slices"]
    assert gone.exists() and cut.stat().st_size > 1000
    kept = [p for p in slices if p not in (gone, cut) and p.stat().st_mtime_ns == stamp[p]]
    assert len(kept) >= 0.85 * len(slices)


@pytest.mark.slow
def test_corners_out_of_order_reported_and_board_left_out(processed, tmp_path):
    path, _, _, summary, _ = processed
    copy = tmp_path / "copy2"
    shutil.copytree(path, copy)
    with Session.open(copy) as s:
        target = json.loads(json.dumps(s.target))
        b = next(b for b in target["boards"] if b["id"] == "t60p000")
        b["corners_px"] = b["corners_px"][::-1]
        s.set_target(target)
        again = pipeline.process(s, size=SIZE)
    geo = _derived(copy, "geometry.json")
    bad = next(b for b in geo["boards"] if b["id"] == "t60p000")
    assert not bad["ok"] and "clockwise" in bad["problems"][0]
    assert again["views"] == 12 and again["slices"] > 0


def test_cli_process_without_calibration_exits_1_with_message(tmp_path, capsys):
    from app.cli import main

    s = Session.create(tmp_path / "s", target={"layout": "pyramid13", "boards": []})
    s.close()
    assert main(["process", str(tmp_path / "s")]) == 1
    err = capsys.readouterr().err
    assert "no calibration yet" in err and "btfcap calibrate" in err
    assert main(["calibrate", str(tmp_path / "s")]) == 1
    assert "no checkerboard photos" in capsys.readouterr().err
    assert main(["process", str(tmp_path / "missing")]) == 1
    assert "no session folder" in capsys.readouterr().err


@pytest.mark.slow
def test_whole_target_fit_holds_every_board_and_reports_residuals(processed):
    path, truth, _, _, _ = processed
    geo = _derived(path, "geometry.json")
    tb = {b["id"]: b for b in truth["rig"]["boards"]}
    assert geo["target_fit"]["held_by_layout"] and geo["target_fit"]["off_layout"] == []
    for b in geo["boards"]:
        err = angular_distance_deg(np.array(b["R"])[:, 2], np.array(tb[b["id"]]["normal_camera"]))
        # the head-on top board included (alone from its corners it is degrees off)
        assert err < 1.0, (b["id"], err)
        assert b["fit"]["held_by_layout"] and len(b["fit"]["residual_px"]) == 4
        assert max(b["fit"]["residual_px"]) < 3.0


@pytest.mark.slow
def test_cards_on_the_table_and_flash_uncertainty_in_mm(processed):
    path, truth, _, _, _ = processed
    geo = _derived(path, "geometry.json")
    assert set(geo["table"]["cards_on_table"]) == {c["id"] for c in truth["rig"]["gray_cards"]}
    tc = {c["id"]: c for c in truth["rig"]["gray_cards"]}
    for c in geo["gray_cards"]:
        centre = np.mean(np.array(tc[c["id"]]["corners_camera_mm"]), axis=0)
        assert np.linalg.norm(np.array(c["t_mm"]) - centre) < 2.0
    shots = {s["shot_id"]: s for s in truth["shots"]}
    z = []
    for x in _derived(path, "lights.json")["shots"]:
        tr = shots.get(x["shot_id"])
        if x["flash_camera_mm"] is None or tr is None or tr["misfire"]:
            continue
        assert x["uncertainty_mm"] > 0 and len(x["position_sigma_mm"]) == 3
        err = np.linalg.norm(np.array(x["flash_camera_mm"]) - np.array(tr["flash_camera_mm"]))
        z.append(err / x["uncertainty_mm"])
    # The stated uncertainty is the error's RMS (1σ): a Gaussian error falls within it on about
    # 60 % of the shots and within twice it on about 99 %; it must not claim more than that.
    z = np.array(z)
    assert 0.3 < np.median(z) < 1.0
    assert np.mean(z <= 1.0) >= 0.6 and np.mean(z <= 2.0) >= 0.9


@pytest.mark.slow
def test_sphere_outlines_and_centres_against_truth(processed):
    path, truth, _, _, _ = processed
    ts = {s["id"]: s for s in truth["rig"]["spheres"]}
    geo = {s["id"]: s for s in _derived(path, "geometry.json")["spheres"]}
    refined = {s["id"]: s for s in _derived(path, "spheres.json")["spheres"]}
    assert set(geo) == set(ts) and all(s["ok"] for s in geo.values())
    for sid, t in ts.items():
        # the outline (dark balls were found 2.5-3.4 px too small)
        assert abs(geo[sid]["circle_px"][2] - t["circle_px"][2]) < 0.6, sid
        # the centre in 3-D, from the outline, the table and the highlights (the camera is the
        # calibrated one: its principal point is ~1 px off, ~0.5 mm here)
        err = np.array(refined[sid]["center_mm"]) - np.array(t["center_camera_mm"])
        assert np.linalg.norm(err) < 2.0, (sid, err)
