"""The tolerance-study engine: draws, one level against a plain reference, failures, statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from carmcheck.study import montecarlo as mc
from carmcheck.geometry.projection import intrinsics, project


def reference_trial(pair, u, focal_px, pp_px, fit_noise=(0.0, 0.0), eval_noise=(0.0, 0.0)):
    """Slow reference for one trial, written from the paper's steps with OpenCV and numpy only."""
    import cv2

    Ks, Ps, poses = [], [], []
    for v, view in enumerate((pair.ap, pair.lat)):
        f, cx, cy = view.K[0, 0], view.K[0, 2], view.K[1, 2]
        K = np.array(
            [[f + u[v, 0] * focal_px, 0, cx + u[v, 1] * pp_px], [0, f + u[v, 0] * focal_px, cy + u[v, 2] * pp_px], [0, 0, 1]]
        )
        ok, rvec, tvec = cv2.solvePnP(view.X_mm, view.points_px + fit_noise[v], K, None, flags=cv2.SOLVEPNP_SQPNP)
        assert ok
        rvec, tvec = cv2.solvePnPRefineLM(
            view.X_mm, view.points_px + fit_noise[v], K, None, rvec, tvec,
            (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14),
        )
        R = cv2.Rodrigues(rvec)[0]
        Ks.append(K)
        poses.append((R, tvec.ravel()))
        Ps.append(K @ np.hstack([R, tvec.reshape(3, 1)]))
    obs = [pair.eval_ap_px + eval_noise[0], pair.eval_lat_px + eval_noise[1]]
    X_hat = []
    for i in range(pair.eval_X_mm.shape[0]):
        A = []
        for P, x in zip(Ps, obs):
            for row in (x[i, 0] * P[2] - P[0], x[i, 1] * P[2] - P[1]):
                A.append(row / np.linalg.norm(row))
        Xh = np.linalg.svd(np.array(A))[2][-1]
        X_hat.append(Xh[:3] / Xh[3])
    X_hat = np.array(X_hat)
    # Procrustes by scipy (an independent Kabsch)
    from scipy.spatial.transform import Rotation

    a, b = X_hat - X_hat.mean(0), pair.eval_X_mm - pair.eval_X_mm.mean(0)
    rot, _ = Rotation.align_vectors(b, a)
    aligned = rot.apply(a) + pair.eval_X_mm.mean(0)
    rmse = np.sqrt(np.mean(np.sum((aligned - pair.eval_X_mm) ** 2, axis=1)))
    reproj = []
    for (R, t), K, x in zip(poses, Ks, obs):
        p = []
        for Xi in X_hat:
            q = K @ (R @ Xi + t)
            p.append(q[:2] / q[2])
        reproj.append(np.mean(np.linalg.norm(np.array(p) - x, axis=1)))
    return rmse, reproj[0], reproj[1]


@pytest.fixture(scope="module")
def pair(default_scene):
    return default_scene.pair()


def test_draws_shape_range_and_prefix_property():
    d = mc.draw_perturbations(np.random.default_rng(3), 500)
    assert d.shape == (500, 2, 3)
    assert d.min() >= -1 and d.max() < 1 and abs(d.mean()) < 0.05
    np.testing.assert_array_equal(mc.draw_perturbations(np.random.default_rng(3), 7), d[:7])
    with pytest.raises(ValueError):
        mc.draw_perturbations(np.random.default_rng(3), 0)


def test_study_rngs_are_reproducible_and_independent():
    a, b = mc.study_rngs(5), mc.study_rngs(5)
    assert np.array_equal(a.perturbations.uniform(size=4), b.perturbations.uniform(size=4))
    c = mc.study_rngs(5)
    assert not np.array_equal(c.points.uniform(size=4), c.perturbations.uniform(size=4))
    assert not np.array_equal(mc.study_rngs(6).points.uniform(size=4), mc.study_rngs(5).points.uniform(size=4))


def test_perturbed_intrinsics_formula():
    K = intrinsics(4500.0, 511.5, 500.0)
    Kp = mc.perturbed_intrinsics(K, np.array([0.5, -0.25, 1.0]), 400.0, 80.0)
    np.testing.assert_array_equal(Kp, [[4700.0, 0, 491.5], [0, 4700.0, 580.0], [0, 0, 1]])
    assert K[0, 0] == 4500.0  # not modified in place


