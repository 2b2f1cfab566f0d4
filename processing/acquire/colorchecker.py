"""The ColorChecker Classic: its published patch values, its layout, and its patches in a photo.

Patches are numbered 1..24 row by row as the chart is read (dark skin first, black last); the
chart's four corners are the outer corners of its four corner patches, in the order
0 = dark skin (1), 1 = bluish green (6), 2 = black (24), 3 = white (19). In chart units (one
unit = the patch pitch) corner 0 is (0, 0), corner 1 (``GRID_W``, 0), corner 2
(``GRID_W``, ``GRID_H``), corner 3 (0, ``GRID_H``); a patch is ``PATCH_SIDE`` units wide and
its neighbours' gaps make up the rest of the pitch. The Classic and the Classic Mini share the
layout; only their size differs, and nothing here needs it.

Finding the chart: four clicked corners (``target.color_chart.corners_px``), else OpenCV
contrib's ``mcc`` detector (``cv2.mcc.CCheckerDetector``, chart type ``MCC24``) on the photo.
Either way the patch order is checked against the published colours over the four turns of the
chart (a chart clicked from another corner, or a detector's box that starts elsewhere, is
turned to the right one and says so).

References
----------
X-Rite, "ColorChecker Classic" reference values for charts made after November 2014, CIE 1931
2° observer, D50, as published in the colour-science dataset
``CCS_COLOURCHECKERS["ColorChecker24 - After November 2014"]`` (xyY).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from processing.core.color import linear_to_srgb8
from processing.core.colorimetry import WHITE_D50, lab_d50_to_rec709, xyy_to_xyz, xyz_to_lab

ROWS, COLS = 4, 6
PATCH_SIDE = 0.82  # patch width / pitch (the Classic: 40 mm patches at a ~49 mm pitch)
GRID_W = COLS - 1 + PATCH_SIDE  # corner 0 -> corner 1, chart units
GRID_H = ROWS - 1 + PATCH_SIDE  # corner 0 -> corner 3, chart units
SAMPLE_FRACTION = 0.4  # the central part of each patch that is sampled (clicks are ±1 px)

PATCH_NAMES = (
    "dark skin", "light skin", "blue sky", "foliage", "blue flower", "bluish green",
    "orange", "purplish blue", "moderate red", "purple", "yellow green", "orange yellow",
    "blue", "green", "red", "yellow", "magenta", "cyan",
    "white 9.5", "neutral 8", "neutral 6.5", "neutral 5", "neutral 3.5", "black 2",
)  # fmt: skip
NEUTRALS = tuple(range(18, 24))  # indices of the bottom row, white to black

# X-Rite's published values for the ColorChecker Classic made after November 2014: CIE xyY,
# D50, 2° observer (the colour-science dataset "ColorChecker24 - After November 2014").
CLASSIC_XYY_D50 = np.array(
    [
        [0.4325, 0.3788, 0.1034],
        [0.4191, 0.3748, 0.3525],
        [0.2761, 0.3004, 0.1847],
        [0.3700, 0.4501, 0.1335],
        [0.3020, 0.2877, 0.2324],
        [0.2856, 0.3910, 0.4174],
        [0.5291, 0.4075, 0.3117],
        [0.2339, 0.2155, 0.1140],
        [0.5008, 0.3293, 0.1979],
        [0.3326, 0.2556, 0.0644],
        [0.3989, 0.4998, 0.4435],
        [0.4962, 0.4428, 0.4358],
        [0.2040, 0.1696, 0.0579],
        [0.3270, 0.5033, 0.2307],
        [0.5709, 0.3298, 0.1268],
        [0.4694, 0.4732, 0.6081],
        [0.4177, 0.2704, 0.2007],
        [0.2151, 0.3037, 0.1903],
        [0.3488, 0.3628, 0.9129],
        [0.3451, 0.3596, 0.5885],
        [0.3446, 0.3590, 0.3595],
        [0.3438, 0.3589, 0.1912],
        [0.3423, 0.3576, 0.0893],
        [0.3439, 0.3565, 0.0320],
    ]
)


def reference_lab_d50() -> np.ndarray:
    """The 24 patches' published CIELAB (D50), (24, 3)."""
    return xyz_to_lab(xyy_to_xyz(CLASSIC_XYY_D50), WHITE_D50)


