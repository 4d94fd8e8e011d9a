"""Perspective-n-Point: the pose of one view from known 3D points and their 2D observations.

OpenCV gives the start (SQPNP, or EPnP, or the caller's initial pose) and the Levenberg-Marquardt
refinement of the reprojection error. OpenCV's own "ok" is not trusted (``SOLVEPNP_ITERATIVE`` can
report success with an absurd error, opencv #25094; degenerate layouts give wrong poses, #4854):
:func:`solve_pnp` checks the point configuration before the solve and the pose after it, and
returns every failure as ``PnPResult(ok=False, reason=...)``.

It runs inside Monte Carlo loops, so it stays cheap: two SVDs of at most (N, 3), one solve.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = ["PnPResult", "solve_pnp", "MIN_POINTS", "DEFAULT_MAX_RMS_PX", "DEFAULT_MAX_ERR_PX"]

#: PnP with an unknown pose needs 6 points in general position to be well determined and checkable
MIN_POINTS = 6
#: default residual limits; the tolerance study's worst case (+-700 px focal, +-200 px principal
#: point) leaves an RMS residual of a few pixels, a diverged solve leaves tens to thousands
DEFAULT_MAX_RMS_PX = 10.0
DEFAULT_MAX_ERR_PX = 30.0
#: singular-value ratio below which a point set counts as collinear
_COLLINEAR_RATIO = 1e-3

_LM_CRITERIA = (3, 100, 1e-12)  # TERM_CRITERIA_COUNT | TERM_CRITERIA_EPS, max iterations, eps


def _nan_pose() -> tuple[np.ndarray, np.ndarray]:
    return np.full((3, 3), np.nan), np.full(3, np.nan)


@dataclass(frozen=True)
class PnPResult:
    """Outcome of :func:`solve_pnp`.

    Attributes
    ----------
    ok : bool
        True only when every check passed.
    reason : str or None
        Why the solve was rejected (None when ``ok``).
    R : (3, 3) ndarray
        Rotation of ``T_cam_phantom`` (NaN when no pose was obtained).
    t : (3,) ndarray
        Translation of ``T_cam_phantom``, millimetres (NaN when no pose was obtained).
    rms_px, max_px : float
        RMS and largest reprojection residual of the fit points, pixels (NaN when no pose).
    n_points : int
        Number of correspondences used.
    """

    ok: bool
    reason: str | None
    R: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)
    rms_px: float
    max_px: float
    n_points: int


def _fail(reason: str, n: int, R=None, t=None, rms=np.nan, mx=np.nan) -> PnPResult:
    if R is None or t is None:
        R, t = _nan_pose()
    return PnPResult(False, reason, np.asarray(R, float), np.asarray(t, float), float(rms), float(mx), n)


def _collinear(points: np.ndarray) -> bool:
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(s[0] <= 1e-12 or s[1] < _COLLINEAR_RATIO * s[0])


def _residuals(K, R, t, X, x) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame depths (N,) and reprojection distances (N,) of a pose."""
    x_cam = X @ R.T + t
    uvw = x_cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = uvw[:, :2] / uvw[:, 2:3]
    d = proj - x
    return x_cam[:, 2], np.hypot(d[:, 0], d[:, 1])


def _check_pose(K, R, t, X, x, dist, max_rms_px, max_err_px) -> PnPResult:
    n = X.shape[0]
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return _fail("the solve returned a non-finite pose", n)
    if abs(np.linalg.det(R) - 1.0) > 1e-6:
        return _fail("the solve returned an improper rotation", n)
    depth, err = _residuals(K, R, t, X, x) if dist is None else _residuals_distorted(K, dist, R, t, X, x)
    behind = int(np.sum(depth <= 0))
    if behind:
        return _fail(f"{behind} of {n} points lie behind the source after the solve", n, R, t)
    if not np.all(np.isfinite(err)):
        return _fail("non-finite reprojection residual", n, R, t)
    rms = float(np.sqrt(np.mean(err**2)))
    mx = float(err.max())
    if rms > max_rms_px:
        return _fail(
            f"reprojection residual too large (RMS {rms:.3g} px > {max_rms_px:g} px)", n, R, t, rms, mx
        )
    if mx > max_err_px:
        return _fail(
            f"reprojection residual too large (max {mx:.3g} px > {max_err_px:g} px)", n, R, t, rms, mx
        )
    return PnPResult(True, None, R, t, rms, mx, n)


def _residuals_distorted(K, dist, R, t, X, x) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    x_cam = X @ R.T + t
    rvec, _ = cv2.Rodrigues(R)
    proj, _ = cv2.projectPoints(X, rvec, t, K, dist)
    d = proj.reshape(-1, 2) - x
    return x_cam[:, 2], np.hypot(d[:, 0], d[:, 1])


