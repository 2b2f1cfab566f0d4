"""The camera-bump guard against the virtual rig's knocked tripod."""

from __future__ import annotations

import json

import numpy as np
import pytest

from processing.acquire.bump import board_tiles, register_to_reference, structure_image
from processing.core.directions import angular_distance_deg, to_vector
from processing.synth.rig import VirtualRig


@pytest.fixture(scope="module")
def knocked():
    rig = VirtualRig("knit", seed=3, image_size=(1200, 800), texture_size=96, path_shots=8,
                     bump_at_shot=2)  # fmt: skip
    photos = [rig.render_linear(k)[0] for k in range(3)]
    return rig, photos


def test_a_knock_is_found_and_a_moving_flash_is_not(knocked):
    rig, photos = knocked
    truth = rig.truth()
    quads = [np.asarray(b["corners_px"]) for b in truth["boards"]]
    ref = structure_image(photos[0])
    tiles = board_tiles(quads, (1200, 800))
    # where the knock puts the boards' corners: the truth's motion in the image
    after = {b["id"]: np.asarray(b["corners_px"]) for b in truth["bump"]["boards"]}
    true_move = max(
        float(np.max(np.linalg.norm(after[b["id"]] - np.asarray(b["corners_px"]), axis=1)))
        for b in truth["boards"]
    )
    assert true_move > 1.0
    steady = register_to_reference(ref, structure_image(photos[1]), tiles)
    assert steady is not None and not steady.moved and steady.max_move_px < 0.5
    reg = register_to_reference(ref, structure_image(photos[2]), tiles)
    assert reg is not None and reg.moved
    assert abs(reg.max_move_px - true_move) < 0.5 * true_move
    assert "camera moved" in reg.reason()


def _slice_figures(path, size):
    """Per slice: the shot's index, its light direction's error (degrees) and its PSNR (dB)
    against the material rendered under the truth's light and view."""
    from processing.acquire.rectify import psnr_db
    from processing.formats.btf_io import decode_exr
    from processing.synth.materials import get_material

    truth = json.loads((path / "sim_truth.json").read_text())
    shots = {t["shot_id"]: t for t in truth["shots"]}
    mat = get_material(truth["rig"]["material"], seed=truth["rig"]["seed"])
    out = {}
    for e in json.loads((path / "derived" / "slices" / "index.json").read_text())["slices"]:
        tr = shots[e["shot_id"]]["boards"][e["board"]]
        err = angular_distance_deg(
            to_vector(e["theta_i"], e["phi_i"]), to_vector(tr["theta_i"], tr["phi_i"])
        )
        exr = path / "derived" / "slices" / f"{e['name']}.exr"
        gt = mat.render((tr["theta_i"], tr["phi_i"]), (tr["theta_v"], tr["phi_v"]), size)
        out[e["name"]] = (
            shots[e["shot_id"]]["k"],
            err,
            psnr_db(decode_exr(exr.read_bytes(), exr), gt),
        )
    return out


def _psnr_against_the_photos_truth(path, size, board, ks):
    """Per slice of ``board`` from shots ``ks``: its PSNR (dB) against the slice the same photo
    gives with the truth's pose (the knocked one after a knock), flash and power.

    What the photo allows: against the material rendered directly, even that slice is only
    29 dB (median) on the knit top board over the flash path's grazing half (θ_i 50-75°:
    sharp texel-sized shadows, which a photo resampled to the slice keeps less of than a
    render at the slice's size), 32 dB over its first half; the pipeline's slices are
    41-47 dB from it over the whole path (30 shots, 1600 x 1072, slices of 64 texels).
    """
    from processing.acquire.pipeline import read_linear
    from processing.acquire.rectify import psnr_db, rectify_board
    from processing.formats.btf_io import decode_exr
    from processing.store.session import Session

    truth = json.loads((path / "sim_truth.json").read_text())
    rig = truth["rig"]
    K, dist = np.array(rig["K"]), np.array(rig["dist"])
    shots = {t["shot_id"]: t for t in truth["shots"]}
    with Session.open(path, readonly=True) as s:
        photos = {sh.id: sh.path for sh in s.shots}
    out = []
    for e in json.loads((path / "derived" / "slices" / "index.json").read_text())["slices"]:
        tr = shots[e["shot_id"]]
        if e["board"] != board or tr["k"] not in ks:
            continue
        knocked = rig["bump"] is not None and tr["k"] >= rig["bump"]["at_shot"]
        boards = rig["bump"]["boards"] if knocked else rig["boards"]
        b = next(x for x in boards if x["id"] == board)
        size_mm = next(x for x in rig["boards"] if x["id"] == board)["size_mm"]
        photo = read_linear(photos[e["shot_id"]], tuple(rig["image_size"]))
        best = rectify_board(
            photo, np.array(b["R"]), np.array(b["t_mm"]), tuple(size_mm), K, dist,
            np.array(tr["flash_camera_mm"]), tr["power"] * np.array(tr["flash_rgb"]), size=size,
        ).image  # fmt: skip
        exr = path / "derived" / "slices" / f"{e['name']}.exr"
        out.append(psnr_db(decode_exr(exr.read_bytes(), exr), best))
    return out


