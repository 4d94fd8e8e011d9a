"""Candidate stage of carmcheck.image.detect: duplicates merged, small BBs not swallowed, sub-pixel starts.

From ground truth: synthetic overviews with known blob centres, and a rendered scene in which a
2 mm BB sits in the large-scale response of dense anatomy (the case blob_log's own pruning lost).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from carmcheck.image import detect as D
from carmcheck.image.detection import candidates as candmod
from carmcheck.image.detection import classify as classifymod
from carmcheck.image.detection import fit as fitmod

sys.path.insert(0, str(Path(__file__).parent))
from test_detect import grid, nearest, synth  # noqa: E402


def _disc_overview(shape, centres_rc, radius, amp=30.0, rng=None):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    img = np.zeros(shape)
    for cy, cx in centres_rc:
        rho2 = ((yy - cy) ** 2 + (xx - cx) ** 2) / radius**2
        img += amp * np.sqrt(np.clip(1.0 - rho2, 0.0, None))  # a sphere's chord profile
    if rng is not None:
        img += rng.normal(size=shape)
    return img


def test_duplicates_of_one_blob_merge_and_the_stronger_stays():
    blobs = np.array([[50.0, 50.0, 1.4], [50.6, 49.5, 3.0], [80.0, 20.0, 1.4], [50.0, 53.0, 1.4]])
    con = np.array([10.0, 12.0, 5.0, 9.0])
    b, c = candmod._merge_duplicates(blobs, con)
    # the first two are one blob (0.8 px apart, radius 4.2): the stronger (second) stays; the
    # fourth is 3 px away from the first, beyond 0.6 of both radii it is compared with... except
    # the second's (0.6 * 4.24 = 2.5 px): 2.97 px from it, so it stays too
    assert b.tolist() == [[50.6, 49.5, 3.0], [80.0, 20.0, 1.4], [50.0, 53.0, 1.4]]
    assert c.tolist() == [12.0, 5.0, 9.0]


def test_merge_keeps_order_and_is_stable_under_ties():
    blobs = np.array([[10.0, 10.0, 2.0], [10.2, 10.0, 2.0], [40.0, 40.0, 2.0]])
    b, c = candmod._merge_duplicates(blobs, np.array([7.0, 7.0, 1.0]))
    assert b.tolist() == [[10.0, 10.0, 2.0], [40.0, 40.0, 2.0]]
    assert candmod._merge_duplicates(blobs[:1], np.array([1.0]))[0].shape == (1, 3)


def test_overview_start_recovers_sub_pixel_centres_from_the_smallest_scale():
    rng = np.random.default_rng(4)
    truth = rng.uniform(20, 108, (12, 2))
    truth = truth[np.all(np.hypot(*(truth[:, None] - truth[None]).transpose(2, 0, 1)) + 99 * np.eye(12) > 12, 0)]
    ov = _disc_overview((128, 128), truth, 1.9, rng=rng)
    # blob_log's answer: the nearest pixel, at the smallest scale searched (a one-pixel window)
    blobs = np.column_stack([np.rint(truth), np.full(len(truth), 0.8)])
    centres, radius = candmod._overview_start(ov, blobs, 1.3)
    before = np.hypot(*(blobs[:, :2] - truth).T)
    after = np.hypot(*(centres - truth).T)
    assert np.sqrt(np.mean(after**2)) < 0.5 * np.sqrt(np.mean(before**2))
    assert np.all(after < 0.45)
    # the half-maximum radius of a chord profile of radius 1.9 (not the 1.13 of the blob's scale)
    assert np.all(np.abs(radius - 1.9) < 0.6)


def test_small_bb_beside_a_large_dark_region_is_found():
    # a 2 mm-like BB (radius 7 px) 26 px from the edge of a large, dense, soft blob (anatomy): the
    # large blob answers blob_log's top scale over the BB; the BB must still be found and located
    rng = np.random.default_rng(21)
    centres = grid(n=3, step=110, start=70, jitter=5, rng=rng)
    radii = np.full(len(centres), 7.0)
    img = synth((320, 320), centres, radii, rng=rng, mu_per_px=0.25)
    yy, xx = np.mgrid[:320, :320]
    cx, cy = centres[4] + np.array([0.0, 40.0])
    soft = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 16.0**2))
    img = (img * (1.0 - 0.45 * soft)).astype(np.float32)
    det = D.detect_bbs(img, diameter_px_range=(10, 40))
    d, j = nearest(det, centres)
    assert 4 in set(j[d < 0.5].tolist())
    assert np.all(d < 1.0)
    assert math.isfinite(det.noise)


def _bb_beside_a_screw(gap_px, seed, *, width_px=6.0, length_px=80.0):
    """16 BBs (radius 7.5 px), a dense vertical screw whose near edge is gap_px beyond BB 5's rim."""
    rng = np.random.default_rng(3)
    centres = grid(n=4, step=80, start=60, jitter=4, rng=rng)
    cx, cy = centres[5]
    # (synth's elongated blobs: an ellipsoid of semi-axes r a, r b; here r = 5 or 10)
    r = 5.0 if width_px <= 6.0 else 10.0
    screw = [(cx + 7.5 + gap_px + width_px / 2, cy, r, width_px / 2 / r, length_px / 2 / r, 0.0)]
    img = synth((340, 340), centres, np.full(len(centres), 7.5), rng=np.random.default_rng(seed),
                mu_per_px=0.25, elongated=screw)
    return img, centres


