"""The routine check on synthetic pairs with known intrinsics (pure core, no images)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from carmcheck.geometry import projection as geometry
from carmcheck.qa.check import (
    BaselineView,
    CheckCriteria,
    StudyBound,
    ViewDrift,
    ViewFit,
    ViewObservation,
    run_check,
    verdict_for,
)
from carmcheck.errors import AnalysisError
from synthetic_pairs import observe, pose, random_phantom

PH = random_phantom(32, seed=3)
TRUE = {"AP": (4800.0, 515.0, 505.0), "LAT": (4850.0, 508.0, 520.0)}
BOUND = StudyBound(bound_focal_px=500.0, max_pp_px=200.0, verdict="PASS",
                   tolerance_study_at=dt.datetime(2026, 1, 5))


def _obs(view, f, cx, cy, *, noise=0.05, seed=0, drop=()):
    K = geometry.intrinsics(f, cx, cy)
    R, t = pose(view, tilt_deg=4.0, shift_mm=(5.0, -3.0, 2.0))
    ids, x = observe(PH, K, R, t, noise_px=noise, seed=seed, drop=drop)
    return ViewObservation(view=view, ids=ids, points_px=[tuple(p) for p in x],
                           pixel_spacing_mm=0.21, image_shape=(1024, 1024))


def _baseline():
    return {v: BaselineView(f_px=f, cx_px=cx, cy_px=cy, pixel_spacing_mm=0.21)
            for v, (f, cx, cy) in TRUE.items()}


def test_healthy_unit_passes_and_drift_is_small():
    res = run_check("E0284", _obs("AP", *TRUE["AP"]), _obs("LAT", *TRUE["LAT"], seed=1),
                    PH, _baseline(), BOUND)
    assert res.verdict == "PASS", res.reasons
    assert res.reasons == []
    assert res.points == 32
    assert res.rmse_mm < 0.05
    for v in ("AP", "LAT"):
        assert res.fits[v].ok
        assert abs(res.drift[v].df_px) < 5 * res.drift[v].std_f_px + 1.0
        assert res.drift[v].within_bound is True
        assert res.drift[v].df_mm == pytest.approx(res.drift[v].df_px * 0.21)


def test_exact_projections_give_zero_error_and_zero_drift():
    res = run_check("E0284", _obs("AP", *TRUE["AP"], noise=0), _obs("LAT", *TRUE["LAT"], noise=0),
                    PH, _baseline(), BOUND)
    assert res.rmse_mm < 1e-6
    for v in ("AP", "LAT"):
        assert abs(res.drift[v].df_px) < 1e-3
        assert abs(res.drift[v].dcx_px) < 1e-3 and abs(res.drift[v].dcy_px) < 1e-3


def test_focal_length_far_outside_the_bound_fails_and_names_the_drift():
    f_today = TRUE["LAT"][0] + 900.0
    res = run_check("E1272", _obs("AP", *TRUE["AP"]),
                    _obs("LAT", f_today, *TRUE["LAT"][1:], seed=2), PH, _baseline(), BOUND)
    assert res.verdict == "FAIL"
    assert res.drift["LAT"].within_bound is False and res.drift["AP"].within_bound is True
    assert res.drift["LAT"].df_px == pytest.approx(900.0, abs=15.0)
    lat = [r for r in res.reasons if r.startswith("LAT focal drift")]
    assert len(lat) == 1
    assert "exceeds the tolerance bound ±500 px of the study of 2026-01-05" in lat[0]
    assert "mm)" in lat[0]


def test_principal_point_beyond_the_studied_level_fails():
    cx = TRUE["AP"][1] + 260.0
    res = run_check("E0284", _obs("AP", TRUE["AP"][0], cx, TRUE["AP"][2]),
                    _obs("LAT", *TRUE["LAT"]), PH, _baseline(), BOUND)
    assert res.verdict == "FAIL"
    assert any(r.startswith("AP principal-point drift dcx +2") for r in res.reasons), res.reasons


def test_study_without_bound_fails_every_check():
    bound = BOUND.model_copy(update={"bound_focal_px": None, "verdict": "FAIL"})
    res = run_check("E0284", _obs("AP", *TRUE["AP"]), _obs("LAT", *TRUE["LAT"]), PH,
                    _baseline(), bound)
    assert res.verdict == "FAIL"
    assert sum("tolerated no focal perturbation" in r for r in res.reasons) == 2


def test_rmse_criterion_alone_can_fail():
    res = run_check("E0284", _obs("AP", *TRUE["AP"], noise=0.5),
                    _obs("LAT", *TRUE["LAT"], noise=0.5, seed=4), PH, _baseline(), BOUND,
                    criteria=CheckCriteria(max_rmse_mm=0.01))
    assert res.verdict == "FAIL"
    assert any(r.startswith("3D RMSE") and "exceeds the criterion 0.01 mm" in r
               for r in res.reasons)


def test_swapped_views_are_refused():
    with pytest.raises(AnalysisError, match="expected an AP and a LAT image, got LAT and AP"):
        run_check("E0284", _obs("LAT", *TRUE["LAT"]), _obs("AP", *TRUE["AP"]), PH,
                  _baseline(), BOUND)


def test_too_few_common_bbs_is_an_analysis_error():
    ids = PH.ids
    ap = _obs("AP", *TRUE["AP"], drop=ids[:13])
    lat = _obs("LAT", *TRUE["LAT"], drop=ids[14:])
    with pytest.raises(AnalysisError, match="share only 1 matched BBs"):
        run_check("E0284", ap, lat, PH, _baseline(), BOUND)


def test_verdict_rules_are_strict_about_failed_pnp():
    fits = {"AP": ViewFit(ok=False, reason="reprojection residual too large", n_points=32),
            "LAT": ViewFit(ok=True, n_points=32)}
    drift = {v: ViewDrift(ok=True, f_px=1, cx_px=0, cy_px=0, df_px=0.0, dcx_px=0.0, dcy_px=0.0)
             for v in ("AP", "LAT")}
    verdict, reasons, _ = verdict_for(fits=fits, rmse_mm=None, drift=drift, bound=BOUND,
                                      criteria=CheckCriteria())
    assert verdict == "FAIL"
    assert reasons == ["AP PnP with the baseline intrinsics failed: reprojection residual too large"]


def test_the_same_view_twice_is_refused():
    ap = _obs("AP", *TRUE["AP"])
    lat_as_ap = ap.model_copy(update={"view": "LAT"})
    with pytest.raises(AnalysisError, match="same direction .* the same view twice"):
        run_check("E0284", ap, lat_as_ap, PH, _baseline(), BOUND)


def test_baseline_distortion_is_removed_before_pinhole_steps():
    import cv2

    k = (-0.8, 0.0)  # strong pincushion-like radial term (normalised coordinates)
    obs = {}
    for v, (f, cx, cy) in TRUE.items():
        K = geometry.intrinsics(f, cx, cy)
        R, t = pose(v, tilt_deg=4.0, shift_mm=(5.0, -3.0, 2.0))
        rvec, _ = cv2.Rodrigues(R)
        x, _ = cv2.projectPoints(PH.xyz_mm, rvec, t, K, np.array([k[0], k[1], 0, 0, 0.0]))
        obs[v] = ViewObservation(view=v, ids=PH.ids, points_px=[tuple(p) for p in x.reshape(-1, 2)])
    with_k = {v: b.model_copy(update={"dist_k": k}) for v, b in _baseline().items()}
    good = run_check("E0284", obs["AP"], obs["LAT"], PH, with_k, BOUND)
    assert good.rmse_mm < 1e-4, good.rmse_mm
    assert all(abs(good.drift[v].df_px) < 0.5 for v in ("AP", "LAT"))
    from carmcheck.qa.check import undistort_points

    und = undistort_points(np.asarray(obs["AP"].points_px), with_k["AP"])
    R, t = pose("AP", tilt_deg=4.0, shift_mm=(5.0, -3.0, 2.0))
    assert np.abs(und - geometry.project(with_k["AP"].K(), R, t, PH.xyz_mm)).max() < 1e-4
    ignored = run_check("E0284", obs["AP"], obs["LAT"], PH, _baseline(), BOUND)
    assert ignored.rmse_mm is None or ignored.rmse_mm > 100 * good.rmse_mm
