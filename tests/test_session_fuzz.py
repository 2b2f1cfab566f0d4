"""Fuzzed manifests and journals: Session.open opens or raises SessionError, nothing else."""

from __future__ import annotations

import atexit
import json
import shutil
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from processing.core.errors import SessionError
from processing.store.journal import EVENTS
from processing.store.records import Calibration
from processing.store.session import Session

_JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)
_KEYS = st.sampled_from(
    ["schema_version", "id", "created", "camera", "target", "calibration", "settings", "software"]
)
_EVENT_KEYS = st.sampled_from(
    [
        "event",
        "id",
        "index",
        "filename",
        "name",
        "meta",
        "source_id",
        "sha256",
        "size",
        "recovered",
        "flag",
        "reason",
        "target",
        "calibration",
        "key",
        "value",
        "camera_time",
        "stored_at",
    ]
)
_EVENTS = st.sampled_from([*EVENTS, "bogus"])  # every event the journal knows, and one it does not


def _template() -> tuple[Path, bytes, bytes]:
    """A real session with two shots, a flag, marks and calibration: the seed to mutate."""
    root = Path(tempfile.mkdtemp(prefix="btfcap-fuzz-")) / "s"
    with Session.create(root, camera="sim://") as s:
        s.add_shot(b"A" * 10, "a.jpg", source_id="x")
        s.add_shot(b"B" * 10, "b.jpg")
        s.flag_shot("000000", "misfire", "r")
        s.set_target({"layout": "pyramid13", "boards": [{"id": "top", "corners_px": None}]})
        s.set_calibration({"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]})
    return root, (root / "session.json").read_bytes(), (root / "journal.jsonl").read_bytes()


_ROOT, _MANIFEST, _JOURNAL = _template()
atexit.register(shutil.rmtree, _ROOT.parent, True)


def _open_with(manifest: bytes, journal: bytes, readonly: bool) -> None:
    work = Path(tempfile.mkdtemp(prefix="btfcap-fuzz-"))
    try:
        root = work / "s"
        shutil.copytree(_ROOT, root)
        (root / "session.json").write_bytes(manifest)
        (root / "journal.jsonl").write_bytes(journal)
        try:
            s = Session.open(root, readonly=readonly)
        except SessionError as exc:
            assert exc.path is not None and exc.path.name in ("session.json", "journal.jsonl")
            return
        with s:
            _ = (s.shots, s.target, s.calibration, s.settings, s.manifest, s.reconcile_report)
            if not readonly:
                # Still usable: a new shot goes in and survives a reopen.
                shot = s.add_shot(b"new", "new.jpg")
        if not readonly:
            with Session.open(root) as s2:
                assert shot.id in {x.id for x in s2.shots}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _mutate_manifest(m: dict, key: str, value: object) -> bytes:
    m = dict(m)
    m[key] = value
    return json.dumps(m).encode()


_FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_FAST
@given(data=st.binary(max_size=300), cut=st.integers(min_value=0, max_value=2000))
def test_random_or_truncated_manifest_bytes(data, cut):
    _open_with(data, _JOURNAL, readonly=False)
    _open_with(_MANIFEST[:cut], _JOURNAL, readonly=True)


@_FAST
@given(key=_KEYS, value=_JSON)
def test_manifest_with_wrong_types(key, value):
    manifest = _mutate_manifest(json.loads(_MANIFEST), key, value)
    _open_with(manifest, _JOURNAL, readonly=False)


@_FAST
@given(data=st.binary(max_size=400), cut=st.integers(min_value=0, max_value=3000))
def test_random_or_truncated_journal_bytes(data, cut):
    _open_with(_MANIFEST, data, readonly=False)
    _open_with(_MANIFEST, _JOURNAL[:cut] + data[:20], readonly=False)


@_FAST
@given(
    lines=st.lists(st.tuples(_EVENTS, st.dictionaries(_EVENT_KEYS, _JSON, max_size=5)), max_size=6),
    readonly=st.booleans(),
)
def test_journal_events_with_wrong_types(lines, readonly):
    extra = b"".join(json.dumps({**fields, "event": ev}).encode() + b"\n" for ev, fields in lines)
    _open_with(_MANIFEST, _JOURNAL + extra, readonly=readonly)


@_FAST
@given(
    filename=st.sampled_from(["../x", "/abs/x", "a/b", "..", ".", "", "a\\b", "ok.jpg"])
    | st.text(max_size=10),
    index=st.integers(min_value=-2, max_value=10**8),
)
def test_journal_paths_that_escape_the_folder(filename, index):
    line = {"event": "shot_stored", "id": f"{index:06d}", "index": index, "filename": filename}
    _open_with(_MANIFEST, _JOURNAL + json.dumps(line).encode() + b"\n", readonly=False)


def test_deeply_nested_json_is_a_session_error_not_a_recursion_error():
    deep = b"[" * 100_000 + b"]" * 100_000
    _open_with(deep, _JOURNAL, readonly=False)
    _open_with(_MANIFEST, _JOURNAL + deep + b"\n", readonly=False)
    text = (
        _MANIFEST.decode().rstrip()[:-1] + ', "extra": ' + '{"a": ' * 5000 + "{}" + "}" * 5000 + "}"
    )
    _open_with(text.encode(), _JOURNAL, readonly=True)


_CALIBRATIONS = st.fixed_dictionaries(
    {},
    optional={
        "K": st.just([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
        | st.lists(st.lists(st.floats(-10, 10), max_size=4), max_size=4)
        | _JSON,
        "dist": st.lists(st.floats(-1e7, 1e7), min_size=3, max_size=6) | _JSON,
        "image_size": st.lists(st.integers(-5, 10**7), min_size=2, max_size=2) | _JSON,
        "rms_px": st.floats(-1, 10) | _JSON,
    },
)


_COMPLETE = {"K": [[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]], "dist": [0.0] * 5,
             "image_size": [640, 480]}  # fmt: skip


@_FAST
@given(calibration=_CALIBRATIONS)
def test_a_journalled_calibration_reaches_session_json_only_when_valid(calibration):
    """Opening for writing replays a calibration_set line into session.json only when every
    field it has is one processing reads; otherwise the line is reported (naming journal.jsonl
    and its line) and session.json keeps its bytes."""
    work = Path(tempfile.mkdtemp(prefix="btfcap-fuzz-"))
    try:
        root = work / "s"
        shutil.copytree(_ROOT, root)
        line = json.dumps({"event": "calibration_set", "calibration": calibration})
        (root / "journal.jsonl").write_bytes(_JOURNAL + line.encode() + b"\n")
        lineno = _JOURNAL.count(b"\n") + 1
        with Session.open(root) as s:
            errors = s.reconcile_report.errors
        manifest = (root / "session.json").read_bytes()
        try:
            Calibration.read({**_COMPLETE, **calibration})
            valid = True
        except SessionError:
            valid = False
        if valid:
            assert not errors, errors
            assert json.loads(manifest)["calibration"] == calibration
        else:
            assert len(errors) == 1, errors
            assert f"journal.jsonl: line {lineno}: calibration_set: calibration" in errors[0]
            assert manifest == _MANIFEST
    finally:
        shutil.rmtree(work, ignore_errors=True)
