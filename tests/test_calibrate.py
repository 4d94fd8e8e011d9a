"""calibrate_view on synthetic projections: exact recovery, honest sigmas, outliers, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from carmcheck.geometry.calibrate import (
    ViewObservation,
    calibrate_view,
    decompose_projection_matrix,
    dlt_projection_matrix,
    jacobian,
    project_points,
    residuals,
)
from carmcheck.errors import AnalysisError, InputError
from carmcheck.geometry.projection import rodrigues, rotation_y

F, CX, CY = 4500.0, 520.0, 505.0
SHAPE = (1024, 1024)
IDS = [f"B{i:02d}" for i in range(32)]


def phantom_points(seed: int = 7, n: int = 32) -> np.ndarray:
    """A 3D BB layout that fits the field at 400 mm (about 90 mm across at the isocentre)."""
    return np.random.default_rng(seed).uniform(-35.0, 35.0, (n, 3))


def random_pose(rng: np.random.Generator, *, lat: bool = False):
    R = rodrigues(rng.normal(0.0, 0.08, 3))
    if lat:
        R = R @ rotation_y(-math.pi / 2)
    t = np.array([*rng.normal(0.0, 10.0, 2), 400.0 + rng.normal(0.0, 20.0)])
    return R, t


def scene(seed: int, *, n_images: int = 4, noise_px: float = 0.0, lat: bool = False,
          k1: float = 0.0, k2: float = 0.0, X: np.ndarray | None = None):
    rng = np.random.default_rng(seed)
    X = phantom_points() if X is None else X
    ids = IDS[: len(X)]
    obs, poses = [], []
    for k in range(n_images):
        R, t = random_pose(rng, lat=lat)
        x = project_points(F, CX, CY, R, t, X, k1=k1, k2=k2)
        x = x + rng.normal(0.0, noise_px, x.shape) if noise_px else x
        obs.append(ViewObservation(ids, X, x, source=f"img{k}.dcm"))
        poses.append((R, t))
    return obs, poses


# ---------------------------------------------------------------------------------------------
# slow plain-loop reference of the model, and the fast vectorised residual / Jacobian beside it


def reference_residuals(theta, observations, distortion):
    ni = 5 if distortion else 3
    f, cx, cy = theta[:3]
    k1, k2 = (theta[3], theta[4]) if distortion else (0.0, 0.0)
    out = []
    for m, o in enumerate(observations):
        rv = theta[ni + 6 * m : ni + 6 * m + 3]
        t = theta[ni + 6 * m + 3 : ni + 6 * m + 6]
        ang = math.sqrt(sum(v * v for v in rv))
        if ang == 0.0:
            Rm = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        else:
            kx, ky, kz = (v / ang for v in rv)
            c, s, C = math.cos(ang), math.sin(ang), 1 - math.cos(ang)
            Rm = [
                [c + kx * kx * C, kx * ky * C - kz * s, kx * kz * C + ky * s],
                [ky * kx * C + kz * s, c + ky * ky * C, ky * kz * C - kx * s],
                [kz * kx * C - ky * s, kz * ky * C + kx * s, c + kz * kz * C],
            ]
        for X, x in zip(o.X_mm, o.points_px):
            xc = [sum(Rm[r][j] * X[j] for j in range(3)) + t[r] for r in range(3)]
            xn, yn = xc[0] / xc[2], xc[1] / xc[2]
            r2 = xn * xn + yn * yn
            d = 1 + k1 * r2 + k2 * r2 * r2
            out += [f * xn * d + cx - x[0], f * yn * d + cy - x[1]]
    return np.array(out)


def reference_jacobian(theta, observations, distortion):
    """Central differences of the loop reference."""
    cols = []
    for j in range(len(theta)):
        h = 1e-6 * max(1.0, abs(theta[j]))
        a, b = theta.copy(), theta.copy()
        a[j] += h
        b[j] -= h
        cols.append(
            (reference_residuals(a, observations, distortion)
             - reference_residuals(b, observations, distortion)) / (2 * h)
        )
    return np.column_stack(cols)


@pytest.mark.parametrize("distortion", [False, True])
@pytest.mark.parametrize("rot_scale", [0.0, 1e-7, 1e-3, 0.4, 2.5])
def test_fast_residuals_and_jacobian_match_the_loop_reference(distortion, rot_scale):
    rng = np.random.default_rng(3)
    obs, _ = scene(1, n_images=2, noise_px=0.3)
    intr = [F, CX, CY] + ([1.5, 20.0] if distortion else [])
    poses = [np.r_[rot_scale * rng.normal(size=3), rng.normal(0, 5, 2), 420.0] for _ in obs]
    theta = np.concatenate([intr, *poses])
    r = residuals(theta, obs, distortion=distortion)
    np.testing.assert_allclose(r, reference_residuals(theta, obs, distortion), rtol=0, atol=1e-9)
    J = jacobian(theta, obs, distortion=distortion)
    Jr = reference_jacobian(theta, obs, distortion)
    assert J.shape == Jr.shape == (2 * 64, len(theta))
    np.testing.assert_allclose(J, Jr, rtol=1e-6, atol=1e-5 * np.abs(Jr).max())


def test_dlt_decomposition_round_trip():
    X = phantom_points()
    R, t = random_pose(np.random.default_rng(0), lat=True)
    K = np.array([[F, 0.0, CX], [0.0, F, CY], [0.0, 0.0, 1.0]])
    x = project_points(F, CX, CY, R, t, X)
    K_, R_, t_ = decompose_projection_matrix(dlt_projection_matrix(X, x))
    np.testing.assert_allclose(K_, K, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(R_, R, atol=1e-8)
    np.testing.assert_allclose(t_, t, atol=1e-5)
    assert np.linalg.det(R_) == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------
# exact projections give the truth


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("lat", [False, True])
def test_exact_projections_recover_the_intrinsics(seed, lat):
    obs, poses = scene(seed, lat=lat)
    cal = calibrate_view(obs, view="LAT" if lat else "AP", image_shape=SHAPE, pixel_spacing_mm=0.21)
    assert abs(cal.f_px - F) / F < 1e-6
    assert abs(cal.cx_px - CX) < 1e-4 and abs(cal.cy_px - CY) < 1e-4
    assert cal.rms_px < 1e-6 and cal.dropped == [] and cal.init == "dlt"
    assert cal.f_mm == pytest.approx(cal.f_px * 0.21)
    assert cal.n_images == 4 and cal.n_points == 128 and cal.dof == 256 - 27
    for img, (R, t) in zip(cal.images, poses):
        np.testing.assert_allclose(np.array(img.R), R, atol=1e-8)
        np.testing.assert_allclose(img.t_mm, t, atol=1e-5)
        assert img.source_to_phantom_mm == pytest.approx(np.linalg.norm(-R.T @ t), abs=1e-5)
        assert img.n_used == img.n_matched == 32


def test_a_single_image_of_a_3d_phantom_is_enough():
    obs, _ = scene(11, n_images=1)
    cal = calibrate_view(obs)
    assert abs(cal.f_px - F) / F < 1e-6 and abs(cal.cx_px - CX) < 1e-4
    assert cal.f_mm is None and cal.f_mm_std is None and cal.pixel_spacing_mm is None


def test_distortion_is_recovered():
    obs, _ = scene(5, k1=1.5, k2=20.0)
    cal = calibrate_view(obs, distortion=True, image_shape=SHAPE)
    assert abs(cal.f_px - F) / F < 1e-6 and abs(cal.cx_px - CX) < 1e-4 and abs(cal.cy_px - CY) < 1e-4
    assert cal.k1 == pytest.approx(1.5, abs=1e-5) and cal.k2 == pytest.approx(20.0, abs=1e-2)
    assert cal.std.k1 is not None and len(cal.covariance) == 5
    assert np.allclose(cal.dist_coeffs, [cal.k1, cal.k2, 0, 0, 0])


def test_sid_start_converges_to_the_same_answer():
    obs, _ = scene(2, noise_px=0.05)
    a = calibrate_view(obs, image_shape=SHAPE)
    b = calibrate_view(obs, image_shape=SHAPE, f_init_px=4000.0)
    assert b.init == "sid" and b.f_init_px == 4000.0
    assert b.f_px == pytest.approx(a.f_px, rel=1e-9) and b.cx_px == pytest.approx(a.cx_px, abs=1e-6)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rv=st.lists(st.floats(-0.35, 0.35), min_size=3, max_size=3),
    txy=st.lists(st.floats(-20.0, 20.0), min_size=2, max_size=2),
    tz=st.floats(300.0, 700.0),
    lat=st.booleans(),
    n_images=st.integers(1, 3),
)
def test_exact_recovery_over_poses(rv, txy, tz, lat, n_images):
    X = phantom_points()
    base = rotation_y(-math.pi / 2) if lat else np.eye(3)
    obs = []
    for k in range(n_images):
        R = rodrigues(np.array(rv) * (1.0 - 0.5 * k)) @ base  # the images differ
        t = np.array([txy[0] + 5.0 * k, txy[1], tz + 30.0 * k])
        obs.append(ViewObservation(IDS, X, project_points(F, CX, CY, R, t, X)))
    cal = calibrate_view(obs, image_shape=SHAPE)
    assert abs(cal.f_px - F) / F < 1e-6
    assert abs(cal.cx_px - CX) < 1e-4 and abs(cal.cy_px - CY) < 1e-4


# ---------------------------------------------------------------------------------------------
# noisy projections: errors consistent with the reported sigma


def test_reported_sigma_matches_the_actual_errors():
    z = []
    for seed in range(40):
        obs, _ = scene(100 + seed, noise_px=0.05)
        cal = calibrate_view(obs, image_shape=SHAPE)
        assert cal.sigma_px == pytest.approx(0.05, rel=0.2)
        z.append(
            [(cal.f_px - F) / cal.std.f_px, (cal.cx_px - CX) / cal.std.cx_px,
             (cal.cy_px - CY) / cal.std.cy_px]
        )
    z = np.abs(np.array(z))
    inside = np.all(z <= 3.0, axis=1)
    assert inside.mean() >= 0.95
    # not just wide: the errors have unit variance in sigma units
    assert 0.75 < math.sqrt(np.mean(z**2)) < 1.25


# ---------------------------------------------------------------------------------------------
# outliers


def test_outlier_bb_is_flagged_dropped_and_reported():
    obs, _ = scene(4, noise_px=0.05)
    x = obs[2].points_px.copy()
    x[9] += [6.0, -4.0]
    obs[2] = ViewObservation(IDS, obs[2].X_mm, x, source="img2.dcm")
    cal = calibrate_view(obs, image_shape=SHAPE)
    assert [(d.image, d.source, d.id) for d in cal.dropped] == [(2, "img2.dcm", "B09")]
    assert cal.dropped[0].residual_px > 5.0 > cal.dropped[0].threshold_px
    assert cal.images[2].n_used == 31 and "B09" not in cal.images[2].ids_used
    assert abs(cal.f_px - F) < 4 * cal.std.f_px and cal.rms_px < 0.1


def test_noise_alone_drops_nothing():
    obs, _ = scene(9, noise_px=0.05)
    assert calibrate_view(obs).dropped == []


def test_too_many_outliers_are_refused():
    obs, _ = scene(6)
    rng = np.random.default_rng(0)
    bad = [ViewObservation(IDS, o.X_mm, o.points_px[rng.permutation(32)]) for o in obs]
    with pytest.raises(AnalysisError):
        calibrate_view(bad, image_shape=SHAPE)


# ---------------------------------------------------------------------------------------------
# agreement with OpenCV on the same points


@pytest.mark.parametrize("distortion", [False, True])
def test_agrees_with_cv2_calibrate_camera(distortion):
    import cv2

    obs, _ = scene(8, noise_px=0.05, k1=1.5 if distortion else 0.0)
    # OpenCV takes float32: give both solvers the same rounded points
    obs = [ViewObservation(IDS, o.X_mm.astype(np.float32), o.points_px.astype(np.float32))
           for o in obs]
    cal = calibrate_view(obs, distortion=distortion, image_shape=SHAPE)
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_ASPECT_RATIO
             | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3)
    if not distortion:
        flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2
    K0 = np.array([[4300.0, 0.0, 511.5], [0.0, 4300.0, 511.5], [0.0, 0.0, 1.0]])
    rms, K, dist, _, _, std_intr, _, _ = cv2.calibrateCameraExtended(
        [o.X_mm.astype(np.float32) for o in obs], [o.points_px.astype(np.float32) for o in obs],
        (SHAPE[1], SHAPE[0]), K0, np.zeros(5), flags=flags,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-15),
    )
    assert K[0, 0] == K[1, 1]
    assert cal.f_px == pytest.approx(K[0, 0], abs=2e-3)
    assert cal.cx_px == pytest.approx(K[0, 2], abs=2e-3)
    assert cal.cy_px == pytest.approx(K[1, 2], abs=2e-3)
    assert cal.rms_px == pytest.approx(rms, rel=1e-4)
    # OpenCV reports the sigma of the shared focal length under fy
    std_intr = std_intr.ravel()
    assert cal.std.f_px == pytest.approx(std_intr[1], rel=1e-3)
    assert cal.std.cx_px == pytest.approx(std_intr[2], rel=1e-3)
    assert cal.std.cy_px == pytest.approx(std_intr[3], rel=1e-3)
    if distortion:
        assert cal.k1 == pytest.approx(dist.ravel()[0], abs=1e-4)
        assert cal.k2 == pytest.approx(dist.ravel()[1], abs=1e-2)


# ---------------------------------------------------------------------------------------------
# planar phantoms and refusals


def planar_points() -> np.ndarray:
    g = np.linspace(-30.0, 30.0, 6)
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(36)])


def test_planar_phantom_with_tilted_images_is_calibrated():
    X = planar_points()
    ids = [f"P{i:02d}" for i in range(36)]
    obs = []
    for k, rv in enumerate([(0.5, 0.1, 0.0), (-0.3, 0.45, 0.2), (0.1, -0.5, -0.1)]):
        R, t = rodrigues(np.array(rv)), np.array([3.0 * k, -2.0, 420.0 + 10 * k])
        obs.append(ViewObservation(ids, X, project_points(F, CX, CY, R, t, X)))
    cal = calibrate_view(obs)
    assert cal.init == "homography"
    assert abs(cal.f_px - F) / F < 1e-6 and abs(cal.cx_px - CX) < 1e-4 and abs(cal.cy_px - CY) < 1e-4


def test_planar_phantom_in_one_image_is_refused():
    X = planar_points()
    ids = [f"P{i:02d}" for i in range(36)]
    R, t = rodrigues(np.array([0.4, 0.2, 0.0])), np.array([0.0, 0.0, 420.0])
    with pytest.raises(InputError, match="one image of coplanar BBs: the intrinsics are not observable"):
        calibrate_view([ViewObservation(ids, X, project_points(F, CX, CY, R, t, X))])


def test_parallel_planar_images_are_refused():
    X = planar_points()
    ids = [f"P{i:02d}" for i in range(36)]
    obs = [ViewObservation(ids, X, project_points(F, CX, CY, np.eye(3), np.array([dx, 0.0, 420.0]), X))
           for dx in (-10.0, 10.0)]
    with pytest.raises(AnalysisError, match="intrinsics"):
        calibrate_view(obs)
    with pytest.raises(AnalysisError, match="not observable"):
        calibrate_view(obs, f_init_px=4400.0, image_shape=SHAPE)


def test_fewer_than_six_bbs_is_refused():
    obs, _ = scene(1, n_images=2)
    short = ViewObservation(IDS[:5], obs[1].X_mm[:5], obs[1].points_px[:5], source="b.dcm")
    with pytest.raises(InputError, match=r"AP image b.dcm has 5 matched BBs; at least 6 are needed"):
        calibrate_view([obs[0], short], view="AP")


def test_no_images_and_bad_options_are_refused():
    with pytest.raises(InputError, match="no images"):
        calibrate_view([])
    obs, _ = scene(1, n_images=1)
    with pytest.raises(InputError, match="pixel spacing"):
        calibrate_view(obs, pixel_spacing_mm=0.0)
    with pytest.raises(InputError, match="initial focal length"):
        calibrate_view(obs, f_init_px=-1.0)


def test_large_residual_is_refused_not_reported():
    # strong distortion fitted without a distortion model: the pinhole cannot explain it
    obs, _ = scene(3, k1=40.0)
    with pytest.raises(AnalysisError, match="distortion"):
        calibrate_view(obs, image_shape=SHAPE)


def test_observation_validation():
    X = phantom_points()
    with pytest.raises(InputError, match="correspond row by row"):
        ViewObservation(IDS, X, np.zeros((31, 2)))
    with pytest.raises(InputError, match="appears twice"):
        ViewObservation(["A"] * 32, X, np.zeros((32, 2)))
    with pytest.raises(InputError, match="non-finite"):
        ViewObservation(IDS, X, np.full((32, 2), np.nan))
    o = ViewObservation(IDS, X, np.zeros((32, 2)))
    assert not o.X_mm.flags.writeable and len(o) == 32
