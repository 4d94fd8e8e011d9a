"""BB detection: sub-pixel accuracy from ground truth, rejections, field, polarity, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from carmcheck.image.detect import (
    DetectionResult,
    FieldMask,
    detect_bbs,
    expected_diameter_px,
    expected_diameter_range_px,
    find_field,
)
from carmcheck.errors import InputError
from carmcheck.image.detection import classify as classifymod
from carmcheck.image.detection import fit as fitmod


def synth(shape, centres, radii, *, I0=4000.0, mu_per_px=0.15, blur=0.7, rng=None, field_radius=None,
          shading=0.0, elongated=(), offset=24.0):
    """A radiograph of steel spheres: Beer-Lambert on the analytic sphere chord 2 sqrt(r^2 - rho^2),
    supersampled 4x4, multiplicative shading, Gaussian blur, Poisson noise (when ``rng``)."""
    h, w = shape
    att = np.zeros(shape)
    o = (np.arange(4) + 0.5) / 4 - 0.5

    def add(cx, cy, r, a=1.0, b=1.0, ang=0.0):
        ext = int(max(a, b) * r) + 3
        x0, y0 = int(cx) - ext, int(cy) - ext
        yy, xx = np.mgrid[y0:y0 + 2 * ext + 1, x0:x0 + 2 * ext + 1]
        X = xx[..., None, None] + o[None, None, None, :] - cx
        Y = yy[..., None, None] + o[None, None, :, None] - cy
        u = (np.cos(ang) * X + np.sin(ang) * Y) / a
        v = (-np.sin(ang) * X + np.cos(ang) * Y) / b
        ch = 2 * np.sqrt(np.clip(r**2 - u**2 - v**2, 0, None))
        att[y0:y0 + 2 * ext + 1, x0:x0 + 2 * ext + 1] += -np.log(np.exp(-mu_per_px * ch).mean(axis=(2, 3)))

    for (cx, cy), r in zip(centres, radii):
        add(cx, cy, r)
    for cx, cy, r, a, b, ang in elongated:
        add(cx, cy, r, a, b, ang)
    yy, xx = np.mgrid[:h, :w]
    I = I0 * np.exp(-att) * (1 + shading * (xx / w - 0.5) + 0.5 * shading * (yy / h - 0.5) ** 2)
    if field_radius is not None:
        I = I * (np.hypot(xx - (w - 1) / 2, yy - (h - 1) / 2) <= field_radius)
    I = ndi.gaussian_filter(I, blur)
    if rng is not None:
        I = rng.poisson(I).astype(float)
    return (I + offset).astype(np.float32)


def grid(n=5, step=90, start=80, jitter=12, rng=None):
    rng = rng or np.random.default_rng(7)
    g = np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1).reshape(-1, 2) * step + start
    return g + rng.uniform(-jitter, jitter, g.shape)


def nearest(det: DetectionResult, truth: np.ndarray):
    from scipy.spatial import cKDTree

    d, j = cKDTree(truth).query(det.points_px())
    return d, j


def test_expected_diameter():
    assert expected_diameter_px(2.0, 4800, 650) == pytest.approx(2 * 4800 / 650)
    lo, hi = expected_diameter_range_px(np.array([2.0, 4.0]), 4800, source_object_mm_range=(500, 800), tolerance=0.2)
    assert lo == pytest.approx(2 * 4800 / 800 * 0.8) and hi == pytest.approx(4 * 4800 / 500 * 1.2)


def test_noise_free_centres_are_exact():
    c = grid()
    r = np.full(len(c), 9.0)
    img = synth((512, 512), c, r, shading=0.3)
    det = detect_bbs(img, diameter_px_range=(12, 30))
    d, j = nearest(det, c)
    assert len(det.bbs) == len(c) and len(set(j)) == len(c)
    assert np.sqrt(np.mean(d**2)) < 0.01
    assert det.polarity == "dark" and det.field.kind == "full"
    # the diameter estimate is the half-maximum one: within 10 % of the true shadow
    np.testing.assert_allclose(det.diameters_px(), 18.0, rtol=0.1)


def test_poisson_noise_rms_below_target(rng):
    c = grid()
    img = synth((512, 512), c, np.full(len(c), 9.0), rng=rng, shading=0.3)
    det = detect_bbs(img, diameter_px_range=(12, 30))
    d, _ = nearest(det, c)
    assert len(det.bbs) == len(c)
    assert np.sqrt(np.mean(d**2)) < 0.05
    assert all(b.snr > 10 and 0.9 < b.roundness <= 1 and b.contrast > 0 for b in det.bbs)


def test_same_image_same_answer_bit_for_bit(rng):
    img = synth((384, 384), grid(4), np.full(16, 9.0), rng=rng)
    a = detect_bbs(img, diameter_px_range=(12, 30)).model_dump_json()
    b = detect_bbs(img.copy(), diameter_px_range=(12, 30)).model_dump_json()
    assert a == b


def test_bright_polarity_is_found_and_located(rng):
    c = grid(4)
    img = synth((384, 384), c, np.full(16, 9.0), rng=rng)
    inv = (img.max() + 10.0) - img
    det = detect_bbs(inv, diameter_px_range=(12, 30))
    assert det.polarity == "bright" and det.polarity_source == "auto"
    d, _ = nearest(det, c)
    assert len(det.bbs) == 16 and np.sqrt(np.mean(d**2)) < 0.08
    # told the wrong polarity, nothing BB-like is found
    assert detect_bbs(inv, diameter_px_range=(12, 30), polarity="dark").bbs == []


def test_circular_field_is_found_and_its_outside_excluded(rng):
    c = np.vstack([grid(5, step=80, start=100), [[30.0, 30.0]]])  # the last one is outside the field
    img = synth((512, 512), c, np.full(len(c), 8.0), rng=rng, field_radius=240)
    f = find_field(img)
    assert f.kind == "circle"
    assert f.radius_px == pytest.approx(240, abs=2.0)
    assert f.centre_xy == pytest.approx((255.5, 255.5), abs=1.0)
    det = detect_bbs(img, diameter_px_range=(12, 30))
    d, j = nearest(det, c)
    assert len(c) - 1 not in set(j)  # the BB outside the field is not passed on
    inside = f.inside_distance_px(c, img.shape) > 8 + 6  # whole shadow + margin inside
    assert set(j) == set(np.nonzero(inside)[0])


def test_given_field_restricts_detection(rng):
    c = grid(4)
    img = synth((384, 384), c, np.full(16, 9.0), rng=rng)
    field = FieldMask(kind="circle", centre_xy=(100.0, 100.0), radius_px=90.0, source="given")
    det = detect_bbs(img, diameter_px_range=(12, 30), field=field)
    assert det.field == field
    assert all(field.inside_distance_px(np.array([[b.x, b.y]]), img.shape)[0] > b.diameter_px / 2 for b in det.bbs)
    assert len(det.bbs) >= 1


def test_screws_and_touching_pairs_are_rejected_with_a_reason(rng):
    c = np.array([[80.0, 80.0], [300.0, 90.0], [90.0, 300.0], [300.0, 300.0], [190.0, 190.0],
                  [80.0, 190.0], [300.0, 190.0]])
    pair = np.array([[190.0, 300.0], [208.5, 300.0]])  # touching: 18.5 px apart, radii 9
    screw = [(190.0, 80.0, 5.0, 4.0, 1.0, 0.4)]  # 40 x 10 px ellipsoid
    img = synth((400, 400), np.vstack([c, pair]), np.full(len(c) + 2, 9.0), rng=rng, elongated=screw)
    det = detect_bbs(img, diameter_px_range=(12, 30))
    d, j = nearest(det, np.vstack([c, pair]))
    assert set(j[d < 1]) == set(range(len(c)))  # the single BBs, and nothing else, pass
    assert len(det.bbs) == len(c)
    reasons = {(round(r.x / 20), round(r.y / 20)): r.reason for r in det.rejected}
    near_pair = [r.reason for r in det.rejected if abs(r.y - 300) < 15 and 170 < r.x < 230]
    assert near_pair and set(near_pair) <= {"touching another blob", "elongated", "irregular"}
    assert "touching another blob" in near_pair
    near_screw = [r.reason for r in det.rejected if abs(r.y - 80) < 30 and abs(r.x - 190) < 30]
    assert near_screw and set(near_screw) <= {"elongated", "irregular", "touching another blob"}
    assert "elongated" in near_screw
    assert reasons  # rejections carry positions


def test_no_phantom_gives_no_bbs(rng):
    img = synth((256, 256), np.empty((0, 2)), [], rng=rng, shading=0.4)
    det = detect_bbs(img, diameter_px_range=(12, 30))
    assert det.bbs == []


def test_blank_and_saturated_images_are_input_errors():
    with pytest.raises(InputError) as e:
        detect_bbs(np.full((128, 128), 7.0, np.float32), diameter_px_range=(10, 20))
    assert str(e.value) == ("the image is blank (every pixel is 7); check that the exposure reached the "
                            "detector and that the right file was exported")
    sat = np.full((128, 128), 4095.0, np.float32)
    sat[:2, :2] = 100.0
    with pytest.raises(InputError) as e:
        detect_bbs(sat, diameter_px_range=(10, 20))
    assert str(e.value) == ("the image is saturated (100% of pixels at its minimum or maximum value); "
                            "acquire again with lower dose, or export the unprocessed image")


@pytest.mark.parametrize("rng_", [(1.0, 20.0), (30.0, 20.0), (float("nan"), 20.0), (10.0, 200.0)])
def test_impossible_diameter_ranges(rng_):
    with pytest.raises(InputError):
        detect_bbs(np.random.default_rng(0).normal(100, 5, (256, 256)), diameter_px_range=rng_)


def test_rendered_image_with_distractors():
    """On a physically based render (anatomy, scatter, II blur, vignetting, screws): no distractor is
    passed on as a BB, nearly every separate BB in the field is found, and centres are sub-pixel."""
    from carmcheck.synth.fleet import view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom
    from carmcheck.synth.render import RenderSettings, render

    ph = default_phantom()
    R, t = view_pose("AP", source_iso_mm=420.0)
    K = intrinsics(2400.0, 255.5, 255.5)
    r = render(ph, K, R, t, shape=(512, 512), rng=np.random.default_rng(3),
               settings=RenderSettings(distractors=4, field_radius_px=245.0, dose=6000))
    det = detect_bbs(r.image.astype(np.float32), diameter_px_range=(7, 30))
    truth = r.truth.points_px()
    d, j = nearest(det, truth)
    assert np.all(d < 1.0), "every accepted detection is a real BB"
    usable = {k for k, b in enumerate(r.truth.bbs) if b.inside_field and not b.overlapped and not b.occluded}
    found = set(j) & usable
    assert len(found) >= 0.9 * len(usable)
    assert np.sqrt(np.mean(d[np.isin(j, list(usable))] ** 2)) < 0.2
    assert det.field.kind == "circle" and det.field.radius_px == pytest.approx(245, abs=2.5)


def test_profile_fit_recovers_centres_on_a_fluence_gradient():
    # noise-free spheres of two sizes on strong multiplicative shading plus an offset (scatter-
    # like): the forward-model fit is within 0.02 px from a start 0.3 px off (0.004-0.016 measured)
    from carmcheck.image.detection.fit import _fit_profile

    rng = np.random.default_rng(11)
    centres = grid(n=3, step=100, start=70, rng=rng)
    radii = np.where(np.arange(len(centres)) % 2 == 0, 7.0, 15.0)
    img = synth((300, 300), centres, radii, shading=0.6, mu_per_px=0.25, blur=0.85, offset=300.0)
    start = centres + rng.uniform(-0.3, 0.3, centres.shape)
    fit = _fit_profile(-img.astype(np.float64), start, radii * 1.05, zero_level=0.0, inside=None,
                       others_xy=start, others_r=radii)
    assert fit["ok"].all()
    err = np.hypot(*(fit["centre"] - centres).T)
    assert err.max() < 0.02, err
    assert np.allclose(fit["radius"], radii, rtol=0.02)


def test_profile_fit_noise_matches_its_cramer_rao_scale():
    # Poisson noise: the fit's scatter over repeated noise draws stays within 1.5x of the spread
    # implied by its own Gauss-Newton covariance (weights ~ 1 / variance), i.e. no excess noise
    c = np.array([[60.37, 59.81]])
    errs = []
    for seed in range(12):
        img = synth((120, 120), c, [9.0], mu_per_px=0.25, blur=0.85, I0=2000.0, rng=np.random.default_rng(seed))
        f = fitmod._fit_profile(-img.astype(np.float64), c + 0.2, np.array([9.5]), zero_level=0.0, inside=None,
                           others_xy=c, others_r=np.array([9.0]))
        errs.append(f["centre"][0] - c[0])
    fitmod._FIT_TRACE = {}
    try:
        clean = synth((120, 120), c, [9.0], mu_per_px=0.25, blur=0.85, I0=2000.0)
        fitmod._fit_profile(-clean.astype(np.float64), c, np.array([9.0]), zero_level=0.0, inside=None,
                       others_xy=c, others_r=np.array([9.0]))
        t = fitmod._FIT_TRACE["fits"][0]
    finally:
        fitmod._FIT_TRACE = None
    # Poisson variance of the unblurred counts; the blur after the noise is left in the model,
    # so this bound is slightly loose (conservative)
    var = np.maximum(t["model"], 1.0)
    H = np.einsum("nmi,nm,nmj->nij", t["J"], t["m"] / var, t["J"])
    crlb = float(np.sqrt(np.linalg.inv(H)[0, 0, 0] + np.linalg.inv(H)[0, 1, 1]))
    rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))
    assert 0.3 * crlb < rms < 1.5 * crlb, (rms, crlb)


def test_close_pair_with_background_between_is_kept(rng):
    # 21 px apart with radii 9 and the blur 0.7: 3 px of background between the shadows. The
    # conservative pre-fit test calls them touching; the fit, with the neighbour masked out,
    # keeps both and locates them (a 0.5 px gap stays rejected: the test above)
    c = np.array([[80.0, 80.0], [200.0, 80.0], [80.0, 200.0], [200.0, 200.0]])
    pair = np.array([[130.3, 140.0], [151.3, 140.4]])
    truth = np.vstack([c, pair])
    img = synth((280, 280), truth, np.full(len(truth), 9.0), rng=rng)
    det = detect_bbs(img, diameter_px_range=(12, 30))
    d, j = nearest(det, truth)
    assert len(det.bbs) == len(truth)
    assert set(j) == set(range(len(truth)))
    assert d.max() < 0.15, d


def test_masked_median_equals_nanmedian():
    # the one-sort masked median against numpy's reference, empty rows included
    import warnings

    from carmcheck.image.detection.refine import _masked_median

    g = np.random.default_rng(3)
    for _ in range(40):
        v = g.normal(size=(6, 31))
        m = g.random((6, 31)) < g.random()
        m[0] = False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ref = np.nanmedian(np.where(m, v, np.nan), axis=1)
        np.testing.assert_array_equal(_masked_median(v, m), ref)


def test_fit_block_normal_equations_equal_the_dense_jacobian():
    # the fit builds J^T W J and J^T W r block by block; the reference forms the whole (N, M, 16)
    # Jacobian. Same system to rounding, and the same fitted centres
    rng = np.random.default_rng(12)
    centres = grid(n=3, step=100, start=70, rng=rng)
    radii = np.where(np.arange(len(centres)) % 2 == 0, 7.0, 15.0)
    img = synth((300, 300), centres, radii, shading=0.6, mu_per_px=0.25, blur=0.85, offset=300.0,
                I0=3000.0, rng=rng)
    start = centres + rng.uniform(-0.3, 0.3, centres.shape)
    kw = dict(zero_level=0.0, inside=None, others_xy=start, others_r=radii)
    fast = fitmod._fit_profile(-img.astype(np.float64), start, radii * 1.05, **kw)
    fitmod._FIT_DENSE_NORMAL = []
    try:
        ref = fitmod._fit_profile(-img.astype(np.float64), start, radii * 1.05, **kw)
        systems = fitmod._FIT_DENSE_NORMAL
    finally:
        fitmod._FIT_DENSE_NORMAL = None
    assert systems
    for H, g, H_ref, g_ref in systems:
        np.testing.assert_allclose(H, H_ref, rtol=1e-9, atol=1e-9 * np.abs(H_ref).max())
        np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9 * np.abs(g_ref).max())
    np.testing.assert_allclose(fast["centre"], ref["centre"], atol=1e-8)


def test_core_fraction_equals_the_per_blob_form():
    # saturation fraction of the core, stacked by patch size, against the per-blob expression
    from carmcheck.image.detection.refine import _core_fraction_at

    g = np.random.default_rng(4)
    for _ in range(20):
        R = g.uniform(0.5, 20, 25)
        patches, rhos = [], []
        for i in range(25):
            size = int(g.choice([9, 25, 49]))
            p = g.integers(0, 5, size).astype(np.float32) + np.float32(0.1)
            r = g.uniform(0, 30, size).astype(np.float32)
            r[:2] = np.float32(max(0.5 * R[i], 1.0))  # on the boundary
            patches.append(p)
            rhos.append(r)
        ref = np.array([float(np.mean(c >= 4.1)) if (c := p[r <= max(0.5 * Ri, 1.0)]).size else 0.0
                        for p, r, Ri in zip(patches, rhos, R)])
        np.testing.assert_array_equal(_core_fraction_at(patches, rhos, R, 4.1), ref)


def test_radial_misfit_forward_fill_equals_the_bin_loop():
    # empty radial bins take the previous bin's value: vectorised fill against the bin-by-bin loop
    import math

    from carmcheck.image.detection.refine import _radial_misfit

    def reference(res, rho, R):
        n, binw = len(res), 0.5
        m = rho <= 1.2 * R[:, None]
        nb = int(math.ceil(float((1.2 * R).max()) / binw)) + 2
        b = np.minimum((rho / binw).astype(np.int64), nb - 1)
        flat = np.arange(n)[:, None] * nb + b
        cnt = np.bincount(flat[m], minlength=n * nb).reshape(n, nb)
        tot = np.bincount(flat[m], weights=res[m], minlength=n * nb).reshape(n, nb)
        prof = tot / np.maximum(cnt, 1)
        for j in range(1, nb):
            empty = cnt[:, j] == 0
            prof[empty, j] = prof[empty, j - 1]
        t = np.clip(rho / binw - 0.5, 0, nb - 1.000001)
        i0 = np.floor(t).astype(np.int64)
        fr = t - i0
        rows = np.arange(n)[:, None]
        model = prof[rows, i0] * (1 - fr) + prof[rows, np.minimum(i0 + 1, nb - 1)] * fr
        model = np.where(rho < binw, prof[:, :1], model)
        e = np.where(m, res - model, 0.0)
        return np.sqrt(np.sum(e**2, axis=1) / np.maximum(m.sum(axis=1), 1))

    g = np.random.default_rng(5)
    for _ in range(30):
        res = g.normal(size=(7, 200)).astype(np.float32)
        rho = (g.uniform(0, 20, (7, 200)) ** g.uniform(0.5, 2)).astype(np.float32)  # sparse bins
        R = g.uniform(1, 15, 7)
        np.testing.assert_array_equal(_radial_misfit(res, rho, R), reference(res, rho, R))



def test_every_centre_says_how_it_was_found(rng, monkeypatch):
    """Centres come from the forward-model fit; a BB whose fit fails keeps its centroid, flagged."""
    centres = grid(n=3, rng=rng)
    img = synth((400, 400), centres, np.full(len(centres), 9.0), rng=rng)
    det = detect_bbs(img, diameter_px_range=(10, 30))
    assert det.bbs and {b.centre_method for b in det.bbs} == {"fit"}

    real_fit = classifymod._fit_profile

    def failing_fit(*args, **kw):
        out = real_fit(*args, **kw)
        out["ok"] = np.zeros_like(out["ok"])
        return out

    monkeypatch.setattr(classifymod, "_fit_profile", failing_fit)
    fallback = detect_bbs(img, diameter_px_range=(10, 30))
    assert fallback.bbs and {b.centre_method for b in fallback.bbs} == {"centroid"}


def test_masked_median_selection_equals_the_sort_form():
    # wide rows take the per-row selection path: the same values as sorting the +inf-filled rows
    # (NaNs sort last), ties, infinities, NaNs and empty rows included
    from carmcheck.image.detection.refine import _masked_median

    def reference(v, m):
        cnt = m.sum(axis=1)
        srt = np.sort(np.where(m, v, np.inf), axis=1)
        rows = np.arange(len(v))
        lo = srt[rows, np.maximum(cnt - 1, 0) // 2]
        hi = srt[rows, np.minimum(cnt // 2, v.shape[1] - 1)]
        return np.where(cnt > 0, (lo + hi) / 2.0, np.nan)

    g = np.random.default_rng(6)
    for t in range(60):
        n, w = int(g.integers(1, 7)), int(g.choice([256, 300, 1000]))
        v = g.normal(size=(n, w)).astype(np.float32 if t % 2 else np.float64)
        if t % 3 == 0:
            v = np.round(v, 1)
        if t % 5 == 0:
            v[g.random(v.shape) < 0.3] = np.nan
        if t % 7 == 0:
            v[g.random(v.shape) < 0.2] = np.inf
        m = g.random((n, w)) < g.random()
        m[0] = t % 4 != 0  # an empty row, or a full one
        out = _masked_median(v, m)
        assert out.dtype == reference(v, m).dtype
        np.testing.assert_array_equal(out, reference(v, m))


def _reference_refine_group(sig, c0, r0, *, half, max_iter, zero_level=None, inside=None):
    """The refinement on whole square patches (every pixel of every step), for comparison."""
    import math

    from carmcheck.image.detection.refine import (
        ANNULUS_WIDTH,
        _central_mean,
        _masked_mad,
        _radial_misfit,
        _window,
    )

    h, w = sig.shape
    n = len(c0)
    r_cap = (half - 2.0) / (1.4 + ANNULUS_WIDTH)
    off_i = np.arange(-half, half + 1)
    P = off_i.size
    F = np.float32
    gy, gx = np.meshgrid(off_i.astype(F), off_i.astype(F), indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    basis = np.stack([np.ones_like(gx), gx, gy], axis=1)
    quad = np.stack([np.ones_like(gx), gx, gy, gx * gx, gx * gy, gy * gy], axis=1)
    u, v = gx / half, gy / half
    bmodel = np.stack([u**0, u, v, u * u, u * v, v * v, u**3, u * u * v, u * v * v, v**3], axis=1)
    nb = bmodel.shape[1]
    c = c0.astype(np.float64).copy()
    R = np.minimum(r0.astype(np.float64), r_cap)
    start = c.copy()

    def extract(cen):
        ix = np.clip(np.rint(cen[:, 0]).astype(np.int64), 0, w - 1)
        iy = np.clip(np.rint(cen[:, 1]).astype(np.int64), 0, h - 1)
        rows = np.clip(iy[:, None] + off_i[None, :], 0, h - 1)
        cols = np.clip(ix[:, None] + off_i[None, :], 0, w - 1)
        patch = sig[rows[:, :, None], cols[:, None, :]].reshape(n, P * P).astype(F)
        inf = True if inside is None else inside[rows[:, :, None], cols[:, None, :]].reshape(n, P * P)
        return patch, inf, ix, iy

    def geometry(ix, iy, cen):
        return np.hypot(gx[None, :] - (cen[:, 0] - ix).astype(F)[:, None],
                        gy[None, :] - (cen[:, 1] - iy).astype(F)[:, None])

    def plane(patch, m):
        mf = m.astype(np.float64)
        A = np.einsum("np,pi,pj->nij", mf, bmodel, bmodel)
        A += np.eye(nb)[None] * (1e-9 * np.maximum(A[:, :1, :1], 1.0))
        coef = np.linalg.solve(A, ((mf * patch) @ bmodel.astype(np.float64))[..., None])[..., 0]
        return (coef @ bmodel.T.astype(np.float64)).astype(F)

    def background(patch, inf, rho, Rad):
        r_in = 1.35 * Rad[:, None]
        ann = (rho >= r_in) & (rho <= r_in + np.maximum(3.0, ANNULUS_WIDTH * Rad)[:, None]) & inf
        res = patch - plane(patch, ann)
        m = ann
        scale = np.sum(np.where(ann, np.abs(patch), 0.0), axis=1) / np.maximum(ann.sum(axis=1), 1)
        for _ in range(2):
            sd = np.sqrt(np.sum(np.where(m, res, 0.0) ** 2, axis=1) / np.maximum(m.sum(axis=1), 1))
            sd = np.maximum(sd, 2e-3 * scale)
            m = ann & (res <= 2.5 * sd[:, None] + 1e-12) & (res >= -4.0 * sd[:, None] - 1e-12)
            res = patch - plane(patch, m)
        bg = patch - res
        if zero_level is None:
            return res, res, m
        den = zero_level - bg
        floor = 1e-3 * np.maximum(np.abs(den).max(axis=1, keepdims=True), 1e-12)
        return res, res / np.maximum(den, floor), m

    patch, inf, ix, iy = extract(c)
    res, active, recentred = None, np.ones(n, bool), 0
    for it in range(max_iter):
        rho = geometry(ix, iy, c)
        if it < 2 or res is None:
            _, res, _ = background(patch, inf, rho, R)
            peak = _central_mean(res, rho, R)
            r50 = np.sqrt(np.count_nonzero((res >= 0.5 * peak[:, None]) & (rho <= 1.3 * R[:, None]), axis=1) / math.pi)
            R = np.where((peak > 0) & active, np.clip(r50 / (math.sqrt(3.0) / 2.0), 1.0, r_cap), R)
        sums = (res * _window(rho, R)) @ basis
        ok = sums[:, 0] > 0
        safe = np.where(ok, sums[:, 0], 1.0)
        new = np.column_stack([ix + sums[:, 1] / safe, iy + sums[:, 2] / safe])
        upd = ok & active
        new[~upd] = c[~upd]
        shift = np.hypot(*(new - c).T)
        c = new
        active &= np.hypot(*(c - start).T) <= np.maximum(R, 3.0)
        if recentred < 2 and np.any(active & (np.hypot(c[:, 0] - ix, c[:, 1] - iy) > 2.5)):
            patch, inf, ix, iy = extract(c)
            res = None
            recentred += 1
        if it >= 2 and np.all(((shift < 0.02) & ok) | ~upd):
            break
    patch, inf, ix, iy = extract(c)
    rho = geometry(ix, iy, c)
    res_abs, res, m = background(patch, inf, rho, R)
    wp = np.where(rho <= 0.9 * R[:, None], np.clip(res, 0, None), 0.0)
    mom = wp @ quad
    m0 = np.maximum(mom[:, 0], 1e-12)
    mx, my = mom[:, 1] / m0, mom[:, 2] / m0
    sxx, syy, sxy = mom[:, 3] / m0 - mx**2, mom[:, 5] / m0 - my**2, mom[:, 4] / m0 - mx * my
    disc = np.sqrt(np.maximum((sxx + syy) ** 2 / 4 - (sxx * syy - sxy**2), 0.0))
    lmax, lmin = (sxx + syy) / 2 + disc, np.maximum((sxx + syy) / 2 - disc, 0.0)
    return {"centre": c, "radius": R, "peak": _central_mean(res, rho, R), "peak_abs": _central_mean(res_abs, rho, R),
            "noise_abs": _masked_mad(res_abs, m), "roundness": np.sqrt(lmin / np.maximum(lmax, 1e-12)),
            "fit_rms": _radial_misfit(res, rho, R)}


@pytest.mark.parametrize("multiplicative", [True, False])
@pytest.mark.parametrize("field", [True, False])
def test_refinement_on_pixel_subsets_equals_whole_patches(multiplicative, field):
    # the refinement reads only the disc / annulus pixels each step can use: the same figures as
    # on whole square patches (to rounding), with start centres far enough off for the patches
    # to be re-centred, and a field mask or a BB at the image border (edge-padded patches). A
    # BB whose annulus the field edge cuts to a sliver is left out: its cubic background is
    # ill-posed and moves with the rounding of any implementation
    from carmcheck.image.detection.refine import _refine_group

    rng = np.random.default_rng(21)
    truth = np.array([[60.3, 70.6], [150.2, 160.7], [238.6, 92.4], [200.4, 250.1], [14.2, 150.5]])
    radii = np.array([7.0, 8.5, 7.5, 8.0, 6.5])
    start = truth + np.array([[2.8, -1.9], [-0.7, 0.4], [1.5, 2.6], [-2.7, -1.1], [0.3, -0.2]])
    r0 = radii * np.array([1.1, 0.9, 1.15, 0.85, 1.0])
    if field:
        truth, radii, start, r0 = truth[:4], radii[:4], start[:4], r0[:4]
    img = synth((300, 300), truth, radii, shading=0.5, rng=rng, field_radius=140.0 if field else None)
    sig = -img.astype(np.float32)
    inside = None
    if field:
        inside = FieldMask(kind="circle", centre_xy=(149.5, 149.5), radius_px=140.0).shrunk_mask((300, 300), 3.0)
    kw = dict(half=24, max_iter=12, zero_level=0.0 if multiplicative else None, inside=inside)
    fast = _refine_group(sig, start, r0, **kw)
    ref = _reference_refine_group(sig, start, r0, **kw)
    np.testing.assert_allclose(fast["centre"], ref["centre"], atol=1e-3)
    np.testing.assert_allclose(fast["radius"], ref["radius"], rtol=1e-4)
    for key in ("peak", "peak_abs", "noise_abs", "roundness", "fit_rms"):
        np.testing.assert_allclose(fast[key], ref[key], rtol=1e-3, err_msg=key)


def test_refinement_subsets_grow_and_floor_like_whole_patches():
    # a start radius well below the BB's (the residuals are extended as the radius grows), and a
    # background falling to ~0 beside the BB (the denominator's floor, over the whole square)
    from carmcheck.image.detection.refine import _refine_group

    rng = np.random.default_rng(3)
    img = synth((200, 200), np.array([[100.3, 99.6]]), np.array([9.0]), shading=0.5, rng=rng)
    yy, xx = np.mgrid[:200, :200]
    ramp = np.clip((xx - 80) / 60.0, 0, None) ** 2
    dim = (synth((200, 200), np.array([[100.3, 99.6]]), np.array([6.0]), offset=0.0) * ramp + 0.5).astype(np.float32)
    for image, r0, zero_level in ((img, 6.0, 0.0), (img, 6.0, None), (dim, 6.0, 0.0)):
        kw = dict(half=24, max_iter=12, zero_level=zero_level, inside=None)
        c0, r0 = np.array([[101.1, 98.9]]), np.array([r0])
        fast = _refine_group(-image, c0, r0, **kw)
        ref = _reference_refine_group(-image, c0, r0, **kw)
        np.testing.assert_allclose(fast["centre"], ref["centre"], atol=1e-4)
        for key in ("radius", "peak", "peak_abs", "noise_abs", "roundness", "fit_rms"):
            if key == "noise_abs" and image is dim:
                continue  # noise-free: the annulus MAD is that of rounding
            np.testing.assert_allclose(fast[key], ref[key], rtol=1e-4, err_msg=key)

