"""solve_pnp: pose recovery, the compensation the paper relies on, and every failure as a value."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carmcheck.geometry import projection as g
from carmcheck.geometry.pnp import MIN_POINTS, PnPResult, _check_pose, solve_pnp

K = g.intrinsics(4500.0, 511.5, 511.5)


def pose(rng):
    R = g.rodrigues(rng.normal(0, 0.6, 3))
    t = np.array([*rng.uniform(-20, 20, 2), rng.uniform(350, 600)])
    return R, t


def cloud(rng, n=40, half=40.0):
    return rng.uniform(-half, half, (n, 3))


@pytest.mark.parametrize("method", ["sqpnp", "epnp"])
def test_recovers_known_pose_from_exact_projections(rng, method):
    for _ in range(5):
        R, t = pose(rng)
        X = cloud(rng)
        res = solve_pnp(K, X, g.project(K, R, t, X), method=method)
        assert res.ok, res.reason
        assert res.reason is None and res.n_points == 40
        np.testing.assert_allclose(res.R, R, atol=1e-9)
        np.testing.assert_allclose(res.t, t, atol=1e-6)
        assert res.rms_px < 1e-6 and res.max_px < 1e-6


def test_initial_pose_start_gives_the_same_pose(rng):
    R, t = pose(rng)
    X = cloud(rng)
    x = g.project(K, R, t, X) + rng.normal(0, 0.3, (40, 2))
    a = solve_pnp(K, X, x)
    b = solve_pnp(K, X, x, R0=g.rodrigues(np.array([0.05, -0.03, 0.02])) @ R, t0=t + [5.0, -3.0, 20.0])
    assert a.ok and b.ok
    np.testing.assert_allclose(b.R, a.R, atol=1e-7)
    np.testing.assert_allclose(b.t, a.t, atol=1e-4)
    assert 0.2 < a.rms_px < 0.6  # noise sigma 0.3 px per axis -> ~0.42 px RMS distance


def test_bad_initial_pose_falls_back_to_the_closed_form_start(rng):
    R, t = pose(rng)
    X = cloud(rng)
    # an initial pose facing away: LM from there cannot reach the points
    res = solve_pnp(K, X, g.project(K, R, t, X), R0=g.rotation_x(np.pi) @ R, t0=-t)
    assert res.ok, res.reason
    np.testing.assert_allclose(res.t, t, atol=1e-6)


def test_enlarged_focal_length_moves_the_source_away():
    """The compensation the paper relies on: a longer assumed f puts the source farther away."""
    rng = np.random.default_rng(1)
    X = rng.uniform(-40, 40, (60, 3))
    R, t = np.eye(3), np.array([0.0, 0.0, 400.0])
    x = g.project(K, R, t, X)
    distances = []
    for df in (-300.0, 0.0, 300.0, 700.0):
        res = solve_pnp(g.intrinsics(4500.0 + df, 511.5, 511.5), X, x)
        assert res.ok, res.reason
        distances.append(np.linalg.norm(g.camera_centre_mm(res.R, res.t)))
    assert np.all(np.diff(distances) > 0)
    assert distances[1] == pytest.approx(400.0, abs=1e-6)
    # to first order the magnification f / d is kept: d grows by about d * df / f
    assert distances[3] == pytest.approx(400.0 * 5200 / 4500, rel=0.02)


def test_coplanar_points_are_solved(rng):
    X = np.c_[rng.uniform(-50, 50, (30, 2)), np.zeros(30)]
    R, t = g.rotation_x(0.3) @ g.rotation_y(0.2), np.array([5.0, -4.0, 450.0])
    res = solve_pnp(K, X, g.project(K, R, t, X))
    assert res.ok, res.reason
    np.testing.assert_allclose(res.t, t, atol=1e-6)


def test_too_few_points_is_a_failure(rng):
    X = cloud(rng, n=MIN_POINTS - 1)
    res = solve_pnp(K, X, g.project(K, np.eye(3), [0, 0, 400.0], X))
    assert not res.ok
    assert res.reason == "PnP needs at least 6 points, got 5"
    assert np.all(np.isnan(res.R)) and np.all(np.isnan(res.t)) and np.isnan(res.rms_px)


def test_collinear_object_points_are_a_failure():
    X = np.outer(np.linspace(-50, 50, 10), [1.0, 2.0, 0.5])
    res = solve_pnp(K, X, g.project(K, np.eye(3), [0, 0, 400.0], X))
    assert not res.ok
    assert res.reason == "the 3D points are collinear (or coincide): the pose is not determined"


def test_plane_seen_edge_on_is_a_failure(rng):
    # points in the plane x = 0 seen by a source in that plane: all project onto one image line
    X = np.c_[np.zeros(20), rng.uniform(-50, 50, (20, 2))]
    res = solve_pnp(K, X, g.project(K, np.eye(3), [0, 0, 400.0], X))
    assert not res.ok
    assert res.reason == "the image points are collinear: the pose is not determined"


def test_non_finite_and_invalid_intrinsics_are_failures(rng):
    X = cloud(rng)
    x = g.project(K, np.eye(3), [0, 0, 400.0], X)
    bad = x.copy()
    bad[3, 0] = np.nan
    assert solve_pnp(K, X, bad).reason == "non-finite input (points or intrinsics)"
    res = solve_pnp(g.intrinsics(-4500.0, 511.5, 511.5), X, x)
    assert res.reason == "intrinsics are not valid: the focal length must be positive"


def test_large_residual_is_reported_not_trusted(rng):
    X = cloud(rng)
    x = g.project(K, np.eye(3), [0, 0, 400.0], X)
    swapped = x.copy()
    swapped[[0, 1, 2, 3]] = swapped[[3, 2, 1, 0]]  # four wrong correspondences
    res = solve_pnp(K, X, swapped)
    assert not res.ok
    assert res.reason.startswith("reprojection residual too large (")
    assert np.isfinite(res.rms_px) and res.max_px >= res.rms_px
    assert np.all(np.isfinite(res.R))  # the rejected pose is kept for diagnosis
    # the same data pass when the caller accepts that residual
    assert solve_pnp(K, X, swapped, max_rms_px=1e6, max_err_px=1e6).ok


def test_max_residual_limit_catches_a_single_outlier(rng):
    X = cloud(rng, n=60)
    x = g.project(K, np.eye(3), [0, 0, 400.0], X)
    x[7] += [25.0, 0.0]
    res = solve_pnp(K, X, x, max_rms_px=10.0, max_err_px=15.0)
    assert not res.ok
    assert "max" in res.reason and res.rms_px < 10.0 < 15.0 < res.max_px


def test_points_behind_the_source_are_rejected(rng):
    X = cloud(rng)
    R, t = np.eye(3), np.array([0.0, 0.0, 20.0])  # the source sits inside the cloud
    x = g.project(K, np.eye(3), [0.0, 0.0, 400.0], X)
    res = _check_pose(K, R, t, X, x, None, 10.0, 30.0)
    assert not res.ok
    n_behind = int(np.sum(X[:, 2] + 20.0 <= 0))
    assert n_behind > 0
    assert res.reason == f"{n_behind} of 40 points lie behind the source after the solve"


def test_distortion_coefficients_are_used(rng):
    import cv2

    X = cloud(rng)
    R, t = g.rotation_y(0.2), np.array([3.0, 1.0, 420.0])
    dist = np.array([-0.3, 0.1, 0.0, 0.0])
    x, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)
    res = solve_pnp(K, X, x.reshape(-1, 2), dist_coeffs=dist)
    assert res.ok, res.reason
    np.testing.assert_allclose(res.t, t, atol=1e-5)
    assert not solve_pnp(K, X, x.reshape(-1, 2), max_rms_px=1e-3).ok  # pinhole cannot fit it


def test_programming_errors_raise():
    with pytest.raises(ValueError, match="image points"):
        solve_pnp(K, np.zeros((6, 3)), np.zeros((7, 2)))
    with pytest.raises(ValueError, match="method"):
        solve_pnp(K, np.zeros((6, 3)), np.zeros((6, 2)), method="p3p")
    with pytest.raises(ValueError, match="R0 and t0"):
        solve_pnp(K, np.zeros((6, 3)), np.zeros((6, 2)), R0=np.eye(3))


def test_result_is_frozen(rng):
    X = cloud(rng)
    res = solve_pnp(K, X, g.project(K, np.eye(3), [0, 0, 400.0], X))
    assert isinstance(res, PnPResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.ok = False  # type: ignore[misc]


def test_near_coplanar_points_are_solved(rng):
    # a 0.5 mm thin slab: neither rejected as degenerate nor mis-solved
    X = np.c_[rng.uniform(-50, 50, (30, 2)), rng.uniform(-0.25, 0.25, 30)]
    R, t = g.rotation_x(-0.4) @ g.rotation_z(0.3), np.array([-6.0, 2.0, 500.0])
    res = solve_pnp(K, X, g.project(K, R, t, X) + rng.normal(0, 0.1, (30, 2)))
    assert res.ok, res.reason
    np.testing.assert_allclose(res.t, t, atol=0.5)
    np.testing.assert_allclose(res.R, R, atol=2e-3)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_pose_recovery_property(seed):
    rng = np.random.default_rng(seed)
    R, t = pose(rng)
    X = cloud(rng, n=int(rng.integers(6, 60)))
    res = solve_pnp(K, X, g.project(K, R, t, X))
    assert res.ok, res.reason
    np.testing.assert_allclose(res.R, R, atol=1e-6)
    np.testing.assert_allclose(res.t, t, atol=1e-4)
