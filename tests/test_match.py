"""Tests of carmcheck.match.matcher: synthetic projections from ground truth (no renderer needed).

The adversarial sweeps (any frame, symmetric designs, twins' distractors) are in
tests/test_match_adversarial.py; the rendered images through the CLI in tests/test_cli_match.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from match_cases import IMAGE, make_case, random_phantom, random_pose, run, symmetric_phantom, wrong_ids

from carmcheck.errors import AnalysisError
from carmcheck.geometry.projection import intrinsics, project, rotation_x
from carmcheck.match.matcher import MatchResult, match_bbs, p3p
from carmcheck.match.phantom import BB, Phantom

@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return random_phantom(np.random.default_rng(123), views=True)


# ---------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------


def test_quartic_roots_match_numpy():
    from carmcheck.match.matcher import _quartic_roots

    rng = np.random.default_rng(0)
    co = rng.normal(size=(300, 4)) * rng.uniform(0.1, 10, (300, 1))
    roots = _quartic_roots(co[:, 0], co[:, 1], co[:, 2], co[:, 3])
    for k in range(300):
        ref = np.roots(np.r_[1.0, co[k]])
        # every reference root has a computed root next to it
        gap = np.abs(ref[:, None] - roots[k][None, :]).min(axis=1)
        assert np.all(gap <= 1e-6 * np.maximum(1, np.abs(ref))), (k, ref, roots[k])


def test_p3p_recovers_the_true_pose_in_c_arm_geometry():
    rng = np.random.default_rng(1)
    B = 2000
    X = rng.uniform(-75, 75, (B, 3, 3))
    from carmcheck.geometry.projection import rodrigues

    Rs = rodrigues(rng.normal(size=(B, 3)))
    ts = np.c_[rng.uniform(-20, 20, (B, 2)), rng.uniform(400, 800, B)]
    Pc = np.einsum("bij,bnj->bni", Rs, X) + ts[:, None]
    rays = Pc / np.linalg.norm(Pc, axis=2, keepdims=True)
    R, t, prob = p3p(X, rays)
    assert np.all(np.bincount(prob, minlength=B) <= 4)
    err = np.full(B, np.inf)
    for k in range(R.shape[0]):
        b = prob[k]
        err[b] = min(err[b], np.abs(R[k] - Rs[b]).max() + np.abs(t[k] - ts[b]).max() / 1000)
    # narrow-field rays (cosines ~0.99) are the hard case for P3P; all 2000 must be found
    assert np.all(err < 1e-4), np.sort(err)[-5:]
    # every returned solution puts the three points exactly on their rays
    Xc = np.einsum("sij,snj->sni", R, X[prob]) + t[:, None]
    cosang = np.sum(Xc / np.linalg.norm(Xc, axis=2, keepdims=True) * rays[prob], axis=2)
    assert np.all(cosang > 1 - 1e-9)


def test_p3p_agrees_with_opencv():
    import cv2

    rng = np.random.default_rng(2)
    K = intrinsics(4800, 511.5, 511.5)
    for _ in range(20):
        X = rng.uniform(-60, 60, (3, 3))
        R, t = random_pose(rng, "AP")
        x = project(K, R, t, X)
        n, rv, tv = cv2.solveP3P(X, x, K, None, flags=cv2.SOLVEPNP_P3P)
        rays = np.c_[x, np.ones(3)] @ np.linalg.inv(K).T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        Rm, tm, _ = p3p(X[None], rays[None])
        ours = sorted(np.round(tm[:, 2], 3))
        theirs = sorted(np.round(np.array([v.ravel()[2] for v in tv]), 3))
        # the same solutions (OpenCV may drop near-duplicates)
        for z in theirs:
            assert min(abs(z - o) for o in ours) < 1e-2


# ---------------------------------------------------------------------------------------------
# the contract: every id returned is right, over many seeded cases at full difficulty
# ---------------------------------------------------------------------------------------------


def _sweep(phantom, seed, n):
    rng = np.random.default_rng(seed)
    wrong = refused = 0
    for _ in range(n):
        case = make_case(rng, phantom)
        res = run(case, phantom)
        wrong += wrong_ids(res, case["truth"])
        refused += not res.ok
        if res.ok:
            # the matched set is one-to-one, consistent with the counts
            got = [i for i in res.ids if i is not None]
            assert len(got) == len(set(got)) == res.matched
            assert set(res.missing) == set(phantom.ids) - set(got)
            assert res.rms_px <= 1.5 and res.max_px <= res.gate_px <= 4.0
    return wrong, refused


def test_random_phantom_sweep_no_wrong_ids(phantom):
    wrong, refused = _sweep(phantom, seed=11, n=60)
    assert wrong == 0
    assert refused == 0


def test_default_phantom_sweep_no_wrong_ids():
    from carmcheck.match.phantom import default_phantom

    wrong, refused = _sweep(default_phantom(), seed=12, n=50)
    assert wrong == 0
    assert refused == 0


def test_match_finds_every_visible_bb_when_clean(phantom):
    rng = np.random.default_rng(3)
    case = make_case(
        rng, phantom, drop_frac=(0, 0), n_distractors=(0, 0), noise_px=(0.05, 0.05), d_range=(800, 900)
    )
    res = run(case, phantom)
    assert res.ok and wrong_ids(res, case["truth"]) == 0
    # the pose found is the true one (the focal length error goes into depth)
    assert np.allclose(np.array(res.R), case["R"], atol=0.02)
    assert res.matched >= len(phantom.bbs) - len(res.conflicts)
    assert res.view == case["view"] and res.tilt_deg < 28.5  # tilts of +-20 deg about two axes


def test_without_diameters_still_correct(phantom):
    rng = np.random.default_rng(4)
    case = make_case(rng, phantom, n_distractors=(3, 3))
    res = match_bbs(case["points"], phantom, case["K_guess"], image_shape=IMAGE)
    assert res.ok and wrong_ids(res, case["truth"]) == 0


def test_a_mislabelled_view_is_reported_never_searched_around(phantom):
    rng = np.random.default_rng(5)
    case = make_case(rng, phantom, view="LAT")
    right = run(case, phantom, view_hint="LAT")
    assert right.ok and right.view == "LAT" and wrong_ids(right, case["truth"]) == 0
    wrong_view = run(case, phantom, view_hint="AP")
    assert not wrong_view.ok and all(i is None for i in wrong_view.ids)
    assert wrong_view.reason == "the detections match phantom 'test-random' in a LAT view, not the AP view given"
    assert wrong_view.hint == f"check the view (--view) or the image's positioner angle; {right.matched} BBs matched as LAT"
    # the label did not narrow the search: the same hypotheses, the same pose
    assert wrong_view.hypotheses == right.hypotheses and wrong_view.R == right.R
    # a phantom that declares no views: the label is not checked, the view is not guessed
    bare = phantom.model_copy(update={"views": None})
    res = run(case, bare, view_hint="AP")
    assert res.ok and res.view is None and math.isnan(res.tilt_deg) and res.ids == right.ids


# ---------------------------------------------------------------------------------------------
# refusals: wrong phantom, too few BBs, mirror image, symmetry, distortion, residual
# ---------------------------------------------------------------------------------------------


def test_wrong_phantom_is_refused(phantom):
    other = random_phantom(np.random.default_rng(7), name="other")
    rng = np.random.default_rng(6)
    for _ in range(2):
        case = make_case(rng, other)
        res = run(case, phantom, max_hypotheses=20_000)
        assert not res.ok
        assert all(i is None for i in res.ids)
        assert "is this the right phantom file" in res.hint


def test_mirrored_phantom_is_refused(phantom):
    mirror = Phantom(
        name="mirror",
        bbs=[BB(id=b.id, xyz_mm=(-b.xyz_mm[0], b.xyz_mm[1], b.xyz_mm[2]), diameter_mm=b.diameter_mm) for b in phantom.bbs],
    )
    rng = np.random.default_rng(8)
    for view in ("AP", "LAT"):
        case = make_case(rng, mirror, view=view)
        res = run(case, phantom, max_hypotheses=20_000)
        assert not res.ok and all(i is None for i in res.ids)


def test_symmetric_phantom_is_refused_naming_its_symmetry():
    sym = symmetric_phantom(np.random.default_rng(5), axis="z")
    rng = np.random.default_rng(9)
    for view in ("AP", "LAT"):
        case = make_case(rng, sym, view=view)
        res = run(case, sym)
        assert not res.ok and all(i is None for i in res.ids)
        # the axis is the z axis, named at its point nearest the BBs' centroid
        zc = float(np.mean(sym.xyz_mm[:, 2]))
        assert res.reason == (
            "phantom 'symmetric-z' is symmetric: a 2-fold rotation (180 deg) about (0.00, 0.00, 1.00) "
            f"through (0.0, 0.0, {zc:.1f}) mm puts every BB on a BB of its size (B01a on B01b, ...), "
            "so no image can tell the two assignments apart"
        )
        assert res.hypotheses == 0  # refused before any search: no image could be matched


def test_too_few_detections():
    ph = random_phantom(np.random.default_rng(123))
    rng = np.random.default_rng(10)
    case = make_case(rng, ph, n_distractors=(0, 0))
    res = run({**case, "points": case["points"][:5], "diameters": case["diameters"][:5]}, ph)
    assert not res.ok
    assert res.reason == "only 5 BB-like blobs were detected but 16 of the phantom's 32 BBs must match"
    with pytest.raises(AnalysisError, match="only 5 BB-like blobs"):
        res.raise_for_failure()


def test_too_few_matched_bbs_names_the_counts(phantom):
    rng = np.random.default_rng(13)
    case = make_case(rng, phantom, drop_frac=(0, 0), n_distractors=(4, 4), d_range=(800, 900))
    size = {bb.id: bb.diameter_mm for bb in phantom.bbs}
    real = [k for k, t in enumerate(case["truth"]) if t is not None]
    large = [k for k in real if size[case["truth"][k]] == 4.0][:4]
    small = [k for k in real if size[case["truth"][k]] == 2.0][:8]
    # 12 real BBs (of 32) and 4 distractors: 16 blobs, but only 12 can match
    keep = large + small + [k for k, t in enumerate(case["truth"]) if t is None]
    sub = {**case, "points": case["points"][keep], "diameters": case["diameters"][keep]}
    truth = [case["truth"][k] for k in keep]
    res = run(sub, phantom, max_hypotheses=20_000)
    assert not res.ok
    assert res.reason == "only 12 of 32 phantom BBs matched (need 16)"
    assert res.hint == "is this the right phantom file? is the whole phantom in the field?"
    assert wrong_ids(res, truth) == 0
    # with a lower requirement the same detections match, correctly
    res = run(sub, phantom, min_matched=10)
    assert res.ok and res.matched == 12 and wrong_ids(res, truth) == 0


def test_strong_distortion_is_refused_or_right(phantom):
    rng = np.random.default_rng(14)
    outcomes = []
    for k1 in (0.5, 3.0, 12.0):  # about 8, 50 and 200 px at the image corner (f 4800 px)
        case = make_case(rng, phantom, k1=k1, d_range=(600, 700))
        res = run(case, phantom, max_hypotheses=20_000)
        assert wrong_ids(res, case["truth"]) == 0
        outcomes.append(res.ok)
    assert outcomes[0] and not outcomes[-1]


def test_distortion_coefficients_undo_the_distortion(phantom):
    rng = np.random.default_rng(15)
    case = make_case(rng, phantom, k1=12.0, d_range=(600, 700))
    # make_case distorts about the true principal point with the true f: undistorting with the
    # true K and k1 restores the pinhole image
    res = run({**case, "K_guess": case["K_true"]}, phantom, dist_coeffs=np.array([12.0, 0.0]))
    assert res.ok and wrong_ids(res, case["truth"]) == 0 and res.rms_px < 0.5


def test_focal_length_guess_far_off_still_matches(phantom):
    rng = np.random.default_rng(16)
    case = make_case(rng, phantom, f_err=0.0)
    K = case["K_guess"].copy()
    K[0, 0] *= 1.10
    K[1, 1] *= 1.10
    res = match_bbs(case["points"], phantom, K, diameters_px=case["diameters"], image_shape=IMAGE)
    assert res.ok and wrong_ids(res, case["truth"]) == 0
    # the matching model fits f; with K held the residual is larger
    assert res.rms_px_fixed_k > res.rms_px


# ---------------------------------------------------------------------------------------------
# invariants
# ---------------------------------------------------------------------------------------------


def test_permuting_detections_permutes_ids(phantom):
    from hypothesis import given, settings
    from hypothesis import strategies as st

    case = make_case(np.random.default_rng(17), phantom)
    ref = run(case, phantom)
    assert ref.ok
    n = len(case["points"])

    @settings(max_examples=8, deadline=None)
    @given(st.permutations(list(range(n))), st.integers(0, 3))
    def check(perm, seed):
        perm = np.array(perm)
        res = run({**case, "points": case["points"][perm], "diameters": case["diameters"][perm]}, phantom, rng_seed=seed)
        assert res.ids == [ref.ids[k] for k in perm]

    check()


def test_deterministic(phantom):
    case = make_case(np.random.default_rng(18), phantom)
    a, b = run(case, phantom), run(case, phantom)
    assert a.model_dump() == b.model_dump()


def test_bad_arguments_raise(phantom):
    K = intrinsics(4800, 511.5, 511.5)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        match_bbs(np.zeros((5, 3)), phantom, K)
    with pytest.raises(ValueError, match="diameters_px"):
        match_bbs(np.zeros((7, 2)), phantom, K, diameters_px=np.ones(6))
    with pytest.raises(ValueError, match="view_hint"):
        match_bbs(np.zeros((7, 2)), phantom, K, view_hint="PA")


def test_result_round_trips_through_json(phantom):
    case = make_case(np.random.default_rng(19), phantom)
    res = run(case, phantom)
    again = MatchResult.model_validate_json(res.model_dump_json())
    assert again.ids == res.ids and again.ok


def test_pose_and_focal_refinement_matches_a_reference_solver():
    """The matcher's LM (analytic Jacobian) against scipy's least_squares and carmcheck.geometry.pnp."""
    from scipy.optimize import least_squares

    from carmcheck.geometry.projection import rodrigues
    from carmcheck.match.matcher import _refine
    from carmcheck.geometry.pnp import solve_pnp

    rng = np.random.default_rng(20)
    X = rng.uniform(-50, 50, (30, 3))
    K_true = intrinsics(4800, 515, 508)
    R, t = random_pose(rng, "AP")
    x = project(K_true, R, t, X) + rng.normal(0, 0.2, (30, 2))
    c = np.array([511.5, 511.5])
    R0 = rotation_x(0.02) @ R
    t0 = t + [3, -2, 25]

    def resid(p):
        P = X @ rodrigues(p[:3]).T + p[3:6]
        return (p[6] * P[:, :2] / P[:, 2:3] + c - x).ravel()

    import cv2

    rv0 = cv2.Rodrigues(R0)[0].ravel()
    ref = least_squares(resid, np.r_[rv0, t0, 5000.0], x_scale=np.r_[1e-3 * np.ones(3), np.ones(3), 10.0], xtol=1e-14, ftol=1e-14, gtol=1e-14)
    Rm, tm, fm, r = _refine(R0, t0, 5000.0, c, X, x, free_f=True, iters=60)
    assert abs(fm - ref.x[6]) < 0.05
    assert np.sqrt(np.mean(np.sum(r**2, 1))) == pytest.approx(np.sqrt(np.mean(ref.fun**2) * 2), rel=1e-6)
    # focal length held: the same optimum as carmcheck.geometry.pnp's solve (SQPNP start + OpenCV LM)
    K = intrinsics(4800 * 1.04, 511.5, 511.5)
    _, _, _, r = _refine(R0, t0, K[0, 0], c, X, x, free_f=False, iters=60)
    pnp = solve_pnp(K, X, x, max_rms_px=math.inf, max_err_px=math.inf)
    assert np.sqrt(np.mean(np.sum(r**2, 1))) == pytest.approx(pnp.rms_px, rel=1e-6)


def test_phantom_upside_down_is_found_like_any_other_orientation(phantom):
    rng = np.random.default_rng(21)
    case = make_case(rng, phantom, view="AP", n_distractors=(2, 2))
    # the same detections as if the phantom had been turned over: X -> (x, -y, -z) flips the beam
    flipped = Phantom(
        name="flipped",
        bbs=[BB(id=b.id, xyz_mm=(b.xyz_mm[0], -b.xyz_mm[1], -b.xyz_mm[2]), diameter_mm=b.diameter_mm) for b in phantom.bbs],
    )
    found = run(case, flipped)
    assert found.ok and wrong_ids(found, case["truth"]) == 0
    # the beam (third row of R) runs along -z of the flipped phantom's frame
    assert np.array(found.R)[2] @ np.array([0.0, 0.0, 1.0]) < -0.8


@pytest.mark.parametrize("sep_mm, touching", [(2.05, True), (2.6, False)])
def test_bbs_whose_shadows_touch_under_the_pose_are_left_unassigned(sep_mm, touching):
    # a second 2 mm BB beside B01 (2 mm) at its depth: 0.3-0.5 px between the shadows at
    # 2.05 mm, 3-5 px at 2.6 mm. A centre measured beside another shadow is not trusted, even
    # where the detector passed both on: both ids are left out, the rest is matched
    base = random_phantom(np.random.default_rng(7))
    small = next(b for b in base.bbs if b.diameter_mm == 2.0)
    x, y, z = small.xyz_mm
    extra = BB(id="T01", xyz_mm=(x + sep_mm, y, z), diameter_mm=2.0)
    ph = Phantom(name="with-a-neighbour", bbs=[*base.bbs, extra])
    case = make_case(np.random.default_rng(8), ph, view="AP", drop_frac=(0.0, 0.0), n_distractors=(0, 0),
                     noise_px=(0.05, 0.05), max_tilt_deg=0.0)
    res = run(case, ph, view_hint="AP")
    assert res.ok and wrong_ids(res, case["truth"]) == 0
    pair = {small.id, "T01"}
    if touching:
        assert set(res.touching) == pair
        assert pair <= set(res.missing) and not pair & set(res.ids)
        assert res.matched == len(ph.bbs) - 2
    else:
        assert res.touching == [] and res.matched == len(ph.bbs)
