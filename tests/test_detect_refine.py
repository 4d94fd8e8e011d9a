"""Refinement stage (carmcheck.image.detect._refine / _refine_group): batching, monomial normal
equations, row dots, and the early stop of noise candidates."""

import sys
from pathlib import Path

import numpy as np

from carmcheck.image.detection.refine import _batch_classes, _patch_basis, _refine, _refine_group, _rowdot

sys.path.insert(0, str(Path(__file__).parent))
from test_detect import synth  # noqa: E402


def test_gram_of_monomials_equals_pair_products():
    # the normal matrix of a masked cubic fit, from the mask's monomial sums
    for half in (18, 30):
        *_, bmodel, mono, gram = _patch_basis(half, 3)
        rng = np.random.default_rng(half)
        m = (rng.random((3, len(bmodel))) > 0.4).astype(np.float64)
        direct = np.einsum("np,pi,pj->nij", m, bmodel.astype(np.float64), bmodel.astype(np.float64))
        via = (m @ mono.astype(np.float64))[:, gram]
        np.testing.assert_allclose(via, direct, rtol=2e-6, atol=1e-6)


def test_patch_basis_powers_equal_the_elementwise_ones():
    # the basis takes the powers of the 2 half + 1 coordinate values and gathers them: the same
    # values (bit for bit) as the powers of every pixel's coordinates
    for half in (6, 18, 24, 31, 48, 66, 72, 90):
        for order in (1, 3):
            _, ox, oy, gx, gy, _, _, bmodel, mono, _ = _patch_basis(half, order)
            u, v = gx / half, gy / half
            terms = [np.ones_like(u)]
            for deg in range(1, order + 1):
                terms += [u ** (deg - k) * v**k for k in range(deg + 1)]
            expo = [(deg - k, k) for deg in range(2 * order + 1) for k in range(deg + 1)]
            u64, v64 = u.astype(np.float64), v.astype(np.float64)
            ref_mono = np.stack([u64**a * v64**b for a, b in expo], axis=1).astype(np.float32)
            assert np.array_equal(bmodel, np.stack(terms, axis=1)) and bmodel.dtype == np.float32
            assert np.array_equal(mono, ref_mono) and mono.dtype == np.float32


def test_rowdot_equals_the_sum_of_products():
    rng = np.random.default_rng(1)
    a, b = rng.standard_normal((2, 7, 300)).astype(np.float32)
    np.testing.assert_allclose(_rowdot(a, b), np.sum(a.astype(np.float64) * b, axis=1), rtol=1e-5, atol=1e-4)


def test_batches_are_contiguous_runs_of_all_classes():
    halves, counts = np.array([18, 24, 30, 42, 48, 66]), np.array([1, 22, 2, 7, 5, 10])
    runs = _batch_classes(halves, counts)
    np.testing.assert_array_equal(np.concatenate(runs), halves)
    # a lone small class joins its neighbour; the many small BBs are not put in huge patches
    assert any(18 in r and 24 in r for r in runs)
    assert not any(24 in r and 66 in r for r in runs)


def test_batched_classes_equal_separate_groups():
    # classes refined in one batch (patches of the largest) give the figures of each class
    # refined alone (to rounding): they keep their own radius cap, stop and re-centring
    rng = np.random.default_rng(5)
    truth = np.array([[60.3, 70.6], [150.2, 160.7], [238.6, 92.4], [200.4, 250.1]])
    radii = np.array([6.0, 8.5, 12.0, 7.5])
    img = synth((300, 300), truth, radii, shading=0.5, rng=rng)
    sig = -img.astype(np.float32)
    start = truth + np.array([[0.8, -0.6], [-0.7, 0.4], [1.1, 0.9], [-0.3, -1.0]])
    r0 = radii * np.array([1.1, 0.9, 1.05, 0.95])
    cls = np.ceil(np.ceil(2.4 * r0 + 3.0) / 6.0).astype(int) * 6
    kw = dict(max_iter=12, zero_level=0.0, inside=None)
    batched = _refine_group(sig, start, r0, half=int(cls.max()), classes=cls, **kw)
    for h in np.unique(cls):
        i = np.flatnonzero(cls == h)
        alone = _refine_group(sig, start[i], r0[i], half=int(h), **kw)
        np.testing.assert_allclose(batched["centre"][i], alone["centre"], atol=1e-4)
        for key in ("radius", "peak", "peak_abs", "roundness", "fit_rms"):
            np.testing.assert_allclose(batched[key][i], alone[key], rtol=1e-4, err_msg=key)
        # the annulus MAD is an order statistic: a pixel the rounding moves across the outlier
        # cut moves it to a neighbouring value
        np.testing.assert_allclose(batched["noise_abs"][i], alone["noise_abs"], rtol=3e-3)


def test_noise_candidates_stop_early_and_are_reported_as_noise_level():
    # a candidate on pure noise stops after the second background fit (its figures are those
    # of where it stopped); the BBs beside it are refined as without it
    rng = np.random.default_rng(11)
    truth = np.array([[80.4, 90.2], [200.7, 180.3]])
    img = synth((300, 300), truth, np.array([8.0, 8.0]), rng=rng)
    sig = -img.astype(np.float32)
    c0 = np.vstack([truth + 0.5, [[150.0, 60.0]]])
    r0 = np.array([8.0, 8.0, 8.0])
    out = _refine(sig, c0, r0, max_iter=12, zero_level=0.0)
    ref = _refine(sig, c0[:2], r0[:2], max_iter=12, zero_level=0.0)
    snr = out["peak_abs"] / out["noise_abs"]
    assert abs(snr[2]) < 3.0 <= snr[:2].min()
    np.testing.assert_allclose(out["centre"][:2], ref["centre"], atol=1e-6)
    np.testing.assert_allclose(out["centre"][:2], truth, atol=0.1)