@pytest.mark.slow
def test_knocked_session_re_poses_the_shots_after_the_knock(tmp_path):
    from processing.acquire import pipeline
    from processing.store.session import Session
    from processing.synth.simulate import simulate_session

    at, n, size = 8, 16, 32
    common = {"shots": n, "size": 3 * size, "seed": 3, "image_size": (1200, 800)}
    knocked = simulate_session(tmp_path / "knocked", "knit", bump_at_shot=at, **common)
    steady = simulate_session(tmp_path / "steady", "knit", **common)
    for path in (knocked, steady):
        with Session.open(path) as s:
            pipeline.calibrate(s)
            summary = pipeline.process(s, size=size)
    assert summary["camera_moves"] == []  # the steady session's
    with Session.open(knocked, readonly=True) as s:
        flags = {sh.id: sh.flags for sh in s.shots}
    truth = json.loads((knocked / "sim_truth.json").read_text())
    k_of = {t["shot_id"]: t["k"] for t in truth["shots"]}
    # the knock is found: exactly the shots after it are flagged, and say they were re-posed
    for sid, k in k_of.items():
        assert ("camera_moved" in flags[sid]) == (k >= at), (k, flags[sid])
        if k >= at:
            assert "re-posed" in flags[sid]["camera_moved"]
    poses = json.loads((knocked / "derived" / "poses.json").read_text())["groups"]
    assert len(poses) == 1 and poses[0]["ok"] and len(poses[0]["shot_ids"]) == n - at
    lights = json.loads((knocked / "derived" / "lights.json").read_text())["shots"]
    assert all((x.get("pose") == "pose1") == (k_of[x["shot_id"]] >= at) for x in lights)
    hit, ref = _slice_figures(knocked, size), _slice_figures(steady, size)
    # no shot is lost: the knocked session gives the slices the steady one gives
    assert len(hit) >= len(ref) - 2

    def figures(slices, after, board=None):
        rows = [v for name, v in slices.items() if (v[0] >= at) == after
                and (board is None or name.endswith(f"_{board}"))]  # fmt: skip
        return [v[1] for v in rows], [v[2] for v in rows]

    # the shots after the knock: light and slices as good as the session's without a knock
    (err, db), (err_ref, db_ref) = figures(hit, True), figures(ref, True)
    assert len(err) > 6 * (n - at)
    assert np.median(err) < np.median(err_ref) + 0.3
    assert np.percentile(err, 90) < np.percentile(err_ref, 90) + 0.5
    assert np.median(db) > np.median(db_ref) - 1.0
    top, top_ref = figures(hit, True, "top")[1], figures(ref, True, "top")[1]
    assert np.median(top) > np.median(top_ref) - 1.0
    # the re-posed top-board slices within 30 dB of the truth their photos allow
    best = _psnr_against_the_photos_truth(knocked, size, "top", range(at, n))
    assert len(best) >= n - at - 2 and min(best) > 30.0, best
    # and the shots before it are as accurate as in the session without the knock
    (err, db), (err_ref, db_ref) = figures(hit, False), figures(ref, False)
    assert np.median(err) < np.median(err_ref) + 0.15
    assert np.percentile(err, 90) < np.percentile(err_ref, 90) + 0.3
    assert np.median(db) > np.median(db_ref) - 0.5


def _true_motion(truth):
    """The knock as the truth has it: marked camera frame → moved camera frame (R, t mm)."""
    R1, t1 = np.asarray(truth["camera_R_world"]), np.asarray(truth["camera_t_mm"])
    bump = truth["bump"]
    R2, t2 = np.asarray(bump["camera_R_world"]), np.asarray(bump["camera_t_mm"])
    return R2 @ R1.T, t2 - R2 @ R1.T @ t1


@pytest.fixture(scope="module")
def knocked_run():
    rig = VirtualRig("knit", seed=5, image_size=(1200, 800), texture_size=96, path_shots=8,
                     bump_at_shot=3)  # fmt: skip
    photos = {f"{k:06d}": rig.render_linear(k)[0] for k in range(7)}
    return rig, photos


