"""The exposed field: the unexposed (collimated, shuttered) part found on an overview; a circle or a polygon."""

from __future__ import annotations

import math

import numpy as np

from carmcheck.image.detection.imageops import _block_mean, _dilate, _ds_to_full, _erode, _gauss
from carmcheck.image.detection.models import FieldMask


def find_field(pixels: np.ndarray) -> FieldMask:
    """Find the exposed field (circle or polygon) of a radiograph, or the whole image.

    The unexposed part of an image (outside a collimator or shutter) is a flat region at one end of
    the grey range that touches the image border; both ends are tried, so this does not depend on
    the display polarity.

    Parameters
    ----------
    pixels : (H, W) ndarray

    Returns
    -------
    FieldMask
    """
    s = _field_downsample(pixels.shape)
    return _field_from_overview(_block_mean(pixels, s).astype(np.float64), s, pixels.shape)


def _field_downsample(shape: tuple[int, int]) -> int:
    """Block size of :func:`find_field`'s ~256-pixel overview."""
    return max(1, int(round(max(shape) / 256)))


def _field_from_overview(ov: np.ndarray, s: int, shape: tuple[int, int]) -> FieldMask:
    """:func:`find_field` on its s x s block-mean overview ``ov`` (float64) of an image of ``shape``."""
    from scipy import ndimage as ndi

    h, w = shape
    sm = _gauss(ov, 1.0)
    lo, hi = np.percentile(sm, [1.0, 99.0])
    rng = hi - lo
    if not rng > 0:
        return FieldMask.full((h, w))
    resid = np.abs(ov - sm)
    outside = np.zeros(ov.shape, bool)
    min_area = 0.01 * ov.size
    for cand in (sm >= hi - 0.15 * rng, sm <= lo + 0.15 * rng):
        lab, n = ndi.label(cand)
        if n == 0:
            continue
        border_labels = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
        border_labels = border_labels[border_labels > 0]
        if border_labels.size == 0:
            continue
        areas = np.bincount(lab.ravel(), minlength=n + 1)[border_labels]
        keep = border_labels[areas >= min_area]
        if keep.size == 0:
            continue
        region = np.isin(lab, keep)
        rest = ~region
        # the field must be able to hold a phantom: at least a quarter of the image
        if rest.mean() < 0.25:
            continue
        # the unexposed region is flat (much less pixel noise than the field) and ends in a step
        # (a steep edge), unlike a dark corner of shading or anatomy
        noise_out = float(np.median(resid[region]))
        noise_in = float(np.median(resid[rest]))
        rim = region & ~_erode(region)
        rim[0, :] = rim[-1, :] = rim[:, 0] = rim[:, -1] = False
        steep = float(np.median(_grad_at(sm, rim))) >= 0.05 * rng if rim.any() else False
        if noise_out <= 0.5 * noise_in + 1e-3 * rng and steep:
            outside |= region
    if not outside.any():
        return FieldMask.full((h, w))
    # the 15 % band above marks the region; its edge is where the grey level is halfway between
    # the unexposed level and the field's
    out_level = float(np.median(ov[outside]))
    in_level = float(np.median(ov[~outside]))
    halfway = 0.5 * (out_level + in_level)
    near = _dilate(outside, 3)
    on_out_side = (ov >= halfway) if out_level > in_level else (ov <= halfway)
    outside = outside | (near & on_out_side)
    outside &= on_out_side | ~near  # the band pixels on the field side of halfway are inside
    inside = ~outside
    lab, n = ndi.label(inside)
    if n == 0:
        return FieldMask.full((h, w))
    areas = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    inside = _fill_holes(lab == (1 + int(np.argmax(areas))))
    if inside.mean() < 0.2:  # scattered pieces, not a field: do not trust the outside region
        return FieldMask.full((h, w))
    return _describe_field(inside, s, (h, w)).model_copy(update={"unexposed_level": out_level})


def _grad_at(img: np.ndarray, at: np.ndarray) -> np.ndarray:
    """``np.hypot(*np.gradient(img))[at]`` for pixels ``at`` (bool, same shape) off the image border,
    computed there only (the same central differences), (K,) ndarray."""
    yy, xx = np.nonzero(at)
    gy = (img[yy + 1, xx] - img[yy - 1, xx]) / 2.0
    gx = (img[yy, xx + 1] - img[yy, xx - 1]) / 2.0
    return np.hypot(gx, gy)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``scipy.ndimage.binary_fill_holes(mask)``: the mask with every part of its complement that is
    not 4-connected to the image border set, by OpenCV's labelling (the same pixels, ~4x faster)."""
    import cv2

    bg = ~mask
    _, lab = cv2.connectedComponents(bg.astype(np.uint8), connectivity=4)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    open_ = np.zeros(int(lab.max()) + 1, bool)
    open_[edge] = True
    open_[0] = False  # (the label of the mask's own pixels)
    return ~open_[lab]


def _describe_field(inside: np.ndarray, s: int, shape: tuple[int, int]) -> FieldMask:
    import cv2

    hh, ww = inside.shape
    edge = inside & ~_erode(inside)
    yy, xx = np.nonzero(edge)
    on_border = (yy == 0) | (xx == 0) | (yy == hh - 1) | (xx == ww - 1)
    # the boundary between an inside pixel and an outside pixel lies half a pixel outward
    fx, fy = _ds_to_full(xx[~on_border].astype(float), s), _ds_to_full(yy[~on_border].astype(float), s)
    if fx.size >= 20:
        # algebraic circle fit, refitted without the edge points that a BB or an object at the
        # field edge pulled inward; a circle when nearly all edge points lie on it
        use = np.ones(fx.size, bool)
        for _ in range(3):
            A = np.column_stack([fx[use], fy[use], np.ones(use.sum())])
            sol, *_ = np.linalg.lstsq(A, fx[use] ** 2 + fy[use] ** 2, rcond=None)
            cx, cy = sol[0] / 2, sol[1] / 2
            r2 = sol[2] + cx**2 + cy**2
            if r2 <= 0:
                break
            r = math.sqrt(r2)
            dev = np.hypot(fx - cx, fy - cy) - r
            use = np.abs(dev) <= 1.5 * s
            if use.sum() < 20:
                break
        else:
            if use.mean() >= 0.9:
                # notches (BBs at the edge) are inside the circle: they are excluded by the mask
                return FieldMask(kind="circle", centre_xy=(float(cx), float(cy)), radius_px=float(r + 0.5 * s))
    contours, _ = cv2.findContours(inside.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return FieldMask.full(shape)
    c = max(contours, key=cv2.contourArea)
    approx = cv2.approxPolyDP(c, 1.5, True).reshape(-1, 2).astype(float)
    verts = [(float(_ds_to_full(x, s)), float(_ds_to_full(y, s))) for x, y in approx]
    return FieldMask(kind="polygon", vertices_xy=verts)