def test_zero_perturbation_is_exact(pair):
    draws = mc.draw_perturbations(np.random.default_rng(0), 5)
    m = mc.run_level(pair, 0.0, 0.0, draws)
    assert not m.failed.any()
    assert np.all(m.rmse_mm < 1e-6)
    assert np.all(m.reproj_ap_px < 1e-6) and np.all(m.reproj_lat_px < 1e-6)


def test_run_level_matches_the_slow_reference(pair):
    draws = mc.draw_perturbations(np.random.default_rng(11), 4)
    m = mc.run_level(pair, 600.0, 150.0, draws)
    for i in range(4):
        rmse, ap, lat = reference_trial(pair, draws[i], 600.0, 150.0)
        assert m.rmse_mm[i] == pytest.approx(rmse, abs=1e-6)
        assert m.reproj_ap_px[i] == pytest.approx(ap, abs=1e-6)
        assert m.reproj_lat_px[i] == pytest.approx(lat, abs=1e-6)
        assert rmse > 1e-3  # the comparison is not between zeros


def test_noise_matches_the_reference_and_is_shared_with_the_evaluation(pair):
    draws = mc.draw_perturbations(np.random.default_rng(2), 3)
    noise = mc.draw_noise(np.random.default_rng(9), 3, pair, 0.5)
    assert noise.eval_ap_px is noise.fit_ap_px  # the same detections are fitted and scored
    m = mc.run_level(pair, 300.0, 50.0, draws, noise=noise)
    for i in range(3):
        fit = (noise.fit_ap_px[i], noise.fit_lat_px[i])
        rmse, ap, lat = reference_trial(pair, draws[i], 300.0, 50.0, fit, fit)
        assert m.rmse_mm[i] == pytest.approx(rmse, abs=1e-6)
        assert m.reproj_ap_px[i] == pytest.approx(ap, abs=1e-6)
    z = mc.run_level(pair, 0.0, 0.0, draws, noise=noise)
    assert np.all(z.rmse_mm > 1e-3)  # noise alone leaves an error
    assert mc.draw_noise(np.random.default_rng(9), 3, pair, 0.0) is None


def test_held_out_evaluation_points(pair):
    """Fit on some points, score others (perturb --holdout): independent noise for held-out BBs."""
    fit = slice(0, 60)
    ap = mc.ViewData(pair.ap.K, pair.ap.X_mm[fit], pair.ap.points_px[fit], pair.ap.R0, pair.ap.t0)
    lat = mc.ViewData(pair.lat.K, pair.lat.X_mm[fit], pair.lat.points_px[fit], pair.lat.R0, pair.lat.t0)
    held = mc.PairData(ap, lat, pair.eval_X_mm[60:], pair.eval_ap_px[60:], pair.eval_lat_px[60:])
    assert not held.eval_is_fit("AP")
    draws = mc.draw_perturbations(np.random.default_rng(4), 3)
    assert np.all(mc.run_level(held, 0.0, 0.0, draws).rmse_mm < 1e-6)
    m = mc.run_level(held, 500.0, 100.0, draws)
    for i in range(3):
        rmse, ap_e, lat_e = reference_trial(held, draws[i], 500.0, 100.0)
        assert m.rmse_mm[i] == pytest.approx(rmse, abs=1e-6)
    noise = mc.draw_noise(np.random.default_rng(1), 3, held, 1.0)
    assert noise.eval_ap_px.shape == (3, held.eval_X_mm.shape[0], 2)
    assert not np.shares_memory(noise.eval_ap_px, noise.fit_ap_px)


def test_failed_trials_are_counted_and_excluded(pair, monkeypatch):
    """Make every trial with a longer AP focal length fail; stats must come from the others only."""
    real = mc.solve_pnp
    f_ap = pair.ap.K[0, 0]

    def flaky(K, X, x, **kw):
        if K[0, 0] > f_ap and np.array_equal(X, pair.ap.X_mm) and kw["R0"] is pair.ap.R0:
            return real(K, X[:5], x[:5], **kw)  # a genuine failure: too few points
        return real(K, X, x, **kw)

    monkeypatch.setattr(mc, "solve_pnp", flaky)
    draws = mc.draw_perturbations(np.random.default_rng(8), 12)
    m = mc.run_level(pair, 400.0, 20.0, draws)
    expect_failed = draws[:, 0, 0] > 0
    assert 0 < expect_failed.sum() < 12
    np.testing.assert_array_equal(m.failed, expect_failed)
    assert all(r == "AP PnP: PnP needs at least 6 points, got 5" for r, f in zip(m.reasons, m.failed) if f)
    assert all(r is None for r, f in zip(m.reasons, m.failed) if not f)
    assert np.all(np.isnan(m.rmse_mm[expect_failed]))
    lv = mc.summarise_level(400.0, 20.0, m)
    assert lv.trials == 12 and lv.failed == int(expect_failed.sum())
    good = m.rmse_mm[~expect_failed]
    assert lv.rmse_mm.mean == pytest.approx(good.mean())
    assert lv.rmse_mm.max == pytest.approx(good.max())


