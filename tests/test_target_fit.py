"""The whole target in one fit: against the layout's closed-form geometry and the virtual rig."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from processing.acquire.layout import (
    aimed_board_frame,
    layout_tolerance,
    load_layout,
    nominal_boards,
)
from processing.acquire.poses import board_corners_3d, board_pose, refine_quad
from processing.acquire.target_fit import fit_marked_target, fit_target, occluded_sides
from processing.core.directions import angular_distance_deg, from_vector
from processing.core.errors import SessionError

K = np.array([[2040.0, 0, 800.0], [0, 2040.0, 536.0], [0, 0, 1]])
# World (layout) to camera: the camera 1 m above the target, looking down, a little turned.
R_T = cv2.Rodrigues(np.array([math.pi, 0, 0]))[0] @ cv2.Rodrigues(np.array([0.01, -0.02, 0.3]))[0]
T_T = np.array([12.0, -8.0, 1000.0])


def _rot(v):
    return cv2.Rodrigues(np.asarray(v, np.float64).reshape(3, 1))[0]


def _scene(seed: int, moved: dict[str, tuple[float, float]] | None = None):
    """The pyramid13 boards off their places by up to the build tolerance (±1 mm, ±1.5° per
    axis), or as ``moved`` says (mm, degrees); returns (target dict, truth {id: (R, t)})."""
    rng = np.random.default_rng(seed)
    layout = load_layout("pyramid13")
    nominal = nominal_boards(layout)
    truth, boards = {}, []
    for bid, nb in nominal.items():
        dr = np.radians(rng.uniform(-1.5, 1.5, 3))
        dt = rng.uniform(-1.0, 1.0, 3)
        if moved and bid in moved:
            mm, deg = moved[bid]
            dr = np.radians([0.0, deg, 0.0])
            dt = np.array([mm, 0.0, 0.0])
        Rw = _rot(dr) @ nb.frame
        R, t = R_T @ Rw, R_T @ (nb.center_mm + dt) + T_T
        truth[bid] = (R, t)
        X = board_corners_3d(nb.size_mm) @ R.T + t
        px = X @ K.T
        boards.append(
            {"id": bid, "size_mm": list(nb.size_mm), "corners_px": (px[:, :2] / px[:, 2:]).tolist()}
        )
    return {"layout": "pyramid13", "boards": boards}, truth


def _jitter(target, rng, px):
    for b in target["boards"]:
        b["corners_px"] = (np.asarray(b["corners_px"]) + rng.uniform(-px, px, (4, 2))).tolist()
    return target


def test_layout_frames_see_the_camera_at_their_view_directions():
    layout = load_layout("pyramid13")
    eye = np.asarray(layout["camera_mm"], float)
    for b in layout["boards"]:
        F = aimed_board_frame(np.asarray(b["center_mm"]), b["view_deg"], eye)
        np.testing.assert_allclose(F.T @ F, np.eye(3), atol=1e-12)
        theta, phi = from_vector(F.T @ (eye - np.asarray(b["center_mm"])))
        assert abs(theta - b["view_deg"][0]) < 1e-9
        if b["view_deg"][0] > 0:
            assert abs((phi - b["view_deg"][1] + 180) % 360 - 180) < 1e-9
    assert layout_tolerance(layout) == (1.0, 1.5)
    assert layout_tolerance(layout, {"angle_deg": 0.5}) == (1.0, 0.5)
    with pytest.raises(ValueError, match="positive"):
        layout_tolerance(layout, {"position_mm": -1})


def test_exact_corners_give_exact_poses():
    # (with a tolerance so wide that the layout does not pull: exact data are not bent)
    target, truth = _scene(0)
    nominal = nominal_boards(load_layout("pyramid13"))
    fit = fit_target(target["boards"], nominal, K, None, tolerance=(100.0, 100.0))
    assert fit.rms_px < 1e-3 and not fit.summary()["off_layout"]
    for b in fit.boards:
        R, t = truth[b.id]
        assert angular_distance_deg(b.pose.normal, R[:, 2]) < 0.02  # the head-on top: 0.01°
        np.testing.assert_allclose(b.pose.t, t, atol=0.05)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_clicks_of_one_pixel_hold_the_top_board_by_its_neighbours(seed):
    # ±1 px on every corner: alone, the head-on top board tilts by degrees; held by the layout
    # (its true place up to ±1.5° per axis off) it stays near the build tolerance, and no
    # board is named.
    target, truth = _scene(seed)
    _jitter(target, np.random.default_rng(seed + 10), 1.0)
    fit = fit_marked_target(target, K, None)
    errs = {b.id: angular_distance_deg(b.pose.normal, truth[b.id][0][:, 2]) for b in fit.boards}
    alone = {
        b["id"]: angular_distance_deg(
            board_pose(np.asarray(b["corners_px"]), b["size_mm"], K).normal, truth[b["id"]][0][:, 2]
        )
        for b in target["boards"]
    }
    assert max(errs.values()) < 2.0, errs
    assert np.mean(list(errs.values())) < np.mean(list(alone.values()))
    assert errs["top"] < min(2.0, 0.5 * alone["top"]) and not fit.summary()["off_layout"]
    for b in fit.boards:
        assert b.held and len(b.residual_px) == 4 and b.deviation_mm < 3.0


def test_a_board_off_the_layout_is_named_not_bent():
    target, truth = _scene(4, moved={"t30p090": (12.0, 6.0)})
    _jitter(target, np.random.default_rng(5), 0.3)
    fit = fit_marked_target(target, K, None)
    named = fit.summary()["off_layout"]
    assert named == ["t30p090"]
    moved = next(b for b in fit.boards if b.id == "t30p090")
    assert "t30p090" in moved.off_layout and not moved.held
    # posed from its own corners: as good as posing it alone, not bent toward its place
    alone = board_pose(
        np.asarray(next(b for b in target["boards"] if b["id"] == "t30p090")["corners_px"]),
        (80, 80), K,
    )  # fmt: skip
    R = truth["t30p090"][0]
    assert angular_distance_deg(moved.pose.normal, R[:, 2]) < 0.5
    assert abs(angular_distance_deg(moved.pose.normal, alone.normal)) < 0.3
    others = [b for b in fit.boards if b.id != "t30p090"]
    assert max(angular_distance_deg(b.pose.normal, truth[b.id][0][:, 2]) for b in others) < 2.0


@pytest.mark.parametrize("seed", [5, 17])
def test_every_board_of_the_rig_within_a_degree_from_its_photos(tmp_path, seed):
    # The virtual rig's knit target as test_pipeline photographs it (its boards up to the
    # build tolerance off the layout; every side of the head-on top board runs next to a
    # tilted neighbour, with a gap or none), marked by ±1 px clicks and refined on three
    # photos: every board within 1° of the truth, the top one included (alone from its
    # corners it is degrees off), and the cards' table where it is. On seed 17 the nearer
    # top board comes within 3 px of a side of t30p090, whose edge is then the top board's.
    from processing.acquire.target_fit import place_gray_cards
    from processing.formats.photos import read_photo
    from processing.synth.rig import VirtualRig

    rig = VirtualRig("knit", seed=seed, image_size=(1600, 1072), texture_size=128, path_shots=30)
    tr = rig.truth()
    K_rig, dist = np.array(tr["K"]), np.array(tr["dist"])
    photos = []
    for k in range(3):  # as the geometry reads them: the first readable shots, linear
        (tmp_path / f"{k}.jpg").write_bytes(rig.capture(k)[0])
        photos.append(read_photo(tmp_path / f"{k}.jpg").pixels)
    target = rig.clicked_target(1.0)
    fit = fit_marked_target(target, K_rig, dist, images=photos)
    tb = {b["id"]: b for b in tr["boards"]}
    errs = {
        b.id: angular_distance_deg(b.pose.normal, np.array(tb[b.id]["normal_camera"]))
        for b in fit.boards
    }
    assert max(errs.values()) < 1.0, errs
    assert np.median(list(errs.values())) < 0.3, errs
    assert not fit.summary()["off_layout"]
    _, table, _ = place_gray_cards(target["gray_cards"], fit, K_rig, dist, images=photos)
    assert table is not None
    Rw, tw = np.array(tr["camera_R_world"]), np.array(tr["camera_t_mm"])
    up = Rw @ np.array([0.0, 0.0, 1.0])
    on_table = Rw @ np.array([0.0, 0.0, tr["table_z_world_mm"]]) + tw
    assert abs(float((table[0] - on_table) @ up)) < 1.0  # mm
    assert angular_distance_deg(table[1], up) < 0.3


def test_a_side_is_occluded_only_by_a_nearer_board_on_or_against_it():
    # An 80 mm board facing the camera 1 m away, and a narrower one (80 x 40 mm) nearer
    # (960 mm), to its right: its quad over the first's right side, or 3 px beyond it.
    K_ = np.array([[2000.0, 0, 800.0], [0, 2000.0, 540.0], [0, 0, 1]])
    far = board_corners_3d((80, 80)) + [0.0, 0.0, 1000.0]

    def other(dx_mm: float, z_mm: float) -> np.ndarray:
        return board_corners_3d((80, 40)) + [dx_mm, 0.0, z_mm]

    def gap_px(dx_mm: float, z_mm: float) -> float:  # the other's left side past far's right
        return 2000 * ((dx_mm - 40) / z_mm - 40 / 1000)

    # Far's right side is its side 1 (corner 1 → 2, x = +40 mm).
    for dx, margin, hidden in (
        (79.84, 2.0, False),  # 3 px of gap, more than the margin: seen
        (79.84, 4.0, True),  # within the margin: touching
        (70.0, 2.0, True),  # over it
    ):
        assert (gap_px(dx, 960.0) <= margin) == hidden
        occ = occluded_sides({"far": far, "near": other(dx, 960.0)}, K_, None, margin_px=margin)
        assert occ["far"].tolist() == [False, hidden, False, False], (dx, margin)
        assert not occ["near"].any()  # a farther board hides nothing of a nearer one
    # The same overlap with the other board farther (1040 mm): it is the one hidden.
    occ = occluded_sides({"a": far, "b": other(70.0, 1040.0)}, K_, None, margin_px=2.0)
    assert gap_px(70.0, 1040.0) < 0
    assert not occ["a"].any() and occ["b"][3] and not occ["b"][1]


def test_unknown_layout_poses_each_board_alone_and_says_so():
    target, truth = _scene(6)
    target["layout"] = "no-such-layout"
    fit = fit_marked_target(target, K, None)
    assert fit.R is None and "no such target layout" in fit.notes[0]
    assert all(not b.held for b in fit.boards)
    assert all(angular_distance_deg(b.pose.normal, truth[b.id][0][:, 2]) < 1e-3 for b in fit.boards)


def _two_boards(gap_px: float):
    """A bright textured board with a bright neighbour beyond a dark gap on its right."""
    rng = np.random.default_rng(0)
    h, w, s = 200, 300, 4
    big = np.full((h * s, w * s), 0.05, np.float32)
    tex = cv2.resize((0.5 + 0.3 * rng.random((40, 60))).astype(np.float32), (w * s, h * s))
    x0, y0, x1, y1 = 60.0, 50.0, 180.0, 150.0  # the board, pixel-edge coordinates
    xn = x1 + gap_px
    for a, b in ((x0, x1), (xn, xn + 60)):
        sl = (slice(int(y0 * s), int(y1 * s)), slice(int(a * s), int(b * s)))
        big[sl] = tex[sl]
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    corners = np.array([[x0, y1], [x1, y1], [x1, y0], [x0, y0]]) - 0.5  # pixel centres
    return img, corners


def test_refinement_is_not_pulled_by_a_neighbour_beyond_a_narrow_gap():
    img, true_c = _two_boards(gap_px=4.0)
    clicks = true_c + np.array([[0.8, -0.7], [0.9, 0.8], [1.0, -0.9], [-0.8, 0.6]])
    ref = refine_quad(img, clicks)
    assert ref.refined.all(), ref.notes
    assert np.abs(ref.corners_px - true_c).max() < 0.25
    assert (ref.sigma_px > 0).all() and (ref.sigma_px < 0.6).all()


def test_a_side_without_an_edge_keeps_its_clicks():
    img, true_c = _two_boards(gap_px=4.0)
    img[:, :61] = img[100, 100]  # the board's left side (corners 3 -> 0) melts into a flat field
    clicks = true_c + 0.7
    ref = refine_quad(img, clicks)
    assert not ref.refined[0] and not ref.refined[3]
    np.testing.assert_allclose(ref.corners_px[[0, 3]], clicks[[0, 3]])
    assert any("click is used" in n for n in ref.notes)


def test_an_occluded_side_is_not_used_and_its_corners_keep_their_clicks_along_the_other():
    img, true_c = _two_boards(gap_px=1.0)
    clicks = true_c + np.array([[0.8, -0.7], [0.9, 0.8], [1.0, -0.9], [-0.8, 0.6]])
    ref = refine_quad(img, clicks, occluded=[False, True, False, False])  # the right side
    assert ref.refined.all(), ref.notes
    assert np.abs(ref.corners_px[[0, 3]] - true_c[[0, 3]]).max() < 0.25
    # Corners 1 and 2 lie on the bottom and top sides' lines, at their clicks' x.
    assert np.abs(ref.corners_px[[1, 2], 1] - true_c[[1, 2], 1]).max() < 0.25
    np.testing.assert_allclose(ref.corners_px[[1, 2], 0], clicks[[1, 2], 0], atol=0.05)
    for j in (1, 2):  # as uncertain as a click along the seen side, as that side across it
        assert abs(ref.cov_px2[j][0, 0] - 0.6**2) < 0.02 and ref.cov_px2[j][1, 1] < 0.1
    assert sum("under a nearer board" in n for n in ref.notes) == 2


def test_gray_cards_are_placed_on_the_layouts_table_with_their_depth():
    from processing.acquire.target_fit import place_gray_cards

    target, truth = _scene(7)
    layout = load_layout("pyramid13")
    table_z = float(layout["table_z_mm"])
    rng = np.random.default_rng(8)
    cards, true_t = [], {}
    for g in layout["gray_cards"]:
        a = math.radians(g["rotation_deg"])
        Rw = _rot([0, 0, a])
        cw = np.asarray(g["center_mm"], float).copy()
        cw[2] = table_z + 0.5
        R, t = R_T @ Rw, R_T @ cw + T_T
        X = board_corners_3d(g["size_mm"]) @ R.T + t
        px = X @ K.T
        px = px[:, :2] / px[:, 2:] + rng.uniform(-0.3, 0.3, (4, 2))
        cards.append({"id": g["id"], "size_mm": g["size_mm"], "corners_px": px.tolist()})
        true_t[g["id"]] = t
    fit = fit_marked_target(target, K, None)
    placed, table, summary = place_gray_cards(cards, fit, K, None)
    assert table is not None and summary["cards_on_table"] == [c["id"] for c in cards]
    errs, own_errs = [], []
    for c in placed:
        own = board_pose(np.asarray(next(x for x in cards if x["id"] == c["id"])["corners_px"]),
                         c["size_mm"], K)  # fmt: skip
        errs.append(np.linalg.norm(np.asarray(c["t_mm"]) - true_t[c["id"]]))
        own_errs.append(np.linalg.norm(own.t - true_t[c["id"]]))
    assert max(errs) < 1.5, errs  # the target's own tilt, 300 mm away, is most of it
    assert np.mean(errs) < np.mean(own_errs)
    # the table's surface: 0.5 mm below the cards, facing the camera
    n = table[1]
    assert n @ (-table[0]) > 0 and abs(angular_distance_deg(n, R_T @ [0, 0, 1.0])) < 0.5


def test_robust_flash_point_and_its_uncertainty():
    from processing.acquire.lights import closest_point_to_rays, robust_point_to_rays

    rng = np.random.default_rng(2)
    flash = np.array([300.0, -200.0, 400.0])
    origins = rng.uniform(-400, 400, (4, 3)) * [1, 1, 0] + [0, 0, 1100.0]
    dirs = flash - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    x, res, sig = robust_point_to_rays(origins, dirs)
    np.testing.assert_allclose(x, flash, atol=1e-6)
    assert res < 1e-6 and np.all(sig > 0)
    # one ray 3° off: the robust point moves less than the plain least-squares one
    bad = dirs.copy()
    bad[0] = _rot([0.0, math.radians(3.0), 0.0]) @ bad[0]
    x_r, res_r, sig_r = robust_point_to_rays(origins, bad)
    x_ls, _ = closest_point_to_rays(origins, bad)
    assert np.linalg.norm(x_r - flash) < np.linalg.norm(x_ls - flash)
    assert res_r > 10 and np.linalg.norm(sig_r) > np.linalg.norm(sig)


def test_report_names_a_board_off_the_layout_and_the_knocked_shots():
    from processing.outputs.export_report import _target_rows

    target, _ = _scene(4, moved={"t30p090": (12.0, 6.0)})
    fit = fit_marked_target(target, K, None)
    geo = {
        "boards": [{"id": b.id, **b.to_dict()} for b in fit.boards],
        "target_fit": fit.summary(),
    }
    lights = {"shots": [
        {"shot_id": "000003", "uncertainty_mm": 12.0, "flags": {}},
        {"shot_id": "000004", "uncertainty_mm": 14.0, "flags": {"camera_moved": "moved"}},
        {"shot_id": "000005", "uncertainty_mm": 13.0, "flags": {"camera_moved": "moved"},
         "pose": "pose1"},
    ]}  # fmt: skip
    html = _target_rows(geo, lights)
    assert "t30p090 disagrees with the layout" in html and "13.0 mm" in html
    assert "Camera moved" in html and "000004; they could not be re-posed" in html
    assert "000005; the target was re-posed for them" in html


def test_target_tolerance_is_a_typed_setting(tmp_path):
    from processing.store.records import Settings, TargetTolerance

    s = Settings.read({"target_tolerance": {"position_mm": 2, "angle_deg": 0.5}})
    assert s.target_tolerance == TargetTolerance(2.0, 0.5) and "target_tolerance" not in s.extra
    assert s.target_tolerance.to_dict() == {"position_mm": 2.0, "angle_deg": 0.5}
    assert Settings.read({}).target_tolerance.to_dict() == {}
    where = tmp_path / "session.json"
    for bad, says in (
        ({"position_mm": -1}, "settings.target_tolerance.position_mm must be a number"),
        ({"angle_deg": "wide"}, "settings.target_tolerance.angle_deg must be a number"),
        ({"degrees": 1}, "settings.target_tolerance.degrees is not a tolerance"),
        ([1, 2], "settings.target_tolerance must be an object"),
    ):
        with pytest.raises(SessionError, match=says) as err:
            Settings.read({"target_tolerance": bad}, where)
        assert "session.json" in str(err.value)
