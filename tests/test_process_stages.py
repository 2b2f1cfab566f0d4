"""``process`` as named stages: each runs again alone from the stored files of those before it."""

from __future__ import annotations

import hashlib
import shutil

import numpy as np
import pytest

import processing
from processing.acquire import pipeline
from processing.core.errors import SessionError
from processing.store.session import Session

SIZE = 32
# the tests share a processed session: one xdist worker builds it (pyproject.toml: loadgroup)
pytestmark = pytest.mark.xdist_group("process-stages-session")
# What each stage writes in derived/ (docs/design.md, the command line): a folder or a file.
WRITES = {
    "geometry": ("geometry.json", "vignetting.json"),
    "lights": ("shots/", "registration.json", "spheres.json", "lights.json", "qa.json"),
    "colour": ("color.json",),
    "maps": ("maps/",),
    "slices": ("slices/",),
    "statistics": ("stats/", "measured.npz"),
}


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    from processing.synth.simulate import simulate_session

    root = tmp_path_factory.mktemp("stages")
    path = simulate_session(root / "s", "knit", shots=6, size=SIZE, seed=5, workers=1)
    with Session.open(path) as s:
        pipeline.calibrate(s)
        pipeline.process(s, size=SIZE, workers=1)
    return path


def _snapshot(folder):
    return {
        p.relative_to(folder).as_posix(): (
            hashlib.sha256(p.read_bytes()).hexdigest(),
            p.stat().st_mtime_ns,
        )
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_stage_names_are_the_pipelines_and_the_commands():
    from app.commands.process import STAGE_NAMES
    from app.models.process import PROCESS_SUBSTAGES, stage_of

    assert pipeline.STAGES == ("geometry", "lights", "colour", "maps", "slices", "statistics")
    assert STAGE_NAMES == pipeline.STAGES
    assert set(WRITES) == set(pipeline.STAGES)
    # the Process page draws every stage's progress on its "process" bar
    assert PROCESS_SUBSTAGES == pipeline.STAGES
    assert {stage_of(name) for name in pipeline.STAGES} == {"process"}


@pytest.mark.parametrize("stage", list(WRITES))
def test_a_stage_alone_rewrites_only_its_files_with_the_same_bytes(processed, tmp_path, stage):
    copy = tmp_path / "copy"
    shutil.copytree(processed, copy)
    before = _snapshot(copy / "derived")
    mine = {k for k in before if k.startswith(WRITES[stage])}
    assert mine  # the full run wrote this stage's files
    with Session.open(copy) as s:
        summary = processing.process(s, size=SIZE, workers=1, stages=[stage])
    after = _snapshot(copy / "derived")
    assert sorted(after) == sorted(before)
    assert [k for k in before if after[k][0] != before[k][0]] == []  # identical content
    rewritten = {k for k in before if after[k][1] != before[k][1]}
    assert rewritten == mine  # every file of the stage written again, no other touched
    assert summary["slices"] == len([k for k in before if k.endswith(".exr")])


def test_forced_statistics_are_computed_again_not_read_back(processed, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(processed, copy)
    stats = sorted((copy / "derived" / "stats").glob("*.npz"))[0]
    good = stats.read_bytes()
    with np.load(stats, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    # the stored statistics spoiled behind a valid key: a plain run trusts them...
    arrays = {
        k: (v * np.float32(1.01) if v.dtype.kind == "f" and k != "__key__" else v)
        for k, v in arrays.items()
    }
    np.savez(stats, **arrays)
    spoiled = stats.read_bytes()
    with Session.open(copy) as s:
        pipeline.process(s, size=SIZE, workers=1)
        assert stats.read_bytes() == spoiled
        # ...the stage run alone analyses every slice again
        pipeline.process(s, size=SIZE, workers=1, stages="statistics")
    assert stats.read_bytes() == good


def test_a_missing_earlier_stage_is_named_in_one_line(processed, tmp_path, capsys):
    from app.cli import main

    copy = tmp_path / "copy"
    shutil.copytree(processed, copy)
    (copy / "derived" / "lights.json").unlink()
    before = _snapshot(copy / "derived")
    assert main(["process", str(copy), "--size", str(SIZE), "--stage", "slices"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert "stage lights" in err and f"btfcap process {copy} --stage lights" in err
    assert _snapshot(copy / "derived") == before  # nothing written
    # the statistics read the slices, which read the lights: the first missing one is named
    with Session.open(copy) as s, pytest.raises(SessionError, match="stage lights"):
        pipeline.process(s, size=SIZE, workers=1, stages=["statistics"])
    # maps read only the geometry: they run
    with Session.open(copy) as s:
        pipeline.process(s, size=SIZE, workers=1, stages=["maps"])


def test_an_out_of_date_earlier_stage_is_named(processed, tmp_path, capsys):
    from app.cli import main

    copy = tmp_path / "copy"
    shutil.copytree(processed, copy)
    with Session.open(copy) as s:
        s.set_setting("vignetting_strength", 0.1)  # the geometry's inputs changed
    assert main(["process", str(copy), "--size", str(SIZE), "--stage", "lights"]) == 1
    err = capsys.readouterr().err
    assert "stage geometry is missing or out of date" in err
    # another slice size: the maps (keyed by it) must be made first, the geometry is current
    with Session.open(copy) as s:
        s.set_setting("vignetting_strength", 0.0)
    assert main(["process", str(copy), "--size", str(2 * SIZE), "--stage", "slices"]) == 1
    assert "--stage maps' first" in capsys.readouterr().err
    # both stages asked for, in any order, run in the pipeline's order: maps, then slices
    assert main(["process", str(copy), "--size", "16", "--stage", "slices", "--stage", "maps"]) == 0
    idx = (copy / "derived" / "slices" / "index.json").read_text()
    assert '"size": 16' in idx


def test_unknown_stage_is_refused():
    with pytest.raises(ValueError, match="stages must be among.*got lighting"):
        pipeline.process(object(), stages=["lighting"])  # before the session is read
    with pytest.raises(ValueError, match="got none"):
        pipeline.process(object(), stages=[])
