"""Colour channels of a texture: a linear RGB image in a fixed orthonormal colour basis.

Texture statistics treat each channel independently, in a basis fixed for a whole BTF (the
identity, plain linear RGB, by default; or the PCA of its slices, :func:`color_basis`), so that
the statistics of its slices are comparable (:mod:`processing.texture.statistics`).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["check_basis", "check_image", "color_basis", "from_channels", "to_channels"]


def check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must be H x W x 3 (linear RGB), got shape {image.shape}")
    if not np.issubdtype(image.dtype, np.number) or np.iscomplexobj(image):
        raise ValueError(f"{name} must be real numbers, got dtype {image.dtype}")
    image = image.astype(np.float32, copy=False)
    finite = np.isfinite(image)
    if not finite.all():
        bad = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"{name} has non-finite values (first at {bad}: {image[bad]})")
    return image


def check_basis(basis: np.ndarray | None) -> np.ndarray:
    if basis is None:
        return np.eye(3)
    basis = np.asarray(basis, dtype=np.float64)
    if basis.shape != (3, 3) or not np.isfinite(basis).all():
        raise ValueError(f"colour basis must be a finite 3x3 matrix, got shape {basis.shape}")
    err = np.abs(basis @ basis.T - np.eye(3)).max()
    if err > 1e-5:
        raise ValueError(f"colour basis rows must be orthonormal (|B B^T - I| = {err:.2g})")
    return basis


def to_channels(image: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(H, W, 3) image -> (3, H, W) float32 channels in ``basis``."""
    if np.array_equal(basis, np.eye(3)):
        return np.ascontiguousarray(np.moveaxis(image, -1, 0))
    return np.einsum("cj,hwj->chw", basis.astype(np.float32), image, optimize=True)


def from_channels(channels: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(3, H, W) channels in ``basis`` -> (H, W, 3) float32 linear RGB."""
    if np.array_equal(basis, np.eye(3)):
        return cv2.merge(list(np.asarray(channels, dtype=np.float32)))  # 5x moveaxis + copy
    return np.einsum("cj,chw->hwj", basis.astype(np.float32), channels, optimize=True)


def color_basis(images: Sequence[np.ndarray] | np.ndarray, max_pixels: int = 1 << 20) -> np.ndarray:
    """A fixed decorrelating colour basis (PCA of linear RGB) for a set of slices.

    Parameters
    ----------
    images : sequence of (H, W, 3) arrays, or one (..., 3) array
        Slices of one BTF (linear RGB).
    max_pixels : int
        At most this many pixels (a regular subsample) enter the covariance.

    Returns
    -------
    (3, 3) float64
        Orthonormal rows, the principal axes by decreasing variance; each row's largest
        component is positive (so axis 0 is a luminance-like sum for typical materials).
    """
    if isinstance(images, np.ndarray):
        images = [images]
    pix = [_check_any_image(im).reshape(-1, 3) for im in images]
    allpix = np.concatenate(pix, axis=0)
    step = max(1, allpix.shape[0] // max_pixels)
    sample = allpix[::step].astype(np.float64)
    if sample.shape[0] < 2:
        raise ValueError("color_basis needs at least 2 pixels")
    cov = np.cov(sample, rowvar=False)
    vals, vecs = np.linalg.eigh(cov)
    basis = vecs[:, ::-1].T.copy()
    for row in basis:
        if row[np.argmax(np.abs(row))] < 0:
            row *= -1
    return basis


def _check_any_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.shape[-1:] != (3,):
        raise ValueError(f"expected linear RGB (..., 3), got shape {image.shape}")
    if not np.isfinite(image).all():
        raise ValueError("image has non-finite values")
    return image
