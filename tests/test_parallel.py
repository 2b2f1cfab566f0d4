"""Executors (processing.jobs.executors): same bytes in-process, in local workers and on Dask; dead
workers cost only their slices."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from processing.btf.engine import SliceEngine
from processing.btf.reconstruct import Reconstructor
from processing.core.errors import BtfcapError
from processing.jobs.btf_job import run_btf_job
from processing.jobs.executors import DaskExecutor, LocalExecutor, SerialExecutor
from processing.jobs.tasks import SliceTask, light_batches
from processing.store.durable import TEMP_PREFIX
from tests._btf_job_helpers import (
    OUT_LIGHTS,
    OUT_VIEWS,
    folder_bytes,
    measured_set,
    top_view_images_only,
)
from tests._threads import user_threads

N_PAIRS = len(OUT_LIGHTS) * len(OUT_VIEWS)


@pytest.fixture(scope="module")
def measured():
    return measured_set(16)


@pytest.fixture(scope="module")
def reference(measured, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "btf"
    with user_threads():  # what one process computes, against the workers' bytes
        run_btf_job(measured, out, OUT_LIGHTS, OUT_VIEWS, executor=SerialExecutor())
    return folder_bytes(out)


@pytest.mark.parametrize("size", [16, 64])
def test_engine_is_bit_identical_to_the_reconstructor_and_decomposes_each_light_once(size):
    lights = [tuple(map(float, lt)) for lt in OUT_LIGHTS[:3]]
    views = [tuple(map(float, v)) for v in OUT_VIEWS]
    # every view's images (ours blends them: nothing shared by a light's views to decompose),
    # and the top view's only (ours's base is the top view's, displaced)
    full = measured_set(size)
    for m, ours_decomposes in ((full, False), (top_view_images_only(full), True)):
        rec, eng = Reconstructor(m), SliceEngine(m)
        assert rec.blends_views is not ours_decomposes
        for lt in lights:
            for v in views:
                for method in ("ours", "paper"):
                    got, want = eng.slice(lt, v, method), rec.slice(lt, v, method)
                    np.testing.assert_array_equal(got, want)
        # one decomposition a light and method (ours corrects the base texture, the paper not)
        assert eng.decompositions == (1 + ours_decomposes) * len(lights)


def test_ours_decomposes_each_views_image_once_a_light_whatever_came_before():
    # ours blends the views' own images in the pyramid domain: a light's target views share
    # the decompositions of the input views' images at that light, and a slice is the same
    # bytes whatever was computed before it (a fresh reconstructor: another worker)
    m = measured_set(32)
    lights = [tuple(map(float, lt)) for lt in OUT_LIGHTS[:2]]
    views = [tuple(map(float, v)) for v in OUT_VIEWS]
    rec = Reconstructor(m)
    assert rec.blends_views
    for v in views:  # view by view, as validate goes: the lights' pyramids are kept
        for lt in lights:
            got = rec.slice(lt, v)
            np.testing.assert_array_equal(got, Reconstructor(m).slice(lt, v))
    assert 0 < rec.view_decompositions <= len(lights) * len(rec.groups)
    # and with room for one view's pyramids only, each slice decomposes its own again
    small = Reconstructor(m)
    small.parts_budget_bytes = 1
    for v in views:
        for lt in lights:
            np.testing.assert_array_equal(small.slice(lt, v), Reconstructor(m).slice(lt, v))
    assert small.view_decompositions > rec.view_decompositions


def test_engine_matches_with_a_decorrelating_colour_basis():
    # 5000 values a row: the binned histogram path, with a rotated basis
    from processing.btf.measured import MeasuredSet, MeasuredSlice
    from processing.texture.statistics import analyze, color_basis

    m = measured_set(128)
    basis = color_basis([s.image for s in m.slices[:6]])
    slices = [
        MeasuredSlice(*s.light, *s.view, analyze(s.image, basis), s.image, s.view_id)
        for s in m.slices
    ]
    m2 = MeasuredSet(slices, 128)
    rec, eng = Reconstructor(m2), SliceEngine(m2)
    for v in [(0.0, 0.0), (45.0, 40.0)]:
        np.testing.assert_array_equal(eng.slice((30.0, 60.0), v), rec.slice((30.0, 60.0), v))


def test_engine_is_bit_identical_on_peaked_subbands():
    # grazing lights shadow most of a base texture: its subbands are nearly constant, matched
    # with exact quantiles, and the engine reuses their plans across views
    from processing.btf.measured import MeasuredSet, MeasuredSlice
    from processing.texture import statistics as st
    from processing.texture.statistics import analyze

    m = measured_set(128)
    yy, xx = np.mgrid[0:128, 0:128]
    lit = ((xx // 16 + yy // 16) % 5 == 0)[..., None]  # a fifth of the texture in light
    slices = []
    for s in m.slices:
        img = np.where(lit, s.image, np.float32(0.02)).astype(np.float32)
        slices.append(MeasuredSlice(*s.light, *s.view, analyze(img), img, s.view_id))
    # the top view's images only: ours transfers onto the top view's base, shared by the views
    m2 = top_view_images_only(MeasuredSet(slices, 128))
    rec, eng = Reconstructor(m2), SliceEngine(m2)
    light = (60.0, 60.0)
    for v in [(0.0, 0.0), (30.0, 90.0), (45.0, 40.0), (60.0, 270.0)]:
        np.testing.assert_array_equal(eng.slice(light, v), rec.slice(light, v))
    _, per_channel, _, _ = next(iter(eng._cache.values()))
    rows = [b for hi, levels, lo, _ in per_channel for mt in (hi, *levels, lo) for b in mt.rows]
    peaked = [b for b in rows if b is not None and b._sorted]
    assert peaked, "the test exercises the exact path"
    assert any(p is not None for b in peaked for p in b._sorted[0]._plans.values())
    assert st.N_QUANTILES in peaked[0]._sorted[0]._plans


def test_local_workers_write_the_same_bytes(measured, reference, tmp_path):
    out = tmp_path / "btf"
    workers_of_light: dict[int, set[int]] = {}

    def note(index, result):  # pairs are view-major: the light is the index modulo the lights
        workers_of_light.setdefault(index % len(OUT_LIGHTS), set()).add(result.pid)

    rep = run_btf_job(
        measured, out, OUT_LIGHTS, OUT_VIEWS, executor=LocalExecutor(2), on_stored=note
    )
    # two workers were started; how many got work depends on when each was ready (on a loaded
    # machine the first can take every batch of so small a job before the second has started)
    assert rep.computed == N_PAIRS and rep.workers == 2
    assert 1 <= len(rep.worker_peak_rss_mb) <= 2
    assert folder_bytes(out) == reference
    # a light's views go to one worker: its base texture is decomposed once per BTF; the
    # last light is cut in two, so that neither worker computes it alone while the other waits
    shared = [light for light, p in workers_of_light.items() if len(p) > 1]
    assert len(shared) <= 1, workers_of_light


@pytest.mark.slow  # two pools of spawned workers: ~10 s on the shared machine
def test_a_killed_local_worker_costs_only_its_slices(measured, reference, tmp_path):
    out = tmp_path / "btf"
    ex = LocalExecutor(2, in_flight_per_worker=1)
    killed: list[int] = []

    def kill_once(index, result):
        if len(killed) == 0 and len(stored) == 4:
            os.kill(result.pid, signal.SIGKILL)
            killed.append(result.pid)
        stored.append(index)

    stored: list[int] = []
    rep = run_btf_job(measured, out, OUT_LIGHTS, OUT_VIEWS, executor=ex, on_stored=kill_once)
    assert killed and ex.restarts >= 1
    assert sorted(stored) == list(range(N_PAIRS)), "every slice stored exactly once"
    # the in-flight slices (at most 2) were computed again; nothing else
    assert rep.computed == N_PAIRS
    assert folder_bytes(out) == reference


def test_a_write_failing_in_a_worker_stops_the_run_naming_the_file_and_resume_completes(
    measured, reference, tmp_path
):
    # the workers write their slices: a folder that stops being writable mid-run (here: moved
    # away, a file in its place) fails in a worker, and the error must reach the user intact
    out, moved = tmp_path / "btf", tmp_path / "moved"
    stored: list[int] = []

    def block_after_4(index, result):
        if len(stored) == 4:
            out.rename(moved)
            out.write_text("not a folder any more")
        stored.append(index)

    ex = LocalExecutor(2, in_flight_per_worker=1)
    with pytest.raises(BtfcapError, match="cannot write") as info:
        run_btf_job(measured, out, OUT_LIGHTS, OUT_VIEWS, executor=ex, on_stored=block_after_4)
    assert info.value.path is None or out in info.value.path.parents
    assert f"{out}/" in str(info.value), "the message names the slice's file"
    out.unlink()
    moved.rename(out)
    rep = run_btf_job(measured, out, OUT_LIGHTS, OUT_VIEWS, executor=LocalExecutor(2))
    assert rep.reused >= 5 and rep.reused + rep.computed == N_PAIRS
    assert folder_bytes(out) == reference
    assert not list(out.glob(f"{TEMP_PREFIX}*")), "temporaries of the failed run are cleaned up"


class _PoolBrokenAtFirstSubmit:
    """A pool whose worker died between two waits: its next submit raises BrokenProcessPool."""

    def __init__(self, pool):
        self._pool, self._failed = pool, False

    def submit(self, *args):
        from concurrent.futures.process import BrokenProcessPool

        if not self._failed:
            self._failed = True
            raise BrokenProcessPool("a child process terminated abruptly")
        return self._pool.submit(*args)

    def shutdown(self, *args, **kwargs):
        self._pool.shutdown(*args, **kwargs)


def test_a_pool_found_broken_at_submit_is_rebuilt(measured, reference, tmp_path, monkeypatch):
    ex = LocalExecutor(1)
    make_pool = ex._pool
    pools: list = []

    def first_pool_broken():
        pool = make_pool()
        pools.append(pool)
        return _PoolBrokenAtFirstSubmit(pool) if len(pools) == 1 else pool

    monkeypatch.setattr(ex, "_pool", first_pool_broken)
    out = tmp_path / "btf"
    rep = run_btf_job(measured, out, OUT_LIGHTS, OUT_VIEWS, executor=ex)
    assert ex.restarts == 1 and rep.computed == N_PAIRS
    assert folder_bytes(out) == reference


@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=50,
    )
    client = distributed.Client(cluster, set_as_default=False)
    yield client
    client.close()
    cluster.close()


@pytest.mark.slow
def test_dask_cluster_writes_the_same_bytes_and_survives_a_killed_worker(
    measured, reference, tmp_path, dask_client
):
    out = tmp_path / "btf"
    carried: list[bool] = []
    ex = DaskExecutor(dask_client)
    assert ex.shares_folder(tmp_path), "workers on this machine see its files"
    rep = run_btf_job(
        measured, out, OUT_LIGHTS, OUT_VIEWS, executor=ex,
        on_stored=lambda index, result: carried.append(result.data is not None),
    )  # fmt: skip
    assert rep.computed == N_PAIRS and rep.executor == "dask"
    assert folder_bytes(out) == reference
    assert not any(carried), "workers sharing the folder send checksums, not bytes"
    assert not list(tmp_path.glob(".btfcap-probe-*")), "the probe file is removed"
    by_address = DaskExecutor(dask_client.scheduler.address)  # what --scheduler tcp://... does
    try:
        assert by_address.workers == 2
    finally:
        by_address.close()

    out2 = tmp_path / "btf2"
    killed: list[int] = []

    def kill_once(index, result):
        if not killed and index >= 0 and len(seen) == 3:
            os.kill(result.pid, signal.SIGKILL)
            killed.append(result.pid)
        seen.append(index)

    seen: list[int] = []
    run_btf_job(
        measured,
        out2,
        OUT_LIGHTS,
        OUT_VIEWS,
        executor=DaskExecutor(dask_client),
        on_stored=kill_once,
    )
    assert killed and killed[0] != os.getpid()
    assert sorted(seen) == list(range(N_PAIRS))
    assert folder_bytes(out2) == reference


def test_binned_matching_survives_float32_rounding_at_the_extremes():
    # lo * scale = -101.5: float32(1.5 * 2^23 + 101.5) rounds to even (+102), which used to
    # put the maximum one cell past the last (IndexError on the virtual knit at 512²)
    from processing.texture.matching import RowMatcher
    from processing.texture.statistics import match_histogram

    x = np.linspace(-101.5, 3993.5, 16384).astype(np.float32)
    target = np.linspace(0.0, 1.0, 256)
    y = match_histogram(x, target)
    # uniform onto uniform: the affine map, within a histogram cell
    np.testing.assert_allclose(y, (x + 101.5) / 4095.0, atol=1.0 / 4096)
    np.testing.assert_array_equal(RowMatcher(x[None, :]).match(target[None, :])[0], y)


def _blas_threads(_context=None, _item=None) -> list[int]:
    from threadpoolctl import threadpool_info

    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: BLAS has one thread anyway")
def test_workers_compute_on_one_blas_thread_each(monkeypatch):
    # the workers are the parallelism: a BLAS pool of every core in each worker busy-waits
    # after each matrix product, and two workers on two cores each ran at half speed. A worker
    # of the command line has numpy loaded before its initializer runs (spawn re-imports the
    # main module), which a fresh interpreter that imports numpy first reproduces
    import subprocess
    import sys

    from processing.core.pool import THREAD_VARIABLES, ordered_map

    # the workers start as a user's would, without the variables (an xdist worker of this suite
    # has them set: tests/_threads.py)
    for name in THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    env = dict(os.environ)
    code = (
        "import numpy\n"
        "from threadpoolctl import threadpool_info\n"
        "from processing.core.pool import one_thread_each\n"
        "blas = lambda: [p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas']\n"
        "before = blas()\n"
        "one_thread_each()\n"
        "print(max(before), max(blas()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    before, after = map(int, out.stdout.split())
    assert before > 1 and after == 1
    # and both pools run it in their workers
    pool = LocalExecutor(2)._pool()
    try:
        assert max(pool.submit(_blas_threads).result(timeout=120)) == 1
    finally:
        pool.shutdown()
    assert [max(t) for t in ordered_map(_blas_threads, range(2), workers=2)] == [1, 1]


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_light_batches_keep_a_light_together_but_share_the_last_ones(workers):
    # 5 lights x 3 views, light-major: each light a batch of its own, except that the last
    # workers - 1 lights are cut into as many pieces as there are workers (the tail shared)
    lights = [(float(t), 0.0) for t in range(0, 75, 15)]
    tasks = [
        SliceTask(index=3 * i + j, light=light, view=(float(j), 0.0))
        for i, light in enumerate(lights)
        for j in range(3)
    ]
    batches = light_batches(tasks, max_slices=128, workers=workers)
    assert [t for b in batches for t in b] == tasks, "every task once, in order"
    assert all(len({t.light for t in b}) == 1 for b in batches)
    sizes = {light: [len(b) for b in batches if b[0].light == light] for light in lights}
    whole = len(lights) - (workers - 1)
    assert all(sizes[light] == [3] for light in lights[:whole])
    split = {1: [], 2: [[2, 1]], 3: [[1, 1, 1], [1, 1, 1]]}[workers]
    assert [sizes[light] for light in lights[whole:]] == split
    # a light of more views than a batch holds is cut at max_slices first
    assert [len(b) for b in light_batches(tasks[:3], max_slices=2)] == [2, 1]


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A researcher's script that starts a job at its top level: every spawned worker imports it
# and would start the job again, so Python stops each worker as it starts.
UNGUARDED_JOB = """
import sys
sys.path.insert(0, {root!r})
from processing.jobs.btf_job import run_btf_job
from processing.jobs.executors import LocalExecutor
from tests._btf_job_helpers import OUT_LIGHTS, OUT_VIEWS, measured_set
run_btf_job(measured_set(16), {out!r}, OUT_LIGHTS[:1], OUT_VIEWS[:2],
            executor=LocalExecutor(1), method="paper")