def test_a_bb_whose_window_holds_a_screw_edge_is_not_passed_on_biased(monkeypatch):
    # the screw's edge inside the fit window pulls the fitted centre by ~0.15 px; the fit's misfit
    # (over MISFIT_RATIO times the median of the image's BBs) rejects it as irregular instead
    # (where the growth of the screw's outliers does not take the edge out: closer than ~3 px)
    worst_without_gate = 0.0
    for seed in (9, 10):
        for gap in (1.0, 2.0, 3.0, 4.0, 6.0):
            img, centres = _bb_beside_a_screw(gap, seed)
            det = D.detect_bbs(img, diameter_px_range=(10, 30))
            d, j = nearest(det, centres)
            assert set(range(16)) - {5} <= set(j.tolist()), "the clean BBs are all kept"
            assert np.all(d[j != 5] < 0.05)
            if 5 in j.tolist():
                assert d[j == 5][0] < 0.1, (seed, gap, d[j == 5])
            else:
                reasons = [r.reason for r in det.rejected if math.hypot(r.x - centres[5][0], r.y - centres[5][1]) < 5]
                assert reasons == ["irregular"]
            with monkeypatch.context() as mp:
                mp.setattr(classifymod, "MISFIT_RATIO", 1e9)
                # (the screw's edge left in the window: the growth of its outliers takes it out)
                mp.setattr(fitmod, "_OBJECT_MIN_PX", 10**9)
                d0, j0 = nearest(D.detect_bbs(img, diameter_px_range=(10, 30)), centres)
                if 5 in j0.tolist():
                    worst_without_gate = max(worst_without_gate, float(d0[j0 == 5][0]))
    assert worst_without_gate > 0.12  # the case is real: without the gate a biased centre is passed on


def test_a_bb_whose_fit_alone_fails_is_rejected_not_passed_on_as_centroid(monkeypatch):
    # the model fits the image's other BBs: the one it cannot fit is not trusted ("did not
    # converge"); when the fit fails for most BBs, all keep their centroids (flagged), as before
    rng = np.random.default_rng(8)
    centres = grid(n=3, rng=rng)
    img = synth((400, 400), centres, np.full(len(centres), 9.0), rng=rng)
    real_fit = fitmod._fit_profile

    def fit_failing_for(k):
        def fit(sig, c0, *args, **kw):
            out = real_fit(sig, c0, *args, **kw)
            out["ok"] = out["ok"].copy()
            out["ok"][:k] = False
            return out
        return fit

    monkeypatch.setattr(classifymod, "_fit_profile", fit_failing_for(1))
    det = D.detect_bbs(img, diameter_px_range=(10, 30))
    assert len(det.bbs) == len(centres) - 1 and {b.centre_method for b in det.bbs} == {"fit"}
    assert [r.reason for r in det.rejected] == ["did not converge"]

    monkeypatch.setattr(classifymod, "_fit_profile", fit_failing_for(len(centres)))
    det = D.detect_bbs(img, diameter_px_range=(10, 30))
    assert len(det.bbs) == len(centres) and {b.centre_method for b in det.bbs} == {"centroid"}


