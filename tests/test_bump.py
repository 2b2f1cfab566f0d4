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


@pytest.mark.slow
def test_knocked_session_flags_the_moved_shots_and_keeps_the_rest_accurate(tmp_path):
    from processing.acquire import pipeline
    from processing.store.session import Session
    from processing.synth.simulate import simulate_session

    path = simulate_session(tmp_path / "s", "knit", shots=8, size=96, seed=3,
                            image_size=(1200, 800), bump_at_shot=4)  # fmt: skip
    truth = json.loads((path / "sim_truth.json").read_text())
    with Session.open(path) as s:
        pipeline.calibrate(s)
        pipeline.process(s, size=32)
        flags = {sh.id: sh.flags for sh in s.shots}
    k_of = {t["shot_id"]: t["k"] for t in truth["shots"]}
    for sid, k in k_of.items():
        assert ("camera_moved" in flags[sid]) == (k >= 4), (k, flags[sid])
    reg = json.loads((path / "derived" / "registration.json").read_text())
    assert all(e["moved"] == (k_of[sid] >= 4) for sid, e in reg["shots"].items())
    # The shots before the knock are as accurate as in the session without the knocked ones
    # (the same photos, the later ones rejected): nothing of the moved shots leaks into them.
    import shutil

    alone = shutil.copytree(path, tmp_path / "without")
    shutil.rmtree(alone / "derived")
    with Session.open(alone) as s:
        for sh in s.shots:
            if k_of[sh.id] >= 4:
                s.reject_shot(sh.id, "after the knock")
        pipeline.process(s, size=32)

    def light_errors(p):
        out = {}
        shots = {t["shot_id"]: t for t in truth["shots"]}
        for e in json.loads((p / "derived" / "slices" / "index.json").read_text())["slices"]:
            tr = shots[e["shot_id"]]["boards"][e["board"]]
            out[e["name"]] = angular_distance_deg(
                to_vector(e["theta_i"], e["phi_i"]), to_vector(tr["theta_i"], tr["phi_i"])
            )
        return out

    knocked, without = light_errors(path), light_errors(alone)
    assert len(knocked) > 10 and set(knocked) == set(without)
    assert all(k_of[name.split("_")[0]] < 4 for name in knocked)
    np.testing.assert_allclose(
        [knocked[n] for n in sorted(knocked)], [without[n] for n in sorted(knocked)], atol=1e-6
    )
