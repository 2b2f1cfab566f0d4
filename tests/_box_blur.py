"""A box blur applied exactly, against which the camera pixel's footprint is tested."""

from __future__ import annotations

import math

import numpy as np


def box_blur(image: np.ndarray, length: float, phi_deg: float) -> np.ndarray:
    """``image`` (H, W, C) blurred by a box of ``length`` texels along φ (degrees, the x axis
    at 0), periodic: its transfer function sinc(length f·d) on the image's spectrum. float32."""
    h, w = image.shape[:2]
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    d = (math.cos(math.radians(phi_deg)), math.sin(math.radians(phi_deg)))
    transfer = np.sinc(length * (fx * d[0] + fy * d[1]))
    out = np.fft.ifft2(np.fft.fft2(image, axes=(0, 1)) * transfer[..., None], axes=(0, 1))
    return out.real.astype(np.float32)
