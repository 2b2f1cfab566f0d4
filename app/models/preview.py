"""The Preview page's model (Qt-free): pick ω_i and ω_v, reconstruct the slice beside the nearest
measured one and the ``top_view`` / ``brdf_modulated`` baselines, and render the BTF on a sphere
and a cloth under a key and a fill light.

Clicks on the two hemisphere widgets go through :func:`disk_to_direction` /
:func:`direction_to_disk` (the unit disk seen from above: θ = 90° at the rim, φ = 0 to the right,
φ = 90° up). Reconstruction and rendering are blocking calls the GUI runs on a worker.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from processing.core.directions import angular_distance_deg, to_vector
from processing.core.errors import InputError

Direction = tuple[float, float]
MAX_THETA = 89.0
RENDER_SIZE = 256


def disk_to_direction(x: float, y: float) -> Direction:
    """A click at (x, y) of the unit disk (y up; outside the disk: its rim) -> (θ, φ) degrees."""
    r = math.hypot(x, y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"click position must be finite, got {(x, y)}")
    if r > 1.0:
        x, y, r = x / r, y / r, 1.0
    theta = min(math.degrees(math.asin(min(r, 1.0))), MAX_THETA)
    phi = math.degrees(math.atan2(y, x)) % 360.0 if r > 1e-9 else 0.0
    return (theta, phi)


def direction_to_disk(theta_deg: float, phi_deg: float) -> tuple[float, float]:
    """(θ, φ) degrees -> (x, y) on the unit disk (y up)."""
    s = math.sin(math.radians(theta_deg))
    return (s * math.cos(math.radians(phi_deg)), s * math.sin(math.radians(phi_deg)))


def check_direction(theta_deg: float, phi_deg: float, what: str = "direction") -> Direction:
    """A typed direction, validated: θ ∈ [0, 90], φ any finite (wrapped to [0, 360))."""
    try:
        t, p = float(theta_deg), float(phi_deg)
    except (TypeError, ValueError):
        raise InputError(
            f"{what}: θ and φ must be numbers, got {theta_deg!r}, {phi_deg!r}"
        ) from None
    if not (math.isfinite(t) and math.isfinite(p)) or not 0.0 <= t <= 90.0:
        raise InputError(f"{what}: θ must be within [0, 90] degrees, got {theta_deg!r}")
    return (t, p % 360.0)


class PreviewModel:
    """Reconstruction and renders of one measured set (a session's, or a stats BTF's).

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices.
    btf_path : path, optional
        A complete BTF file (``derived/btf``) for the renders; without one they reconstruct the
        slices they need on demand, on a coarser direction set.
    """

    def __init__(self, measured: Any, btf_path: str | Path | None = None) -> None:
        from processing.btf.engine import SliceEngine

        self.measured = measured
        self.reconstructor = SliceEngine(measured)
        self.light: Direction = (30.0, 0.0)
        self.view: Direction = (0.0, 0.0)
        self.key: Direction = (50.0, 135.0)
        self.fill: Direction = (60.0, 350.0)
        self.key_intensity = 0.9
        self.fill_intensity = 0.25
        self.btf_path = Path(btf_path) if btf_path is not None else None
        self._source: Any = None
        self._reader: Any = None

    @classmethod
    def for_session(cls, session: Any) -> PreviewModel:
        """The model of a processed session (blocking: loads the measured slices)."""
        from processing.acquire.pipeline import load_measured
        from processing.formats.btf_io import open_btf

        measured = load_measured(session)
        btf = Path(session.derived_dir) / "btf"
        path = None
        if (btf / "btf.json").is_file():
            try:
                with open_btf(btf) as r:
                    path = btf if r.meta.get("complete") and r.size == measured.size else None
            except InputError:
                path = None
        return cls(measured, path)

    # ------------------------------------------------------------------ directions
    def set_light(self, theta_deg: float, phi_deg: float) -> Direction:
        self.light = check_direction(theta_deg, phi_deg, "light")
        return self.light

    def set_view(self, theta_deg: float, phi_deg: float) -> Direction:
        self.view = check_direction(theta_deg, phi_deg, "view")
        return self.view

    def nearest_measured(self, light: Direction | None = None, view: Direction | None = None):
        """The measured slice nearest to (light, view): smallest sum of the light's and the
        view's angular distances. Returns (slice, distance in degrees)."""
        light = light or self.light
        view = view or self.view
        ms = self.measured.slices
        lt = to_vector(np.array([s.theta_i for s in ms]), np.array([s.phi_i for s in ms]))
        vt = to_vector(np.array([s.theta_v for s in ms]), np.array([s.phi_v for s in ms]))
        d = angular_distance_deg(lt, to_vector(*light)) + angular_distance_deg(vt, to_vector(*view))
        k = int(np.argmin(d))
        return ms[k], float(d[k])

    def slices(self) -> dict[str, Any]:
        """The reconstructed slice at (light, view) and what it is compared with (blocking).

        Returns
        -------
        dict
            ``ours``, ``top_view``, ``brdf_modulated``: (S, S, 3) float32; ``nearest``: the
            nearest measured slice's image (or None when it keeps none) with ``nearest_light``,
            ``nearest_view`` and ``nearest_distance_deg``.
        """
        rec = self.reconstructor
        out: dict[str, Any] = {
            m: rec.slice(self.light, self.view, m) for m in ("ours", "top_view", "brdf_modulated")
        }
        near, dist = self.nearest_measured()
        out["nearest"] = None if near.image is None else np.asarray(near.image, np.float32)
        out["nearest_light"] = near.light
        out["nearest_view"] = near.view
        out["nearest_view_id"] = near.view_id
        out["nearest_distance_deg"] = dist
        return out

    # ------------------------------------------------------------------ renders
    def source(self) -> Any:
        """The slice source of the renders (built once)."""
        if self._source is None:
            from processing.outputs.preview import ReaderSource, ReconstructionSource

            if self.btf_path is not None:
                from processing.formats.btf_io import open_btf

                self._reader = open_btf(self.btf_path)
                self._source = ReaderSource(self._reader, tex_size=min(64, self._reader.size))
            else:
                from processing.core.directions import BONN81

                # rings of 30°: 1 + 12 + 20 directions keep the on-demand reconstruction short
                coarse = BONN81[np.isin(BONN81[:, 0], (0.0, 30.0, 60.0))]
                self._source = ReconstructionSource(
                    self.reconstructor, coarse, coarse, tex_size=min(64, self.measured.size)
                )
        return self._source

    def set_key(self, theta_deg: float, phi_deg: float) -> None:
        self.key = check_direction(theta_deg, phi_deg, "key light")

    def set_fill(self, theta_deg: float, phi_deg: float) -> None:
        self.fill = check_direction(theta_deg, phi_deg, "fill light")

    def lights(self) -> list[Any]:
        from processing.outputs.preview import light_from_angles

        return [
            light_from_angles(*self.key, self.key_intensity),
            light_from_angles(*self.fill, (0.9 * self.fill_intensity, self.fill_intensity,
                                           1.15 * self.fill_intensity)),
        ]  # fmt: skip

    def renders(self, size: int = RENDER_SIZE) -> dict[str, np.ndarray]:
        """``sphere`` and ``cloth`` as (size, size, 3) uint8 sRGB, one display exposure for both
        (blocking)."""
        from processing.outputs.preview import auto_exposure, render_previews, to_srgb8

        imgs = render_previews(self.source(), size, self.lights(), background=0.02)
        if not hasattr(self, "_exposure"):
            # fixed after the first render, so moving a light changes the brightness visibly
            self._exposure = auto_exposure(
                np.concatenate([im.reshape(-1, 3) for im in imgs.values()])[None]
            )
        return {k: to_srgb8(v, self._exposure) for k, v in imgs.items()}

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
            self._source = None