def reference_rec709() -> np.ndarray:
    """The 24 patches' reflectance in linear Rec.709 (Bradford D50 → D65), (24, 3), unclipped
    (the cyan lies a little outside Rec.709: a negative red)."""
    return lab_d50_to_rec709(reference_lab_d50())


def chart_to_px(corners_px: np.ndarray) -> np.ndarray:
    """The (3, 3) homography from chart units to photo pixels for corners 0..3."""
    c = np.asarray(corners_px, np.float32).reshape(4, 2)
    src = np.array([[0, 0], [GRID_W, 0], [GRID_W, GRID_H], [0, GRID_H]], np.float32)
    return cv2.getPerspectiveTransform(src, c)


def patch_centres_chart() -> np.ndarray:
    """Patch centres (24, 2) in chart units, patch order."""
    r, c = np.divmod(np.arange(ROWS * COLS), COLS)
    return np.stack([c + PATCH_SIDE / 2, r + PATCH_SIDE / 2], axis=-1).astype(np.float64)


def _apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ np.asarray(h, np.float64).T
    return p[:, :2] / p[:, 2:3]


def sample_patches(
    image: np.ndarray,
    corners_px: np.ndarray,
    vignetting: np.ndarray | None = None,
    grid: int = 7,
) -> np.ndarray:
    """The median linear RGB (24, 3) over the central part of each patch.

    Each patch is sampled on a ``grid`` × ``grid`` lattice over its central
    :data:`SAMPLE_FRACTION` (bilinear), so a sample never straddles a gap even with ±1 px
    corners; the median keeps a speck of dust or a hot pixel out. The relative illumination
    ``vignetting`` (H, W), when given, is divided out at each sample.

    Raises
    ------
    ValueError
        When a patch lies outside the image.
    """
    img = np.asarray(image, np.float32)
    h_img, w_img = img.shape[:2]
    hmat = chart_to_px(corners_px)
    t = (np.arange(grid) + 0.5) / grid - 0.5
    dx, dy = np.meshgrid(t * PATCH_SIDE * SAMPLE_FRACTION, t * PATCH_SIDE * SAMPLE_FRACTION)
    offs = np.stack([dx.ravel(), dy.ravel()], -1)
    pts = (patch_centres_chart()[:, None, :] + offs[None]).reshape(-1, 2)
    px = _apply_h(hmat, pts).astype(np.float32)
    if (
        (px[:, 0] < 0).any()
        or (px[:, 1] < 0).any()
        or (px[:, 0] > w_img - 1).any()
        or (px[:, 1] > h_img - 1).any()
    ):
        raise ValueError("the colour chart's patches reach outside the photo")
    mx, my = px[:, 0].reshape(1, -1), px[:, 1].reshape(1, -1)
    vals = cv2.remap(img, mx, my, cv2.INTER_LINEAR).reshape(-1, 3).astype(np.float64)
    if vignetting is not None:
        v = cv2.remap(np.asarray(vignetting, np.float32), mx, my, cv2.INTER_LINEAR).ravel()
        vals = vals / np.maximum(v, 1e-3)[:, None]
    return np.median(vals.reshape(ROWS * COLS, grid * grid, 3), axis=1)


def patch_side_px(corners_px: np.ndarray) -> float:
    """About how many pixels a patch is across (the smaller of its two sides)."""
    c = np.asarray(corners_px, np.float64).reshape(4, 2)
    w = 0.5 * (np.linalg.norm(c[1] - c[0]) + np.linalg.norm(c[2] - c[3])) / GRID_W
    h = 0.5 * (np.linalg.norm(c[3] - c[0]) + np.linalg.norm(c[2] - c[1])) / GRID_H
    return float(min(w, h) * PATCH_SIDE)


