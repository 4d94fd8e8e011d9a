"""Pinhole geometry of a C-arm view: projection, triangulation, rigid alignment, error metrics.

Conventions (docs/conventions.md): pixels ``(x, y)`` = (column, row) with ``(0, 0)`` the centre of
the top-left pixel; camera x right, y down, z from the X-ray source toward the detector;
``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]``; a pose ``(R, t)`` maps phantom millimetres into the
camera frame, ``x_cam = R @ X + t``.

Every function here is pure and vectorised over points.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "intrinsics",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "rodrigues",
    "camera_centre_mm",
    "project",
    "projection_matrix",
    "triangulate",
    "kabsch",
    "procrustes_align",
    "rmse_mm",
    "reprojection_errors_px",
    "mean_reprojection_error_px",
]


def intrinsics(f_px: float, cx_px: float, cy_px: float) -> np.ndarray:
    """Return ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]`` (square pixels, no skew).

    Parameters
    ----------
    f_px : float
        Focal length (source-to-detector distance over pixel pitch), pixels.
    cx_px, cy_px : float
        Principal point (foot of the perpendicular from the source), pixels.

    Returns
    -------
    K : (3, 3) ndarray
    """
    return np.array([[f_px, 0.0, cx_px], [0.0, f_px, cy_px], [0.0, 0.0, 1.0]])


def rotation_x(angle_rad: float) -> np.ndarray:
    """Rotation about the x axis by ``angle_rad`` (right-handed), (3, 3) ndarray."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle_rad: float) -> np.ndarray:
    """Rotation about the y axis by ``angle_rad`` (right-handed), (3, 3) ndarray."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle_rad: float) -> np.ndarray:
    """Rotation about the z axis by ``angle_rad`` (right-handed), (3, 3) ndarray."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrices from axis-angle vectors (OpenCV's ``Rodrigues``, vectorised).

    Parameters
    ----------
    rvec : (3,) or (M, 3) ndarray
        Axis times angle, radians.

    Returns
    -------
    R : (3, 3) or (M, 3, 3) ndarray
    """
    rvec = np.asarray(rvec, dtype=float)
    single = rvec.ndim == 1
    r = rvec.reshape(-1, 3)
    theta = np.linalg.norm(r, axis=1)
    small = theta < 1e-12
    k = r / np.where(small, 1.0, theta)[:, None]
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    zero = np.zeros_like(kx)
    Kx = np.stack(
        [
            np.stack([zero, -kz, ky], axis=1),
            np.stack([kz, zero, -kx], axis=1),
            np.stack([-ky, kx, zero], axis=1),
        ],
        axis=1,
    )
    s = np.sin(theta)[:, None, None]
    c = np.cos(theta)[:, None, None]
    R = np.eye(3)[None] + s * Kx + (1.0 - c) * (Kx @ Kx)
    R[small] = np.eye(3)
    return R[0] if single else R


def camera_centre_mm(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Position of the X-ray source (camera centre) in phantom millimetres, ``-R.T @ t``.

    Parameters
    ----------
    R : (3, 3) ndarray
    t : (3,) ndarray

    Returns
    -------
    C_mm : (3,) ndarray
    """
    return -np.asarray(R).T @ np.asarray(t, dtype=float).reshape(3)