def test_a_bb_a_few_px_from_a_screw_is_kept_and_accurate(monkeypatch):
    # the screw's dense core is outliers of the fit; grown by its blurred edge
    # (_OBJECT_GROW_PX), the edge leaves the background too, and the BB is measured, not lost
    missed_without_growth = 0
    for seed in (9, 10, 11):
        for gap in (3.0, 4.0, 6.0):
            img, centres = _bb_beside_a_screw(gap, seed)
            d, j = nearest(D.detect_bbs(img, diameter_px_range=(10, 30)), centres)
            assert 5 in j.tolist(), (seed, gap)
            assert d[j == 5][0] < 0.05, (seed, gap, d[j == 5])
            with monkeypatch.context() as mp:
                mp.setattr(fitmod, "_OBJECT_MIN_PX", 10**9)
                # (and the screw's pieces masked as discs, which leave more of it in the window
                # than their ellipses: the growth is what takes out what no mask covers)
                mp.setattr(fitmod, "ELLIPSE_ROUNDNESS", 0.0)
                d0, j0 = nearest(D.detect_bbs(img, diameter_px_range=(10, 30)), centres)
                missed_without_growth += 5 not in j0.tolist() or d0[j0 == 5][0] >= 0.05
    assert missed_without_growth >= 3  # the case is real: without the growth it is lost or biased


def test_a_bb_with_a_screw_edge_in_the_outer_band_of_its_fit_window_is_refitted_not_lost(monkeypatch):
    # 6.5 px beyond the rim, the screw's edge lies in the outer band of the 1.8 R window: the
    # cubic background bends to it and the fit is "irregular" (chi ~3-6); in the 1.4 R window of
    # the second fit it is outside, and the BB is measured
    for seed in (9, 10, 11):
        img, centres = _bb_beside_a_screw(6.5, seed)
        d, j = nearest(D.detect_bbs(img, diameter_px_range=(10, 30)), centres)
        assert 5 in j.tolist(), seed
        assert d[j == 5][0] < 0.03, (seed, d[j == 5])
        with monkeypatch.context() as mp:
            mp.setattr(classifymod, "RETRY_WINDOW", None)
            det = D.detect_bbs(img, diameter_px_range=(10, 30))
            _, j0 = nearest(det, centres)
            assert 5 not in j0.tolist()  # the case is real: without the second fit it is lost
            reasons = [r.reason for r in det.rejected if math.hypot(r.x - centres[5][0], r.y - centres[5][1]) < 5]
            assert reasons == ["irregular"]


def test_a_bb_beside_a_screw_across_its_axis_is_kept_the_screw_masked_as_a_narrowed_disc(monkeypatch):
    # the screw's candidate (rejected as elongated) has a half-maximum radius of ~13 px: as a disc
    # its mask reaches over the BB 4 px away ("touching another blob"); narrowed across its axis
    # to about its half-width (from its second moments) it does not
    for seed in (10, 11):
        img, centres = _bb_beside_a_screw(4.0, seed, width_px=12.0, length_px=40.0)  # a short, thick one
        det = D.detect_bbs(img, diameter_px_range=(10, 30))
        d, j = nearest(det, centres)
        assert 5 in j.tolist(), seed
        assert d[j == 5][0] < 0.03, (seed, d[j == 5])
        assert {r.reason for r in det.rejected} == {"elongated"}  # (the screw: one or two pieces)
        with monkeypatch.context() as mp:
            mp.setattr(fitmod, "ELLIPSE_ROUNDNESS", 0.0)  # every neighbour a disc
            det0 = D.detect_bbs(img, diameter_px_range=(10, 30))
            _, j0 = nearest(det0, centres)
            assert 5 not in j0.tolist()  # the case is real
            reasons = [r.reason for r in det0.rejected if math.hypot(r.x - centres[5][0], r.y - centres[5][1]) < 5]
            assert reasons == ["touching another blob"]


def test_directional_radius_is_the_ellipse_boundary_along_the_direction():
    rng = np.random.default_rng(41)
    n = 200
    r = rng.uniform(3.0, 30.0, n)
    rnd = rng.uniform(0.2, 1.0, n)
    th = rng.uniform(-math.pi, math.pi, n)
    axis = np.column_stack([np.cos(th), np.sin(th)])
    towards = rng.normal(size=(n, 2)) * rng.uniform(0.1, 50.0, (n, 1))
    got = fitmod.directional_radius(r, rnd, axis, towards)
    a, b = fitmod._ellipse_axes(r, rnd)
    for k in range(n):
        e = towards[k] / np.hypot(*towards[k])
        if rnd[k] >= fitmod.ELLIPSE_ROUNDNESS:
            assert got[k] == r[k]
            continue
        assert a[k] == r[k] and b[k] == pytest.approx(max(rnd[k], 0.3) * r[k])  # the disc, narrowed
        assert got[k] <= r[k]

        def inside(t):  # the point t e in the ellipse's own frame
            pu = t * (e[0] * axis[k, 0] + e[1] * axis[k, 1])
            pv = t * (e[1] * axis[k, 0] - e[0] * axis[k, 1])
            return (pu / a[k]) ** 2 + (pv / b[k]) ** 2 <= 1.0

        lo, hi = 0.0, 2.0 * a[k]
        for _ in range(60):  # bisection on the boundary
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if inside(mid) else (lo, mid)
        assert got[k] == pytest.approx(lo, rel=1e-9)


