"""CIE colorimetry: linear Rec.709 ↔ XYZ ↔ CIELAB (D50 or D65) and the CIEDE2000 difference.

Inside the program pixel values are linear Rec.709 (the sRGB primaries, D65 white). Colour
charts publish their patches as CIE values under the ICC's D50 white; comparing the two goes
through XYZ with the Bradford chromatic adaptation between the white points.

References
----------
IEC 61966-2-1 (sRGB; the Rec.709 primaries and D65 white).
CIE 15:2004, Colorimetry (CIELAB).
Lindbloom, "Chromatic Adaptation" (the Bradford matrices), brucelindbloom.com.
G. Sharma, W. Wu, E. N. Dalal, "The CIEDE2000 color-difference formula: implementation notes,
supplementary test data, and mathematical observations", Color Research & Application 30 (1),
2005, pp. 21-30.
"""

from __future__ import annotations

import numpy as np

# Linear Rec.709 (D65) -> CIE XYZ, Y of white = 1 (IEC 61966-2-1).
REC709_TO_XYZ_D65 = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
XYZ_D65_TO_REC709 = np.linalg.inv(REC709_TO_XYZ_D65)
WHITE_D65 = REC709_TO_XYZ_D65.sum(axis=1)  # the matrix's own white (0.9505, 1, 1.0890)
WHITE_D50 = np.array([0.96422, 1.0, 0.82521])  # the ICC profile connection space's D50

# Bradford cone response (Lindbloom): adapt XYZ between white points.
_BRADFORD = np.array(
    [
        [0.8951000, 0.2664000, -0.1614000],
        [-0.7502000, 1.7135000, 0.0367000],
        [0.0389000, -0.0685000, 1.0296000],
    ]
)


def bradford(src_white: np.ndarray, dst_white: np.ndarray) -> np.ndarray:
    """The (3, 3) Bradford adaptation matrix taking XYZ under ``src_white`` to ``dst_white``."""
    cone_src = _BRADFORD @ np.asarray(src_white, float)
    cone_dst = _BRADFORD @ np.asarray(dst_white, float)
    return np.linalg.inv(_BRADFORD) @ np.diag(cone_dst / cone_src) @ _BRADFORD


D50_TO_D65 = bradford(WHITE_D50, WHITE_D65)
D65_TO_D50 = bradford(WHITE_D65, WHITE_D50)


def xyy_to_xyz(xyy: np.ndarray) -> np.ndarray:
    """CIE xyY (..., 3) to XYZ (..., 3)."""
    a = np.asarray(xyy, np.float64)
    x, y, big_y = a[..., 0], a[..., 1], a[..., 2]
    if np.any(y <= 0):
        raise ValueError("xyY with y ≤ 0 has no XYZ")
    return np.stack([x * big_y / y, big_y, (1 - x - y) * big_y / y], axis=-1)


def xyz_to_lab(xyz: np.ndarray, white: np.ndarray = WHITE_D50) -> np.ndarray:
    """CIE XYZ (..., 3) to CIELAB (..., 3) relative to ``white`` (CIE 15:2004)."""
    t = np.asarray(xyz, np.float64) / np.asarray(white, np.float64)
    eps = (6.0 / 29.0) ** 3
    f = np.where(t > eps, np.cbrt(np.maximum(t, eps)), t / (3 * (6.0 / 29.0) ** 2) + 4.0 / 29.0)
    return np.stack(
        [116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])],
        axis=-1,
    )


def lab_to_xyz(lab: np.ndarray, white: np.ndarray = WHITE_D50) -> np.ndarray:
    """CIELAB (..., 3) relative to ``white`` back to XYZ (..., 3)."""
    a = np.asarray(lab, np.float64)
    fy = (a[..., 0] + 16) / 116
    f = np.stack([fy + a[..., 1] / 500, fy, fy - a[..., 2] / 200], axis=-1)
    d = 6.0 / 29.0
    t = np.where(f > d, f**3, 3 * d * d * (f - 4.0 / 29.0))
    return t * np.asarray(white, np.float64)


