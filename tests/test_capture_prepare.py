"""The capture page of a reopened session: every shot so far measured again, as it came."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.models.app_state import CaptureModel, Events
from processing.acquire.pipeline import calibrate
from processing.store.session import Session
from processing.synth.simulate import simulate_session


@pytest.fixture(scope="module")
def captured(tmp_path_factory) -> Path:
    root = simulate_session(
        tmp_path_factory.mktemp("capture") / "s", "knit", shots=8, size=64, seed=3,
        calibration_photos=8,
    )  # fmt: skip
    with Session.open(root) as s:
        calibrate(s)
    return Path(root)


def _prepared(root: Path, threads: int, monkeypatch) -> dict:
    monkeypatch.setattr("app.models.app_state.MEASURE_THREADS", threads)
    with Session.open(root, readonly=True) as s:
        model = CaptureModel(Events())
        model.bind(s, None)
        assert model.prepare() == []
        return model.results


def _in_turn(root: Path) -> list[dict]:
    # what the live capture computes, one shot after the other as they come
    with Session.open(root, readonly=True) as s:
        model = CaptureModel(Events())
        model.bind(s, None)
        model.prepare()  # the spheres and boards (its own estimates are not used below)
        model.reference.brightness.clear()
        model.reference.sharpness.clear()
        return [model.estimate(Path(shot.path)) for shot in s.shots]


def test_a_reopened_session_is_measured_side_by_side_as_in_turn(captured, monkeypatch):
    expected = _in_turn(captured)
    assert sum("flash_mm" in e for e in expected) >= 6  # the flash located on most shots
    for threads in (1, 4):
        results = _prepared(captured, threads, monkeypatch)
        got = [results[shot_id] for shot_id in sorted(results)]
        assert len(got) == len(expected)
        for res, est in zip(got, expected, strict=True):
            assert res.flash_mm == est.get("flash_mm")
            assert res.highlights == [tuple(h) for h in est["highlights"]]
            assert res.cards == est["cards"]


def test_an_unreadable_photo_leaves_the_others_measured(captured, tmp_path, monkeypatch):
    import shutil

    root = tmp_path / "s"
    shutil.copytree(captured, root)
    with Session.open(root, readonly=True) as s:
        shots = list(s.shots)
    Path(shots[2].path).write_bytes(b"not a photo")
    results = _prepared(root, 4, monkeypatch)
    assert set(results) == {shot.id for shot in shots}  # the shot is kept, listed
    assert results[shots[2].id].flash_mm is None and results[shots[2].id].highlights == []
    located = [shot.id for shot in shots if results[shot.id].flash_mm is not None]
    assert len(located) >= 5
