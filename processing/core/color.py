"""sRGB transfer curve (IEC 61966-2-1) and 8/16-bit conversions.

Inside the program pixel values are linear Rec.709 floats; 8-bit files are sRGB-encoded.
"""

from __future__ import annotations

import numpy as np


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """Decode sRGB values in [0, 1] to linear values (float32)."""
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    """Encode linear values to sRGB in [0, 1] (clipped first), float32."""
    v = np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * v ** (1 / 2.4) - 0.055).astype(np.float32)


# Lookup table for decoding 8-bit sRGB exactly and fast.
_SRGB8_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)


def srgb8_to_linear(v: np.ndarray) -> np.ndarray:
    """Decode an 8-bit sRGB array (uint8) to linear float32 through a lookup table."""
    v = np.asarray(v)
    if v.dtype != np.uint8:
        raise ValueError(f"expected uint8 sRGB values, got {v.dtype}")
    return _SRGB8_TO_LINEAR[v]


def linear_to_srgb8(v: np.ndarray) -> np.ndarray:
    """Encode linear values to 8-bit sRGB (rounded, clipped to [0, 255])."""
    return np.round(linear_to_srgb(v) * 255.0).astype(np.uint8)
