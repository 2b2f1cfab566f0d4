"""Session store: round trips, reconciliation, malformed input, locking, threads."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from processing.core.errors import SessionError
from processing.store.session import SCHEMA_VERSION, Session

REPO = Path(__file__).resolve().parents[1]


def _target() -> dict:
    return {
        "layout": "pyramid13",
        "boards": [
            {"id": "top", "size_mm": [100.0, 100.0], "corners_px": None},
            {
                "id": "t30_0",
                "size_mm": [100.0, 100.0],
                "corners_px": [[0, 0], [9, 0], [9, 9], [0, 9]],
            },
        ],
        "spheres": [{"id": "s0", "diameter_mm": 57.2, "circle_px": [10.0, 20.0, 5.0]}],
        "gray_cards": [{"id": "g0", "reflectance": 0.18, "size_mm": [50, 50], "corners_px": None}],
    }


def _journal(path: Path) -> list[dict]:
    return [json.loads(x) for x in (path / "journal.jsonl").read_text().splitlines() if x]


def test_create_writes_the_documented_folder(tmp_path):
    s = Session.create(tmp_path / "s", camera="sim://", target=_target(), settings={"a": 1})
    s.close()
    root = tmp_path / "s"
    for sub in ("shots", "calibration", "derived", "export"):
        assert (root / sub).is_dir()
    m = json.loads((root / "session.json").read_text())
    assert m["schema_version"] == SCHEMA_VERSION == 1
    assert m["camera"] == "sim://" and m["settings"] == {"a": 1}
    assert m["target"] == _target()
    assert len(m["id"]) == 32 and m["created"].endswith("+00:00")
    assert (root / "journal.jsonl").read_bytes() == b""
    with pytest.raises(SessionError, match="already exists"):
        Session.create(root)


def test_shots_round_trip_through_reopen(tmp_path):
    root = tmp_path / "s"
    payloads = [os.urandom(1000 + 37 * k) for k in range(5)]
    with Session.create(root, camera="sim://") as s:
        shots = [
            s.add_shot(p, f"IMG_{k:04d}.JPG", camera_time=f"2026:01:01 00:00:0{k}", meta={"k": k})
            for k, p in enumerate(payloads)
        ]
        src = tmp_path / "outside.tif"
        src.write_bytes(b"TIFFDATA" * 100)
        from_path = s.add_shot(src, "outside.tif", source_id="card:/DCIM/1")
    assert [x.id for x in shots] == ["000000", "000001", "000002", "000003", "000004"]
    assert shots[3].filename == "000003_IMG_0003.JPG"
    assert shots[3].path == root / "shots" / "000003_IMG_0003.JPG"
    assert shots[3].path.read_bytes() == payloads[3]
    assert from_path.path.read_bytes() == src.read_bytes()

    with Session.open(root) as s2:
        assert s2.reconcile_report.clean, s2.reconcile_report
        got = s2.shots
        assert [x.id for x in got] == ["000000", "000001", "000002", "000003", "000004", "000005"]
        assert [x.meta for x in got[:5]] == [{"k": k} for k in range(5)]
        assert got[2].camera_time == "2026:01:01 00:00:02"
        assert got[1].sha256 == hashlib.sha256(payloads[1]).hexdigest()
        assert got[5].source_id == "card:/DCIM/1"
        assert not any(x.recovered or x.rejected or x.flags for x in got)
        assert s2.verify() == []
        nxt = s2.add_shot(b"more", "next.jpg")
        assert nxt.id == "000006"


def test_source_id_dedupes_a_second_delivery(tmp_path):
    with Session.create(tmp_path / "s") as s:
        a = s.add_shot(b"one", "a.jpg", source_id="ptp:17")
        b = s.add_shot(b"one", "a.jpg", source_id="ptp:17")
        assert a == b
        assert len(s.shots) == 1
        assert len(list((tmp_path / "s" / "shots").iterdir())) == 1
    with Session.open(tmp_path / "s") as s:
        assert s.add_shot(b"one", "a.jpg", source_id="ptp:17").id == a.id
        assert len(s.shots) == 1


def test_flags_rejections_marks_calibration_settings_replay(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        a = s.add_shot(b"A", "a.jpg")
        b = s.add_shot(b"B", "b.jpg")
        s.flag_shot(a.id, "misfire", "cards 40% below the session's power")
        s.reject_shot(b.id, "blurred")
        s.reject_shot(a.id, "operator")
        s.restore_shot(a.id)
        s.set_target(_target())
        s.set_calibration({"K": [[1000.0, 0, 500], [0, 1000.0, 400], [0, 0, 1]], "rms_px": 0.3})
        s.set_setting("texture_size", 512)
        s.set_setting("texture_size", 256)
        s.add_calibration_photo(b"CHECKER", "cb0.jpg")
        p = s.add_calibration_photo(b"CHECKER2", "cb0.jpg")
        assert p.name == "1_cb0.jpg"
        with pytest.raises(SessionError, match="no shot"):
            s.flag_shot("999999", "x", "y")
    events = [e["event"] for e in _journal(root)]
    assert events == [
        "shot_stored",
        "shot_stored",
        "shot_flagged",
        "shot_rejected",
        "shot_rejected",
        "shot_restored",
        "marks_edited",
        "calibration_set",
        "setting_set",
        "setting_set",
        "calibration_photo_stored",
        "calibration_photo_stored",
    ]
    with Session.open(root) as s:
        a2, b2 = s.shots
        assert a2.flags == {"misfire": "cards 40% below the session's power"}
        assert not a2.rejected and b2.rejected and b2.reject_reason == "blurred"
        assert s.target == _target()
        assert s.calibration["rms_px"] == 0.3
        assert s.settings == {"texture_size": 256}
        assert [x.name for x in s.calibration_photos] == ["cb0.jpg", "1_cb0.jpg"]
        # The snapshot agrees with the journal.
        m = json.loads((root / "session.json").read_text())
        assert m["settings"] == {"texture_size": 256} and m["target"] == _target()
        # The read-only view cannot be changed.
        with pytest.raises(TypeError):
            s.manifest["camera"] = "x"  # type: ignore[index]


def test_journal_wins_over_a_stale_snapshot(tmp_path):
    # A crash between the journal line and the session.json rewrite: the journal is the truth.
    root = tmp_path / "s"
    with Session.create(root, settings={"k": 1}) as s:
        stale = (root / "session.json").read_bytes()
        s.set_setting("k", 2)
    (root / "session.json").write_bytes(stale)
    with Session.open(root) as s:
        assert s.settings == {"k": 2}
    assert json.loads((root / "session.json").read_text())["settings"] == {"k": 2}


def test_file_without_journal_line_is_recovered_and_flagged(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.add_shot(b"first", "a.jpg")
    # A crash after the rename, before the journal line; and a file an operator copied in.
    (root / "shots" / "000001_b.jpg").write_bytes(b"second")
    (root / "shots" / "IMG_9.JPG").write_bytes(b"third")
    (root / "shots" / ".tmp-deadbeef").write_bytes(b"half a copy")
    with Session.open(root) as s:
        rep = s.reconcile_report
        assert sorted(x.filename for x in rep.recovered) == ["000001_b.jpg", "IMG_9.JPG"]
        assert rep.removed_temp == [".tmp-deadbeef"]
        shots = {x.filename: x for x in s.shots}
        assert shots["000001_b.jpg"].id == "000001" and shots["000001_b.jpg"].name == "b.jpg"
        assert shots["IMG_9.JPG"].id == "000002"
        for f in ("000001_b.jpg", "IMG_9.JPG"):
            assert shots[f].recovered and "recovered" in shots[f].flags
        assert not shots["000000_a.jpg"].recovered
        assert not (root / "shots" / ".tmp-deadbeef").exists()
        # Redelivering the same bytes with a source id adopts the recovered shot (no duplicate).
        again = s.add_shot(b"second", "b.jpg", source_id="card:b")
        assert again.id == "000001" and again.source_id == "card:b"
        assert len(s.shots) == 3
    with Session.open(root) as s:
        assert s.reconcile_report.clean  # recovered shots were journalled
        assert s.shot("000001").recovered and s.shot("000001").source_id == "card:b"
        assert len(s.shots) == 3


def test_journal_line_without_file_is_reported_missing(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        a = s.add_shot(b"A", "a.jpg")
        s.add_shot(b"B", "b.jpg")
    a.path.unlink()
    with Session.open(root) as s:
        assert [x.id for x in s.reconcile_report.missing] == ["000000"]
        assert [x.id for x in s.missing_shots] == ["000000"]
        assert [x.id for x in s.shots] == ["000001"]
        assert "1 shot file(s) missing" in s.reconcile_report.summary()
        # Ids are never reused, not even a missing one's.
        assert s.add_shot(b"C", "c.jpg").id == "000002"
    # The journal still holds the missing shot's line.
    assert sum(e.get("id") == "000000" for e in _journal(root)) == 1


def test_torn_last_line_is_tolerated_reported_and_cut(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.add_shot(b"A", "a.jpg")
    good = (root / "journal.jsonl").read_bytes()
    (root / "journal.jsonl").write_bytes(good + b'{"event":"shot_flagged","id":"0000')
    with Session.open(root, readonly=True) as s:
        assert s.reconcile_report.torn_tail and "incomplete" in s.reconcile_report.torn_tail
        assert len(s.shots) == 1
    with Session.open(root) as s:
        assert s.reconcile_report.torn_tail
        s.flag_shot("000000", "x", "y")
    assert (root / "journal.jsonl.torn").read_bytes() == b'{"event":"shot_flagged","id":"0000\n'
    assert (root / "journal.jsonl").read_bytes().startswith(good)
    with Session.open(root) as s:
        assert s.reconcile_report.clean
        assert s.shot("000000").flags == {"x": "y"}


def test_whole_last_line_without_newline_is_kept(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.add_shot(b"A", "a.jpg")
        s.flag_shot("000000", "f", "r")
    data = (root / "journal.jsonl").read_bytes()
    (root / "journal.jsonl").write_bytes(data[:-1])  # killed between the line and its newline
    with Session.open(root) as s:
        assert s.reconcile_report.torn_tail is None
        assert s.shot("000000").flags == {"f": "r"}
        s.flag_shot("000000", "g", "r2")
    with Session.open(root) as s:
        assert s.reconcile_report.clean and set(s.shot("000000").flags) == {"f", "g"}


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b'{"schema_version": 1, "id": "x", "created"', "not valid JSON"),
        (b"[1, 2]", "JSON object"),
        (b'{"schema_version": 2, "id": "x", "created": "t"}', "unknown schema_version 2"),
        (b'{"schema_version": "1", "id": "x", "created": "t"}', "schema_version must be"),
        (b'{"schema_version": 1, "id": 5, "created": "t"}', "id must be"),
        (b'{"schema_version": 1, "id": "x", "created": "t", "settings": []}', "settings"),
        (b'{"schema_version": 1, "id": "x", "created": "t", "target": {"boards": 3}}', "boards"),
        (b'{"schema_version": 1, "id": "x", "created": "t", "camera": NaN}', "not valid JSON"),
        (b"\xff\xfe garbage", "not valid JSON"),
    ],
)
def test_malformed_manifest_is_a_session_error_naming_the_file(tmp_path, content, match):
    root = tmp_path / "s"
    Session.create(root).close()
    (root / "session.json").write_bytes(content)
    with pytest.raises(SessionError, match=match) as err:
        Session.open(root)
    assert "session.json" in str(err.value) and err.value.path == root / "session.json"
    # Nothing was touched, and the lock was released: a fixed manifest opens again.
    assert (root / "session.json").read_bytes() == content


def test_no_session_here(tmp_path):
    with pytest.raises(SessionError, match="no session.json"):
        Session.open(tmp_path)
    with pytest.raises(SessionError, match="no such folder"):
        Session.open(tmp_path / "nope")


def test_bad_journal_lines_are_skipped_and_the_rest_stays_usable(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.add_shot(b"A", "a.jpg")
    (root / "shots" / "000009_x.jpg").write_bytes(b"escapee")
    bad = [
        {"event": "shot_stored", "id": "000005", "index": 5, "filename": "../x.jpg"},
        {"event": "shot_stored", "id": "000006", "index": 6, "filename": "/etc/passwd"},
        {"event": "shot_stored", "id": "000007", "index": 7, "filename": "a/b.jpg"},
        {"event": "shot_stored", "id": "000008", "index": "8", "filename": "000008_y.jpg"},
        {"event": "shot_flagged", "id": "000000", "flag": 3, "reason": "r"},
        {"event": "teleport"},
        [1, 2, 3],
    ]
    with open(root / "journal.jsonl", "a") as f:
        for b in bad:
            f.write(json.dumps(b) + "\n")
        f.write("{not json\n")
        f.write(json.dumps({"event": "shot_flagged", "id": "000000", "flag": "ok", "reason": "r"}))
        f.write("\n")
    with Session.open(root) as s:
        errs = s.reconcile_report.errors
        assert len(errs) == 8, errs
        assert all("journal.jsonl: line" in e for e in errs)
        assert "separator" in errs[0] and "separator" in errs[1] and "separator" in errs[2]
        assert "unknown event 'teleport'" in errs[5]
        assert [x.id for x in s.shots] == ["000000", "000009"]
        assert s.shot("000000").flags == {"ok": "r"}
        assert s.add_shot(b"B", "b.jpg").id == "000010"


@pytest.mark.parametrize(
    "target",
    [
        {"boards": [{"id": "top", "corners_px": [[0, 0]]}]},
        {"boards": [{"id": "a", "size_mm": [100, -1]}]},
        {"boards": [{"id": "a", "corners_px": [[0, 0], [1, 0], [1, 1], [0, 2e6]]}]},
        {"spheres": [{"id": "s", "diameter_mm": 50, "circle_px": [1, 2, 0]}]},
        {"gray_cards": [{"id": "g", "reflectance": 1.8}]},
        {"layout": 3},
    ],
)
def test_the_session_refuses_a_target_in_the_records_words(tmp_path, target):
    from processing.store.records import Target

    with pytest.raises(SessionError) as want:
        Target.read(target, partial=True)
    with Session.create(tmp_path / "s") as s, pytest.raises(SessionError) as got:
        s.set_target(target)
    assert str(got.value) == str(want.value)


def test_a_target_still_being_marked_is_stored_and_read_whole_by_processing(tmp_path):
    from processing.store.records import Target

    # no board size yet, and four clicks on one spot: stored as it is (nothing clicked is lost)
    target = {"boards": [{"id": "top", "corners_px": [[5, 5]] * 4}]}
    with Session.create(tmp_path / "s") as s:
        s.set_target(target)
    with Session.open(tmp_path / "s", readonly=True) as s:
        assert s.target == target
    with pytest.raises(SessionError, match=r"target\.boards\[0\]\.size_mm is missing"):
        Target.read(target)
    target["boards"][0]["size_mm"] = [100, 100]
    with pytest.raises(SessionError, match="enclose no area"):
        Target.read(target)


def test_bad_arguments_are_rejected(tmp_path):
    with Session.create(tmp_path / "s") as s:
        for name in ("../x.jpg", "a/b.jpg", "a\\b.jpg", "", ".hidden", "..", "x\x00y"):
            with pytest.raises(SessionError):
                s.add_shot(b"x", name)
        with pytest.raises(SessionError, match="not plain JSON"):
            s.add_shot(b"x", "x.jpg", meta={"a": object()})
        with pytest.raises(SessionError, match="not plain JSON"):
            s.set_setting("nan", float("nan"))
        with pytest.raises(SessionError, match="corners_px"):
            s.set_target({"boards": [{"id": "top", "corners_px": [[0, 0]]}]})
        with pytest.raises(SessionError, match="used twice"):
            s.set_target({"boards": [{"id": "a"}, {"id": "a"}]})
        with pytest.raises(SessionError, match="reflectance"):
            s.set_target({"gray_cards": [{"id": "g", "reflectance": 1.8}]})
        assert s.shots == [] and s.target is None
        assert list((tmp_path / "s" / "shots").iterdir()) == []


def test_readonly_and_closed_sessions_refuse_writes(tmp_path):
    root = tmp_path / "s"
    Session.create(root).close()
    with Session.open(root, readonly=True) as s:
        with pytest.raises(SessionError, match="read-only"):
            s.add_shot(b"x", "x.jpg")
    s = Session.open(root)
    s.close()
    with pytest.raises(SessionError, match="closed"):
        s.set_setting("a", 1)


def test_second_writer_in_another_process_gets_a_clear_error(tmp_path):
    root = tmp_path / "s"
    s = Session.create(root)
    code = (
        "import sys\n"
        "from processing.store.session import Session\n"
        "from processing.core.errors import SessionError\n"
        "try:\n"
        "    Session.open(sys.argv[1])\n"
        "except SessionError as e:\n"
        "    print(e); sys.exit(3)\n"
        "ro = Session.open(sys.argv[1], readonly=True)\n"
    )
    run = [sys.executable, "-c", code, str(root)]
    r = subprocess.run(run, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 3, r.stderr
    assert "open for writing by another process" in r.stdout
    assert f"pid {os.getpid()}" in r.stdout
    # In the same process too (flock is per open file): one writer at a time.
    with pytest.raises(SessionError, match="open for writing"):
        Session.open(root)
    # Read-only opens work beside the writer.
    with Session.open(root, readonly=True):
        pass
    s.close()
    r = subprocess.run(run, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_worker_thread_stores_while_another_reads(tmp_path):
    root = tmp_path / "s"
    s = Session.create(root)
    n = 60
    errors: list[BaseException] = []
    seen_counts: list[int] = []
    done = threading.Event()

    def writer() -> None:
        try:
            for k in range(n):
                s.add_shot(f"shot {k}".encode(), f"{k}.jpg", source_id=f"src{k}")
                if k % 3 == 0:  # duplicate deliveries from a second thread's point of view
                    s.add_shot(f"shot {k}".encode(), f"{k}.jpg", source_id=f"src{k}")
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)
        finally:
            done.set()

    def flagger() -> None:
        try:
            while not done.is_set():
                shots = s.shots
                seen_counts.append(len(shots))
                for shot in shots[-2:]:
                    s.flag_shot(shot.id, "seen", "by the reader")
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=writer), threading.Thread(target=flagger)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors
    assert seen_counts == sorted(seen_counts)  # the list only grows
    assert [x.id for x in s.shots] == [f"{k:06d}" for k in range(n)]
    s.close()
    with Session.open(root) as s2:
        assert s2.reconcile_report.clean
        assert [x.path.read_bytes() for x in s2.shots] == [f"shot {k}".encode() for k in range(n)]


def test_resolve_path_keeps_manifest_paths_inside_the_session(tmp_path):
    with Session.create(tmp_path / "s") as s:
        (s.derived_dir / "ref.jpg").write_bytes(b"x")
        assert s.resolve_path("derived/ref.jpg") == (s.derived_dir / "ref.jpg").resolve()
        for bad in ("../x.jpg", "shots/../../x", "/etc/passwd", ""):
            with pytest.raises(SessionError, match="absolute|escapes|bad"):
                s.resolve_path(bad)
        (s.path / "out").symlink_to(tmp_path)
        with pytest.raises(SessionError, match="escapes"):
            s.resolve_path("out/x")


def test_adopted_recovered_shot_gets_the_redelivered_metadata(tmp_path):
    root = tmp_path / "s"
    Session.create(root).close()
    (root / "shots" / "000000_a.jpg").write_bytes(b"payload")  # crash before the journal line
    with Session.open(root) as s:
        assert s.shots[0].meta == {}
        got = s.add_shot(b"payload", "a.jpg", camera_time=12.5, meta={"k": 0}, source_id="src0")
        assert got.id == "000000" and got.meta == {"k": 0} and got.camera_time == 12.5
    with Session.open(root) as s:
        shot = s.shot("000000")
        assert (shot.meta, shot.camera_time, shot.source_id) == ({"k": 0}, 12.5, "src0")
        assert shot.recovered and len(s.shots) == 1


def test_returned_shots_are_copies(tmp_path):
    with Session.create(tmp_path / "s") as s:
        shot = s.add_shot(b"x", "x.jpg", meta={"a": [1]})
        shot.meta["a"].append(2)
        shot.flags["fake"] = "not journalled"
        s.shots[0].flags["fake"] = "not journalled"
        assert s.shot(shot.id).meta == {"a": [1]} and s.shot(shot.id).flags == {}


def _session_with_id(root, session_id):
    """A new session whose session.json has been hand-edited to hold ``session_id``."""
    Session.create(root).close()
    m = json.loads((root / "session.json").read_text())
    m["id"] = session_id
    (root / "session.json").write_text(json.dumps(m))
    return root


@pytest.mark.parametrize(
    "bad_id",
    ["../../evil", "/abs/path/victim", "a/b", "a\\b", ".hidden", "..", "x\x00y", "tab\tid",
     "line\nbreak", "é", "x" * 129],
)  # fmt: skip
def test_a_session_id_that_is_not_a_plain_name_is_refused(tmp_path, bad_id):
    root = _session_with_id(tmp_path / "s", bad_id)
    before = (root / "session.json").read_bytes()
    for readonly in (True, False):
        with pytest.raises(SessionError, match="id") as err:
            Session.open(root, readonly=readonly)
        assert err.value.path == root / "session.json"
    assert (root / "session.json").read_bytes() == before


@pytest.mark.parametrize("good_id", ["0123456789abcdef0123456789abcdef", "knit-2026_01.v2", "x"])
def test_a_hand_edited_session_id_that_is_a_plain_name_opens(tmp_path, good_id):
    root = _session_with_id(tmp_path / "s", good_id)
    with Session.open(root) as s:
        assert s.id == good_id


@pytest.mark.parametrize("name", ["journal.jsonl", "session.json", ".lock"])
def test_a_session_file_that_is_a_symbolic_link_is_refused_and_never_written(tmp_path, name):
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.add_shot(b"A", "a.jpg")
    victim = tmp_path / "precious.txt"
    victim.write_bytes((root / name).read_bytes() if name != ".lock" else b"keep me")
    before = victim.read_bytes()
    (root / name).unlink()
    (root / name).symlink_to(victim)
    for readonly in (True, False) if name != ".lock" else (False,):
        with pytest.raises(SessionError, match="symbolic link") as err:
            Session.open(root, readonly=readonly)
        assert err.value.path == root / name
    assert victim.read_bytes() == before
    assert (root / name).is_symlink()


def test_a_journal_that_is_not_a_regular_file_is_refused(tmp_path):
    root = tmp_path / "s"
    Session.create(root).close()
    (root / "journal.jsonl").unlink()
    os.mkfifo(root / "journal.jsonl")  # opening it must neither block nor read from a writer
    with pytest.raises(SessionError, match="not a regular file") as err:
        Session.open(root)
    assert err.value.path == root / "journal.jsonl"


def test_a_torn_tail_is_never_set_aside_through_a_link(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.add_shot(b"A", "a.jpg")
    good = (root / "journal.jsonl").read_bytes()
    (root / "journal.jsonl").write_bytes(good + b'{"event":"shot_flag')
    victim = tmp_path / "precious.txt"
    victim.write_bytes(b"keep me")
    (root / "journal.jsonl.torn").symlink_to(victim)
    with pytest.raises(SessionError, match="symbolic link") as err:
        Session.open(root)
    assert err.value.path == root / "journal.jsonl.torn"
    assert victim.read_bytes() == b"keep me"


_GOOD_CALIBRATION = {
    "K": [[1000.0, 0, 500], [0, 1000.0, 400], [0, 0, 1]],
    "dist": [0.01, -0.02, 0, 0, 0],
    "image_size": [1000, 800],
    "rms_px": 0.3,
}


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("K", "abc", "calibration.K must be a 3x3"),
        ("K", [[0, 0, 0], [0, 0, 0], [0, 0, 1]], "fx, fy > 0"),
        ("K", [[1, 2], [3, 4]], "calibration.K must be a 3x3"),
        ("dist", [1e300] * 5, "calibration.dist"),
        ("image_size", [-5, 10], "calibration.image_size"),
        ("rms_px", -1, "calibration.rms_px"),
    ],
)
def test_an_invalid_calibration_in_the_journal_is_skipped_and_never_written(
    tmp_path, field, value, match
):
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.set_calibration(_GOOD_CALIBRATION)
    manifest = (root / "session.json").read_bytes()
    lines = (root / "journal.jsonl").read_text().splitlines()
    edited = []
    for line in lines:
        ev = json.loads(line)
        if ev["event"] == "calibration_set":
            ev["calibration"] = {**ev["calibration"], field: value}
        edited.append(json.dumps(ev))
    (root / "journal.jsonl").write_text("\n".join(edited) + "\n")
    for readonly in (False, True):
        with Session.open(root, readonly=readonly) as s:
            errors = s.reconcile_report.errors
            assert len(errors) == 1 and f"{root / 'journal.jsonl'}: line 1: " in errors[0], errors
            assert match in errors[0] and "skipped" in errors[0]
            assert s.calibration == _GOOD_CALIBRATION  # the last valid one is kept
    assert (root / "session.json").read_bytes() == manifest
    with Session.open(root) as s:  # a new calibration replaces it, as ever
        s.set_calibration({**_GOOD_CALIBRATION, "rms_px": 0.2})
    with Session.open(root) as s:
        assert s.calibration["rms_px"] == 0.2


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("K", "abc", "calibration.K must be a 3x3"),
        ("dist", [1e300] * 5, "calibration.dist"),
        ("image_size", [0, 10], "calibration.image_size"),
    ],
)
def test_an_invalid_calibration_in_session_json_is_refused_on_open(tmp_path, field, value, match):
    # session.json edited by hand: refused when the session is opened, naming the file and the
    # field, before anything reads the calibration; the file is left as it was
    root = tmp_path / "s"
    with Session.create(root) as s:
        s.set_calibration(_GOOD_CALIBRATION)
    (root / "journal.jsonl").write_bytes(b"")  # session.json alone holds the calibration
    m = json.loads((root / "session.json").read_text())
    m["calibration"] = {**m["calibration"], field: value}
    edited = json.dumps(m).encode()
    (root / "session.json").write_bytes(edited)
    for readonly in (False, True):
        with pytest.raises(SessionError, match=match) as err:
            Session.open(root, readonly=readonly)
        assert err.value.path == root / "session.json"
    assert (root / "session.json").read_bytes() == edited


def test_an_invalid_calibration_is_refused_before_it_is_journalled(tmp_path):
    root = tmp_path / "s"
    with Session.create(root) as s:
        with pytest.raises(SessionError, match="calibration.K"):
            s.set_calibration({**_GOOD_CALIBRATION, "K": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]})
        assert s.calibration is None
    assert (root / "journal.jsonl").read_bytes() == b""