def _layout_score(samples: np.ndarray) -> float:
    """How well 24 samples follow the published layout: the summed per-channel correlation
    with the reference (gain-free: a colour cast or an exposure does not change it), max 3."""
    ref = reference_rec709()
    score = 0.0
    for c in range(3):
        m, r = samples[:, c], ref[:, c]
        if m.std() < 1e-9:
            continue
        score += float(np.corrcoef(m, r)[0, 1])
    return score


@dataclass(frozen=True)
class OrientedChart:
    """A chart's corners in patch order, and how sure the layout is of it."""

    corners_px: np.ndarray  # (4, 2): dark skin, bluish green, black, white
    turned: int  # quarter turns applied to the given corners to reach patch order
    layout_score: float  # see _layout_score; a chart reads about 2.5-3, no chart near 0


MIN_LAYOUT_SCORE = 1.5
DETECT_WIDTH_PX = 2400  # photos wider than this are searched at this width


def orient(image: np.ndarray, corners_px: np.ndarray) -> OrientedChart | None:
    """The turn of ``corners_px`` whose patches follow the published layout (None: no turn
    does, it is not a ColorChecker Classic)."""
    c = np.asarray(corners_px, np.float64).reshape(4, 2)
    best: OrientedChart | None = None
    for turn in range(4):
        cc = np.roll(c, -turn, axis=0)
        try:
            s = _layout_score(sample_patches(image, cc))
        except ValueError:
            continue
        if best is None or s > best.layout_score:
            best = OrientedChart(cc, turn, s)
    if best is None or best.layout_score < MIN_LAYOUT_SCORE:
        return None
    return best


def detect_chart(image: np.ndarray) -> np.ndarray | None:
    """The corners (4, 2) px of a ColorChecker Classic found by OpenCV's ``mcc`` detector
    in a linear RGB photo, in no particular turn (see :func:`orient`); None when none is
    found or this OpenCV has no ``mcc`` (contrib) module."""
    mcc = getattr(cv2, "mcc", None)
    if mcc is None:
        return None
    img = np.asarray(image, np.float32)
    # The detector's time grows with the pixels; a chart big enough to sample is found as well
    # at 2400 px across (its corners are scaled back).
    scale = min(1.0, DETECT_WIDTH_PX / img.shape[1])
    if scale < 1.0:
        img = np.asarray(
            cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA), np.float32
        )
    bgr = cv2.cvtColor(linear_to_srgb8(img), cv2.COLOR_RGB2BGR)
    det = mcc.CCheckerDetector_create()
    try:
        if not det.process(bgr, mcc.MCC24, 1):
            return None
        checker = det.getBestColorChecker()
    except cv2.error:
        return None
    patches = np.asarray(checker.getColorCharts(), np.float64).reshape(-1, 2)
    if patches.shape == (4 * ROWS * COLS, 2):
        # The detector's patch outlines, in its patch order: their centres fix the chart's
        # homography far better than its outer box (which is ±10 px on a small chart).
        centres = patches.reshape(ROWS * COLS, 4, 2).mean(axis=1)
        hmat, _ = cv2.findHomography(patch_centres_chart(), centres, 0)
        if hmat is not None:
            grid = np.array([[0, 0], [GRID_W, 0], [GRID_W, GRID_H], [0, GRID_H]], np.float64)
            return _apply_h(hmat, grid) / scale
    box = np.asarray(checker.getBox(), np.float64).reshape(-1, 2)
    if box.shape != (4, 2):
        return None
    return _grid_corners(box) / scale


def _grid_corners(box: np.ndarray) -> np.ndarray:
    """The detector's outer box ordered round the outline (its turn is checked later)."""
    centre = box.mean(axis=0)
    ang = np.arctan2(box[:, 1] - centre[1], box[:, 0] - centre[0])
    return box[np.argsort(ang)]
