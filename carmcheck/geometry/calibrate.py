"""Intrinsic calibration of one C-arm view from images of a BB phantom.

One view (AP or LAT) may have several images. Every image is initialised on its own (DLT on a 3D
phantom, homographies on a planar one, or SID / pixel spacing), then one ``f``, ``cx``, ``cy``
(and optionally radial ``k1``, ``k2``) shared by the view and one pose per image are refined
jointly by Levenberg-Marquardt. BBs whose reprojection residual is an outlier are dropped one at
a time and the fit redone. The standard errors come from the Jacobian covariance
``(J^T J)^-1 s^2`` with ``s^2 = RSS / (2N - n_params)``.

Conventions (docs/conventions.md): ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]``, a pose maps
phantom millimetres into the camera, ``x_cam = R @ X + t``; distortion is OpenCV's radial model
on normalised coordinates with ``p1 = p2 = k3 = 0``.

A calibration that cannot be trusted is refused with :class:`~carmcheck.errors.InputError`
(the observations cannot determine the intrinsics: too few BBs, a coplanar phantom in one image)
or :class:`~carmcheck.errors.AnalysisError` (the fit diverged, is non-finite, is ill-conditioned,
or needs too many BBs dropped). The CLI turns both into exit code 3.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from carmcheck.errors import AnalysisError, InputError
from carmcheck.geometry.projection import camera_centre_mm, rodrigues
from carmcheck.geometry.pnp import MIN_POINTS as MIN_BBS

__all__ = [
    "ViewObservation",
    "IntrinsicsStd",
    "ImagePose",
    "DroppedBB",
    "ViewCalibration",
    "calibrate_view",
    "project_points",
    "dlt_projection_matrix",
    "decompose_projection_matrix",
    "residuals",
    "jacobian",
]

#: the median of the Rayleigh distribution of 2D residual norms is sigma * sqrt(2 ln 2)
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))


# --------------------------------------------------------------------------------------------
# inputs and results


@dataclass(frozen=True, eq=False)
class ViewObservation:
    """One image of a view: matched BB detections and the phantom points they belong to.

    Parameters
    ----------
    ids : sequence of str
        BB ids, one per row, unique.
    X_mm : (N, 3) array_like
        BB centres in phantom coordinates, millimetres.
    points_px : (N, 2) array_like
        Matched detections ``(x, y)``, pixels.
    source : str, optional
        Label of the image (file path or sha256) used in reports of dropped BBs.
    """

    ids: tuple[str, ...]
    X_mm: np.ndarray
    points_px: np.ndarray
    source: str | None = None

    def __post_init__(self) -> None:
        ids = tuple(str(i) for i in self.ids)
        X = np.array(self.X_mm, dtype=float)
        x = np.array(self.points_px, dtype=float)
        where = f" ({self.source})" if self.source else ""
        if X.ndim != 2 or X.shape[1] != 3 or x.ndim != 2 or x.shape[1] != 2:
            raise InputError(
                f"observation{where}: X_mm must be (N, 3) and points_px (N, 2), "
                f"got {X.shape} and {x.shape}"
            )
        if not (len(ids) == X.shape[0] == x.shape[0]):
            raise InputError(
                f"observation{where}: {len(ids)} ids, {X.shape[0]} phantom points and "
                f"{x.shape[0]} detections; they must correspond row by row"
            )
        if len(set(ids)) != len(ids):
            raise InputError(f"observation{where}: a BB id appears twice")
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(x))):
            raise InputError(f"observation{where}: non-finite coordinates")
        X.setflags(write=False)
        x.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "X_mm", X)
        object.__setattr__(self, "points_px", x)

    @classmethod
    def from_phantom(
        cls, phantom, ids: Sequence[str], points_px: np.ndarray, *, source: str | None = None
    ) -> ViewObservation:
        """Build an observation from a :class:`~carmcheck.match.phantom.Phantom` and matched ids."""
        rows = [phantom.index(i) for i in ids]
        return cls(tuple(ids), phantom.xyz_mm[rows], points_px, source)

    def __len__(self) -> int:
        return len(self.ids)


class IntrinsicsStd(BaseModel):
    """1-sigma standard errors of the intrinsics (``k1``, ``k2`` only with distortion)."""

    model_config = ConfigDict(frozen=True)

    f_px: float
    cx_px: float
    cy_px: float
    k1: float | None = None
    k2: float | None = None


class ImagePose(BaseModel):
    """The fitted pose of one image of the view."""

    model_config = ConfigDict(frozen=True)

    index: int
    source: str | None
    n_matched: int
    n_used: int
    rvec: tuple[float, float, float]
    R: tuple[tuple[float, float, float], ...]
    t_mm: tuple[float, float, float]
    camera_centre_mm: tuple[float, float, float]
    #: distance of the source (camera centre) from the phantom origin
    source_to_phantom_mm: float
    rms_px: float
    ids_used: tuple[str, ...]
    residuals_px: tuple[float, ...]


class DroppedBB(BaseModel):
    """A BB left out of the fit because its residual was an outlier."""

    model_config = ConfigDict(frozen=True)

    image: int
    source: str | None
    id: str
    #: reprojection residual when it was dropped
    residual_px: float
    #: the outlier threshold it exceeded
    threshold_px: float


class ViewCalibration(BaseModel):
    """Intrinsics of one view with their uncertainties, per-image poses and dropped BBs."""

    model_config = ConfigDict(frozen=True)

    view: Literal["AP", "LAT"] | None = None
    f_px: float
    cx_px: float
    cy_px: float
    distortion: bool
    k1: float | None = None
    k2: float | None = None
    pixel_spacing_mm: float | None = None
    #: f x pixel spacing: the source-to-detector distance; None without pixel spacing
    f_mm: float | None = None
    f_mm_std: float | None = None
    std: IntrinsicsStd
    #: covariance of (f, cx, cy[, k1, k2]), in px^2 (k: unitless)
    covariance: tuple[tuple[float, ...], ...]
    #: root mean square of the 2D reprojection residual of the BBs used, pixels
    rms_px: float
    #: residual standard deviation per coordinate, sqrt(RSS / dof)
    sigma_px: float
    n_images: int
    n_points: int
    dof: int
    images: list[ImagePose]
    dropped: list[DroppedBB]
    init: Literal["dlt", "homography", "sid"]
    f_init_px: float
    image_shape: tuple[int, int] | None = None
    nfev: int

    @property
    def K(self) -> np.ndarray:
        """``[[f, 0, cx], [0, f, cy], [0, 0, 1]]``, (3, 3) ndarray."""
        return np.array([[self.f_px, 0.0, self.cx_px], [0.0, self.f_px, self.cy_px], [0, 0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion vector ``(k1, k2, 0, 0, 0)``, (5,) ndarray."""
        return np.array([self.k1 or 0.0, self.k2 or 0.0, 0.0, 0.0, 0.0])