def test_a_small_knock_is_re_posed_from_the_registrations(knocked_run):
    from processing.acquire.bump import camera_moves
    from processing.acquire.repose import PoseGroup, group_moved_shots, repose_group

    rig, photos = knocked_run
    truth = rig.truth()
    K, dist = np.asarray(truth["K"]), np.asarray(truth["dist"])
    quads = [np.asarray(b["corners_px"]) for b in truth["boards"]]
    ids = sorted(photos)
    moves = camera_moves(photos[ids[0]], quads, [(i, i) for i in ids], photos.__getitem__)
    groups = group_moved_shots(moves, ids)
    assert groups == [ids[3:]]
    # The marked poses as the whole-target fit would give them: here the truth's.
    boards = [{k: b[k] for k in ("id", "R", "t_mm", "size_mm")} for b in truth["boards"]]
    regs = [{**moves[s], "shot_id": s} for s in groups[0]]
    g = repose_group(PoseGroup("pose1", groups[0]), boards, regs, K, dist)
    assert g.ok, g.reason
    R_true, t_true = _true_motion(truth)
    turn_err = angular_distance_deg(g.R[:, 2], R_true[:, 2])
    assert turn_err < 0.15
    after = {b["id"]: b for b in truth["bump"]["boards"]}
    errs = []
    for b in boards:
        moved = g.board(b)
        n_err = angular_distance_deg(np.asarray(moved["R"])[:, 2],
                                     np.asarray(after[b["id"]]["normal_camera"]))  # fmt: skip
        assert n_err < 0.2, (b["id"], n_err)
        errs.append(np.linalg.norm(np.asarray(moved["t_mm"]) - after[b["id"]]["t_mm"]))
    # the boards land where the moved camera sees them: well under the knock's 1.5 mm
    assert np.median(errs) < 1.0
    assert "re-posed" in g.describe() and g.shot_ids[0] in g.describe()


def test_a_knock_too_large_is_flagged_and_not_re_posed():
    from processing.acquire.bump import camera_moves
    from processing.acquire.repose import group_moved_shots

    rig = VirtualRig("knit", seed=3, image_size=(1200, 800), texture_size=96, path_shots=8,
                     bump_at_shot=2, bump_deg=4.0, bump_mm=20.0)  # fmt: skip
    photos = {f"{k:06d}": rig.render_linear(k)[0] for k in range(5)}
    truth = rig.truth()
    quads = [np.asarray(b["corners_px"]) for b in truth["boards"]]
    ids = sorted(photos)
    moves = camera_moves(photos[ids[0]], quads, [(i, i) for i in ids], photos.__getitem__)
    assert [moves[i]["moved"] for i in ids] == [False, False, True, True, True]
    assert all("cannot be registered" in moves[i]["reason"] for i in ids[2:])
    groups = group_moved_shots(moves, ids)
    assert groups == [ids[2:]]
    assert all(moves[i].get("too_far") for i in groups[0])


def test_moved_shots_group_by_knock():
    from processing.acquire.repose import group_moved_shots

    def mv(dx, moved=True):
        return {"moved": moved, "shift_px": [dx, 0.0], "rotation_deg": 0.0, "max_move_px": abs(dx)}

    moves = {
        "a": mv(0.1, False), "b": mv(2.0), "c": mv(2.1), "d": {"moved": False, "note": "dark"},
        "e": mv(2.05), "f": mv(6.0), "g": mv(6.1), "h": mv(0.0, False), "i": mv(3.0),
        "j": {"moved": True, "too_far": True}, "k": {"moved": True, "too_far": True},
    }  # fmt: skip
    assert group_moved_shots(moves, list("abcdefghijk")) == [
        ["b", "c", "e"],
        ["f", "g"],
        ["i"],
        ["j", "k"],
    ]


@pytest.mark.slow
def test_a_knock_too_large_is_a_flag_and_a_message_not_a_crash(tmp_path, capsys):
    from app.cli import main
    from processing.store.session import Session
    from processing.synth.simulate import simulate_session

    path = simulate_session(tmp_path / "s", "knit", shots=6, size=64, seed=5,
                            image_size=(1200, 800), bump_at_shot=3, bump_deg=4.0,
                            bump_mm=20.0, calibration_photos=6)  # fmt: skip
    assert main(["calibrate", str(path)]) == 0
    capsys.readouterr()
    assert main(["process", str(path), "--size", "16"]) == 0
    out = capsys.readouterr().out
    assert out.count("camera moved: not re-posed") == 1  # one message for the knock
    truth = json.loads((path / "sim_truth.json").read_text())
    k_of = {t["shot_id"]: t["k"] for t in truth["shots"]}
    with Session.open(path, readonly=True) as s:
        assert len(s.shots) == 6 and not any(sh.rejected for sh in s.shots)  # no shot lost
        for sh in s.shots:
            assert ("camera_moved" in sh.flags) == (k_of[sh.id] >= 3), sh.flags
            if k_of[sh.id] >= 3:
                assert "not re-posed" in sh.flags["camera_moved"]
    index = json.loads((path / "derived" / "slices" / "index.json").read_text())
    assert index["slices"] and all(k_of[e["shot_id"]] < 3 for e in index["slices"])
