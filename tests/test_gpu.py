"""The PyTorch path (processing.jobs.gpu) agrees with the CPU reconstruction (run on CPU torch)."""

from __future__ import annotations

import os

import numpy as np
import pytest

if os.environ.get("CI") == "true":  # make test installs CPU torch: in CI these tests must run
    import torch
else:
    torch = pytest.importorskip("torch")

from processing.btf.reconstruct import Reconstructor  # noqa: E402
from processing.core.errors import BtfcapError  # noqa: E402
from processing.formats.btf_io import open_btf  # noqa: E402
from processing.jobs.btf_job import run_btf_job  # noqa: E402
from processing.jobs.gpu import GPU_TOLERANCE, GpuExecutor, TorchEngine, TorchPyramid  # noqa: E402
from processing.texture.pyramid import SteerablePyramid  # noqa: E402
from tests._btf_job_helpers import (  # noqa: E402
    OUT_LIGHTS,
    OUT_VIEWS,
    measured_set,
    texture,
    top_view_images_only,
)

VIEWS = [(0.0, 0.0), (30.0, 90.0), (45.0, 40.0), (60.0, 270.0), (75.0, 15.0)]


def test_torch_pyramid_equals_the_numpy_pyramid_and_inverts():
    x = np.moveaxis(texture(64, 3, 1.0), -1, 0)  # (3, 64, 64)
    tp = TorchPyramid((64, 64), torch.device("cpu"))
    hi, levels, lo = tp.decompose(torch.from_numpy(x))
    ref = SteerablePyramid((64, 64)).decompose_stacked(x)
    np.testing.assert_allclose(hi.numpy(), ref[0], atol=2e-6)
    for a, b in zip(levels, ref[1], strict=True):
        np.testing.assert_allclose(a.numpy(), b, atol=2e-6)
    np.testing.assert_allclose(lo.numpy(), ref[2], atol=2e-6)
    np.testing.assert_allclose(tp.collapse(hi, levels, lo).numpy(), x, atol=1e-5)


@pytest.mark.parametrize("size, every_view", [(64, True), (128, True), (128, False)])
def test_slices_agree_with_the_cpu_path_within_the_stated_tolerance(size, every_view):
    # with every view's images, ours blends the views' pyramids on the device; with the top
    # view's only, the device transfers onto the top view's base
    m = measured_set(size) if every_view else top_view_images_only(measured_set(size))
    rec, eng = Reconstructor(m), TorchEngine(m, "cpu")
    assert rec.blends_views is every_view
    for light in [(0.0, 0.0), (45.0, 200.0), (75.0, 15.0)]:
        batch = eng.slices(light, VIEWS)
        assert batch.shape == (len(VIEWS), size, size, 3) and batch.dtype == np.float32
        for view, got in zip(VIEWS, batch, strict=True):
            want = rec.slice(light, view)
            span = float(want.max() - want.min())
            assert np.abs(got - want).max() <= GPU_TOLERANCE * span
            np.testing.assert_allclose(got.mean(axis=(0, 1)), want.mean(axis=(0, 1)), rtol=1e-4)
            assert got.min() >= 0.0


def test_gpu_executor_writes_a_complete_btf_close_to_the_cpu_one(tmp_path):
    m = measured_set(16)
    out = tmp_path / "btf"
    rep = run_btf_job(
        m, out, OUT_LIGHTS, OUT_VIEWS, executor=GpuExecutor("cpu", batch=3, encoders=1)
    )
    assert rep.computed == len(OUT_LIGHTS) * len(OUT_VIEWS) and rep.executor == "gpu"
    rec = Reconstructor(m)
    btf = open_btf(out)
    for tl, pl, tv, pv in btf.pairs:
        want = rec.slice((tl, pl), (tv, pv))
        span = float(want.max() - want.min())
        # the file holds half floats: 2^-11 relative on top of the GPU tolerance
        tol = GPU_TOLERANCE * span + float(want.max()) * 2.0**-10
        assert np.abs(btf.read(tl, pl, tv, pv) - want).max() <= tol


def test_a_missing_cuda_device_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(BtfcapError, match="no CUDA device"):
        GpuExecutor("cuda")