def test_all_failed_gives_null_statistics_not_nan(pair):
    ap = mc.ViewData(pair.ap.K, pair.ap.X_mm[:5], pair.ap.points_px[:5], pair.ap.R0, pair.ap.t0)
    bad = mc.PairData(ap, pair.lat, pair.eval_X_mm, pair.eval_ap_px, pair.eval_lat_px)
    m = mc.run_level(bad, 100.0, 20.0, mc.draw_perturbations(np.random.default_rng(0), 3))
    lv = mc.summarise_level(100.0, 20.0, m)
    assert lv.failed == 3 and lv.rmse_mm.mean is None and lv.reproj_px.LAT.std is None
    doc = json.loads(lv.model_dump_json())
    assert doc["rmse_mm"] == {"mean": None, "std": None, "p95": None, "max": None}


def test_stats_definitions():
    v = np.array([1.0, 2.0, 3.0, 4.0, np.nan])
    s = mc.Stats.of(v)
    assert s.mean == 2.5 and s.max == 4.0
    assert s.std == pytest.approx(np.sqrt(1.25))  # population std (ddof=0)
    assert s.p95 == pytest.approx(3.85)  # linear interpolation
    assert mc.MeanStd.of(v).model_dump() == {"mean": 2.5, "std": pytest.approx(np.sqrt(1.25))}


def test_level_json_fields(pair):
    m = mc.run_level(pair, 100.0, 20.0, mc.draw_perturbations(np.random.default_rng(0), 2))
    doc = json.loads(mc.summarise_level(100.0, 20.0, m).model_dump_json())
    assert list(doc) == ["focal_px", "pp_px", "trials", "failed", "rmse_mm", "reproj_px"]
    assert list(doc["rmse_mm"]) == ["mean", "std", "p95", "max"]
    assert list(doc["reproj_px"]) == ["AP", "LAT"]
    assert list(doc["reproj_px"]["AP"]) == ["mean", "std"]


def test_run_levels_keeps_order_and_calls_back(pair):
    calls = []
    draws = mc.draw_perturbations(np.random.default_rng(0), 2)
    out = mc.run_levels(pair, [(200.0, 50.0), (100.0, 20.0)], draws, on_level=lambda: calls.append(1))
    assert [(lv.focal_px, lv.pp_px) for lv in out] == [(200.0, 50.0), (100.0, 20.0)]
    assert len(calls) == 2


def test_engine_dispatch_and_argument_checks(pair):
    draws = mc.draw_perturbations(np.random.default_rng(0), 2)
    with pytest.raises(ValueError, match="engine"):
        mc.run_level(pair, 1.0, 1.0, draws, engine="gpu")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="draws"):
        mc.run_level(pair, 1.0, 1.0, draws[:, :1])
    with pytest.raises(ValueError, match="focal_px"):
        mc.run_level(pair, -1.0, 1.0, draws)
    try:
        import carmcheck.study.batched  # noqa: F401
    except ImportError:
        with pytest.raises(NotImplementedError):
            mc.run_level(pair, 1.0, 1.0, draws, engine="batched")


def test_data_classes_validate_shapes(pair):
    with pytest.raises(ValueError, match="K"):
        mc.ViewData(np.eye(2), pair.ap.X_mm, pair.ap.points_px, pair.ap.R0, pair.ap.t0)
    with pytest.raises(ValueError, match="points_px"):
        mc.ViewData(pair.ap.K, pair.ap.X_mm, pair.ap.points_px[:-1], pair.ap.R0, pair.ap.t0)
    with pytest.raises(ValueError, match="eval"):
        mc.PairData(pair.ap, pair.lat, pair.eval_X_mm, pair.eval_ap_px[:-1], pair.eval_lat_px)