"""

UNGUARDED_MAP = """
import sys
sys.path.insert(0, {root!r})
from processing.core.pool import ordered_map
def double(context, x):
    return 2 * x
print(list(ordered_map(double, range(4), workers=2)))
"""


def _run_script(tmp_path, text, **fields):
    import subprocess
    import sys

    script = tmp_path / "script.py"
    script.write_text(text.format(root=ROOT, **fields))
    return subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )


@pytest.mark.slow  # three pools of spawned workers that die as they start: ~10 s
def test_workers_that_cannot_start_are_told_apart_from_a_lack_of_memory(tmp_path):
    out = _run_script(tmp_path, UNGUARDED_JOB, out=str(tmp_path / "btf"))
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("processing.core.errors.BtfcapError: slice 0 ")
    assert "its worker process died 3 times before finishing any work" in last
    assert 'under `if __name__ == "__main__":`' in last, last
    # the process stages' pool says the same
    out = _run_script(tmp_path, UNGUARDED_MAP)
    last = out.stderr.strip().splitlines()[-1]
    assert out.returncode != 0 and "a worker process died before finishing any work" in last
    assert 'under `if __name__ == "__main__":`' in last and "resume" not in last, last
    # guarded, the same map runs
    guarded = UNGUARDED_MAP.replace("print(", 'if __name__ == "__main__":\n    print(')
    out = _run_script(tmp_path, guarded)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[0] == "[0, 2, 4, 6]"
