"""Small image operations of the detection stages: block means, blurs, binary morphology, noise."""

from __future__ import annotations

import math

import numpy as np


def _block_mean(img: np.ndarray, s: int) -> np.ndarray:
    """Mean over s x s blocks (the ragged last row/column of blocks is dropped), float32."""
    import cv2

    a = np.ascontiguousarray(img, dtype=np.float32)
    if s == 1:
        return a
    h, w = a.shape
    hh, ww = h // s * s, w // s * s
    # INTER_AREA with an integer factor is exactly the block mean
    return cv2.resize(a[:hh, :ww], (ww // s, hh // s), interpolation=cv2.INTER_AREA)


def _gauss(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur, edges replicated, float64 out.

    OpenCV (several times faster than scipy.ndimage) in single precision: its float32 path is
    ~5x faster than float64, and the blurred overviews only feed thresholds and rankings.
    """
    import cv2

    k = 2 * int(math.ceil(4.0 * sigma)) + 1
    out = cv2.GaussianBlur(np.asarray(img, dtype=np.float32), (k, k), sigma, sigma,
                           borderType=cv2.BORDER_REPLICATE)
    return out.astype(np.float64)


def _ds_to_full(idx: np.ndarray, s: int) -> np.ndarray:
    """Pixel index on an s-times block-mean overview -> full-resolution coordinate."""
    return idx * s + (s - 1) / 2.0


def _erode(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """``scipy.ndimage.binary_erosion(mask, iterations=iterations)`` (cross element, outside the
    image False), by OpenCV: the same pixels, ~10x faster."""
    import cv2

    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return cv2.erode(mask.astype(np.uint8), cross, iterations=iterations,
                     borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def _dilate(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """``scipy.ndimage.binary_dilation(mask, iterations=iterations)``, by OpenCV (see :func:`_erode`)."""
    import cv2

    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return cv2.dilate(mask.astype(np.uint8), cross, iterations=iterations,
                      borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def _max_filter(img: np.ndarray, size: int) -> np.ndarray:
    """``scipy.ndimage.maximum_filter(img, size=size, mode="nearest")``, by OpenCV (same values)."""
    import cv2

    return cv2.dilate(np.asarray(img), np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)


def _nearest_index(mask: np.ndarray) -> np.ndarray:
    """For every pixel, the flat index of a nearest True pixel of ``mask`` (H, W), (H, W) int64.

    OpenCV's 5 x 5 chamfer distance with pixel labels (labels number the True pixels in raster
    order): ~4x faster than ``scipy.ndimage.distance_transform_edt(..., return_indices=True)``;
    the pixel found is within ~2 px of the exactly nearest one, True pixels map to themselves.
    """
    import cv2

    _, lab = cv2.distanceTransformWithLabels((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                             labelType=cv2.DIST_LABEL_PIXEL)
    return np.flatnonzero(mask).take(lab.astype(np.int64) - 1)


def _robust_noise(img: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Pixel noise from neighbour differences (insensitive to smooth structure), image units."""
    d = np.diff(img.astype(np.float64), axis=1)
    if mask is not None:
        m = mask[:, 1:] & mask[:, :-1]
        d = d[m]
    d = d.ravel()
    if d.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))