def test_the_refined_major_axis_of_an_elongated_blob_is_its_direction():
    from carmcheck.image.detection.refine import _refine

    for ang in (0.0, 0.5, 1.2, -0.8):
        img = synth((120, 120), [], [], rng=np.random.default_rng(5), mu_per_px=0.25,
                    elongated=[(60.0, 60.0, 9.0, 0.6, 1.8, ang)])
        ref = _refine(-img.astype(np.float32), np.array([[60.0, 60.0]]), np.array([10.0]), max_iter=12,
                      zero_level=0.0)
        u = ref["axis"][0]
        assert ref["roundness"][0] < 0.8
        # (the synth's angle turns x toward y: its long axis b is along (-sin, cos))
        assert abs(u[0] * -math.sin(ang) + u[1] * math.cos(ang)) > math.cos(math.radians(3.0)), ang


def _reference_grow(bad, ogx, ogy, half, ox, oy, R):
    """:func:`fitmod._grow_objects` one window at a time on its 2-D square (scipy labels and dilation)."""
    import cv2
    from scipy import ndimage as ndi

    g = fitmod._OBJECT_GROW_PX
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * g + 1, 2 * g + 1)).astype(bool)
    out = np.zeros_like(bad)
    for i in range(len(bad)):
        rho = np.hypot(ogx - ox[i], ogy - oy[i])
        sq = np.zeros((2 * half + 1, 2 * half + 1), bool)
        sq[ogy + half, ogx + half] = bad[i] & (rho > R[i] + fitmod._OBJECT_FAR_PX)
        lab, n = ndi.label(sq, structure=np.ones((3, 3)))
        sizes = np.bincount(lab.ravel(), minlength=n + 1)
        big = (sizes >= fitmod._OBJECT_MIN_PX) & (np.arange(n + 1) > 0)
        grown = ndi.binary_dilation(big[lab], structure=kernel)
        out[i] = grown[ogy + half, ogx + half] & (rho > R[i] + fitmod._OBJECT_NEAR_PX)
    return out


def test_object_growth_equals_the_per_window_reference():
    rng = np.random.default_rng(5)
    half = 24
    dist, gx, gy, ogx, ogy = fitmod._fit_basis(half)[:5]
    M = int(np.searchsorted(dist, 22.0, side="right"))
    gx, gy, ogx, ogy = gx[:M], gy[:M], ogx[:M], ogy[:M]
    n = 6
    ox, oy = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)
    R = rng.uniform(6.0, 9.0, n)
    bad = rng.random((n, M)) < 0.01  # scattered noise outliers: never grown
    # objects: a bar across the window's edge (BB 0), a blob touching the rim (BB 1: grown only
    # beyond R + _OBJECT_NEAR_PX), a 5-pixel cluster (BB 2: too small), nothing (BB 3), two (BB 4)
    bad[0] |= (gx > 14) & (np.abs(gy) < 3)
    bad[1] |= np.hypot(gx - R[1] - 4, gy) < 2.6
    bad[2] |= np.isin(gx * 100 + gy, [1500, 1501, 1600, 1601, 1502])
    bad[4] |= (np.abs(gx + 16) < 2) | (np.hypot(gx - 10, gy - 12) < 3)
    got = fitmod._grow_objects(bad, gx, gy, ogx, ogy, half, ox, oy, R)
    ref = _reference_grow(bad, ogx, ogy, half, ox, oy, R)
    assert np.array_equal(got, ref)
    assert got[0].sum() > bad[0].sum() and got[4].sum() > 0
    assert not got[2].any() and not got[3].any()
    rho1 = np.hypot(gx - ox[1], gy - oy[1])
    assert got[1].any() and not np.any(got[1] & (rho1 <= R[1] + fitmod._OBJECT_NEAR_PX))


