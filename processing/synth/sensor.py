"""The virtual camera's sensor: from the ideal radiance canvas to the file the camera writes.

:class:`Sensor` takes the ideal (undistorted) canvas of :meth:`PinholeCamera.ideal_maps`
through the lens distortion, the natural vignetting ``V = 1 − s (1 − cos⁴ α)``, shot and read
noise and clipping at 1, and returns the linear photo or encodes it at once (sRGB JPEG or a
16-bit linear TIFF). The frame is processed in strips of :data:`STRIP_ROWS` rows, so that a
30-megapixel photo never exists as a dozen full-size float temporaries: each strip is remapped,
vignetted, made noisy and quantised while it is in the cache.

Noise: shot noise (a Gaussian of variance ``signal / full_well``) plus read noise
(``read_noise / full_well``), drawn with OpenCV's generator (fast) seeded from the caller's NumPy
generator: deterministic per seed, whatever the thread or the number of OpenCV threads. One
plane of standard normals serves the three channels, each shifted by a row: every pixel's
channels still get independent draws, at a third of the cost.
"""

from __future__ import annotations

import cv2
import numpy as np

from processing.core.color import linear_to_srgb
from processing.synth.geometry import PinholeCamera

STRIP_ROWS = 128
"""Rows per strip (part of the noise's definition: the same rows always get the same draws)."""
_ZERO, _ONE = np.zeros(1), np.ones(1)  # mean and standard deviation of the draws

# Linear float -> 8-bit sRGB through a 16-bit lookup table.
SRGB8_LUT = np.round(linear_to_srgb(np.arange(65536, dtype=np.float32) / 65535) * 255).astype(
    np.uint8
)


def quantize16(strip: np.ndarray, dtype: type = np.uint16) -> np.ndarray:
    """``floor(clip(x, 0, 1) · 65535 + ½)`` as ``dtype``; ``strip`` (float32) is overwritten."""
    cv2.addWeighted(strip, 65535.0, strip, 0.0, 0.5, dst=strip)
    np.clip(strip, 0.5, 65535.5, out=strip)
    return strip.astype(dtype)


def srgb8_bgr(strip: np.ndarray) -> np.ndarray:
    """Linear RGB (..., 3) float32 in [0, 1] as 8-bit sRGB in BGR order (for OpenCV's
    encoders), through :data:`SRGB8_LUT`; ``strip`` is overwritten."""
    idx = quantize16(strip, np.intp)  # intp indices: the fastest lookup NumPy has
    rgb = np.take(SRGB8_LUT, idx, mode="clip")
    return cv2.cvtColor(rgb.reshape(-1, rgb.shape[-2], 3), cv2.COLOR_RGB2BGR).reshape(rgb.shape)


class Sensor:
    """Distortion, vignetting, noise and quantisation of a :class:`PinholeCamera`.

    Parameters
    ----------
    camera : PinholeCamera
        Gives the photo size and the maps from photo pixels into the ideal canvas.
    vignetting : float
        Strength ``s`` of ``V = 1 − s (1 − cos⁴ α)`` (α the field angle).
    full_well_e, read_noise_e : float
        Electrons at linear 1.0, and the read noise in electrons.
    camera_rgb : (3, 3), optional
        The sensor's colour response: camera RGB = ``camera_rgb @`` scene linear Rec.709
        (None: the camera records Rec.709 as it is).
    """

    def __init__(
        self,
        camera: PinholeCamera,
        vignetting: float,
        full_well_e: float,
        read_noise_e: float,
        camera_rgb: np.ndarray | None = None,
    ) -> None:
        self.camera = camera
        self.camera_rgb = None if camera_rgb is None else np.asarray(camera_rgb, np.float32)
        self.vignetting = float(vignetting)
        self.full_well_e = float(full_well_e)
        self.read_noise_e = float(read_noise_e)
        self._vig: np.ndarray | None = None

    def _vignetting3(self) -> np.ndarray:
        if self._vig is None:
            _, _, field_cos, _ = self.camera.ideal_maps()
            v = (1 - self.vignetting * (1 - field_cos**4)).astype(np.float32)
            self._vig = cv2.merge([v, v, v])
        return self._vig

    def develop(
        self,
        canvas: np.ndarray,
        rng: np.random.Generator | None,
        output: str = "linear",
    ) -> np.ndarray:
        """The photo the sensor records from ``canvas`` (ideal radiance, (ch, cw, 3) float32).

        Parameters
        ----------
        canvas : (ch, cw, 3) float32
            Linear radiance on the ideal canvas of :meth:`PinholeCamera.ideal_maps`, ≥ 0.
        rng : numpy Generator or None
            Seeds the noise; None: no noise and no clipping (a linear photo only).
        output : {"linear", "srgb8", "linear16"}
            Linear float32 (H, W, 3) in [0, 1] (unclipped without noise); 8-bit sRGB in BGR
            order (H, W, 3) uint8; or 16-bit linear RGB (H, W, 3) uint16.

        Returns
        -------
        (H, W, 3) array
            As ``output`` says.
        """
        if output not in ("linear", "srgb8", "linear16"):
            raise ValueError(f"output must be 'linear', 'srgb8' or 'linear16', got {output!r}")
        map_x, map_y, _, _ = self.camera.ideal_maps()
        vig = self._vignetting3()
        h, w = map_x.shape
        dtype = {"linear": np.float32, "srgb8": np.uint8, "linear16": np.uint16}[output]
        out = np.empty((h, w, 3), dtype)
        plane = None
        if rng is not None:
            cv2.setRNGSeed(int(rng.integers(1, 2**31 - 1)))
            plane = np.empty((STRIP_ROWS + 2, w), np.float32)
        read_var = (self.read_noise_e / self.full_well_e) ** 2
        for r0 in range(0, h, STRIP_ROWS):
            r1 = min(h, r0 + STRIP_ROWS)
            n = r1 - r0
            p = cv2.remap(
                canvas, map_x[r0:r1], map_y[r0:r1], cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )  # fmt: skip
            cv2.multiply(p, vig[r0:r1], dst=p)
            if self.camera_rgb is not None:
                p = cv2.transform(p, self.camera_rgb)
                np.maximum(p, 0.0, out=p)  # a saturated colour mixed past zero records none
            if plane is not None:
                # Standard normals for plane rows r0 .. r1 + 1 (channel c uses rows r + c).
                if r0 == 0:
                    cv2.randn(plane[: n + 2], _ZERO, _ONE)
                else:
                    plane[:2] = plane[STRIP_ROWS : STRIP_ROWS + 2]
                    cv2.randn(plane[2 : n + 2], _ZERO, _ONE)
                # σ² = signal / full well + read², signal ≥ 0 (radiance through a positive map)
                sd = cv2.addWeighted(p, 1 / self.full_well_e, p, 0.0, read_var)
                cv2.sqrt(sd, dst=sd)
                noise3 = cv2.merge([plane[0:n], plane[1 : n + 1], plane[2 : n + 2]])
                cv2.accumulateProduct(sd, noise3, p)  # p += σ · normal
                if output == "linear":  # (quantising clips anyway)
                    np.clip(p, 0, 1, out=p)
            if output == "linear":
                out[r0:r1] = p
            elif output == "srgb8":
                out[r0:r1] = srgb8_bgr(p)
            else:
                out[r0:r1] = quantize16(p)
        return out