def rec709_to_lab_d50(rgb: np.ndarray) -> np.ndarray:
    """Linear Rec.709 (..., 3) (white = 1) to CIELAB under D50 (Bradford-adapted)."""
    xyz = np.asarray(rgb, np.float64) @ REC709_TO_XYZ_D65.T
    return xyz_to_lab(xyz @ D65_TO_D50.T, WHITE_D50)


def lab_d50_to_rec709(lab: np.ndarray) -> np.ndarray:
    """CIELAB under D50 (..., 3) to linear Rec.709 (..., 3) (unclipped: out of gamut < 0)."""
    xyz = lab_to_xyz(lab, WHITE_D50) @ D50_TO_D65.T
    return xyz @ XYZ_D65_TO_REC709.T


def ciede2000(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """The CIEDE2000 colour difference ΔE00 of CIELAB pairs (..., 3), kL = kC = kH = 1.

    Implemented as Sharma, Wu & Dalal (2005) write it out, equations (1)-(17), including
    their notes on the hue of achromatic colours and the mean hue across 0°/360°.

    Returns
    -------
    (...) float64
    """
    a1, a2 = np.asarray(lab1, np.float64), np.asarray(lab2, np.float64)
    if a1.shape[-1] != 3 or a2.shape[-1] != 3:
        raise ValueError(f"CIELAB arrays must end in 3 values, got {a1.shape} and {a2.shape}")
    L1, A1, B1 = a1[..., 0], a1[..., 1], a1[..., 2]
    L2, A2, B2 = a2[..., 0], a2[..., 1], a2[..., 2]
    c_bar = 0.5 * (np.hypot(A1, B1) + np.hypot(A2, B2))
    c7 = c_bar**7
    g = 0.5 * (1 - np.sqrt(c7 / (c7 + 25.0**7)))
    ap1, ap2 = (1 + g) * A1, (1 + g) * A2
    cp1, cp2 = np.hypot(ap1, B1), np.hypot(ap2, B2)
    hp1 = np.where(cp1 == 0, 0.0, np.degrees(np.arctan2(B1, ap1)) % 360)
    hp2 = np.where(cp2 == 0, 0.0, np.degrees(np.arctan2(B2, ap2)) % 360)
    dL = L2 - L1
    dC = cp2 - cp1
    dh = hp2 - hp1
    dh = np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh))
    dh = np.where(cp1 * cp2 == 0, 0.0, dh)
    dH = 2 * np.sqrt(cp1 * cp2) * np.sin(np.radians(dh / 2))
    L_bar = 0.5 * (L1 + L2)
    cp_bar = 0.5 * (cp1 + cp2)
    hsum = hp1 + hp2
    h_bar = np.where(
        np.abs(hp1 - hp2) <= 180, hsum / 2, np.where(hsum < 360, (hsum + 360) / 2, (hsum - 360) / 2)
    )
    h_bar = np.where(cp1 * cp2 == 0, hsum, h_bar)
    t = (
        1
        - 0.17 * np.cos(np.radians(h_bar - 30))
        + 0.24 * np.cos(np.radians(2 * h_bar))
        + 0.32 * np.cos(np.radians(3 * h_bar + 6))
        - 0.20 * np.cos(np.radians(4 * h_bar - 63))
    )
    d_theta = 30 * np.exp(-(((h_bar - 275) / 25) ** 2))
    cp7 = cp_bar**7
    r_c = 2 * np.sqrt(cp7 / (cp7 + 25.0**7))
    s_l = 1 + 0.015 * (L_bar - 50) ** 2 / np.sqrt(20 + (L_bar - 50) ** 2)
    s_c = 1 + 0.045 * cp_bar
    s_h = 1 + 0.015 * cp_bar * t
    r_t = -np.sin(np.radians(2 * d_theta)) * r_c
    return np.sqrt(
        (dL / s_l) ** 2 + (dC / s_c) ** 2 + (dH / s_h) ** 2 + r_t * (dC / s_c) * (dH / s_h)
    )
