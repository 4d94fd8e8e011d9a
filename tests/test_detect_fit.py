"""The forward-model fit's helpers (carmcheck.image.detect._fit_*) against slow reference forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carmcheck.image.detection import fit as fitmod
from carmcheck.image.detection import refine as refinemod


def _rows(rng, n, m):
    v = rng.standard_normal((n, m)) * rng.uniform(0.1, 10.0) + (rng.random((n, m)) < 0.05) * 40.0
    mask = rng.random((n, m)) < rng.uniform(0.05, 1.0)
    if n > 1:
        mask[0] = False  # an empty row
        mask[1, :] = False
        mask[1, : min(3, m)] = True  # a tiny one
    return v, mask


@pytest.mark.parametrize("m", [17, 255, 256, 900, 3000])
def test_run_medians_and_fit_noise_equal_masked_median_and_mad(m):
    # the fit's medians (one gather of the masked values, paired-kth partitions) against
    # _masked_median / _masked_mad: the same values, bit for bit, also with NaNs, ties, empty rows
    rng = np.random.default_rng(m)
    for trial in range(40):
        n = int(rng.integers(1, 30))
        v, mask = _rows(rng, n, m)
        if trial % 3 == 0:
            v = np.round(v, 1)  # ties
        if trial % 5 == 0:
            v[rng.random((n, m)) < 0.02] = np.nan
        if trial % 7 == 0:
            v[0 if n == 1 else n - 1, : m // 2] = np.nan  # a row mostly NaN
        cnt = np.count_nonzero(mask, axis=1)
        got = fitmod._run_medians(v.ravel()[np.flatnonzero(mask)], cnt, m)
        np.testing.assert_array_equal(got, refinemod._masked_median(v, mask))
        z = np.nan_to_num(v, nan=0.5)
        mod = np.abs(rng.standard_normal((n, m))) * 10.0 ** rng.uniform(-2, 8)
        for squared in (False, True):
            sd, lvl = fitmod._fit_noise(z, mod, mask, squared=squared)
            np.testing.assert_array_equal(sd, refinemod._masked_mad(z, mask))
            ref = np.sqrt(np.abs(np.nan_to_num(refinemod._masked_median(mod, mask))))
            if squared:
                ref = ref**2
            # the level is only needed where it sets the outlier threshold
            np.testing.assert_array_equal(np.maximum(sd, 0.01 * lvl), np.maximum(sd, 0.01 * ref))


def test_fit_noise_takes_the_level_where_it_sets_the_threshold():
    # a noise-free row (robust sigma 0): the threshold is 0.01 of the level, computed exactly
    z = np.zeros((2, 300))
    z[1] = np.linspace(-1, 1, 300)
    mod = np.full((2, 300), 400.0)
    mask = np.ones((2, 300), bool)
    sd, lvl = fitmod._fit_noise(z, mod, mask, squared=False)
    assert sd[0] == 0.0 and lvl[0] == 20.0
    sd, lvl = fitmod._fit_noise(z, mod, mask, squared=True)
    assert lvl[0] == 400.0


def test_fft_size_is_the_smallest_even_5_smooth_length():
    def smooth(x):
        for p in (2, 3, 5):
            while x % p == 0:
                x //= p
        return x == 1

    for n in range(1, 1200):
        s = fitmod._fft_size(n)
        assert s >= n and s % 2 == 0 and smooth(s)
        assert not any(smooth(t) for t in range(max(n, 2) + (max(n, 2) & 1), s, 2))


@pytest.mark.parametrize("half", [8, 20, 36, 60, 80])
def test_fit_basis_is_the_per_call_construction(half):
    # the cached grid: the widest window is a prefix of the distance-ordered square (the same
    # pixels in the same order as taking the disc first), the bases those of the pixels
    dist, gx, gy, ogx, ogy, A, AA, tri_i, tri_j, pmap, L, au, fq = fitmod._fit_basis(half)
    off = np.arange(-half, half + 1)
    ry, rx = np.meshgrid(off.astype(float), off.astype(float), indexing="ij")
    for rad in (0.6 * half, half - 1.0, float(half), half * 1.5):
        disc = np.hypot(rx, ry) <= rad
        x, y = rx[disc], ry[disc]
        order = np.argsort(x * x + y * y, kind="stable")
        x, y = x[order], y[order]
        M = int(np.searchsorted(dist, rad, side="right"))
        np.testing.assert_array_equal(gx[:M], x)
        np.testing.assert_array_equal(gy[:M], y)
        np.testing.assert_array_equal(ogx[:M], x.astype(np.int64))
        u, v = x / half, y / half
        ex = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3)][:fitmod._FIT_BG_TERMS]
        ref = np.stack([u**i * v**j for i, j in ex], axis=1)
        np.testing.assert_allclose(A[:M], ref, rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(AA[:M][:, pmap], A[:M][:, tri_i] * A[:M][:, tri_j], rtol=1e-14, atol=1e-15)
    assert not A.flags.writeable and not dist.flags.writeable
    assert len(au) == L and len(fq) == L // 2 + 1 and L % 2 == 0


def _blurred(R, sg, k, L, step=0.2):
    # the blurred sphere profile on the full even grid of period L (the reference form)
    au = np.abs((np.arange(L) - L * (np.arange(L) >= L // 2)) * step)
    fq = np.fft.rfftfreq(L, d=step)
    qn = au / R
    q0 = np.where(qn < 1.0, 1.0 - np.exp(-k * np.sqrt(np.clip(1.0 - qn * qn, 0.0, None))), 0.0)
    return np.fft.irfft(np.fft.rfft(q0) * np.exp(-2.0 * math.pi**2 * (sg * fq) ** 2), n=L)


@pytest.mark.parametrize("half", [12, 20, 36, 56, 72])
def test_fit_grid_period_leaves_the_profile_free_of_wrap_around(half):
    # the grid's period L is shorter than the window: the profile is read out to r0 + 8 px plus a
    # centre move; with the largest disc (1.5 r0) and the widest blur (sigma 4) it equals the
    # profile of a 4x longer period there to rounding. (At the narrowest blur, sigma 0.3, the
    # Gaussian's transform is cut at the grid's Nyquist frequency at e^-11: its ringing wraps
    # differently with the period, ~1e-10 of the profile, as it did at the former power-of-2 L.)
    L = fitmod._fit_basis(half)[10]
    r0 = (half - 4.0) / fitmod.FIT_WINDOW
    need = int(math.ceil((r0 + 10.0) / 0.2))
    assert need <= L // 2 - 2
    for R, sg, tol in ((1.5 * r0, 4.0, 1e-14), (0.5 * r0, 4.0, 1e-14), (r0, 1.0, 1e-14), (1.5 * r0, 0.3, 1e-9)):
        short = _blurred(R, sg, 2.0, L)[:need]
        long_ = _blurred(R, sg, 2.0, 4 * L)[:need]
        np.testing.assert_allclose(short, long_, rtol=0, atol=tol)


def test_fit_disc_samples_mirror_into_the_full_grid():
    # the profile is computed on its disc's first K samples and mirrored (sample L - j is j):
    # the same sequence as on the whole grid
    L, K = 450, 80
    au = fitmod._fit_basis(36)[11]
    R = np.array([0.2 * (K - 1) - 0.01, 9.0, 3.3])
    qn = au[None, :] / R[:, None]
    full = np.where(qn < 1.0, 1.0 - np.exp(-2.0 * np.sqrt(np.clip(1.0 - qn * qn, 0.0, None))), 0.0)
    hp = full[:, :K]
    even = np.zeros((3, L))
    even[:, :K] = hp
    even[:, L - K + 1:] = hp[:, :0:-1]
    np.testing.assert_array_equal(even, full)


def test_fit_of_small_bbs_whose_shadow_reach_exceeds_the_window():
    # r0 < 5.6 px: r0 + 8 px reaches past the window (1.8 r0 + 2 px + 1.5); the shadow's pixels
    # are then the whole window
    from scipy import ndimage as ndi

    yy, xx = np.mgrid[0:80, 0:80].astype(float)
    centres = np.array([[25.3, 30.6], [55.8, 48.2]])
    att = np.zeros((80, 80))
    for (cx, cy), r in zip(centres, (3.0, 4.0)):
        rho2 = (xx - cx) ** 2 + (yy - cy) ** 2
        att += 0.3 * 2.0 * np.sqrt(np.clip(r * r - rho2, 0.0, None))
    img = ndi.gaussian_filter(1000.0 * np.exp(-att), 0.7)
    fit = fitmod._fit_profile(-img, centres + 0.2, np.array([3.0, 4.0]), zero_level=0.0, inside=None,
                         others_xy=centres, others_r=np.array([3.0, 4.0]))
    assert fit["ok"].all()
    assert np.hypot(*(fit["centre"] - centres).T).max() < 0.1
