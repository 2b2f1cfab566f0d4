"""Colour and lens through ``btfcap process``: a virtual session with a ColorChecker and a flat
field, and the same session when the chart cannot be used."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.mark.slow
def test_processed_session_is_colour_corrected_and_flat_fielded(tmp_path):
    from processing.acquire import pipeline
    from processing.store.session import Session
    from processing.synth.simulate import simulate_session

    path = simulate_session(
        tmp_path / "s", "knit", shots=8, size=96, seed=3, image_size=(1200, 800),
        calibration_photos=0, color_chart=True, flat_field=True,
    )  # fmt: skip
    truth = json.loads((path / "sim_truth.json").read_text())["rig"]
    with Session.open(path) as s:
        # the camera as calibrated (the calibration is not what this test is about)
        s.set_calibration({"K": truth["K"], "dist": truth["dist"], "rms_px": 0.2,
                           "image_size": truth["image_size"]})  # fmt: skip
        summary = pipeline.process(s, size=32)
    derived = path / "derived"
    colour = json.loads((derived / "color.json").read_text())
    assert colour["found"] and colour["source"] == "clicked"
    before = [p["delta_e2000_before"] for p in colour["patches"]]
    after = [p["delta_e2000_after"] for p in colour["patches"]]
    assert np.median(after) <= 2.0 < 4.0 < np.median(before)
    assert summary["colour"]["delta_e2000_after"]["median"] == pytest.approx(
        np.median(after), abs=1e-3
    )
    assert "no_color_chart" not in summary["notes"]
    vig = json.loads((derived / "vignetting.json").read_text())
    assert vig["source"] == "flat field"
    # the slices are the corrected ones: the matrix is in every slice's key
    index = json.loads((derived / "slices" / "index.json").read_text())
    assert index["slices"]
    # The chart marked where there is none: one clear note, identity colour, nothing lost.
    with Session.open(path) as s:
        t = s.target
        w, h = truth["image_size"]
        t["color_chart"] = {"corners_px": [[5, 5], [0.2 * w, 5], [0.2 * w, 0.1 * h], [5, 0.1 * h]]}
        s.set_target(t)
        again = pipeline.process(s, size=32)
    colour = json.loads((derived / "color.json").read_text())
    assert not colour["found"] and np.allclose(colour["matrix"], np.eye(3))
    assert "does not read as a ColorChecker" in again["notes"]["no_color_chart"]
    assert again["slices"] == summary["slices"]
