"""The Process page's model (Qt-free) on a processed, reconstructed session whose derived files
were damaged since: each is named, none escapes as an internal error, and a reconstruction with
slices missing or cut short is not taken for a complete one."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest

from app.models.process import ProcessModel, changed_slices
from processing.btf.measured import save_measured
from processing.core.errors import InputError
from processing.store.session import Session
from tests.test_stats_btf import measured_set


@pytest.fixture(scope="module")
def reconstructed(tmp_path_factory):
    path = tmp_path_factory.mktemp("process") / "s"
    s = Session.create(path, camera="sim://")
    save_measured(measured_set("knit"), s.derived_dir / "measured.npz")
    assert [r.status for r in ProcessModel(s, "paper13").run(("reconstruct",))] == ["done"]
    s.close()
    return path


@pytest.fixture
def session(reconstructed, tmp_path):
    shutil.copytree(reconstructed, tmp_path / "s")
    s = Session.open(tmp_path / "s")
    yield s
    s.close()


def test_a_damaged_measured_file_is_named_and_the_process_stage_is_to_do(session):
    path = session.derived_dir / "measured.npz"
    model = ProcessModel(session)
    assert model.processed_size() == 16 and model.state()["process"] == "done"
    for damage in (path.read_bytes()[:1000], b"not a measured file"):
        path.write_bytes(damage)  # cut short, then replaced: no zip directory either way
        with pytest.raises(InputError, match=r"measured\.npz: cannot be read .*process stage"):
            model.processed_size()
        assert model.state()["process"] == "to do"
    path.unlink()
    assert model.processed_size() is None and model.state()["process"] == "to do"


@pytest.mark.parametrize("meta", ["[1, 2]", '{"complete": true, "size": 16, "pairs": 5}', "{"])
def test_a_btf_json_of_another_shape_is_not_trusted(session, meta):
    (session.derived_dir / "btf" / "btf.json").write_text(meta)
    model = ProcessModel(session, "paper13")
    assert model.state()["reconstruct"] == "partial"  # the slices journalled are resumed
    res = model.run(("reconstruct",))
    assert [(r.status, r.message) for r in res] == [
        ("done", f"169 slices in {session.derived_dir / 'btf'}")
    ]
    assert json.loads((session.derived_dir / "btf" / "btf.json").read_text())["complete"]


def test_slices_missing_or_cut_short_since_are_computed_again(session):
    btf = session.derived_dir / "btf"
    slices = sorted(btf.glob("*.exr"))
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in slices[:2]}
    model = ProcessModel(session, "paper13")
    assert changed_slices(btf) == [] and model.state()["reconstruct"] == "done"
    slices[0].write_bytes(slices[0].read_bytes()[:100])
    slices[1].unlink()
    assert sorted(changed_slices(btf)) == sorted(before)
    assert model.state()["reconstruct"] == "partial"
    log: list[str] = []
    res = model.run(("reconstruct",), log=log.append)
    assert [r.status for r in res] == ["done"]
    assert any("2 slices missing or cut short since" in line for line in log), log
    after = {name: hashlib.sha256((btf / name).read_bytes()).hexdigest() for name in before}
    assert after == before  # the same job made them again, byte for byte
    assert changed_slices(btf) == [] and model.state()["reconstruct"] == "done"


def test_a_reconstruction_of_a_measured_set_processed_again_since_is_made_again(session):
    # the shots processed again (here: another material's set in measured.npz): the complete
    # BTF in derived/btf is no longer this set's, so it is reconstructed, not skipped
    btf = session.derived_dir / "btf"
    model = ProcessModel(session, "paper13")
    assert [r.status for r in model.run(("reconstruct",))] == ["skipped"]  # still this set's
    before = {p.name: p.read_bytes() for p in btf.glob("*.exr")}
    save_measured(measured_set("corduroy"), session.derived_dir / "measured.npz")
    log: list[str] = []
    res = model.run(("reconstruct",), log=log.append)
    assert [(r.status, r.message) for r in res] == [("done", f"169 slices in {btf}")]
    assert any("made from another measured set" in line for line in log), log
    after = {p.name: p.read_bytes() for p in btf.glob("*.exr")}
    assert after.keys() == before.keys() and all(after[k] != before[k] for k in before)
    assert [r.status for r in model.run(("reconstruct",))] == ["skipped"]