# --------------------------------------------------------------------------------------------
# the camera model, its residuals and Jacobian (vectorised over all images of a view)


def project_points(
    f_px: float,
    cx_px: float,
    cy_px: float,
    R: np.ndarray,
    t: np.ndarray,
    X_mm: np.ndarray,
    *,
    k1: float = 0.0,
    k2: float = 0.0,
) -> np.ndarray:
    """Project phantom points through the pinhole with radial distortion.

    Parameters
    ----------
    f_px, cx_px, cy_px : float
        Intrinsics, pixels.
    R : (3, 3) ndarray
    t : (3,) ndarray
        Pose ``T_cam_phantom``, millimetres.
    X_mm : (N, 3) ndarray
    k1, k2 : float
        Radial distortion on normalised coordinates.

    Returns
    -------
    points_px : (N, 2) ndarray
        Non-finite for points at or behind the source.
    """
    X = np.asarray(X_mm, float).reshape(-1, 3)
    xc = X @ np.asarray(R, float).T + np.reshape(t, (1, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = xc[:, :2] / xc[:, 2:3]
    r2 = np.sum(xn * xn, axis=1, keepdims=True)
    pts = f_px * xn * (1.0 + k1 * r2 + k2 * r2 * r2) + np.array([cx_px, cy_px])
    pts[xc[:, 2] <= 0] = np.nan
    return pts


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices of (M, 3) vectors, (M, 3, 3)."""
    z = np.zeros(v.shape[0])
    return np.stack(
        [
            np.stack([z, -v[:, 2], v[:, 1]], axis=1),
            np.stack([v[:, 2], z, -v[:, 0]], axis=1),
            np.stack([-v[:, 1], v[:, 0], z], axis=1),
        ],
        axis=1,
    )


def _left_jacobian_so3(rvec: np.ndarray) -> np.ndarray:
    """Left Jacobians of SO(3) at (M, 3) axis-angle vectors, (M, 3, 3).

    ``exp([v + dv]x) = exp([J_l(v) dv]x) exp([v]x)`` to first order; series below 1e-4 rad keep
    it accurate near the identity (the AP pose is R = I).
    """
    th = np.linalg.norm(rvec, axis=1)
    th2 = th * th
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / ths**3)
    S = _skew(rvec)
    return np.eye(3)[None] + a[:, None, None] * S + b[:, None, None] * (S @ S)


class _Problem:
    """All observations of a view, stacked, with which image each point belongs to."""

    def __init__(self, X: list[np.ndarray], x: list[np.ndarray], distortion: bool) -> None:
        self.n_images = len(X)
        self.distortion = distortion
        self.n_intr = 5 if distortion else 3
        self.X = np.concatenate(X)
        self.x = np.concatenate(x)
        self.img = np.concatenate([np.full(len(a), i) for i, a in enumerate(X)])
        self.n_params = self.n_intr + 6 * self.n_images

    def unpack(self, theta: np.ndarray):
        intr = theta[: self.n_intr]
        poses = theta[self.n_intr :].reshape(self.n_images, 6)
        return intr, poses[:, :3], poses[:, 3:]

    def pack(self, intr, rvecs, ts) -> np.ndarray:
        poses = np.hstack([np.reshape(rvecs, (-1, 3)), np.reshape(ts, (-1, 3))])
        return np.concatenate([np.asarray(intr, float), poses.ravel()])

    def camera_points(self, theta: np.ndarray):
        _, rvecs, ts = self.unpack(theta)
        R = rodrigues(rvecs).reshape(-1, 3, 3)
        RX = np.einsum("nij,nj->ni", R[self.img], self.X)
        return RX, RX + ts[self.img]

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        intr = theta[: self.n_intr]
        f, cx, cy = intr[:3]
        k1, k2 = (intr[3], intr[4]) if self.distortion else (0.0, 0.0)
        _, xc = self.camera_points(theta)
        xn = xc[:, :2] / xc[:, 2:3]
        r2 = np.sum(xn * xn, axis=1, keepdims=True)
        pred = f * xn * (1.0 + k1 * r2 + k2 * r2 * r2) + np.array([cx, cy])
        return (pred - self.x).ravel()

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        intr, rvecs, _ = self.unpack(theta)
        f = intr[0]
        k1, k2 = (intr[3], intr[4]) if self.distortion else (0.0, 0.0)
        RX, xc = self.camera_points(theta)
        n = xc.shape[0]
        iz = 1.0 / xc[:, 2]
        xn, yn = xc[:, 0] * iz, xc[:, 1] * iz
        r2 = xn * xn + yn * yn
        d = 1.0 + k1 * r2 + k2 * r2 * r2
        g = k1 + 2.0 * k2 * r2  # d(d)/d(r2)
        # d(xn, yn)/d(xc): (N, 2, 3)
        dn = np.zeros((n, 2, 3))
        dn[:, 0, 0] = iz
        dn[:, 0, 2] = -xn * iz
        dn[:, 1, 1] = iz
        dn[:, 1, 2] = -yn * iz
        # d(xd, yd)/d(xn, yn): (N, 2, 2)
        dd = np.empty((n, 2, 2))
        dd[:, 0, 0] = d + 2.0 * xn * xn * g
        dd[:, 0, 1] = 2.0 * xn * yn * g
        dd[:, 1, 0] = dd[:, 0, 1]
        dd[:, 1, 1] = d + 2.0 * yn * yn * g
        dpix_dxc = f * np.einsum("nij,njk->nik", dd, dn)  # (N, 2, 3)
        # d(xc)/d(rvec) = -[R X]x J_l(rvec); d(xc)/d(t) = I
        dxc_dr = -_skew(RX) @ _left_jacobian_so3(rvecs)[self.img]
        J = np.zeros((n, 2, self.n_params))
        J[:, 0, 0] = xn * d
        J[:, 1, 0] = yn * d
        J[:, 0, 1] = 1.0
        J[:, 1, 2] = 1.0
        if self.distortion:
            J[:, 0, 3] = f * xn * r2
            J[:, 1, 3] = f * yn * r2
            J[:, 0, 4] = f * xn * r2 * r2
            J[:, 1, 4] = f * yn * r2 * r2
        cols = self.n_intr + 6 * self.img
        rows = np.arange(n)
        J_r = np.einsum("nij,njk->nik", dpix_dxc, dxc_dr)
        for k in range(3):
            J[rows, :, cols + k] = J_r[:, :, k]
            J[rows, :, cols + 3 + k] = dpix_dxc[:, :, k]
        return J.reshape(2 * n, self.n_params)


def _problem(
    observations: Sequence[ViewObservation], distortion: bool
) -> _Problem:
    return _Problem(
        [o.X_mm for o in observations], [o.points_px for o in observations], distortion
    )


def residuals(
    theta: np.ndarray, observations: Sequence[ViewObservation], *, distortion: bool = False
) -> np.ndarray:
    """Stacked reprojection residuals ``predicted - observed`` of a view.

    Parameters
    ----------
    theta : (P,) ndarray
        ``[f, cx, cy, (k1, k2), rvec_0, t_0, rvec_1, t_1, ...]``; P = 3 (or 5) + 6 M.
    observations : sequence of M ViewObservation

    Returns
    -------
    r : (2N,) ndarray
        ``(x_0, y_0, x_1, y_1, ...)`` over the points of every image in order, pixels.
    """
    return _problem(observations, distortion).residuals(np.asarray(theta, float))


def jacobian(
    theta: np.ndarray, observations: Sequence[ViewObservation], *, distortion: bool = False
) -> np.ndarray:
    """Analytic Jacobian of :func:`residuals` with respect to ``theta``, (2N, P) ndarray."""
    return _problem(observations, distortion).jacobian(np.asarray(theta, float))


# --------------------------------------------------------------------------------------------
# initialisation


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Hartley's similarity: centroid to the origin, mean distance sqrt(dim)."""
    dim = points.shape[1]
    c = points.mean(axis=0)
    s = np.mean(np.linalg.norm(points - c, axis=1))
    s = math.sqrt(dim) / s if s > 0 else 1.0
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * c
    return T


def dlt_projection_matrix(X_mm: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Normalised DLT estimate of the projection matrix from N >= 6 non-coplanar points.

    Parameters
    ----------
    X_mm : (N, 3) ndarray
    points_px : (N, 2) ndarray

    Returns
    -------
    P : (3, 4) ndarray
        Up to scale, with ``det(P[:, :3]) > 0``.
    """
    X = np.asarray(X_mm, float)
    x = np.asarray(points_px, float)
    T3, T2 = _normaliser(X), _normaliser(x)
    Xh = np.hstack([X, np.ones((len(X), 1))]) @ T3.T
    xh = np.hstack([x, np.ones((len(x), 1))]) @ T2.T
    z = np.zeros_like(Xh)
    A = np.vstack(
        [
            np.hstack([Xh, z, -xh[:, 0:1] * Xh]),
            np.hstack([z, Xh, -xh[:, 1:2] * Xh]),
        ]
    )
    _, _, vt = np.linalg.svd(A)
    P = np.linalg.inv(T2) @ vt[-1].reshape(3, 4) @ T3
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    return P


def decompose_projection_matrix(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split ``P = lambda K [R | t]`` by RQ decomposition.

    Parameters
    ----------
    P : (3, 4) ndarray
        With ``det(P[:, :3]) > 0`` (as :func:`dlt_projection_matrix` returns it).

    Returns
    -------
    K : (3, 3) ndarray
        Upper triangular with positive diagonal and ``K[2, 2] = 1`` (skew and aspect as found).
    R : (3, 3) ndarray
        Proper rotation.
    t : (3,) ndarray
    """
    from scipy.linalg import rq

    P = np.asarray(P, float)
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    Kr, R = rq(P[:, :3])
    s = np.sign(np.diag(Kr))
    D = np.diag(np.where(s == 0, 1.0, s))
    Kr, R = Kr @ D, D @ R
    t = np.linalg.solve(Kr, P[:, 3])
    return Kr / Kr[2, 2], R, t


def _rvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (inverse of ``rodrigues``)."""
    from scipy.spatial.transform import Rotation

    U, _, Vt = np.linalg.svd(R)
    return Rotation.from_matrix(U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).as_rotvec()


def _plane(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centroid, right-handed basis (rows: in-plane e1, e2, normal) and relative thickness."""
    c = X.mean(axis=0)
    _, s, Vt = np.linalg.svd(X - c)
    if np.linalg.det(Vt) < 0:
        Vt[2] = -Vt[2]
    return c, Vt, float(s[2] / s[0]) if s[0] > 0 else 0.0


def _homography(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Normalised DLT homography from plane coordinates (N, 2) to pixels (N, 2)."""
    Ta, Tx = _normaliser(a), _normaliser(x)
    ah = np.hstack([a, np.ones((len(a), 1))]) @ Ta.T
    xh = np.hstack([x, np.ones((len(x), 1))]) @ Tx.T
    z = np.zeros_like(ah)
    A = np.vstack(
        [np.hstack([ah, z, -xh[:, 0:1] * ah]), np.hstack([z, ah, -xh[:, 1:2] * ah])]
    )
    _, _, vt = np.linalg.svd(A)
    return np.linalg.inv(Tx) @ vt[-1].reshape(3, 3) @ Ta


def _zhang_square(Hs: list[np.ndarray], centre: np.ndarray, scale: float):
    """Zhang's closed form with square pixels and zero skew; needs >= 2 homographies.

    Returns ``(f, cx, cy)`` or None when the images do not determine them (e.g. parallel planes).
    """
    T = np.array([[1 / scale, 0, -centre[0] / scale], [0, 1 / scale, -centre[1] / scale], [0, 0, 1]])
    rows = []
    for H in Hs:
        h = T @ H
        h = h / np.linalg.norm(h)

        def v(i: int, j: int) -> np.ndarray:
            a, b = h[:, i], h[:, j]
            return np.array(
                [a[0] * b[0] + a[1] * b[1], a[0] * b[2] + a[2] * b[0], a[1] * b[2] + a[2] * b[1], a[2] * b[2]]
            )

        rows.append(v(0, 1))
        rows.append(v(0, 0) - v(1, 1))
    _, s, vt = np.linalg.svd(np.array(rows))
    if len(rows) < 4 or s[-2] < 1e-9 * s[0]:
        return None
    w11, w13, w23, w33 = vt[-1]
    if w11 == 0:
        return None
    cx, cy = -w13 / w11, -w23 / w11
    f2 = w33 / w11 - cx * cx - cy * cy
    if not (f2 > 0 and math.isfinite(f2)):
        return None
    return math.sqrt(f2) * scale, cx * scale + centre[0], cy * scale + centre[1]


def _pose_from_homography(H: np.ndarray, K: np.ndarray, c: np.ndarray, B: np.ndarray):
    """Pose ``(R, t)`` of a planar target with centroid ``c`` and basis rows ``B``."""
    M = np.linalg.solve(K, H)
    lam = 2.0 / (np.linalg.norm(M[:, 0]) + np.linalg.norm(M[:, 1]))
    if M[2, 2] * lam < 0:  # the plane's centroid must be in front of the source
        lam = -lam
    r1, r2, tp = lam * M[:, 0], lam * M[:, 1], lam * M[:, 2]
    Rp = np.column_stack([r1, r2, np.cross(r1, r2)])
    U, _, Vt = np.linalg.svd(Rp)
    Rp = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    R = Rp @ B  # maps phantom axes: R @ B.T[:, k] = Rp[:, k]
    return R, tp - R @ c


# --------------------------------------------------------------------------------------------
# the solver


def _lsq(fun, jac, x0: np.ndarray):
    from scipy.optimize import least_squares

    return least_squares(
        fun, x0, jac=jac, method="lm", x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15,
        max_nfev=2000,
    )


def _refine_pose(
    intr: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray, x: np.ndarray, distortion: bool
):
    """Pose-only Levenberg-Marquardt of one image with the intrinsics held fixed."""
    prob = _Problem([X], [x], distortion)
    ni = prob.n_intr

    def fun(p):
        return prob.residuals(np.concatenate([intr, p]))

    def jac(p):
        return prob.jacobian(np.concatenate([intr, p]))[:, ni:]

    p0 = np.concatenate([_rvec(R), np.asarray(t, float)])
    res = _lsq(fun, jac, p0)
    p = res.x if np.all(np.isfinite(res.x)) else p0
    return rodrigues(p[:3]), p[3:]


def calibrate_view(
    observations: Sequence[ViewObservation],
    *,
    view: Literal["AP", "LAT"] | None = None,
    pixel_spacing_mm: float | None = None,
    f_init_px: float | None = None,
    distortion: bool = False,
    outlier_sigma: float = 4.0,
    outlier_floor_px: float = 0.5,
    max_dropped_fraction: float = 0.25,
    max_rms_px: float = 2.0,
    image_shape: tuple[int, int] | None = None,
) -> ViewCalibration:
    """Calibrate the intrinsics of one view from one or more images of a phantom.

    Parameters
    ----------
    observations : sequence of ViewObservation
        The view's images, each with at least six matched BBs.
    view : {"AP", "LAT"}, optional
        Label copied into the result.
    pixel_spacing_mm : float, optional
        Detector pixel pitch (ImagerPixelSpacing); gives ``f_mm``. None leaves ``f_mm`` None.
    f_init_px : float, optional
        Initial focal length from SID / pixel spacing. When given it replaces the DLT /
        homography estimate, and the principal point starts at the image centre (needs
        ``image_shape``) or at the DLT estimate.
    distortion : bool
        Also fit radial ``k1``, ``k2`` (image-intensifier systems).
    outlier_sigma : float
        A BB whose residual exceeds ``max(outlier_sigma * sigma_robust, outlier_floor_px)`` is
        dropped (the worst one first, then the fit is redone). ``sigma_robust`` is the median
        residual over its Rayleigh median factor ``sqrt(2 ln 2)``.
    outlier_floor_px : float
        Residuals below this never count as outliers (exact data has ``sigma_robust`` ~ 0).
    max_dropped_fraction : float
        Refuse when more than this fraction of the view's BBs would be dropped.
    max_rms_px : float
        Refuse when the final RMS reprojection error exceeds this (a wrong model or match).
    image_shape : (rows, cols), optional
        Image size, for the centre start and sanity checks of the principal point.

    Returns
    -------
    ViewCalibration

    Raises
    ------
    InputError
        No image, an image with fewer than six BBs, a coplanar point set seen in one image, or
        too few residuals for the parameters.
    AnalysisError
        The intrinsics cannot be initialised, the fit is non-finite, diverged, ill-conditioned,
        or needs too many BBs dropped, or the final RMS exceeds ``max_rms_px``.
    """
    obs = list(observations)
    label = f"{view} " if view else ""
    planes, coplanar = _check_inputs(obs, label, pixel_spacing_mm, f_init_px)
    centre = None
    if image_shape is not None:
        centre = np.array([(image_shape[1] - 1) / 2.0, (image_shape[0] - 1) / 2.0])
    start = _initial_intrinsics(obs, planes, coplanar, centre, f_init_px, label)
    intr0 = np.array([start.f_px, start.cx_px, start.cy_px] + ([0.0, 0.0] if distortion else []))
    rv, ts = _initial_poses(obs, start, planes, intr0, distortion)
    fit = _fit_with_outliers(
        obs, intr0, rv, ts, distortion=distortion, outlier_sigma=outlier_sigma,
        outlier_floor_px=outlier_floor_px, max_dropped_fraction=max_dropped_fraction, label=label,
    )
    intr, rvecs, tvecs = fit.prob.unpack(fit.theta)
    f, cx, cy = (float(v) for v in intr[:3])
    _check_converged(fit, f, cx, cy, image_shape, label)
    unc = _uncertainty(fit, label, max_rms_px)
    std = unc.std
    return ViewCalibration(
        view=view,
        f_px=f,
        cx_px=cx,
        cy_px=cy,
        distortion=distortion,
        k1=float(intr[3]) if distortion else None,
        k2=float(intr[4]) if distortion else None,
        pixel_spacing_mm=pixel_spacing_mm,
        f_mm=f * pixel_spacing_mm if pixel_spacing_mm else None,
        f_mm_std=float(std[0]) * pixel_spacing_mm if pixel_spacing_mm else None,
        std=IntrinsicsStd(
            f_px=float(std[0]),
            cx_px=float(std[1]),
            cy_px=float(std[2]),
            k1=float(std[3]) if distortion else None,
            k2=float(std[4]) if distortion else None,
        ),
        covariance=tuple(tuple(float(v) for v in row) for row in unc.cov_intr),
        rms_px=unc.rms_px,
        sigma_px=math.sqrt(unc.s2),
        n_images=len(obs),
        n_points=len(fit.e),
        dof=unc.dof,
        images=_image_poses(obs, fit, rvecs, tvecs),
        dropped=fit.dropped,
        init=start.init,
        f_init_px=start.f_px,
        image_shape=tuple(image_shape) if image_shape is not None else None,
        nfev=int(fit.nfev),
    )


@dataclass
class _Start:
    """Stage 2's output: the starting intrinsics, how they were found, and the per-image starts."""

    f_px: float
    cx_px: float
    cy_px: float
    init: Literal["dlt", "homography", "sid"]
    poses: list[tuple[np.ndarray, np.ndarray] | None]  # per image, from its DLT (3D point sets)
    homographies: dict[int, np.ndarray]  # image index -> plane-to-image homography (coplanar sets)


@dataclass
class _JointFit:
    """Stage 4's output: the last joint problem, its solution and residuals, what was dropped."""

    prob: _Problem
    theta: np.ndarray
    r: np.ndarray  # (2 N,) residuals, x and y interleaved
    e: np.ndarray  # (N,) residual distances, px
    keep: list[np.ndarray]  # per image, (n_i,) bool: BBs still in the fit
    dropped: list[DroppedBB]
    nfev: int


@dataclass
class _Uncertainty:
    cov_intr: np.ndarray  # (n_intr, n_intr)
    std: np.ndarray  # (n_intr,)
    rms_px: float
    s2: float
    dof: int


def _check_inputs(obs, label, pixel_spacing_mm, f_init_px):
    """Stage 1: refuse what cannot be calibrated; each image's best-fit plane and coplanarity."""
    if not obs:
        raise InputError(f"no images for the {label}view", hint="give at least one image")
    if pixel_spacing_mm is not None and not (pixel_spacing_mm > 0 and math.isfinite(pixel_spacing_mm)):
        raise InputError(f"pixel spacing must be a positive number of mm, got {pixel_spacing_mm}")
    if f_init_px is not None and not (f_init_px > 0 and math.isfinite(f_init_px)):
        raise InputError(f"initial focal length must be positive, got {f_init_px}")
    for i, o in enumerate(obs):
        if len(o) < MIN_BBS:
            raise InputError(
                f"{label}image {_name(o, i)} has {len(o)} matched BBs; at least {MIN_BBS} are needed",
                hint="check the detection and matching, or retake the image with the whole phantom in the field",
            )
    planes = [_plane(o.X_mm) for o in obs]
    coplanar = [p[2] < 1e-3 for p in planes]
    if len(obs) == 1 and coplanar[0]:
        raise InputError(
            f"the {label}view has one image of coplanar BBs: the intrinsics are not observable "
            "(calibration needs depth)",
            hint="take several images at different tilts, or use a 3D phantom",
        )
    return planes, coplanar


def _initial_intrinsics(obs, planes, coplanar, centre, f_init_px, label) -> _Start:
    """Stage 2: f, cx, cy to start from: DLT per 3D image, else Zhang's homographies, or SID."""
    poses0: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(obs)
    Ks: list[np.ndarray | None] = [None] * len(obs)
    Hs: dict[int, np.ndarray] = {}
    for i, o in enumerate(obs):
        if coplanar[i]:
            c, B, _ = planes[i]
            Hs[i] = _homography((o.X_mm - c) @ B[:2].T, o.points_px)
        else:
            K, R, t = decompose_projection_matrix(dlt_projection_matrix(o.X_mm, o.points_px))
            if np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0:
                Ks[i] = K
                poses0[i] = (R, t)
    est = [(0.5 * (K[0, 0] + K[1, 1]), K[0, 2], K[1, 2]) for K in Ks if K is not None]
    init: Literal["dlt", "homography", "sid"] = "dlt"
    if not est and len(Hs) >= 2:
        spread = max(float(np.ptp(np.concatenate([obs[i].points_px for i in Hs]))), 1.0)
        mid = centre if centre is not None else np.concatenate([obs[i].points_px for i in Hs]).mean(0)
        z = _zhang_square(list(Hs.values()), mid, spread)
        if z is not None:
            est = [z]
            init = "homography"
    if f_init_px is not None:
        if centre is not None:
            pp = centre
        elif est:
            pp = np.median(np.array(est)[:, 1:], axis=0)
        else:
            raise InputError(
                "an initial focal length needs the image shape or a 3D phantom for the principal point"
            )
        f0, cx0, cy0 = float(f_init_px), float(pp[0]), float(pp[1])
        init = "sid"
    elif est:
        f0, cx0, cy0 = (float(v) for v in np.median(np.array(est), axis=0))
    else:
        raise AnalysisError(
            f"cannot initialise the {label}intrinsics: the images of the coplanar BBs are too alike",
            hint="give the SID and pixel spacing, take images at different tilts, or use a 3D phantom",
        )
    return _Start(f0, cx0, cy0, init, poses0, Hs)


def _initial_poses(obs, start: _Start, planes, intr0, distortion):
    """Stage 3: each image's pose under the starting intrinsics, refined alone."""
    K0 = np.array([[start.f_px, 0, start.cx_px], [0, start.f_px, start.cy_px], [0, 0, 1.0]])
    rv, ts = [], []
    for i, o in enumerate(obs):
        pose = start.poses[i]
        if pose is None:
            c, B, _ = planes[i]
            if i in start.homographies:
                pose = _pose_from_homography(start.homographies[i], K0, c, B)
            else:  # a 3D point set whose DLT failed: homography of its best-fit plane is a start
                H = _homography((o.X_mm - c) @ B[:2].T, o.points_px)
                pose = _pose_from_homography(H, K0, c, B)
        R, t = _refine_pose(intr0, *pose, o.X_mm, o.points_px, distortion)
        rv.append(_rvec(R))
        ts.append(t)
    return rv, ts


def _fit_with_outliers(
    obs, intr0, rv, ts, *, distortion, outlier_sigma, outlier_floor_px, max_dropped_fraction, label
) -> _JointFit:
    """Stage 4: one K and a pose per image refined jointly; outliers dropped one BB at a time."""
    keep = [np.ones(len(o), dtype=bool) for o in obs]
    n_total = sum(len(o) for o in obs)
    dropped: list[DroppedBB] = []
    theta = None
    while True:
        prob = _Problem(
            [o.X_mm[k] for o, k in zip(obs, keep)],
            [o.points_px[k] for o, k in zip(obs, keep)],
            distortion,
        )
        if 2 * len(prob.X) <= prob.n_params:
            raise InputError(f"too few BBs in the {label}view for {prob.n_params} parameters")
        if theta is None:
            theta = prob.pack(intr0, rv, ts)
        res = _lsq(prob.residuals, prob.jacobian, theta)
        theta = res.x
        r = prob.residuals(theta)
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(r))):
            raise AnalysisError(
                f"the {label}calibration fit is not finite",
                hint="check the matched BBs (docs/cli.md, calibrate)",
            )
        e = np.hypot(r[0::2], r[1::2])
        sigma_robust = float(np.median(e)) / _RAYLEIGH_MEDIAN
        thr = max(outlier_sigma * sigma_robust, outlier_floor_px)
        worst = int(np.argmax(e))
        if e[worst] <= thr:
            return _JointFit(prob, theta, r, e, keep, dropped, int(res.nfev))
        i_img = int(prob.img[worst])
        local = worst - int(np.sum(prob.img < i_img))
        idx = np.flatnonzero(keep[i_img])[local]
        o = obs[i_img]
        dropped.append(
            DroppedBB(
                image=i_img, source=o.source, id=o.ids[idx], residual_px=float(e[worst]),
                threshold_px=float(thr),
            )
        )
        keep[i_img][idx] = False
        if len(dropped) > max_dropped_fraction * n_total:
            raise AnalysisError(
                f"the {label}calibration would drop {len(dropped)} of {n_total} BBs as outliers",
                hint="the match may be wrong, or the images distorted (try --distortion)",
            )
        if keep[i_img].sum() < MIN_BBS:
            raise AnalysisError(
                f"{label}image {_name(o, i_img)} keeps {int(keep[i_img].sum())} BBs after dropping "
                f"outliers; at least {MIN_BBS} are needed",
                hint="check the detection and matching of that image",
            )


def _check_converged(fit: _JointFit, f, cx, cy, image_shape, label) -> None:
    """Stage 5: a positive f, every BB in front of the source, the principal point near the image."""
    _, xc = fit.prob.camera_points(fit.theta)
    if not (f > 0) or np.any(xc[:, 2] <= 0):
        raise AnalysisError(
            f"the {label}calibration diverged (f = {f:.1f} px or BBs behind the source)",
            hint="check the matched BBs, or give the SID and pixel spacing",
        )
    if image_shape is not None:
        h, w = image_shape
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            raise AnalysisError(
                f"the {label}calibration diverged: principal point ({cx:.0f}, {cy:.0f}) px is far "
                f"outside the {w} x {h} image",
                hint="check the matched BBs, or give the SID and pixel spacing",
            )


def _uncertainty(fit: _JointFit, label, max_rms_px) -> _Uncertainty:
    """Stage 6: the intrinsics' covariance (J^T J)^-1 s^2 and the RMS limit."""
    J = fit.prob.jacobian(fit.theta)
    m, p = J.shape
    rss = float(fit.r @ fit.r)
    dof = m - p
    s2 = rss / dof
    col = np.linalg.norm(J, axis=0)
    if np.any(col == 0):
        raise AnalysisError(f"the {label}intrinsics are not observable from these images")
    Js = J / col
    sv = np.linalg.svd(Js, compute_uv=False)
    if sv[-1] <= 1e-7 * sv[0]:
        raise AnalysisError(
            f"the {label}intrinsics are not observable from these images (ill-conditioned fit)",
            hint="use a 3D phantom or images at different tilts",
        )
    cov = np.linalg.inv(Js.T @ Js) / np.outer(col, col) * s2
    ni = fit.prob.n_intr
    cov_i = cov[:ni, :ni]
    rms = math.sqrt(rss / len(fit.e))
    if not math.isfinite(rms) or rms > max_rms_px:
        raise AnalysisError(
            f"the {label}calibration leaves an RMS reprojection error of {rms:.2f} px "
            f"(limit {max_rms_px:g} px)",
            hint="check the matching; image-intensifier systems need --distortion",
        )
    return _Uncertainty(cov_i, np.sqrt(np.diag(cov_i)), rms, s2, dof)


def _image_poses(obs, fit: _JointFit, rvecs, tvecs) -> list[ImagePose]:
    """Stage 7: each image's pose, residuals and the BBs it kept."""
    images = []
    start = 0
    for i, o in enumerate(obs):
        n_i = int(fit.keep[i].sum())
        e_i = fit.e[start : start + n_i]
        start += n_i
        R = rodrigues(rvecs[i])
        C = camera_centre_mm(R, tvecs[i])
        images.append(
            ImagePose(
                index=i,
                source=o.source,
                n_matched=len(o),
                n_used=n_i,
                rvec=tuple(float(v) for v in rvecs[i]),
                R=tuple(tuple(float(v) for v in row) for row in R),
                t_mm=tuple(float(v) for v in tvecs[i]),
                camera_centre_mm=tuple(float(v) for v in C),
                source_to_phantom_mm=float(np.linalg.norm(C)),
                rms_px=float(np.sqrt(np.mean(e_i**2))),
                ids_used=tuple(np.array(o.ids)[fit.keep[i]].tolist()),
                residuals_px=tuple(float(v) for v in e_i),
            )
        )
    return images


def _name(o: ViewObservation, i: int) -> str:
    return o.source if o.source else f"#{i + 1}"