def solve_pnp(
    K: np.ndarray,
    X_mm: np.ndarray,
    points_px: np.ndarray,
    *,
    dist_coeffs: np.ndarray | None = None,
    R0: np.ndarray | None = None,
    t0: np.ndarray | None = None,
    max_rms_px: float = DEFAULT_MAX_RMS_PX,
    max_err_px: float = DEFAULT_MAX_ERR_PX,
    method: Literal["sqpnp", "epnp"] = "sqpnp",
) -> PnPResult:
    """Estimate the pose ``(R, t)`` of one view, checked.

    Start: the initial pose ``(R0, t0)`` when given, otherwise OpenCV SQPNP (or EPnP). Then
    Levenberg-Marquardt refinement of the reprojection error (``cv2.solvePnPRefineLM``). When a
    solve started from ``(R0, t0)`` fails the checks, it is retried once from the ``method`` start
    (a poor initial pose must not turn into a failure the data do not justify).

    Checks, each a failure with a reason: at least :data:`MIN_POINTS` correspondences; finite
    input; object points not collinear (coplanar points are a valid configuration and are
    solved); image points not collinear; a finite proper rotation; every point in front of the
    source; RMS residual <= ``max_rms_px`` and largest residual <= ``max_err_px``.

    Parameters
    ----------
    K : (3, 3) ndarray
        Intrinsics, pixels; focal lengths must be positive.
    X_mm : (N, 3) ndarray
        Points in phantom coordinates, millimetres.
    points_px : (N, 2) ndarray
        Their observed image positions, pixels.
    dist_coeffs : (4,) or (5,) ndarray, optional
        OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3])``; None for a pinhole.
    R0 : (3, 3) ndarray, optional
        Initial rotation (with ``t0``).
    t0 : (3,) ndarray, optional
        Initial translation, millimetres.
    max_rms_px, max_err_px : float
        Residual limits, pixels.
    method : {"sqpnp", "epnp"}
        Closed-form start used when no initial pose is given.

    Returns
    -------
    PnPResult
        ``ok`` with the refined pose and its residuals, or ``ok=False`` with a reason.

    Raises
    ------
    ValueError
        Arrays of the wrong shape, or an unknown ``method`` (programming errors).
    """
    import cv2

    X = np.asarray(X_mm, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    Kf = np.asarray(K, dtype=np.float64)
    n = X.shape[0]
    if x.shape[0] != n:
        raise ValueError(f"{n} object points but {x.shape[0]} image points")
    if Kf.shape != (3, 3):
        raise ValueError("K must be (3, 3)")
    if method not in ("sqpnp", "epnp"):
        raise ValueError(f"unknown PnP method {method!r}")
    if (R0 is None) != (t0 is None):
        raise ValueError("give both R0 and t0, or neither")
    dist = None if dist_coeffs is None else np.asarray(dist_coeffs, dtype=np.float64).reshape(-1)
    if dist is not None and not np.any(dist):
        dist = None

    if n < MIN_POINTS:
        return _fail(f"PnP needs at least {MIN_POINTS} points, got {n}", n)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(x)) and np.all(np.isfinite(Kf))):
        return _fail("non-finite input (points or intrinsics)", n)
    if not (Kf[0, 0] > 0 and Kf[1, 1] > 0):
        return _fail("intrinsics are not valid: the focal length must be positive", n)
    if _collinear(X):
        return _fail("the 3D points are collinear (or coincide): the pose is not determined", n)
    if _collinear(x):
        return _fail("the image points are collinear: the pose is not determined", n)

    flag = cv2.SOLVEPNP_SQPNP if method == "sqpnp" else cv2.SOLVEPNP_EPNP

    def refine(rvec: np.ndarray, tvec: np.ndarray) -> PnPResult:
        try:
            rvec, tvec = cv2.solvePnPRefineLM(X, x, Kf, dist, rvec, tvec, _LM_CRITERIA)
        except cv2.error as exc:
            return _fail(f"OpenCV refinement failed: {str(exc).strip().splitlines()[-1]}", n)
        R, _ = cv2.Rodrigues(rvec)
        return _check_pose(Kf, R, tvec.reshape(3), X, x, dist, max_rms_px, max_err_px)

    def closed_form() -> PnPResult:
        try:
            ok, rvec, tvec = cv2.solvePnP(X, x, Kf, dist, flags=flag)
        except cv2.error as exc:
            return _fail(f"OpenCV {method} failed: {str(exc).strip().splitlines()[-1]}", n)
        if not ok:
            return _fail(f"OpenCV {method} found no pose", n)
        return refine(rvec, tvec)

    if R0 is None:
        return closed_form()
    R0 = np.asarray(R0, dtype=np.float64)
    if not (np.all(np.isfinite(R0)) and np.all(np.isfinite(t0))):
        return closed_form()
    rvec0, _ = cv2.Rodrigues(R0)
    first = refine(rvec0, np.asarray(t0, dtype=np.float64).reshape(3, 1).copy())
    if first.ok:
        return first
    second = closed_form()
    return second if second.ok else first
