"""Geometry core: projection, DLT triangulation, Kabsch/Procrustes, metrics, rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carmcheck.geometry import projection as g


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def project_loop(K, R, t, X):
    """Slow reference: one point at a time, textbook formula."""
    out = []
    for p in X:
        xc = R @ p + t
        if xc[2] <= 0:
            out.append([np.nan, np.nan])
            continue
        u = K @ xc
        out.append([u[0] / u[2], u[1] / u[2]])
    return np.array(out)


def triangulate_loop(Ks, Rs, ts, obs):
    """Slow reference: one SVD per point of the DLT rows, each row scaled to unit norm."""
    n = obs[0].shape[0]
    out = np.zeros((n, 3))
    for i in range(n):
        rows = []
        for K, R, t, x in zip(Ks, Rs, ts, obs):
            P = K @ np.hstack([R, t.reshape(3, 1)])
            rows.append(x[i, 0] * P[2] - P[0])
            rows.append(x[i, 1] * P[2] - P[1])
        A = np.array(rows)
        _, _, vt = np.linalg.svd(A / np.linalg.norm(A, axis=1, keepdims=True))
        out[i] = vt[-1, :3] / vt[-1, 3]
    return out


AP = (np.eye(3), np.array([0.0, 0.0, 400.0]))
LAT = (g.rotation_y(-np.pi / 2), np.array([0.0, 0.0, 400.0]))
K_AP = g.intrinsics(4500.0, 511.5, 511.5)
K_LAT = g.intrinsics(4550.0, 511.5, 511.5)


def test_intrinsics_and_conventions():
    np.testing.assert_array_equal(K_AP, [[4500, 0, 511.5], [0, 4500, 511.5], [0, 0, 1]])
    # docs/conventions.md: R_LAT = R_y(-90 deg) = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]
    np.testing.assert_allclose(LAT[0], [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(g.camera_centre_mm(*AP), [0, 0, -400])
    np.testing.assert_allclose(g.camera_centre_mm(*LAT), [-400, 0, 0], atol=1e-12)


def test_project_known_points():
    # the isocentre lands on the principal point in both views
    np.testing.assert_allclose(g.project(K_AP, *AP, np.zeros((1, 3))), [[511.5, 511.5]])
    np.testing.assert_allclose(g.project(K_LAT, *LAT, np.zeros((1, 3))), [[511.5, 511.5]], atol=1e-9)
    # AP: +x is toward increasing columns, +y toward increasing rows, magnified by f / depth
    np.testing.assert_allclose(g.project(K_AP, *AP, [[10.0, 0, 0]]), [[511.5 + 4500 * 10 / 400, 511.5]])
    np.testing.assert_allclose(g.project(K_AP, *AP, [[0, 10.0, 0]]), [[511.5, 511.5 + 4500 * 10 / 400]])
    # LAT: a point toward the AP detector (+z) is at smaller columns; farther along +x is smaller
    lat = g.project(K_LAT, *LAT, [[0, 0, 10.0], [50.0, 10.0, 0]])
    assert lat[0, 0] < 511.5
    np.testing.assert_allclose(lat[1], [511.5, 511.5 + 4550 * 10 / 450], atol=1e-9)


def test_project_matches_loop_and_marks_points_behind_the_source(rng):
    R, t = random_rotation(rng), np.array([3.0, -2.0, 300.0])
    X = rng.uniform(-100, 100, (50, 3))
    X[:3] = [[0, 0, -5.0], [0, 0, 0.0], [1.0, 2.0, 1.0]]  # camera frame: behind, on, in front
    X[:3] = (X[:3] - t) @ R  # so that R @ X + t = the above camera-frame points
    fast = g.project(K_AP, R, t, X)
    slow = project_loop(K_AP, R, t, X)
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-9)
    assert np.all(np.isnan(fast[:1])) and np.all(np.isnan(fast[1]))
    assert np.all(np.isfinite(fast[2:]))


def test_triangulate_round_trip_two_and_three_views(rng):
    X = rng.uniform(-75, 75, (200, 3))
    views = [(K_AP, *AP), (K_LAT, *LAT)]
    obs = [g.project(K, R, t, X) for K, R, t in views]
    Xh = g.triangulate([v[0] for v in views], [v[1] for v in views], [v[2] for v in views], obs)
    np.testing.assert_allclose(Xh, X, atol=1e-8)
    # a third, oblique view
    R3, t3 = g.rotation_x(0.4) @ g.rotation_y(-0.7), np.array([5.0, -3.0, 500.0])
    views.append((g.intrinsics(4000.0, 500.0, 520.0), R3, t3))
    obs.append(g.project(views[2][0], R3, t3, X))
    Xh3 = g.triangulate([v[0] for v in views], [v[1] for v in views], [v[2] for v in views], obs)
    np.testing.assert_allclose(Xh3, X, atol=1e-8)


def test_triangulate_matches_loop_reference_with_noise(rng):
    X = rng.uniform(-75, 75, (40, 3))
    Ks, Rs, ts = [K_AP, K_LAT], [AP[0], LAT[0]], [AP[1], LAT[1]]
    obs = [g.project(K, R, t, X) + rng.normal(0, 0.5, (40, 2)) for K, R, t in zip(Ks, Rs, ts)]
    fast = g.triangulate(Ks, Rs, ts, obs)
    slow = triangulate_loop(Ks, Rs, ts, obs)
    np.testing.assert_allclose(fast, slow, atol=1e-9)
    assert 0 < g.rmse_mm(fast, X) < 0.5  # noisy, yet near the truth


def test_triangulate_rejects_bad_input():
    with pytest.raises(ValueError, match="two views"):
        g.triangulate([K_AP], [AP[0]], [AP[1]], [np.zeros((3, 2))])
    with pytest.raises(ValueError, match="same number"):
        g.triangulate([K_AP, K_LAT], [AP[0], LAT[0]], [AP[1], LAT[1]], [np.zeros((3, 2)), np.zeros((4, 2))])


rotations = st.integers(min_value=0, max_value=2**32 - 1).map(lambda s: np.random.default_rng(s))


@settings(max_examples=60, deadline=None)
@given(rotations, st.floats(-500, 500), st.integers(3, 40))
def test_kabsch_recovers_known_rigid_transform(gen, shift, n):
    R = random_rotation(gen)
    t = gen.uniform(-1, 1, 3) * shift
    P = gen.uniform(-80, 80, (n, 3))
    Q = P @ R.T + t
    R_hat, t_hat = g.kabsch(P, Q)
    np.testing.assert_allclose(R_hat, R, atol=1e-8)
    np.testing.assert_allclose(t_hat, t, atol=1e-6)
    np.testing.assert_allclose(g.procrustes_align(P, Q), Q, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(rotations, st.integers(4, 30))
def test_kabsch_never_returns_a_reflection(gen, n):
    P = gen.uniform(-50, 50, (n, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    Q = P @ (random_rotation(gen) @ mirror).T  # a mirrored copy: the best orthogonal map reflects
    R_hat, _ = g.kabsch(P, Q)
    assert np.linalg.det(R_hat) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(R_hat @ R_hat.T, np.eye(3), atol=1e-9)
    # a proper rotation cannot undo a reflection: the best one leaves the cloud's thinnest
    # direction flipped, RMSE = 2 s3 / sqrt(n) (s3: the centred cloud's smallest singular value;
    # a nearly planar cloud is nearly undone, so no fixed floor holds)
    s3 = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)[-1]
    assert g.rmse_mm(g.procrustes_align(P, Q), Q) == pytest.approx(2.0 * s3 / np.sqrt(n), rel=1e-6, abs=1e-9)


def test_kabsch_rejects_too_few_or_mismatched_points():
    with pytest.raises(ValueError, match="three points"):
        g.kabsch(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="same shape"):
        g.kabsch(np.zeros((4, 3)), np.zeros((5, 3)))


def test_rmse_and_reprojection_metrics(rng):
    X = rng.uniform(-10, 10, (30, 3))
    shifted = X + np.array([3.0, 4.0, 0.0])  # every point moved by 5 mm
    assert g.rmse_mm(shifted, X) == pytest.approx(5.0)
    obs = g.project(K_AP, *AP, X)
    errs = g.reprojection_errors_px(K_AP, *AP, X, obs + np.array([0.6, 0.8]))
    np.testing.assert_allclose(errs, 1.0)
    assert g.mean_reprojection_error_px(K_AP, *AP, X, obs) == pytest.approx(0.0, abs=1e-12)


def test_rodrigues_matches_opencv_and_is_vectorised(rng):
    import cv2

    rvecs = rng.normal(0, 1.5, (20, 3))
    rvecs[0] = 0.0
    rvecs[1] = [1e-14, 0, 0]
    fast = g.rodrigues(rvecs)
    for r, R in zip(rvecs, fast):
        np.testing.assert_allclose(R, cv2.Rodrigues(r)[0], atol=1e-12)
    np.testing.assert_allclose(g.rodrigues(rvecs[5]), fast[5])
    np.testing.assert_allclose(g.rotation_z(0.3), cv2.Rodrigues(np.array([0, 0, 0.3]))[0], atol=1e-15)
    np.testing.assert_allclose(g.rotation_x(-0.2), cv2.Rodrigues(np.array([-0.2, 0, 0]))[0], atol=1e-15)
