"""Camera calibration from checkerboard photos (Zhang's method, through OpenCV).

The chessboard's inner corners are detected (``findChessboardCornersSB``, with the classic
detector + ``cornerSubPix`` as the fallback), the intrinsics solved by ``cv2.calibrateCamera``,
each image's reprojection error measured, outlier images rejected with the reason and the
problem solved again. A coverage score says where in the frame the corners fell: corners only in
the middle of the frame constrain the lens distortion badly.

Corner refinement uses a 5 px half window by default. On OpenCV's own sample photos
(``samples/data/left*.jpg``) the sample program's 11 px window reaches past the outer squares of
``left02.jpg`` and pulls those corners up to 6 px off (reprojection error 1.2 px for that image,
0.2 px for the rest), which raises its focal length to 535.9 px; with the 5 px window every image
fits to < 0.3 px and f = 532.8 px, stable within ±0.3 px when any one image is left out.

The result is a JSON-able dict (:func:`CalibrationResult.to_dict`) that the session stores with
``session.set_calibration``.

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE PAMI 22(11), 2000.
Ngan & Durand, "Statistical Acquisition of Texture Appearance", EGSR 2006, Section 2.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.core.errors import InputError
from processing.formats.photos import DEFAULT_MAX_PIXELS, header_size

# An image whose RMS reprojection error is this many times the median, or above
# ``DEFAULT_MAX_ERROR_PX``, is rejected and the problem solved again without it.
DEFAULT_OUTLIER_FACTOR = 3.0
DEFAULT_MAX_ERROR_PX = 1.0
DEFAULT_COVERAGE_GRID = (8, 6)  # cells across, cells down
DEFAULT_SUBPIX_WINDOW = 5
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)


@dataclass
class ImageReport:
    """One calibration image: its name, whether it was used, its RMS error and why not used."""

    name: str
    detected: bool
    used: bool = False
    error_px: float | None = None
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "detected": self.detected,
            "used": self.used,
            "error_px": self.error_px,
            "reason": self.reason,
        }


@dataclass
class CalibrationResult:
    """Intrinsics, distortion and quality figures of one calibration.

    Attributes
    ----------
    K : (3, 3) float64
        Camera matrix in pixels.
    dist : (N,) float64
        OpenCV distortion coefficients (k1, k2, p1, p2, k3 ...).
    image_size : (width, height)
        In pixels.
    rms_px : float
        RMS reprojection error over all corners of the images used.
    images : list of ImageReport
    coverage : float
        Fraction of the coverage grid's cells that hold at least one corner, in [0, 1].
    coverage_grid : (rows, cols) int
        Number of corners in each cell (rows down the frame), for the GUI's heat map.
    rvecs, tvecs : list of (3,) float64
        Pose of each used image's board (board units as given by the object points).
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    images: list[ImageReport]
    coverage: float
    coverage_grid: np.ndarray
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)
    flags: int = 0
    pattern: dict[str, Any] = field(default_factory=dict)

    @property
    def n_used(self) -> int:
        return sum(1 for r in self.images if r.used)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (lists and plain numbers), the form stored in the session."""
        return {
            "method": "zhang-opencv",
            "K": np.asarray(self.K, dtype=float).tolist(),
            "dist": np.asarray(self.dist, dtype=float).ravel().tolist(),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "rms_px": float(self.rms_px),
            "n_used": self.n_used,
            "images": [r.to_dict() for r in self.images],
            "coverage": float(self.coverage),
            "coverage_grid": np.asarray(self.coverage_grid, dtype=int).tolist(),
            "flags": int(self.flags),
            "pattern": dict(self.pattern),
        }


def intrinsics_from_dict(d: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """``(K, dist, (width, height))`` from a stored calibration dict.

    Raises
    ------
    InputError
        When the dict lacks K, dist or image_size or they have the wrong shape.
    """
    try:
        K = np.asarray(d["K"], dtype=np.float64)
        dist = np.asarray(d["dist"], dtype=np.float64).ravel()
        w, h = (int(v) for v in d["image_size"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"calibration result is incomplete or malformed: {exc}") from None
    if K.shape != (3, 3):
        raise InputError(f"calibration K must be 3x3, got shape {K.shape}")
    return K, dist, (w, h)


def board_object_points(pattern_size: tuple[int, int], square_size: float) -> np.ndarray:
    """The inner corners of a chessboard in its own plane, shape (cols*rows, 3), float32.

    Parameters
    ----------
    pattern_size : (cols, rows)
        Inner corners across and down, as OpenCV counts them.
    square_size : float
        Side of one square (any unit; millimetres in btfcap).
    """
    cols, rows = (int(v) for v in pattern_size)
    if cols < 2 or rows < 2:
        raise ValueError(f"a chessboard needs at least 2x2 inner corners, got {pattern_size}")
    if not square_size > 0:
        raise ValueError(f"square size must be positive, got {square_size}")
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32)
    pts = np.zeros((cols * rows, 3), np.float32)
    pts[:, :2] = grid * np.float32(square_size)
    return pts


def _to_gray_u8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            img = img[:, :, :3].mean(axis=2)
    if img.dtype != np.uint8:
        f = img.astype(np.float32)
        top = float(f.max()) if f.size else 1.0
        # Linear floats: encode them for the detector, which expects a display-like contrast.
        f = np.clip(f / (top if top > 0 else 1.0), 0.0, 1.0) ** (1 / 2.2)
        img = np.round(f * 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def detect_chessboard(
    image: np.ndarray, pattern_size: tuple[int, int], *, subpix_window: int = DEFAULT_SUBPIX_WINDOW
) -> np.ndarray | None:
    """Find a chessboard's inner corners to subpixel accuracy.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array
        uint8 (display values) or linear floats.
    pattern_size : (cols, rows)
        Inner corners across and down.
    subpix_window : int
        Half size of the ``cornerSubPix`` search window, pixels.

    Returns
    -------
    (cols*rows, 2) float32 or None
        Corner positions in pixels, in OpenCV's row-major order; None when not found.
    """
    gray = _to_gray_u8(image)
    size = (int(pattern_size[0]), int(pattern_size[1]))
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, size, flags=flags)
    if found:
        corners = cv2.cornerSubPix(
            gray, corners, (subpix_window, subpix_window), (-1, -1), _SUBPIX_CRITERIA
        )
        return corners.reshape(-1, 2).astype(np.float32)
    # The sector-based detector copes better with blur and strong perspective; it is
    # already subpixel accurate.
    found, corners = cv2.findChessboardCornersSB(
        gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE + cv2.CALIB_CB_EXHAUSTIVE
    )
    if found:
        return corners.reshape(-1, 2).astype(np.float32)
    return None


def coverage_grid(
    points: Sequence[np.ndarray], image_size: tuple[int, int], grid: tuple[int, int]
) -> np.ndarray:
    """Corners per cell of a ``grid`` = (cols, rows) partition of the frame, shape (rows, cols)."""
    w, h = image_size
    cols, rows = grid
    counts = np.zeros((rows, cols), dtype=np.int64)
    if not points:
        return counts
    p = np.concatenate([np.asarray(q, dtype=np.float64).reshape(-1, 2) for q in points])
    inside = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
    p = p[inside]
    cx = np.minimum((p[:, 0] * cols / w).astype(int), cols - 1)
    cy = np.minimum((p[:, 1] * rows / h).astype(int), rows - 1)
    np.add.at(counts, (cy, cx), 1)
    return counts


def _per_image_errors(
    obj: list[np.ndarray],
    img: list[np.ndarray],
    K: np.ndarray,
    dist: np.ndarray,
    rvecs: Sequence[np.ndarray],
    tvecs: Sequence[np.ndarray],
) -> np.ndarray:
    errs = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        d = proj.reshape(-1, 2) - i.reshape(-1, 2)
        errs.append(float(np.sqrt(np.mean(np.sum(d**2, axis=1)))))
    return np.asarray(errs)


def calibrate_points(
    object_points: Sequence[np.ndarray],
    image_points: Sequence[np.ndarray],
    image_size: tuple[int, int],
    *,
    names: Sequence[str] | None = None,
    flags: int = 0,
    outlier_factor: float = DEFAULT_OUTLIER_FACTOR,
    max_error_px: float | None = DEFAULT_MAX_ERROR_PX,
    min_images: int = 3,
    grid: tuple[int, int] = DEFAULT_COVERAGE_GRID,
    K_guess: np.ndarray | None = None,
) -> CalibrationResult:
    """Solve the intrinsics from known plane points and their images, rejecting outliers.

    Parameters
    ----------
    object_points : list of (N_j, 3) arrays
        Board points in the board's plane (z = 0), any length unit.
    image_points : list of (N_j, 2) arrays
        Their positions in each image, pixels.
    image_size : (width, height)
    names : list of str, optional
        One name per image for the report (default ``image0`` ...).
    flags : int
        ``cv2.CALIB_*`` flags passed to ``calibrateCamera``.
    outlier_factor, max_error_px : float
        An image whose RMS error exceeds ``outlier_factor`` × the median, or ``max_error_px``
        (None: no absolute limit), is rejected with that reason and the problem re-solved; this
        repeats until nothing more is rejected or only ``min_images`` remain.
    min_images : int
        Fewest images the solve accepts.
    grid : (cols, rows)
        Coverage grid over the frame.
    K_guess : (3, 3), optional
        Initial camera matrix (sets ``CALIB_USE_INTRINSIC_GUESS``).

    Raises
    ------
    InputError
        Fewer than ``min_images`` images, or mismatched point counts.
    """
    n = len(object_points)
    if len(image_points) != n:
        raise InputError(f"{n} sets of object points but {len(image_points)} sets of image points")
    names = list(names) if names is not None else [f"image{j}" for j in range(n)]
    if len(names) != n:
        raise InputError(f"{n} images but {len(names)} names")
    if n < min_images:
        raise InputError(
            f"calibration needs at least {min_images} images with a detected board, got {n}"
        )
    obj = [np.ascontiguousarray(np.asarray(o, np.float32).reshape(-1, 3)) for o in object_points]
    img = [np.ascontiguousarray(np.asarray(i, np.float32).reshape(-1, 1, 2)) for i in image_points]
    for j, (o, i) in enumerate(zip(obj, img, strict=True)):
        if len(o) != len(i) or len(o) < 4:
            raise InputError(f"{names[j]}: {len(o)} object points but {len(i)} image points")
    reports = [ImageReport(name=nm, detected=True, used=True) for nm in names]
    active = list(range(n))
    w, h = int(image_size[0]), int(image_size[1])
    solve_flags = int(flags)
    K0 = None
    if K_guess is not None:
        K0 = np.asarray(K_guess, np.float64).copy()
        solve_flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    elif flags & cv2.CALIB_FIX_ASPECT_RATIO:
        K0 = np.eye(3)  # aspect ratio fixed to fx/fy of the guess: 1
    while True:
        o_act = [obj[j] for j in active]
        i_act = [img[j] for j in active]
        Kin = None if K0 is None else K0.copy()
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            o_act, i_act, (w, h), Kin, None, flags=solve_flags
        )
        errs = _per_image_errors(o_act, i_act, K, dist, rvecs, tvecs)
        for j, e in zip(active, errs, strict=True):
            reports[j].error_px = float(e)
        med = float(np.median(errs))
        worst = int(np.argmax(errs))
        e = float(errs[worst])
        reason = ""
        if e > outlier_factor * med and len(errs) > 2:
            reason = f"reprojection error {e:.2f} px > {outlier_factor:g} x median {med:.2f} px"
        elif max_error_px is not None and e > max_error_px:
            reason = f"reprojection error {e:.2f} px > {max_error_px:g} px"
        if not reason or len(active) <= min_images:
            break
        j = active.pop(worst)
        reports[j].used = False
        reports[j].reason = reason
    used_pts = [img[j] for j in active]
    counts = coverage_grid(used_pts, (w, h), grid)
    return CalibrationResult(
        K=np.asarray(K, np.float64),
        dist=np.asarray(dist, np.float64).ravel(),
        image_size=(w, h),
        rms_px=float(rms),
        images=reports,
        coverage=float(np.mean(counts > 0)),
        coverage_grid=counts,
        rvecs=[np.asarray(r, np.float64).ravel() for r in rvecs],
        tvecs=[np.asarray(t, np.float64).ravel() for t in tvecs],
        flags=solve_flags,
    )


def _declared_too_big(path: Path, max_pixels: int) -> str | None:
    """Why a photo file is not decoded (its header declares too many pixels), or None."""
    try:
        with open(path, "rb") as f:
            size = header_size(f.read(1 << 18))
    except OSError:
        return None  # cv2 says it cannot be read
    if size is not None and size[0] * size[1] > max_pixels:
        return (
            f"its header declares {size[0]}x{size[1]} px, more than the limit of "
            f"{max_pixels / 1e6:.0f} MP (the session setting max_pixels); not decoded"
        )
    return None


def calibrate_images(
    images: Sequence[tuple[str, np.ndarray | str | Path]],
    pattern_size: tuple[int, int],
    square_size: float,
    *,
    flags: int = 0,
    outlier_factor: float = DEFAULT_OUTLIER_FACTOR,
    max_error_px: float | None = DEFAULT_MAX_ERROR_PX,
    grid: tuple[int, int] = DEFAULT_COVERAGE_GRID,
    subpix_window: int = DEFAULT_SUBPIX_WINDOW,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> CalibrationResult:
    """Detect the chessboard in each image and calibrate.

    Parameters
    ----------
    images : list of (name, image or path)
        Arrays as for :func:`detect_chessboard`, or files that OpenCV can read.
    pattern_size : (cols, rows)
        Inner corners of the chessboard.
    square_size : float
        Side of a square, millimetres.
    subpix_window : int
        Half size of the ``cornerSubPix`` window, pixels. Keep it well under half a square as
        seen in the photos: a window that reaches the board's border pulls the outer corners
        off (OpenCV's sample uses 11, which moves corners of its ``left02.jpg`` by up to 6 px).
    flags, outlier_factor, max_error_px, grid
        As for :func:`calibrate_points`.
    max_pixels : int
        A file whose header declares more pixels is not decoded (listed as not used).

    Returns
    -------
    CalibrationResult
        Images where no board was found, that cannot be read or whose size differs from the first
        readable one are listed as not used with the reason.

    Raises
    ------
    InputError
        Fewer than 3 images with a detected board.
    """
    template = board_object_points(pattern_size, square_size)
    reports: list[ImageReport] = []
    obj: list[np.ndarray] = []
    pts: list[np.ndarray] = []
    used_names: list[str] = []
    size: tuple[int, int] | None = None
    for name, src in images:
        if isinstance(src, str | Path):
            too_big = _declared_too_big(Path(src), max_pixels)
            if too_big:
                reports.append(ImageReport(name, False, reason=too_big))
                continue
            arr = cv2.imread(str(src), cv2.IMREAD_GRAYSCALE)
            if arr is None:
                reports.append(ImageReport(name, False, reason="cannot be read as an image"))
                continue
        else:
            arr = np.asarray(src)
        hw = (int(arr.shape[1]), int(arr.shape[0]))
        if size is None:
            size = hw
        elif hw != size:
            reports.append(
                ImageReport(
                    name, False, reason=f"size {hw[0]}x{hw[1]} differs from {size[0]}x{size[1]}"
                )
            )
            continue
        corners = detect_chessboard(arr, pattern_size, subpix_window=subpix_window)
        if corners is None:
            reports.append(
                ImageReport(
                    name, False, reason=f"no {pattern_size[0]}x{pattern_size[1]} chessboard found"
                )
            )
            continue
        reports.append(ImageReport(name, True))
        obj.append(template)
        pts.append(corners)
        used_names.append(name)
    if size is None or len(obj) < 3:
        why = "; ".join(f"{r.name}: {r.reason}" for r in reports if r.reason) or "no images"
        raise InputError(
            f"calibration needs at least 3 photos with a detected chessboard, "
            f"got {len(obj)} ({why})"
        )
    res = calibrate_points(
        obj,
        pts,
        size,
        names=used_names,
        flags=flags,
        outlier_factor=outlier_factor,
        max_error_px=max_error_px,
        grid=grid,
    )
    by_name = {r.name: r for r in res.images}
    res.images = [by_name.get(r.name, r) if r.detected else r for r in reports]
    res.pattern = {
        "inner_corners": [int(pattern_size[0]), int(pattern_size[1])],
        "square_mm": float(square_size),
    }
    return res