def test_a_very_clean_image_keeps_its_bbs():
    # without noise the image's median fit residual is the model's own small misfit: the misfit
    # rule's floor (MODEL_ERROR_FRACTION of each BB's contrast) keeps clean BBs from "irregular"
    from carmcheck.synth.fleet import view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom
    from carmcheck.synth.render import RenderSettings, render

    R, t = view_pose("AP")
    r = render(default_phantom(), intrinsics(4800.0, 511.5, 511.5), R, t, rng=np.random.default_rng(4),
               settings=RenderSettings(noise=False))
    det = D.detect_bbs(r.image.astype(np.float32), diameter_px_range=(10.5, 40.0))
    truth = r.truth.points_px()
    usable = [k for k, b in enumerate(r.truth.bbs) if b.inside_field and not b.overlapped and not b.occluded]
    d, j = nearest(det, truth)
    assert set(usable) <= set(j.tolist())
    assert np.sqrt(np.mean(d[np.isin(j, usable)] ** 2)) < 0.03
    assert "irregular" not in [x.reason for x in det.rejected]


def test_a_faint_blob_in_a_very_clean_image_is_low_contrast_not_a_bb(monkeypatch):
    # a render at 100x the default dose: a broad anatomy blob that removes 4 % of the fluence
    # passes the SNR test when the noise is tiny, but no metal BB is that faint (min_fraction,
    # as on the overview)
    from scipy.spatial import cKDTree

    from carmcheck.synth.fleet import Placement, view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom
    from carmcheck.synth.render import RenderSettings, render

    rng = np.random.default_rng(9516)
    # (the draws of the benchmark scene this case was found in: the same anatomy follows)
    rng.choice([-1, 1]), rng.choice([-1, 1]), rng.uniform(0, 360), rng.uniform(0, 360), rng.uniform(-10, 10, 3)
    R, t = view_pose("LAT", placement=Placement(
        shift_mm=(6.390048091035428, -2.547153767905737, 2.317516426234274), tilt_deg=(345.45193129346814, 15.0, -15.0)))
    r = render(default_phantom(), intrinsics(4850.0, 511.5, 511.5), R, t, rng=rng,
               settings=RenderSettings(dose=300000.0))
    img = r.image.astype(np.float32)
    tree = cKDTree(r.truth.points_px())
    # (response="linear": the case was found before the white knee was undone, which moves it)
    det = D.detect_bbs(img, diameter_px_range=(10.46, 39.96), response="linear")
    assert np.all(tree.query(det.points_px())[0] < 2.0), "every accepted detection is a BB"
    assert all(b.contrast >= 0.12 for b in det.bbs)
    auto = D.detect_bbs(img, diameter_px_range=(10.46, 39.96))
    assert np.all(tree.query(auto.points_px())[0] < 2.0)
    # (the rim test, classify.RIM_MAX, rejects the blob too: its broad shadow reaches past its rim)
    monkeypatch.setattr(classifymod, "RIM_MAX", math.inf)
    loose = D.detect_bbs(img, diameter_px_range=(10.46, 39.96), min_fraction=0.0, response="linear")
    far = tree.query(loose.points_px())[0] >= 2.0
    assert far.sum() >= 1  # the case is real: without the floor the faint blob is passed on
    assert all(b.contrast < 0.12 for b, f in zip(loose.bbs, far) if f)


def _big_neighbour_onto(target_xy, radius_px, *, found_there):
    """A _refine wrapper: the candidate farthest from ``target_xy`` ends 0.8 radii from it with a
    large radius, having run there (``found_there=False``, as a blob on a clipped background once
    did) or having been found there (True: a genuine large neighbour over the BB)."""
    orig = D._refine

    def run(sig, c0, r0, **kw):
        ref = orig(sig, c0, r0, **kw)
        k = int(np.argmax(np.hypot(*(ref["centre"] - target_xy).T)))
        ref["centre"][k] = np.asarray(target_xy) + [0.0, 0.8 * radius_px]
        ref["radius"][k] = radius_px
        if found_there:
            ref["start"][k] = ref["centre"][k]
            ref["r0"][k] = radius_px
        return ref
    return run


