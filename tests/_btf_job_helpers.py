"""Small measured sets for the parallel / job tests: synthetic 1/f textures."""

from __future__ import annotations

import dataclasses

import numpy as np

from processing.btf.measured import MeasuredSet, MeasuredSlice
from processing.core.progress import CancelToken
from processing.texture.statistics import analyze

VIEWS = [(0.0, 0.0), (30.0, 0.0), (30.0, 90.0), (30.0, 180.0), (30.0, 270.0), (60.0, 45.0)]
LIGHTS = [(0.0, 0.0), (30.0, 0.0), (30.0, 120.0), (30.0, 240.0), (60.0, 60.0), (60.0, 180.0)]
OUT_LIGHTS = np.array([(0, 0), (15, 0), (30, 60), (45, 200), (60, 300), (75, 15)], float)
OUT_VIEWS = np.array([(0, 0), (30, 90), (45, 40), (60, 270)], float)


def texture(size: int, seed: int, gain: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    spec = np.fft.rfft2(rng.standard_normal((3, size, size)))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    spec /= 1.0 + (np.hypot(fx, fy) / 0.1) ** 1.5
    s = np.fft.irfft2(spec, s=(size, size))
    s /= s.std(axis=(1, 2), keepdims=True)
    img = gain * np.exp(0.4 * np.moveaxis(s, 0, -1)) * np.array([0.5, 0.35, 0.2])
    return img.astype(np.float32)


def measured_set(size: int = 16) -> MeasuredSet:
    out = []
    for vi, v in enumerate(VIEWS):
        for li, lt in enumerate(LIGHTS):
            img = texture(size, vi * 10 + li, np.cos(np.radians(lt[0])) * (1 + 0.1 * vi))
            out.append(MeasuredSlice(lt[0], lt[1], v[0], v[1], analyze(img), img, f"v{vi}"))
    return MeasuredSet(out, size)


def top_view_images_only(measured: MeasuredSet) -> MeasuredSet:
    """``measured`` with the top view's images only (a reconstruction that loaded no others, a
    stats BTF): ``ours``'s base is then the top view's, displaced, not the views' own blend."""
    top = measured.top_view_id()
    return dataclasses.replace(
        measured,
        slices=[s if s.view_id == top else dataclasses.replace(s, image=None) for s in measured],
    )


def folder_bytes(folder) -> dict[str, bytes]:
    """Every slice file and btf.json of an exr folder (not the job manifest)."""
    return {
        p.name: p.read_bytes()
        for p in sorted(folder.iterdir())
        if p.suffix == ".exr" and not p.name.startswith(".") or p.name == "btf.json"
    }


class CancelledDuring(CancelToken):
    """A token the user cancels while slice ``n`` (from 1) is computed: the job sees it when it
    polls the token next, before slice ``n + 1`` (jobs poll between slices)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n, self.polls = n, 0

    @property
    def cancelled(self) -> bool:
        self.polls += 1
        if self.polls > self.n:
            self.cancel()
        return super().cancelled
