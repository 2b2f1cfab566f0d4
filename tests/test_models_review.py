import pytest

from app.models.review import ShotRow, _time_text


def test_shot_times_read_as_times_of_day_whatever_the_camera_gives():
    # a Unix time (the simulated camera), an EXIF string, an ISO stamp
    assert _time_text(86400 + 3661.7) == "1970-01-02 01:01:01+00:00"
    assert ShotRow(id="0", name="a", time=_time_text(3661.7)).cell("time") == "01:01:01"
    assert ShotRow(id="0", name="a", time=_time_text("2026:01:01 10:00:32")).cell("time") == (
        "10:00:32"
    )
    assert ShotRow(id="0", name="a", time=_time_text("2026-01-01T10:00:32")).cell("time") == (
        "10:00:32"
    )
    assert _time_text(None) == ""


def _session_with_slices(path, entries):
    import json

    import cv2
    import numpy as np

    from processing.formats.btf_io import encode_exr
    from processing.store.session import Session

    s = Session.create(path, camera="sim://")
    ok, jpg = cv2.imencode(".jpg", np.full((30, 40, 3), 100, np.uint8))
    s.add_shot(jpg.tobytes(), "IMG_0.JPG")
    folder = s.derived_dir / "slices"
    folder.mkdir(parents=True)
    (folder / "000000_top.exr").write_bytes(encode_exr(np.ones((8, 8, 3), np.float32)))
    (folder / "index.json").write_text(json.dumps({"slices": entries}))
    return s


GOOD_ENTRY = {"name": "000000_top", "shot_id": "000000", "board": "top", "theta_i": 30.0,
              "phi_i": 10.0, "theta_v": 0.0, "phi_v": 0.0, "mean_rgb": [0.5, 0.4, 0.3],
              "scale_rgb": [1.0, 1.0, 1.0]}  # fmt: skip


@pytest.mark.parametrize(
    ("slices", "problem"),
    [
        ("many", "slices must be a list, got str"),
        ([5], r"slices\[0\]: not an object"),
        ([{**GOOD_ENTRY, "theta_i": "high"}], r"slices\[0\]: theta_i must be a finite number"),
        ([GOOD_ENTRY, {**GOOD_ENTRY, "board": None}], r"slices\[1\]: board must be"),
        ([{**GOOD_ENTRY, "scale_rgb": [1, 2]}], r"slices\[0\]: scale_rgb must be 3"),
        ([{**GOOD_ENTRY, "mean_rgb": "grey"}], r"slices\[0\]: mean_rgb must be 3"),
        ([{**GOOD_ENTRY, "name": "../../session"}], r"slices\[0\]: name must be a slice"),
    ],
)
def test_a_damaged_slice_index_is_named_and_its_slices_left_out(tmp_path, slices, problem):
    """Entries the page cannot use are not shown half-read: the index is read as absent, the
    shot table, the average BRDF and the coverage still work, and the problem names the file."""
    import re

    from app.models.review import ReviewModel

    s = _session_with_slices(tmp_path / "s", slices)
    model = ReviewModel(s)
    assert model.slice_entries == [] and model.boards() == []
    assert len(model.rows()) == 1 and model.coverage() == {}
    assert model.average_brdf()["before"].shape == (0,)
    index = s.derived_dir / "slices" / "index.json"
    assert len(model.problems) == 1
    assert re.search(re.escape(str(index)) + ": " + problem, model.problems[0])
    assert "process the session again" in model.problems[0]
    s.close()


def test_damaged_lights_are_named_and_a_sound_index_is_read(tmp_path):
    from app.models.review import ReviewModel

    s = _session_with_slices(tmp_path / "s", [GOOD_ENTRY])
    (s.derived_dir / "lights.json").write_text('{"shots": [{"shot_id": 1}]')  # cut short
    model = ReviewModel(s)
    assert [e["name"] for e in model.slice_entries] == ["000000_top"]
    assert model.slice_image(model.slice_entries[0]).shape == (8, 8, 3)
    assert len(model.problems) == 1 and "lights.json" in model.problems[0]
    assert model.rows()[0].power is None
    (s.derived_dir / "lights.json").unlink()
    model.reload()  # not processed is not damaged
    assert model.problems == []
    s.close()
