"""The OpenCV morphology, blur and mask helpers of carmcheck.image.detect against their slow references.

Each fast helper must give exactly what the scipy / plain numpy form gives (the detector was tuned
with those), on random masks and images of random sizes, including masks touching the border;
the nearest-pixel index is the one approximation, bounded against scipy's exact transform.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from carmcheck.image.detection import candidates as candmod
from carmcheck.image.detection import field as fieldmod
from carmcheck.image.detection import imageops as imgops
from carmcheck.image.detection import models


def _masks(seed: int, count: int = 40):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        shape = (int(rng.integers(5, 90)), int(rng.integers(5, 90)))
        smooth = ndi.gaussian_filter(rng.random(shape), rng.uniform(0.5, 4.0))
        yield rng, smooth > np.quantile(smooth, rng.uniform(0.2, 0.8))


@pytest.mark.parametrize("iterations", [1, 2, 5])
def test_erode_and_dilate_equal_scipy(iterations):
    for _, m in _masks(iterations):
        assert np.array_equal(imgops._erode(m, iterations), ndi.binary_erosion(m, iterations=iterations))
        assert np.array_equal(imgops._dilate(m, iterations), ndi.binary_dilation(m, iterations=iterations))


def test_max_filter_equals_scipy():
    for rng, m in _masks(7):
        img = rng.normal(size=m.shape) + 3.0 * m
        for size in (3, 5, 7):
            assert np.array_equal(imgops._max_filter(img, size), ndi.maximum_filter(img, size=size, mode="nearest"))


def test_fill_holes_and_rim_gradient_equal_scipy_and_numpy():
    for rng, m in _masks(11, 60):
        holes = m & (rng.random(m.shape) > 0.1)  # pinholes, and masks with none
        for mask in (m, holes, ~holes, np.zeros_like(m), np.ones_like(m)):
            assert np.array_equal(fieldmod._fill_holes(mask), ndi.binary_fill_holes(mask))
        img = ndi.gaussian_filter(rng.normal(size=m.shape), 1.5)
        at = m & ~ndi.binary_erosion(m)
        at[0, :] = at[-1, :] = at[:, 0] = at[:, -1] = False
        assert np.array_equal(fieldmod._grad_at(img, at), np.hypot(*np.gradient(img)[::-1])[at])


def test_circle_mask_equals_distance_test():
    rng = np.random.default_rng(3)
    for _ in range(20):
        h, w = int(rng.integers(20, 300)), int(rng.integers(20, 300))
        cx, cy, r = rng.uniform(-20, w + 20), rng.uniform(-20, h + 20), rng.uniform(1, 200)
        f = models.FieldMask(kind="circle", centre_xy=(cx, cy), radius_px=r)
        yy, xx = np.mgrid[:h, :w]
        ref = np.hypot(xx - cx, yy - cy) <= r
        got = f.mask((h, w))
        # a pixel centre within 1e-9 px of the circle may round either way
        edge = np.abs(np.hypot(xx - cx, yy - cy) - r) < 1e-9
        assert np.array_equal(got[~edge], ref[~edge])


def test_gauss_single_precision_matches_double():
    import cv2

    rng = np.random.default_rng(11)
    img = ndi.gaussian_filter(rng.normal(size=(120, 90)), 2.0) * 1000.0 + 3000.0
    for sigma in (1.0, 2.5, 8.8):
        k = 2 * int(np.ceil(4.0 * sigma)) + 1
        ref = cv2.GaussianBlur(img, (k, k), sigma, sigma, borderType=cv2.BORDER_REPLICATE)
        got = imgops._gauss(img, sigma)
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=0)


def test_overview_contrast_matches_dense_reference():
    rng = np.random.default_rng(5)
    norm = rng.normal(size=(200, 180))
    yy, xx = np.mgrid[:200, :180]
    for cy, cx, r in ((50, 60, 4.0), (120, 100, 7.0), (3, 175, 3.0)):
        norm += 20.0 * (np.hypot(xx - cx, yy - cy) <= r)
    blobs = np.array([[50, 60, 4.0 / np.sqrt(2)], [120, 100, 7.0 / np.sqrt(2)], [3, 175, 3.0 / np.sqrt(2)],
                      [150, 30, 2.0]])
    shifts = np.stack([blobs[:, :2] + d for d in ((0, 0), (-1.4, 2.2), (3, -3))])

    def slow(centre, sigma):
        r = sigma * np.sqrt(2.0)
        half = int(np.ceil(2.2 * blobs[:, 2].max() * np.sqrt(2.0))) + 1
        iy, ix = int(np.rint(centre[0])), int(np.rint(centre[1]))
        off = np.arange(-half, half + 1)
        rows = np.clip(iy + off, 0, 199)
        cols = np.clip(ix + off, 0, 179)
        p = norm[np.ix_(rows, cols)]
        rho = np.hypot(*np.meshgrid(off, off, indexing="ij")) / r
        return p[rho <= 0.7].mean(), p[(rho >= 1.5) & (rho <= 2.2)].mean()

    got = candmod._overview_contrast(norm, blobs, centres=shifts)
    ring = candmod._overview_contrast(norm, blobs, ring_only=True)
    for k in range(len(shifts)):
        for i in range(len(blobs)):
            mi, mo = slow(shifts[k, i], blobs[i, 2])
            assert got[k, i] == pytest.approx(mi - mo, rel=1e-5, abs=1e-5)
            if k == 0:
                assert ring[i] == pytest.approx(mo, rel=1e-5, abs=1e-5)


def test_nearest_index_points_at_a_near_mask_pixel():
    # not exact like the helpers above (a chamfer distance): every pixel gets a mask pixel within
    # 3 % + 1 px of the exactly nearest one's distance (scipy's EDT), mask pixels themselves
    for _, m in _masks(13, 60):
        if not m.any():
            continue
        idx = imgops._nearest_index(m)
        assert idx.shape == m.shape and idx.dtype == np.int64
        assert m.ravel()[idx].all()
        assert np.array_equal(idx[m], np.flatnonzero(m))
        rows, cols = np.indices(m.shape)
        exact = ndi.distance_transform_edt(~m)
        found = np.hypot(idx // m.shape[1] - rows, idx % m.shape[1] - cols)
        assert np.all(found <= 1.03 * exact + 1.0 + 1e-9), float(np.max(found - exact))
