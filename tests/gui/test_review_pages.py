"""The session pages (Review, Process, Preview, Export) on a processed session, offscreen; waits on
signals, never on sleeps."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PySide6.QtCore import QPointF, Qt

from app.models.app_state import AppState
from processing.btf.measured import save_measured
from processing.formats.btf_io import encode_exr, open_btf
from processing.store.session import Session

pytestmark = pytest.mark.gui


@functools.lru_cache(maxsize=1)
def _measured():
    from tests.test_stats_btf import measured_set

    return measured_set("knit")


def _processed_session(path: Path):
    """A session with what 'btfcap process' leaves in derived/ (measured.npz, slices/index.json
    and the slice files, lights.json, qa.json), built from a virtual material."""
    measured = _measured()
    s = Session.create(path, camera="sim://")
    rng = np.random.default_rng(0)
    n_shots = 1 + max(int(m.shot_id) for m in measured)
    for k in range(n_shots):
        img = (rng.random((60, 90, 3)) * 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", img)
        s.add_shot(buf.tobytes(), f"IMG_{k:04d}.JPG")
    s.flag_shot("000003", "overexposed", "9% of the pixels clip")
    derived = Path(s.derived_dir)
    save_measured(measured, derived / "measured.npz")
    entries = []
    (derived / "slices").mkdir(parents=True)
    for j, m in enumerate(measured):
        name = f"{m.shot_id}_{m.view_id}"
        (derived / "slices" / f"{name}.exr").write_bytes(encode_exr(m.image))
        mean = m.image.reshape(-1, 3).mean(0)
        entries.append({"name": name, "shot_id": m.shot_id, "board": m.view_id,
                        "theta_i": m.theta_i, "phi_i": m.phi_i, "theta_v": m.theta_v,
                        "phi_v": m.phi_v, "mean_rgb": mean.tolist(),
                        "scale_rgb": [1.0 + 0.01 * (j % 5)] * 3})  # fmt: skip
    (derived / "slices" / "index.json").write_text(json.dumps({"slices": entries}))
    (derived / "lights.json").write_text(
        json.dumps(
            {"shots": [{"shot_id": f"{k:06d}", "power": 1000.0 + k} for k in range(n_shots)]}
        )
    )
    (derived / "qa.json").write_text(json.dumps({"000005": {"card_shadowed": "g1 in shadow"}}))
    return s, measured


@pytest.fixture
def make_page(no_leaks, qtbot, tmp_path):
    """``make_page(PageClass)`` → the page, shown, over an AppState holding a processed session."""
    from app.gui.workers import wait_all

    state = AppState()
    session, measured = _processed_session(tmp_path / "sess")
    state._bind(session)
    state.measured = measured
    pages = []

    def make(cls):
        page = cls(state)
        page.resize(1300, 850)
        page.show()
        qtbot.waitExposed(page)
        pages.append(page)
        return page

    make.state = state
    yield make
    wait_all(60000)
    for p in pages:
        p.close()
        p.deleteLater()
    state.close_session()


def test_review_sorts_filters_rejects_and_restores(make_page, qtbot):
    from app.gui.pages.review import ReviewPage

    page = make_page(ReviewPage)
    session = make_page.state.session
    n = len(session.shots)
    assert page.table.rowCount() == n
    flags_col = 6
    page.table.horizontalHeader().sectionClicked.emit(flags_col)
    first = [page.table.item(i, 0).text() for i in range(2)]
    assert set(first) == {"000003", "000005"}  # flagged shots sort first (journal and QA flags)
    assert page.table.item(0, 5).text() != ""  # power from lights.json
    page.filter_box.setCurrentText("flagged")
    assert page.table.rowCount() == 2
    page.filter_box.setCurrentText("all")
    page.search_box.setText("IMG_0007")
    assert page.table.rowCount() == 1
    page.search_box.setText("")
    # photo with overlays
    with qtbot.waitSignal(page.photo_shown, timeout=20000) as sig:
        page.select("000007")
    assert sig.args == ["000007"] and page.photo.image is not None
    # reject, then restore
    page.reject_selected()
    assert session.shot("000007").rejected
    assert (
        "rejected"
        in page.table.item(
            [page.table.item(i, 0).text() for i in range(n)].index("000007"), flags_col
        ).text()
    )
    page.filter_box.setCurrentText("rejected")
    assert page.table.rowCount() == 1
    page.select("000007")
    page.restore_selected()
    assert not session.shot("000007").rejected
    assert page.table.rowCount() == 0  # no rejected shot left


def test_review_slice_browser_brdf_and_coverage(make_page, qtbot):
    from app.gui.pages.review import ReviewPage

    page = make_page(ReviewPage)
    measured = make_page.state.measured
    views = measured.views()
    assert page.board_box.count() == len(views)
    page.board_box.setCurrentText("v30-90")
    assert page.slice_list.count() == len(views["v30-90"])
    with qtbot.waitSignal(page.slice_shown, timeout=20000):
        page.slice_list.setCurrentRow(2)
    assert "ω_i" in page.slice_label.text() and "v30-90" in page.slice_label.text()
    assert page.brdf_light.point_count == 2 * len(measured)
    assert page.coverage_grid.count() == len(views)


def test_review_names_a_damaged_slice_index_and_keeps_the_shot_table(make_page, qtbot):
    from app.gui.pages.review import ReviewPage

    session = make_page.state.session
    index = Path(session.derived_dir) / "slices" / "index.json"
    entries = json.loads(index.read_text())["slices"]
    entries[4]["theta_i"] = "high"
    index.write_text(json.dumps({"slices": entries}))
    page = make_page(ReviewPage)
    assert page.table.rowCount() == len(session.shots)
    assert page.board_box.count() == 0 and page.slice_list.count() == 0
    assert page.banner.kind == "warn"
    assert f"{index}: slices[4]: theta_i must be a finite number" in page.banner.text()
    index.write_text(json.dumps({"slices": [{**entries[4], "theta_i": 30.0}]}))
    page.refresh()  # processed again: the warning goes
    assert page.banner.isHidden() and page.board_box.count() == 1


def test_process_page_names_a_damaged_measured_file(make_page, qtbot):
    from app.gui.pages.process import ProcessPage

    path = Path(make_page.state.session.derived_dir) / "measured.npz"
    path.write_bytes(path.read_bytes()[:4096])  # cut short: no zip directory
    page = make_page(ProcessPage)
    assert page.status["process"].text() == "to do"
    assert page.banner.kind == "warn"
    assert f"{path}: cannot be read" in page.banner.text()


def test_process_runs_cancels_and_resumes_the_reconstruction(make_page, qtbot):
    from app.gui.pages.process import ProcessPage

    page = make_page(ProcessPage)
    session = make_page.state.session
    assert page.status["process"].text() == "done"  # measured.npz is there
    assert page.status["reconstruct"].text() == "to do"
    page.sampling_box.setCurrentText("paper13")
    page.checks["calibrate"].setChecked(False)
    page.checks["process"].setChecked(False)
    page.recalibrate.setChecked(False)

    # cancel as soon as the first slices are written
    def cancel_early(p):
        if p.stage == "reconstruct" and p.done >= 3:
            page.cancel()

    with qtbot.waitSignal(page.finished, timeout=60000) as sig:
        page.run()
        assert page.running and not page.run_button.isEnabled()
        page.worker.progress.connect(cancel_early)
    assert [r.status for r in sig.args[0]] == ["cancelled"]
    # the resumable job of btfcap reconstruct: what was written is journalled, no btf.json yet
    folder = Path(session.derived_dir) / "btf"
    journal = (folder / "job.jsonl").read_text().splitlines()
    written = [json.loads(line) for line in journal[1:]]
    assert 3 <= len(written) < 169 and not (folder / "btf.json").exists()
    assert all((folder / f"{w['name']}.exr").is_file() for w in written)
    page.show_state()
    assert page.status["reconstruct"].text() == "partial"

    with qtbot.waitSignal(page.finished, timeout=120000) as sig:
        page.run()
    assert [r.status for r in sig.args[0]] == ["done"]
    assert "resuming" in page.log.toPlainText()
    btf = open_btf(Path(session.derived_dir) / "btf")
    assert len(btf.pairs) == 169 and btf.meta["complete"] is True
    assert page.bars["reconstruct"].value() == page.bars["reconstruct"].maximum()


def test_process_reports_a_stage_that_cannot_run(make_page, qtbot):
    from app.gui.pages.process import ProcessPage

    page = make_page(ProcessPage)
    page.recalibrate.setChecked(True)
    with qtbot.waitSignal(page.finished, timeout=30000) as sig:
        page.run()
    res = sig.args[0]
    assert res[0].stage == "calibrate" and res[0].status == "failed"
    assert len(res) == 1  # stops at the first failure
    assert page.banner.kind == "error" and "checkerboard" in page.banner.text()


def test_preview_picks_directions_and_renders(make_page, qtbot):
    from app.gui.pages.preview import PreviewPage
    from app.models.preview import PreviewModel
    from processing.btf.reconstruct import Reconstructor

    page = make_page(PreviewPage)
    measured = make_page.state.measured
    with qtbot.waitSignal(page.slices_ready, timeout=30000) as first:
        with qtbot.waitSignal(page.renders_ready, timeout=60000) as renders:
            page.set_model(PreviewModel(measured))
    assert first.args[0]["ours"].shape == (16, 16, 3)
    assert renders.args[0]["sphere"].shape == (256, 256, 3)
    # a click on the light hemisphere: right of the centre, half-way to the rim -> θ 30°, φ 0
    picker = page.light_box.picker
    c, r = picker._geometry()
    with qtbot.waitSignal(page.slices_ready, timeout=30000) as sig:
        qtbot.mouseClick(picker, Qt.MouseButton.LeftButton,
                         pos=QPointF(c.x() + r * 0.5, c.y()).toPoint())  # fmt: skip
    t, p = page.model.light
    assert abs(t - 30.0) < 1.0 and min(p, 360 - p) < 1.0
    assert abs(page.light_box.theta.value() - t) < 0.05
    out = sig.args[0]
    ref = Reconstructor(measured).slice(page.model.light, page.model.view)
    np.testing.assert_array_equal(out["ours"], ref)
    assert out["nearest"] is not None and out["nearest_view_id"] == "v0-0"
    # typing a view direction
    with qtbot.waitSignal(page.slices_ready, timeout=30000) as sig:
        page.view_box.theta.setValue(60.0)
    assert page.model.view == (60.0, 0.0)
    assert sig.args[0]["nearest_view"][0] == pytest.approx(60.0)
    # moving the key light re-renders
    before = renders.args[0]["sphere"]
    with qtbot.waitSignal(page.renders_ready, timeout=60000) as sig:
        page.key_box.phi.setValue(315.0)
    assert not np.array_equal(sig.args[0]["sphere"], before)


def test_export_bundle_with_one_click(make_page, qtbot, tmp_path):
    from app.gui.pages.export import ExportPage

    page = make_page(ExportPage)
    assert page.format_box.currentData() == "bundle"
    page.sampling_box.setCurrentText("paper13")
    out = tmp_path / "bundle"
    page.out_edit.setText(str(out))
    with qtbot.waitSignal(page.exported, timeout=120000) as sig:
        page.export_button.click()
    res = sig.args[0]
    assert res["format"] == "bundle" and Path(res["out"]) == out
    assert len(open_btf(out / "btf").pairs) == 169
    for f in ("report.html", "bundle.json", "previews/sphere.png", "previews/cloth.png"):
        assert (out / f).is_file(), f
    assert page.open_button.isVisible() and "Open the folder" in page.banner.text()
    assert page.last_out == out
    # one format on its own
    qtbot.waitUntil(lambda: page.export_button.isEnabled(), timeout=10000)
    page.format_box.setCurrentIndex(3)  # stats
    with qtbot.waitSignal(page.exported, timeout=60000) as sig:
        page.export_button.click()
    assert sig.args[0]["out"].endswith(".btfstats.npz") and Path(sig.args[0]["out"]).is_file()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_simulated_session_review_process_preview_export(no_leaks, qtbot, tmp_path):
    """The whole review flow on a session of the virtual rig: reject a shot, calibrate, process
    and reconstruct on the Process page, preview a direction, export the bundle."""
    from app.gui.pages.export import ExportPage
    from app.gui.pages.preview import PreviewPage
    from app.gui.pages.process import ProcessPage
    from app.gui.pages.review import ReviewPage
    from app.gui.workers import wait_all
    from processing.btf.stats_btf import read_stats_btf
    from processing.synth.simulate import simulate_session

    path = simulate_session(tmp_path / "sim", "flat", shots=8, size=32, seed=2,
                            calibration_photos=6)  # fmt: skip
    state = AppState()
    state.open_session(path)
    pages = []
    try:
        review = ReviewPage(state)
        pages.append(review)
        review.show()
        assert review.table.rowCount() == 8
        review.select("000002")
        review.reject_selected()
        assert state.session.shot("000002").rejected

        process = ProcessPage(state)
        pages.append(process)
        process.show()
        process.sampling_box.setCurrentText("paper13")
        process.size_box.setCurrentText("32")
        assert process.size_box.currentText() == "32"
        with qtbot.waitSignal(process.finished, timeout=300000) as sig:
            process.run()
        statuses = [r.status for r in sig.args[0]]
        assert statuses[0] in ("done", "skipped"), process.log.toPlainText()
        assert statuses[1:] == ["done", "done"], process.log.toPlainText()
        review.refresh()
        assert review.model.slice_entries and "000002" not in {
            e["shot_id"] for e in review.model.slice_entries
        }

        preview = PreviewPage(state)
        pages.append(preview)
        preview.show()
        with qtbot.waitSignal(preview.slices_ready, timeout=60000) as sig:
            preview.on_show()
        assert sig.args[0]["ours"].shape == (32, 32, 3)
        assert preview.model.btf_path is not None  # renders from derived/btf

        export = ExportPage(state)
        pages.append(export)
        export.show()
        export.sampling_box.setCurrentText("paper13")
        with qtbot.waitSignal(export.exported, timeout=300000) as sig:
            export.export_button.click()
        res = sig.args[0]
        assert res["sizes"]["exr_copied_from_derived"] is True
        out = Path(res["out"])
        assert out == Path(state.session.export_dir)
        stats = read_stats_btf(res["files"]["stats"])
        assert "000002" not in {s.shot_id for s in stats.slices}
        assert (out / "report.html").is_file()
    finally:
        wait_all(60000)
        for p in pages:
            p.close()
            p.deleteLater()
        state.close_session()