def projection_matrix(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``P = K [R | t]``, (3, 4) ndarray."""
    return np.asarray(K, float) @ np.hstack([np.asarray(R, float), np.reshape(t, (3, 1))])


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X_mm: np.ndarray) -> np.ndarray:
    """Project phantom points into the image.

    Parameters
    ----------
    K : (3, 3) ndarray
        Intrinsic matrix, pixels.
    R : (3, 3) ndarray
        Rotation of ``T_cam_phantom``.
    t : (3,) ndarray
        Translation of ``T_cam_phantom``, millimetres.
    X_mm : (N, 3) ndarray
        Points in phantom coordinates, millimetres.

    Returns
    -------
    points_px : (N, 2) ndarray
        ``(x, y)`` pixel coordinates. Points at or behind the source give non-finite values.
    """
    X_mm = np.asarray(X_mm, dtype=float).reshape(-1, 3)
    x_cam = X_mm @ np.asarray(R, float).T + np.reshape(t, (1, 3))
    uvw = x_cam @ np.asarray(K, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = uvw[:, :2] / uvw[:, 2:3]
    pts[x_cam[:, 2] <= 0] = np.nan
    return pts


def triangulate(
    Ks: Sequence[np.ndarray],
    Rs: Sequence[np.ndarray],
    ts: Sequence[np.ndarray],
    points_px: Sequence[np.ndarray],
) -> np.ndarray:
    """Linear (DLT) triangulation of N points seen in V >= 2 views.

    Each view contributes the rows ``x P3 - P1`` and ``y P3 - P2``; every row is scaled to unit
    norm for conditioning, and the homogeneous solution is the right singular vector of the
    smallest singular value, computed for all points at once.

    Parameters
    ----------
    Ks, Rs, ts : sequences of length V
        Intrinsics (3, 3), rotations (3, 3) and translations (3,) of each view.
    points_px : sequence of length V of (N, 2) ndarray
        The same N points observed in each view, pixels.

    Returns
    -------
    X_mm : (N, 3) ndarray
        Triangulated points in phantom coordinates, millimetres.
    """
    if len(points_px) < 2:
        raise ValueError("triangulation needs at least two views")
    obs = [np.asarray(p, dtype=float).reshape(-1, 2) for p in points_px]
    n = obs[0].shape[0]
    if any(o.shape[0] != n for o in obs):
        raise ValueError("every view must observe the same number of points")
    rows = []
    for K, R, t, x in zip(Ks, Rs, ts, obs):
        P = projection_matrix(K, R, t)
        rows.append(x[:, 0:1] * P[2] - P[0])  # (N, 4)
        rows.append(x[:, 1:2] * P[2] - P[1])
    A = np.stack(rows, axis=1)  # (N, 2V, 4)
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1, :]
    return Xh[:, :3] / Xh[:, 3:4]


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform (no scaling, no reflection) that best maps ``source`` onto ``target``.

    Minimises ``sum ||R @ source_i + t - target_i||^2`` over rotations ``R`` (det +1) and ``t``.

    Parameters
    ----------
    source, target : (N, 3) ndarray
        Corresponding points, N >= 3 not all collinear.

    Returns
    -------
    R : (3, 3) ndarray
        Proper rotation.
    t : (3,) ndarray
    """
    P = np.asarray(source, dtype=float).reshape(-1, 3)
    Q = np.asarray(target, dtype=float).reshape(-1, 3)
    if P.shape != Q.shape:
        raise ValueError("source and target must have the same shape")
    if P.shape[0] < 3:
        raise ValueError("rigid alignment needs at least three points")
    p0, q0 = P.mean(axis=0), Q.mean(axis=0)
    H = (P - p0).T @ (Q - q0)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    d = 1.0 if d == 0 else d
    D = np.diag([1.0, 1.0, d])  # flips the weakest axis instead of returning a reflection
    R = Vt.T @ D @ U.T
    return R, q0 - R @ p0


def procrustes_align(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``source`` moved rigidly onto ``target`` by :func:`kabsch`, (N, 3) ndarray."""
    R, t = kabsch(source, target)
    return np.asarray(source, float) @ R.T + t


def rmse_mm(estimate: np.ndarray, reference: np.ndarray) -> float:
    """Root mean square Euclidean distance between corresponding points, millimetres.

    Parameters
    ----------
    estimate, reference : (N, 3) ndarray
    """
    d = np.asarray(estimate, float) - np.asarray(reference, float)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def reprojection_errors_px(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, X_mm: np.ndarray, points_px: np.ndarray
) -> np.ndarray:
    """Distance between observed and reprojected points in one view.

    Parameters
    ----------
    K, R, t : intrinsics and pose of the view (see :func:`project`)
    X_mm : (N, 3) ndarray
        3D points, millimetres.
    points_px : (N, 2) ndarray
        Observed image points, pixels.

    Returns
    -------
    errors_px : (N,) ndarray
    """
    d = project(K, R, t, X_mm) - np.asarray(points_px, float).reshape(-1, 2)
    return np.hypot(d[:, 0], d[:, 1])


def mean_reprojection_error_px(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, X_mm: np.ndarray, points_px: np.ndarray
) -> float:
    """Mean of :func:`reprojection_errors_px` (the paper's reprojection metric), pixels."""
    return float(np.mean(reprojection_errors_px(K, R, t, X_mm, points_px)))