def test_a_runaway_candidate_is_masked_where_it_was_found_not_over_a_bb(monkeypatch):
    rng = np.random.default_rng(31)
    centres = grid(n=4, step=110, start=120, rng=rng)
    img = synth((512, 512), centres, np.full(len(centres), 8.0), rng=rng)
    base = D.detect_bbs(img, diameter_px_range=(12.0, 20.0))
    target = centres[5]
    monkeypatch.setattr(D, "_refine", _big_neighbour_onto(target, 26.0, found_there=False))
    det = D.detect_bbs(img, diameter_px_range=(12.0, 20.0))
    d, j = nearest(det, centres)
    assert 5 in j.tolist()
    d0, j0 = nearest(base, centres)
    assert d[j.tolist().index(5)] == pytest.approx(d0[j0.tolist().index(5)], abs=0.01)


def test_a_bb_whose_disc_a_neighbours_mask_covers_is_touching_not_measured(monkeypatch):
    rng = np.random.default_rng(31)
    centres = grid(n=4, step=110, start=120, rng=rng)
    img = synth((512, 512), centres, np.full(len(centres), 8.0), rng=rng)
    target = centres[5]
    monkeypatch.setattr(D, "_refine", _big_neighbour_onto(target, 26.0, found_there=True))
    det = D.detect_bbs(img, diameter_px_range=(12.0, 20.0))
    d, j = nearest(det, centres)
    assert 5 not in j.tolist()
    near = [r for r in det.rejected if np.hypot(r.x - target[0], r.y - target[1]) < 2.0]
    assert [r.reason for r in near] == ["touching another blob"]


@pytest.mark.parametrize("seed", [1, 2])
def test_rim_excess_sees_a_dense_object_at_the_rim_that_no_candidate_stands_for(seed):
    # a dense blob (radius 20 px) whose edge is gap px beyond a BB's rim: unknown to the fit (not
    # among its neighbours) its shadow fills the ring just outside the rim; as a known neighbour
    # it is masked out and the touching test's; beyond ~3 px it is outside the ring
    c = np.array([[100.3, 99.6]])

    def rim(gap, *, known=False):
        el = () if gap is None else [(c[0, 0] + 7.5 + gap + 20.0, c[0, 1], 10.0, 2.0, 2.0, 0.0)]
        img = synth((200, 200), c, [7.5], rng=np.random.default_rng(seed), mu_per_px=0.25, elongated=el)
        others, others_r = c, np.array([7.5])
        if known:
            others, others_r = np.vstack([c, [[c[0, 0] + 7.5 + gap + 20.0, c[0, 1]]]]), np.array([7.5, 20.0])
        fit = fitmod._fit_profile(-img.astype(np.float64), c, np.array([7.5 * 1.05]), zero_level=0.0, inside=None,
                                  others_xy=others, others_r=others_r)
        return float(fit["rim"][0])

    assert rim(None) < 0.1
    for gap in (0.5, 1.0):
        assert rim(gap) > 1.5 * classifymod.RIM_MAX, gap
        assert rim(gap, known=True) < 0.1, gap
    assert rim(4.0) < 0.1


def test_rim_excess_equals_a_per_bb_reference():
    # the vectorised form reads only the runs of pixels its rings can reach: the same as each BB's
    # rings taken from its whole window (np.median, np.percentile "lower")
    rng = np.random.default_rng(5)
    half = 28
    dist, gx, gy = fitmod._fit_basis(half)[:3]
    n = 12
    r0 = rng.uniform(4.0, 12.0, n)
    ox, oy = rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n)
    rho = np.hypot(gx[None] - ox[:, None], gy[None] - oy[:, None])
    d = 1000.0 - 600.0 * (rho < r0[:, None]) + rng.normal(0, 20.0, rho.shape)
    mask = rng.random(rho.shape) > 0.2
    got = fitmod._rim_excess(d, mask, gx, gy, dist, ox, oy, r0)
    lo, hi = fitmod.RIM_RING_PX
    blo, bhi = fitmod._RIM_BACKGROUND_PX
    for i in range(n):
        ring = mask[i] & (rho[i] > r0[i] + lo) & (rho[i] < r0[i] + hi)
        bgm = mask[i] & (rho[i] > r0[i] + blo) & (rho[i] < r0[i] + bhi)
        bg = np.median(d[i][bgm])
        contrast = bg - np.mean(d[i][rho[i] <= max(0.35 * r0[i], 1.0)])
        want = np.percentile((bg - d[i][ring]) / contrast, 90, method="lower")
        assert got[i] == pytest.approx(want, rel=1e-12, abs=1e-12), i
