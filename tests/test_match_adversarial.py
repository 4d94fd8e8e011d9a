"""The matcher cannot be fooled: any phantom file, in any frame, symmetric or not.

Synthetic detections from ground truth (tests/match_cases.py); the thousands of seeded cases are
in ``benchmarks/match.py --designs``, a few hundred fast ones here. Every test asserts that no
returned id is wrong; the regression tests pin the three ways the cone-limited matcher was fooled.
"""

from __future__ import annotations

import math

import numpy as np
import phantom_designs as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from match_cases import IMAGE, make_case, random_phantom, run, wrong_ids

from carmcheck.match.matcher import match_bbs
from carmcheck.match.phantom import default_phantom
from carmcheck.match.symmetry import near_symmetries

#: conventions -> a vendor's frame: the AP beam (+z) along the file's +y, LAT (+x) along -x, so a
#: helix built along the conventions' y runs along the file's z
Q_VENDOR = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
#: the helix (axis z, 2-fold flip axis x) turned so that its axis is the conventions' y axis and
#: its flip axis the conventions' z: in the file, the helix runs along z and flips about y (the
#: AP beam), which turns a LAT beam along -x into one along +x
R_HELIX = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def _helix_conventions():
    h = pd.helix_4_large()
    return pd.in_frame(h, R_HELIX, views=False, name=h.name)


def _beam_angle_deg(R: np.ndarray, beam) -> float:
    return math.degrees(math.acos(min(1.0, float(R[2] @ np.asarray(beam)))))


# ---------------------------------------------------------------------------------------------
# regressions: the three failures of the matcher that searched 35 deg cones about +z and +x
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("view", ["AP", "LAT"])
def test_a_phantom_file_in_its_vendors_frame_is_matched(view):
    design = _helix_conventions()
    vendor = pd.in_frame(design, Q_VENDOR, name="helix-vendor")
    assert vendor.views["AP"].beam == (0.0, 1.0, 0.0) and vendor.views["LAT"].beam == (-1.0, 0.0, 0.0)
    rng = np.random.default_rng(61)
    for _ in range(4):
        case = make_case(rng, design, view=view, drop_frac=(0.0, 0.1), n_distractors=(0, 3))
        R_file = case["R"] @ Q_VENDOR.T
        # the pose lies outside the old cones (its beam is along the file's y or -x)
        assert min(_beam_angle_deg(R_file, (0, 0, 1)), _beam_angle_deg(R_file, (1, 0, 0))) > 35.0
        res = run(case, vendor, view_hint=view)
        assert res.ok, res.reason
        assert wrong_ids(res, case["truth"]) == 0 and res.view == view


def test_the_symmetric_twin_inside_the_old_cone_is_not_taken():
    # the LAT view of the vendor-frame helix: the true beam is along the file's -x, and the
    # helix's 2-fold twin has its beam along +x, inside the old LAT cone, where the cone-limited
    # matcher found it and returned 26 of 27 ids wrong
    design = _helix_conventions()
    vendor = pd.in_frame(design, Q_VENDOR, name="helix-vendor")
    (flip,) = [g for g in near_symmetries(vendor.xyz_mm, tol_mm=0.5, min_support=32)]
    rng = np.random.default_rng(62)
    case = make_case(rng, design, view="LAT", drop_frac=(0.0, 0.0), n_distractors=(0, 0), max_tilt_deg=5.0)
    R_file = case["R"] @ Q_VENDOR.T
    assert _beam_angle_deg(R_file @ flip.R, (1, 0, 0)) < 35.0 < _beam_angle_deg(R_file, (1, 0, 0))
    res = run(case, vendor)
    assert res.ok and wrong_ids(res, case["truth"]) == 0 and res.matched >= 24
    assert res.twins >= 1 and res.size_refuted >= 1  # the twin was evaluated and its sizes refute it


def test_a_helix_whose_symmetry_only_its_sizes_break_is_matched_in_every_lat_view():
    h = pd.helix_4_large()
    rng = np.random.default_rng(63)
    for _ in range(5):
        case = make_case(rng, h, view="LAT", drop_frac=(0.0, 0.0), n_distractors=(0, 2))
        res = run(case, h)
        assert res.ok, res.reason
        assert wrong_ids(res, case["truth"]) == 0
    # without the diameters nothing tells the twins apart: refused, naming the symmetry
    res = match_bbs(case["points"], h, case["K_guess"], image_shape=IMAGE)
    assert not res.ok and all(i is None for i in res.ids)
    assert res.reason.startswith("ambiguous: a ") and "puts " in res.reason and "twin it gives" in res.reason


