"""``process`` in worker processes: what it stores does not depend on how many there are."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from processing.acquire import pipeline
from processing.formats.btf_io import decode_exr
from processing.store.session import Session
from tests._threads import user_threads

pytestmark = pytest.mark.timeout(600)


def _files(folder):
    return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_derived_byte_identical_for_one_and_two_workers(tmp_path):
    from processing.synth.simulate import simulate_session

    src = simulate_session(tmp_path / "src", "knit", shots=8, size=96, seed=5, workers=1)
    with Session.open(src) as s:
        pipeline.calibrate(s)
    paths = {}
    for n in (1, 2):
        paths[n] = tmp_path / f"w{n}"
        shutil.copytree(src, paths[n])
        # one worker computes in this process, with the thread pools a user's process has
        with Session.open(paths[n]) as s, user_threads():
            summary = pipeline.process(s, size=32, workers=n)
        assert summary["slices"] >= 8 * 5  # the top and the 30° boards of 8 shots at least
    one, two = _files(paths[1] / "derived"), _files(paths[2] / "derived")
    assert sorted(one) == sorted(two)
    assert len([k for k in one if k.startswith("maps/") and k.endswith(".npz")]) == 13
    differ = [k for k in one if one[k].read_bytes() != two[k].read_bytes()]
    assert differ == []
    # a second run finds every shot, map, slice and statistics up to date: none is written again
    per_item = ("shots/", "maps/", "slices/", "stats/")
    stamps = {
        k: p.stat().st_mtime_ns
        for k, p in two.items()
        if k.startswith(per_item) and not k.endswith("index.json")
    }
    with Session.open(paths[2]) as s:
        pipeline.process(s, size=32, workers=2)
    again = _files(paths[2] / "derived")
    rewritten = [k for k in stamps if again[k].stat().st_mtime_ns != stamps[k]]
    assert rewritten == []
    assert all(again[k].read_bytes() == one[k].read_bytes() for k in one)
    # measured.npz holds the top view's images; the others' are their slices times scale_rgb
    index = json.loads((paths[1] / "derived" / "slices" / "index.json").read_text())["slices"]
    with Session.open(paths[1], readonly=True) as s:
        every = pipeline.load_measured(s)
        stored = pipeline.load_measured(s, images="stored")
    top = every.top_view_id()
    assert top == "top"
    assert [x.image is not None for x in stored] == [x.view_id == top for x in stored]
    for x, e in zip(every, index, strict=True):
        exr = paths[1] / "derived" / "slices" / f"{e['name']}.exr"
        want = decode_exr(exr.read_bytes(), exr) * np.asarray(e["scale_rgb"], np.float32)
        np.testing.assert_array_equal(x.image, want)