# ---------------------------------------------------------------------------------------------
# symmetric designs: refused when nothing tells the twins apart, matched when the sizes do
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fold", [2, 3, 4])
def test_exact_n_fold_designs(fold):
    rng = np.random.default_rng(70 + fold)
    same = pd.n_fold(rng, fold, n_orbits=8)
    case = make_case(rng, same)
    res = run(case, same)
    assert not res.ok and res.hypotheses == 0
    assert res.reason.startswith(f"phantom '{fold}-fold' is symmetric: a {fold}-fold rotation")
    coded = pd.n_fold(np.random.default_rng(70 + fold), fold, n_orbits=8, sizes_break=True)
    orbit1 = {coded.bbs[fold + k].id for k in range(fold)}
    for _ in range(3):
        case = make_case(rng, coded, drop_frac=(0.0, 0.1), n_distractors=(0, 4))
        res = run(case, coded)
        assert wrong_ids(res, case["truth"]) == 0
        if orbit1 <= {t for t in case["truth"] if t}:
            assert res.ok, res.reason  # the one large BB of orbit 1 and its small copies: decisive
    # orbit 1 hidden: the rotation's twins explain the image as well
    case = make_case(rng, coded, drop_frac=(0.0, 0.0), n_distractors=(0, 0))
    keep = [k for k, t in enumerate(case["truth"]) if t not in orbit1]
    hidden = {**case, "points": case["points"][keep], "diameters": case["diameters"][keep]}
    res = run(hidden, coded)
    assert not res.ok and res.reason.startswith(f"ambiguous: a {fold}-fold rotation"), res.reason


# ---------------------------------------------------------------------------------------------
# sweeps: designs in random frames, 25 % missing, distractors where a twin's BBs project
# ---------------------------------------------------------------------------------------------


def _designs():
    return {
        "coded-helix": pd.coded_helix(),
        "two-rings": pd.two_rings(),
        "two-plane": pd.two_plane(),
        "cloud": random_phantom(np.random.default_rng(301), name="cloud"),
        "3-fold-coded": pd.n_fold(np.random.default_rng(9), 3, n_orbits=10, sizes_break=True),
    }


@pytest.mark.parametrize("name", list(_designs()))
def test_sweep_in_random_frames_with_the_twins_distractors(name):
    design = _designs()[name]
    rng = np.random.default_rng(sum(map(ord, name)))
    twins = near_symmetries(design.xyz_mm, tol_mm=0.5, min_support=max(4, math.ceil(len(design.bbs) / 5)))
    wrong = ok = 0
    n = 16
    for k in range(n):
        if k % 8 == 0:  # two random frames of the file
            ph = pd.in_frame(design, pd.random_rotation(rng), name=design.name)
        case = make_case(rng, design, twins=twins)
        res = run(case, ph)
        wrong += wrong_ids(res, case["truth"])
        ok += res.ok
        if res.ok:
            got = [i for i in res.ids if i is not None]
            assert len(got) == len(set(got)) == res.matched
    assert wrong == 0
    assert ok >= n // 2  # most cases are decidable; benchmarks/match.py --designs measures how many


def test_the_default_phantom_with_distractors_on_its_best_near_twins():
    ph = default_phantom()
    # no motion puts 5 of the default phantom's BBs on BBs within 0.5 mm; 82 put 4: distractors
    # go where those weak twins put the other 32
    twins = near_symmetries(ph.xyz_mm, tol_mm=0.5, min_support=4)
    assert near_symmetries(ph.xyz_mm, tol_mm=0.5, min_support=5) == [] and len(twins) == 82
    rng = np.random.default_rng(81)
    for _ in range(8):
        case = make_case(rng, ph, twins=twins, drop_frac=(0.25, 0.25), n_distractors=(10, 10))
        res = run(case, ph)
        assert res.ok and wrong_ids(res, case["truth"]) == 0


# ---------------------------------------------------------------------------------------------
# invariants: the file's frame and the detection order do not change the answer
# ---------------------------------------------------------------------------------------------


def test_rotating_the_phantom_files_frame_gives_the_same_ids():
    ph = default_phantom()
    case = make_case(np.random.default_rng(90), ph, n_distractors=(4, 4))
    ref = run(case, ph)
    assert ref.ok and wrong_ids(ref, case["truth"]) == 0

    @settings(max_examples=12, deadline=None)
    @given(q=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
           shift=st.lists(st.floats(-40.0, 40.0), min_size=3, max_size=3))
    def check(q, shift):
        w, x, y, z = np.asarray(q) / np.linalg.norm(q)
        Q = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
        moved = pd.in_frame(ph, Q, shift_mm=shift, name=ph.name)
        res = run(case, moved, view_hint=case["view"])
        assert res.ids == ref.ids
        assert res.view == case["view"]  # the declared beams turned with the file

    check()

