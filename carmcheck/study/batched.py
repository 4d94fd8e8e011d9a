"""The batched Monte Carlo engine: every trial of a level at once, in compiled loops.

The reference engine (:mod:`carmcheck.study.montecarlo`, ``engine="opencv"``) runs one OpenCV PnP
per view and trial. This engine computes the same quantities for a batch of trials in
:mod:`carmcheck.study._kernel` (C, built with the package), with numpy around it for the inputs
and the rare cases:

* :func:`solve_pnp_batch` -- the pose of one view for every trial: Levenberg-Marquardt on the
  reprojection error (the objective of OpenCV's ``solvePnPRefineLM``) over the 6-dof pose, with
  analytic Jacobians, per-trial damping and a per-trial convergence test, started from the
  baseline pose (the solution moves continuously with K);
* :func:`triangulate_batch` -- the DLT of :func:`carmcheck.geometry.projection.triangulate`
  (unit-norm rows, smallest right singular vector);
* :func:`kabsch_batch` -- rigid alignment without scaling or reflection (polar decomposition by
  Newton's iteration; Horn's quaternion where that is not safe);
* :func:`run_level_batched`, :func:`run_levels_batched` -- one level (or several sharing the
  draws) of the tolerance study: both PnPs, triangulation, reprojection, rigid alignment and RMSE
  per trial, returning the reference engine's :class:`~carmcheck.study.trials.TrialMetrics`;
  with ``PairData.registration == "fit"`` (held-out targets) the registration BBs are
  triangulated after the targets and the rigid fit is estimated on them alone. Trials the batch
  cannot vouch for are re-solved by the reference PnP, so failures and their reasons are the
  reference's.

Why the solve is cheap: with the camera-frame update ``R <- exp([dw]x) R``,
``t <- exp([dw]x) t + d * dtau`` (``d`` the mean depth at the start) and normalised image
coordinates ``a = x/z``, ``b = y/z``, a point's Jacobian depends on ``(a, b, d/z)`` only (the
image Jacobian of visual servoing), so the 6x6 normal equations are 17 sums of short polynomials
over the points. With a trial's fixed focal length ``f`` the pixel error ``f (a - m)`` has the
same minimiser as the normalised error ``a - m``, whose targets ``m = (u - c) / f`` carry the
trial's perturbed intrinsics. Every trial starts from the same baseline pose, so the first
Gauss-Newton step shares its Jacobian (one 2N x 6 matrix for all trials, :func:`_shared_start`),
and its translation is perspective-corrected (fewer iterations after it). A step that raises a
trial's error is rejected and its damping raised tenfold; the damped 6x6 systems are solved by
LDL^T. Triangulation is the fixed point of ``x = x0 + lambda C^-1 x`` (``lambda`` the Rayleigh
quotient of the DLT's 4x4 ``A^T A``), three to four symmetric 3x3 products per point; points that
do not settle (rays centimetres apart) take the 4x4 eigenvector itself.

Reproducibility: each trial is computed alone, in a fixed order of operations, in float64 without
FMA contraction or fast-math (the kernel's compile flags), so a trial's result is the same bits
whatever batch, chunk, thread or process it runs in and on whichever SIMD width: ``--jobs N``,
the thread count and the chunk size never change an output bit (tested).

Threads: the trials are cut into chunks that run on :func:`engine_threads` threads (the kernel
releases the GIL); ``CARMCHECK_THREADS`` sets their number, :mod:`carmcheck.parallel` sets it to
1 in its worker processes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carmcheck.study import _kernel
from carmcheck.study.trials import ObservationNoise, PairData, TrialMetrics, perturbed_intrinsics

__all__ = [
    "PoseBatch",
    "project_batch",
    "solve_pnp_batch",
    "triangulate_batch",
    "kabsch_batch",
    "rmse_batch",
    "reprojection_batch",
    "run_level_batched",
    "run_levels_batched",
    "engine_threads",
    "DEFAULT_MAX_ITER",
    "DEFAULT_STEP_TOL",
    "THREADS_VAR",
]

#: Levenberg-Marquardt iterations after the shared first step (the paper's worst level needs ~4)
DEFAULT_MAX_ITER = 30
#: convergence: the scaled pose step (radians, and translation over depth) falls below this
DEFAULT_STEP_TOL = 1e-9
#: a 2D point set counts as possibly collinear below this singular-value ratio; the reference's
#: own test (carmcheck.geometry.pnp, 1e-3) then decides, so this only has to be the looser of the two
_COLLINEAR_SCREEN = 2e-3
#: trials per chunk: the work one thread does between two returns to Python
_CHUNK_TRIALS = 2048
#: the environment variable that sets the engine's thread count
THREADS_VAR = "CARMCHECK_THREADS"


def engine_threads() -> int:
    """Threads the engine runs its chunks on: ``CARMCHECK_THREADS``, else the usable CPUs."""
    text = os.environ.get(THREADS_VAR, "").strip()
    if text:
        try:
            return max(1, int(text))
        except ValueError:
            raise ValueError(f"{THREADS_VAR} must be a positive integer, got {text!r}") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _as_batch(a: np.ndarray, T: int, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` of shape ``shape`` or ``(T, *shape)`` as ``(T, *shape)`` float64 (broadcast view)."""
    a = np.asarray(a, dtype=float)
    if a.shape == shape:
        return np.broadcast_to(a, (T, *shape))
    if a.shape != (T, *shape):
        raise ValueError(f"expected shape {shape} or {(T, *shape)}, got {a.shape}")
    return a


# --------------------------------------------------------------------------------------------
# projection and scores (plain numpy: the tests' and callers' helpers)


def project_batch(
    f_px: np.ndarray,
    cx_px: np.ndarray,
    cy_px: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    X_mm: np.ndarray,
) -> np.ndarray:
    """Project points with per-trial intrinsics and poses.

    Parameters
    ----------
    f_px, cx_px, cy_px : (T,) ndarray
        Focal length and principal point of each trial, pixels.
    R : (3, 3) or (T, 3, 3) ndarray
        Rotations of ``T_cam_phantom``.
    t : (3,) or (T, 3) ndarray
        Translations, millimetres.
    X_mm : (N, 3) or (T, N, 3) ndarray
        Phantom points, shared by every trial or per trial.

    Returns
    -------
    points_px : (T, N, 2) ndarray
        Pixel positions; points at or behind the source are NaN (as :func:`geometry.project`).
    """
    f = np.asarray(f_px, float).reshape(-1)
    T = f.shape[0]
    cx = np.broadcast_to(np.asarray(cx_px, float), (T,))
    cy = np.broadcast_to(np.asarray(cy_px, float), (T,))
    Rb, tb = _as_batch(R, T, (3, 3)), _as_batch(t, T, (3,))
    X = np.asarray(X_mm, float)
    P = np.einsum("tij,nj->tni" if X.ndim == 2 else "tij,tnj->tni", Rb, X) + tb[:, None, :]
    z = P[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.stack([f[:, None] * (P[..., 0] / z) + cx[:, None],
                        f[:, None] * (P[..., 1] / z) + cy[:, None]], axis=-1)
    out[~(z > 0)] = np.nan
    return out


def rmse_batch(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Root mean square distance per trial, (T,), of estimate (T, M, 3) to reference (M, 3)."""
    d = np.asarray(estimate, float) - np.asarray(reference, float)
    return np.sqrt(np.mean(np.sum(d * d, axis=-1), axis=-1))


def reprojection_batch(
    f_px: np.ndarray,
    cx_px: np.ndarray,
    cy_px: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    X_mm: np.ndarray,
    points_px: np.ndarray,
) -> np.ndarray:
    """Mean distance per trial, (T,), between observations and reprojected points, pixels.

    Parameters
    ----------
    f_px, cx_px, cy_px : (T,) ndarray
    R : (T, 3, 3) ndarray
    t : (T, 3) ndarray
    X_mm : (T, M, 3) or (M, 3) ndarray
    points_px : (M, 2) or (T, M, 2) ndarray

    Returns
    -------
    mean_px : (T,) ndarray
        NaN where a point lies at or behind the source.
    """
    p = project_batch(f_px, cx_px, cy_px, R, t, X_mm)
    d = p - np.asarray(points_px, float)
    return np.mean(np.hypot(d[..., 0], d[..., 1]), axis=-1)


# --------------------------------------------------------------------------------------------
# PnP


@dataclass(frozen=True)
class PoseBatch:
    """Outcome of :func:`solve_pnp_batch` for T trials.

    Attributes
    ----------
    R : (T, 3, 3) ndarray
        Rotations of ``T_cam_phantom`` (the last iterate, also for trials that are not ``ok``).
    t : (T, 3) ndarray
        Translations, millimetres.
    rms_px, max_px : (T,) ndarray
        RMS and largest reprojection residual of the fit points, pixels.
    iterations : (T,) int ndarray
        Iterations used (the shared first step counts as one).
    converged : (T,) bool ndarray
        The step fell below the tolerance within the iteration limit.
    ok : (T,) bool ndarray
        Converged and passed the checks of :func:`carmcheck.geometry.pnp.solve_pnp` (finite pose,
        every point in front of the source, RMS and largest residual within the limits).
    reasons : tuple of (str or None), length T
        Why a trial is not ``ok``, in :func:`carmcheck.geometry.pnp.solve_pnp`'s words where it
        has them.
    """

    R: np.ndarray
    t: np.ndarray
    rms_px: np.ndarray
    max_px: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    ok: np.ndarray
    reasons: tuple[str | None, ...]


def _jacobian_rows(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The (2N, 6) Jacobian of one pose (u rows, then v rows) in normalised coordinates.

    Columns: rotation (3, radians), translation over depth (3); per point, with ``w = d / z``:
    ``J_u = [-ab, 1 + a^2, -b, w, 0, -aw]``, ``J_v = [-(1 + b^2), ab, a, 0, w, -bw]``.
    """
    z = np.zeros_like(a)
    Ju = np.stack([-a * b, 1 + a * a, -b, w, z, -a * w], axis=1)
    Jv = np.stack([-(1 + b * b), a * b, a, z, w, -b * w], axis=1)
    return np.concatenate([Ju, Jv], axis=0)


@dataclass(frozen=True)
class _Start:
    """Where every trial of one view starts: pose, mean depth, the shared step's matrix."""

    R0: np.ndarray  # (9,) or (T, 9)
    t0: np.ndarray  # (3,) or (T, 3)
    depth: np.ndarray  # (T,)
    G: np.ndarray | None  # (2N, 6): the first Gauss-Newton step is -[eu | ev] @ G
    per_trial: bool

    def rows(self, lo: int, hi: int) -> _Start:
        """The start of trials ``lo:hi``."""
        if self.per_trial:
            return _Start(self.R0[lo:hi], self.t0[lo:hi], self.depth[lo:hi], self.G, True)
        return _Start(self.R0, self.t0, self.depth[lo:hi], self.G, False)


def _shared_start(X: np.ndarray, R0: np.ndarray, t0: np.ndarray, T: int) -> _Start:
    """The start of T trials from one pose: its depth and the shared Gauss-Newton step.

    The step's matrix ``G = (J^T J)^-1 J^T`` depends on the start pose alone, so it is the same
    for every batch of trials (and computed once per batch).
    """
    P = X @ R0.T + t0
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = abs(float(np.sum(P[:, 2])) / X.shape[0])
        if not (depth > 0 and np.isfinite(depth)):
            depth = 1.0
        a, b, w = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2], depth / P[:, 2]
    G = None
    if np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(w)):
        J = _jacobian_rows(a, b, w)
        try:
            G = np.linalg.solve(J.T @ J, J.T).T
        except np.linalg.LinAlgError:
            G = np.linalg.pinv(J).T
        G = _f64(G) if np.all(np.isfinite(G)) else None
    return _Start(_f64(R0.reshape(9)), _f64(t0), np.full(T, depth), G, False)


def _trial_starts(X: np.ndarray, R0: np.ndarray, t0: np.ndarray) -> _Start:
    """The start of trials with a pose each (no shared step)."""
    z = np.einsum("nj,tj->tn", X, R0[:, 2, :]) + t0[:, 2, None]
    with np.errstate(invalid="ignore"):
        depth = np.abs(z.sum(axis=1) / X.shape[0])
    depth[~(depth > 0) | ~np.isfinite(depth)] = 1.0
    T = R0.shape[0]
    return _Start(_f64(R0.reshape(T, 9)), _f64(t0), _f64(depth), None, True)


def _pnp_kernel(X, obs, f, cx, cy, start: _Start, max_iter: int, step_tol: float):
    """The kernel's PnP: (R (T, 3, 3), t (T, 3), rms, max (normalised x f), its, conv, behind)."""
    T, N = f.shape[0], X.shape[0]
    R = np.empty((T, 3, 3))
    t = np.empty((T, 3))
    rms, mx = np.empty(T), np.empty(T)
    its, behind = np.empty(T, dtype=np.int64), np.empty(T, dtype=np.int64)
    conv = np.empty(T, dtype=np.uint8)
    G = start.G if start.G is not None else np.empty(0)
    _kernel.pnp(
        T, N, obs.ndim == 3, start.per_trial, start.G is not None, int(max_iter), float(step_tol),
        X, obs, f, cx, cy, start.R0, start.t0, start.depth, G, R, t, rms, mx, its, conv, behind,
    )
    return R, t, rms, mx, its, conv.astype(bool), behind


def _pose_batch(R, t, rms, mx, its, converged, behind, *, N: int, max_iter: int,
                max_rms_px: float, max_err_px: float) -> PoseBatch:
    """The kernel's PnP outputs checked as :func:`carmcheck.geometry.pnp.solve_pnp` checks."""
    T = R.shape[0]
    finite_pose = np.all(np.isfinite(R.reshape(T, 9)), axis=1) & np.all(np.isfinite(t), axis=1)
    with np.errstate(invalid="ignore"):
        ok_rms = rms <= max_rms_px
        ok_max = mx <= max_err_px
    ok = converged & finite_pose & (behind == 0) & np.isfinite(rms) & ok_rms & ok_max
    reasons: list[str | None] = [None] * T
    for i in np.flatnonzero(~ok):
        if not finite_pose[i]:
            reasons[i] = "the solve returned a non-finite pose"
        elif behind[i]:
            reasons[i] = f"{behind[i]} of {N} points lie behind the source after the solve"
        elif not np.isfinite(rms[i]):
            reasons[i] = "non-finite reprojection residual"
        elif not converged[i]:
            reasons[i] = f"the batched Levenberg-Marquardt solve did not converge in {max_iter} iterations"
        elif not ok_rms[i]:
            reasons[i] = f"reprojection residual too large (RMS {rms[i]:.3g} px > {max_rms_px:g} px)"
        else:
            reasons[i] = f"reprojection residual too large (max {mx[i]:.3g} px > {max_err_px:g} px)"
    return PoseBatch(R, t, rms, mx, its, converged, ok, tuple(reasons))


def solve_pnp_batch(
    X_mm: np.ndarray,
    points_px: np.ndarray,
    f_px: np.ndarray,
    cx_px: np.ndarray,
    cy_px: np.ndarray,
    R0: np.ndarray,
    t0: np.ndarray,
    *,
    max_iter: int = DEFAULT_MAX_ITER,
    step_tol: float = DEFAULT_STEP_TOL,
    max_rms_px: float | None = None,
    max_err_px: float | None = None,
) -> PoseBatch:
    """The pose of one view for T trials: Levenberg-Marquardt from the starting pose.

    Minimises the sum of squared reprojection errors (pixels) over ``(R, t)``, like
    ``cv2.solvePnPRefineLM``, for every trial at once. Each iteration solves the Marquardt-damped
    normal equations of each trial; a step that raises the trial's error is rejected and its
    damping raised tenfold, an accepted one lowers it tenfold. A trial has converged when a
    Gauss-Newton-like step (damping <= 1e-2) is shorter than ``step_tol``, or when the rate at
    which its steps shrink says the remaining distance is. The pixels are square (one focal
    length per trial). A start shared by every trial begins with one shared Gauss-Newton step.

    Parameters
    ----------
    X_mm : (N, 3) ndarray
        Object points (shared by every trial), millimetres.
    points_px : (N, 2) or (T, N, 2) ndarray
        Observations, shared or per trial (noisy observations).
    f_px, cx_px, cy_px : (T,) ndarray
        Each trial's (perturbed) intrinsics, pixels; ``f_px > 0``.
    R0 : (3, 3) or (T, 3, 3) ndarray
        Starting rotation(s).
    t0 : (3,) or (T, 3) ndarray
        Starting translation(s), millimetres.
    max_iter : int
        Iteration limit; a trial not converged by then is not ``ok``.
    step_tol : float
        Convergence threshold on the scaled step (radians; translation over the mean depth).
    max_rms_px, max_err_px : float, optional
        Residual limits (defaults :data:`carmcheck.geometry.pnp.DEFAULT_MAX_RMS_PX` and
        :data:`carmcheck.geometry.pnp.DEFAULT_MAX_ERR_PX`).

    Returns
    -------
    PoseBatch
    """
    from carmcheck.geometry.pnp import DEFAULT_MAX_ERR_PX, DEFAULT_MAX_RMS_PX

    max_rms_px = DEFAULT_MAX_RMS_PX if max_rms_px is None else float(max_rms_px)
    max_err_px = DEFAULT_MAX_ERR_PX if max_err_px is None else float(max_err_px)
    f = _f64(np.asarray(f_px, float).reshape(-1))
    T = f.shape[0]
    cx = _f64(np.broadcast_to(np.asarray(cx_px, float), (T,)))
    cy = _f64(np.broadcast_to(np.asarray(cy_px, float), (T,)))
    X = _f64(np.asarray(X_mm, float).reshape(-1, 3))
    N = X.shape[0]
    obs = np.asarray(points_px, float)
    if obs.shape not in ((N, 2), (T, N, 2)):
        raise ValueError(f"points_px must be (N, 2) or (T, N, 2), got {obs.shape}")
    R0, t0 = np.asarray(R0, float), np.asarray(t0, float)
    if R0.shape == (3, 3) and t0.shape == (3,):
        start = _shared_start(X, R0, t0, T)
    else:
        start = _trial_starts(X, _f64(_as_batch(R0, T, (3, 3))), _f64(_as_batch(t0, T, (3,))))
    out = _pnp_kernel(X, _f64(obs), f, cx, cy, start, max_iter, step_tol)
    return _pose_batch(*out, N=N, max_iter=max_iter, max_rms_px=max_rms_px, max_err_px=max_err_px)


# --------------------------------------------------------------------------------------------
# triangulation and rigid alignment


def triangulate_batch(P: list[np.ndarray], points_px: list[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of M points in two views for T trials.

    The estimator of :func:`carmcheck.geometry.projection.triangulate`: rows ``x P3 - P1`` and
    ``y P3 - P2`` of each view scaled to unit norm, homogeneous solution = the smallest right
    singular vector (see the module docstring for how the kernel finds it).

    Parameters
    ----------
    P : list of 2 (T, 3, 4) ndarray
        Projection matrices ``K [R | t]`` of each view and trial.
    points_px : list of 2 (M, 2) or (T, M, 2) ndarray
        The observations in each view, shared or per trial.

    Returns
    -------
    X_mm : (T, M, 3) ndarray
        Non-finite where the system is degenerate.
    """
    if len(P) != 2 or len(points_px) != 2:
        raise ValueError("the batched triangulation takes two views, one observation set each")
    Ps = [_f64(p) for p in P]
    obs = [_f64(x) for x in points_px]
    T, M = Ps[0].shape[0], obs[0].shape[-2]
    out = np.empty((T, M, 3))
    _kernel.triangulate(T, M, obs[0].ndim == 3, obs[1].ndim == 3, Ps[0], Ps[1], obs[0], obs[1], out)
    return out


def kabsch_batch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transforms (no scaling, no reflection) mapping each trial's ``source`` onto ``target``.

    The batched :func:`carmcheck.geometry.projection.kabsch`: ``R`` is the polar factor of ``H^T``
    (with ``H = sum (p - p_bar)(q - q_bar)^T``) by Newton's iteration with determinant scaling;
    where ``det H <= 0`` (a reflection would fit better) or the iteration does not settle, the
    best proper rotation by Horn's quaternion method.

    Parameters
    ----------
    source : (T, M, 3) ndarray
    target : (M, 3) or (T, M, 3) ndarray

    Returns
    -------
    R : (T, 3, 3) ndarray
        Proper rotations.
    t : (T, 3) ndarray
    """
    S = np.asarray(source, float)
    Q = np.broadcast_to(np.asarray(target, float), S.shape)
    T = S.shape[0]
    p0, q0 = S.mean(axis=1), Q.mean(axis=1)
    H = _f64(np.einsum("tmi,tmj->tij", S - p0[:, None], Q - q0[:, None]))
    R = np.empty((T, 3, 3))
    _kernel.kabsch_rotation(T, H, R)
    return R, q0 - np.einsum("tij,tj->ti", R, p0)


# --------------------------------------------------------------------------------------------
# one level of the study


def _screen_collinear_2d(obs: np.ndarray) -> np.ndarray:
    """(T,) True where the (T, N, 2) point sets may be collinear (see :data:`_COLLINEAR_SCREEN`)."""
    c = obs - obs.mean(axis=1, keepdims=True)
    sxx = np.sum(c[..., 0] ** 2, axis=1)
    syy = np.sum(c[..., 1] ** 2, axis=1)
    sxy = np.sum(c[..., 0] * c[..., 1], axis=1)
    half_tr = 0.5 * (sxx + syy)
    disc = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy * sxy, 0.0))
    l0 = half_tr + disc
    l1 = np.maximum(half_tr - disc, 0.0)
    with np.errstate(invalid="ignore"):
        return ~(np.sqrt(l0) > 1e-12) | ~(np.sqrt(l1) >= _COLLINEAR_SCREEN * np.sqrt(l0))


def _view_intrinsics(K: np.ndarray, u: np.ndarray, focal_px: np.ndarray, pp_px: np.ndarray):
    """Per-trial (f, cx, cy) of one view, (T,) each, as :func:`trials.perturbed_intrinsics`."""
    if not (K[0, 0] == K[1, 1] and K[0, 1] == 0 and K[1, 0] == 0):
        raise ValueError("the batched engine needs square pixels and no skew (K[0,0] == K[1,1])")
    return (_f64(K[0, 0] + u[:, 0] * focal_px), _f64(K[0, 2] + u[:, 1] * pp_px),
            _f64(K[1, 2] + u[:, 2] * pp_px))


def run_level_batched(
    pair: PairData,
    focal_px: float,
    pp_px: float,
    draws: np.ndarray,
    *,
    noise: ObservationNoise | None = None,
    max_rms_px: float | None = None,
    max_err_px: float | None = None,
    chunk: int | None = None,
    threads: int | None = None,
    fallback: bool = True,
    max_iter: int = DEFAULT_MAX_ITER,
    step_tol: float = DEFAULT_STEP_TOL,
) -> TrialMetrics:
    """Every trial of one level with the batched engine (``run_level(..., engine="batched")``).

    Same inputs, draws, noise and outputs as the reference loop of
    :mod:`carmcheck.study.montecarlo`. Trials the batched solve cannot vouch for -- not converged,
    residual over the limits, points behind the source, or inputs the reference rejects before
    solving (non-positive focal length, collinear points, non-finite values, too few points) --
    are handed to the reference :func:`carmcheck.geometry.pnp.solve_pnp` one by one when
    ``fallback`` is true (the default), so a failure and its reason are exactly the reference's;
    with ``fallback=False`` they fail with the batched solve's reason. Fallbacks are rare: none in
    the paper's study.

    Parameters
    ----------
    pair : PairData
    focal_px, pp_px : float
        Level scales, pixels.
    draws : (T, 2, 3) ndarray
        Unit draws (:func:`carmcheck.study.montecarlo.draw_perturbations`).
    noise : ObservationNoise, optional
    max_rms_px, max_err_px : float, optional
        PnP residual limits (the reference's defaults).
    chunk : int, optional
        Trials per chunk (default: up to 2048, at least one chunk per thread).
    threads : int, optional
        Threads the chunks run on (default :func:`engine_threads`). Neither changes a result.
    fallback : bool
        Re-solve the trials the batch flags with the reference PnP.
    max_iter, step_tol : see :func:`solve_pnp_batch`.

    Returns
    -------
    TrialMetrics
    """
    return run_levels_batched(
        pair, [(focal_px, pp_px)], draws, noise=noise, max_rms_px=max_rms_px,
        max_err_px=max_err_px, chunk=chunk, threads=threads, fallback=fallback,
        max_iter=max_iter, step_tol=step_tol,
    )[0]


def run_levels_batched(
    pair: PairData,
    levels: Sequence[tuple[float, float]],
    draws: np.ndarray,
    *,
    noise: ObservationNoise | None = None,
    max_rms_px: float | None = None,
    max_err_px: float | None = None,
    chunk: int | None = None,
    threads: int | None = None,
    fallback: bool = True,
    max_iter: int = DEFAULT_MAX_ITER,
    step_tol: float = DEFAULT_STEP_TOL,
) -> list[TrialMetrics]:
    """:func:`run_level_batched` for several levels sharing the draws, in one batch.

    The trials of all levels go through the engine together, in chunks of ``chunk`` trials
    whatever level they belong to. Each level's result is exactly what
    :func:`run_level_batched` gives for it alone.

    Parameters
    ----------
    pair : PairData
    levels : sequence of (focal_px, pp_px)
        Level scales, pixels (each >= 0).
    draws : (T, 2, 3) ndarray
        Unit draws shared by every level.
    noise : ObservationNoise, optional
        Per-trial observation noise, shared by every level (trial ``i`` of every level has the
        same detections).
    max_rms_px, max_err_px, chunk, threads, fallback, max_iter, step_tol
        See :func:`run_level_batched`.

    Returns
    -------
    list of TrialMetrics
        One per level, in order.
    """
    draws = np.asarray(draws, dtype=float)
    T = draws.shape[0]
    L = len(levels)
    if L == 0:
        return []
    fp = np.array([float(f) for f, _ in levels])
    cp = np.array([float(c) for _, c in levels])
    # trial k of the flat batch is trial k % T of level k // T
    engine = _Engine(pair, noise=noise, max_rms_px=max_rms_px, max_err_px=max_err_px,
                     fallback=fallback, max_iter=max_iter, step_tol=step_tol, n=T * L)
    rmse, e_ap, e_lat, failed, reasons = engine.run(
        draws, np.tile(np.arange(T), L), np.repeat(fp, T), np.repeat(cp, T),
        chunk=chunk, threads=threads,
    )
    return [
        TrialMetrics(
            rmse[i * T:(i + 1) * T], e_ap[i * T:(i + 1) * T], e_lat[i * T:(i + 1) * T],
            failed[i * T:(i + 1) * T], tuple(reasons[i * T:(i + 1) * T]),
        )
        for i in range(L)
    ]


#: why a reconstruction could not be scored (codes of the kernel's score), the reference's words
_SCORE_REASONS = {1: "triangulation gave non-finite points", 2: "triangulated points lie behind a source"}
VIEWS = ("AP", "LAT")


class _Engine:
    """One pair's engine: what every chunk shares (starts, checks, registration), and the chunks."""

    def __init__(self, pair: PairData, *, noise, max_rms_px, max_err_px, fallback, max_iter,
                 step_tol, n: int) -> None:
        from carmcheck.geometry.pnp import DEFAULT_MAX_ERR_PX, DEFAULT_MAX_RMS_PX, MIN_POINTS, _collinear

        self.pair, self.noise, self.fallback = pair, noise, fallback
        self.max_iter, self.step_tol = int(max_iter), float(step_tol)
        self.max_rms_px = DEFAULT_MAX_RMS_PX if max_rms_px is None else float(max_rms_px)
        self.max_err_px = DEFAULT_MAX_ERR_PX if max_err_px is None else float(max_err_px)
        self.views = (pair.ap, pair.lat)
        self.X = [_f64(v.X_mm) for v in self.views]
        self.starts = [_shared_start(X, v.R0, v.t0, n) for X, v in zip(self.X, self.views)]
        # per view, once: what the reference rejects for every trial alike
        self.static_bad = [
            X.shape[0] < MIN_POINTS
            or not (np.all(np.isfinite(X)) and np.all(np.isfinite(v.K)))
            or bool(_collinear(X))
            for X, v in zip(self.X, self.views)
        ]
        # without noise the 2D point sets are the same in every trial: screen them once
        self.static_collinear = [bool(_screen_collinear_2d(v.points_px[None])[0]) for v in self.views]
        # scoring: the rigid fit onto the evaluation points, or onto the registration BBs
        # triangulated after them (held-out targets)
        M = pair.eval_X_mm.shape[0]
        self.X_true = _f64(pair.eval_X_mm)
        target = pair.reg_X_mm if pair.registration == "fit" else pair.eval_X_mm
        q0 = target.mean(axis=0)
        self.q0, self.Qc = _f64(q0), _f64(target - q0)
        self.k0 = M if pair.registration == "fit" else 0
        self.nk = target.shape[0]

    def run(self, draws, trial, focal, pp, *, chunk: int | None, threads: int | None):
        """Every row k of the flat batch: draw ``trial[k]`` at scales ``focal[k], pp[k]``."""
        n_all = trial.shape[0]
        threads = engine_threads() if threads is None else max(1, int(threads))
        if chunk is None:
            chunk = max(64, min(_CHUNK_TRIALS, -(-n_all // threads)))
        bounds = [(lo, min(n_all, lo + int(chunk))) for lo in range(0, n_all, int(chunk))]

        def one(b: tuple[int, int]):
            return self._chunk(draws, trial, focal, pp, *b)

        if threads > 1 and len(bounds) > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(min(threads, len(bounds))) as pool:
                parts = list(pool.map(one, bounds))
        else:
            parts = [one(b) for b in bounds]
        rmse = np.concatenate([p[0] for p in parts])
        e_ap = np.concatenate([p[1] for p in parts])
        e_lat = np.concatenate([p[2] for p in parts])
        failed = np.zeros(n_all, dtype=bool)
        reasons: list[str | None] = [None] * n_all
        for (lo, _), p in zip(bounds, parts):
            for i, why in p[3].items():
                failed[lo + i] = True
                reasons[lo + i] = why
        rmse[failed] = e_ap[failed] = e_lat[failed] = np.nan
        return rmse, e_ap, e_lat, failed, reasons

    def _fit_obs(self, v: int, rows: np.ndarray) -> np.ndarray:
        obs = self.views[v].points_px
        if self.noise is not None:
            obs = obs + (self.noise.fit_ap_px if v == 0 else self.noise.fit_lat_px)[rows]
        return _f64(obs)

    def _chunk(self, draws, trial, focal, pp, lo: int, hi: int):
        """Rows ``lo:hi``: (rmse, reproj AP, reproj LAT, {row in chunk: failure reason})."""
        n = hi - lo
        rows = trial[lo:hi]
        u_all = draws[rows]
        fail: dict[int, str] = {}
        intr, poses, fit_obs = [], [], []
        for v, (name, view) in enumerate(zip(VIEWS, self.views)):
            f, cx, cy = _view_intrinsics(view.K, u_all[:, v], focal[lo:hi], pp[lo:hi])
            obs = self._fit_obs(v, rows)
            fit_obs.append(obs)
            pre = np.full(n, self.static_bad[v]) | ~(f > 0) | ~np.isfinite(f)
            pre |= ~np.isfinite(cx) | ~np.isfinite(cy)
            if obs.ndim == 3:
                pre |= ~np.all(np.isfinite(obs.reshape(n, -1)), axis=1) | _screen_collinear_2d(obs)
            else:
                pre |= self.static_collinear[v]
            out = _pnp_kernel(self.X[v], obs, np.where(pre, 1.0, f), cx, cy,
                              self.starts[v].rows(lo, hi), self.max_iter, self.step_tol)
            pose = _pose_batch(*out, N=self.X[v].shape[0], max_iter=self.max_iter,
                               max_rms_px=self.max_rms_px, max_err_px=self.max_err_px)
            R, t = pose.R, pose.t
            for i in np.flatnonzero(pre | ~pose.ok):
                if i in fail:
                    continue  # the AP view already failed this trial
                if self.fallback:
                    from carmcheck.geometry.pnp import solve_pnp

                    K = perturbed_intrinsics(view.K, u_all[i, v], focal[lo + i], pp[lo + i])
                    res = solve_pnp(
                        K, view.X_mm, obs if obs.ndim == 2 else obs[i], R0=view.R0, t0=view.t0,
                        max_rms_px=self.max_rms_px, max_err_px=self.max_err_px,
                    )
                    if res.ok:
                        R[i], t[i] = res.R, res.t
                        continue
                    fail[int(i)] = f"{name} PnP: {res.reason}"
                else:
                    why = pose.reasons[i] if not pre[i] else "the input is rejected by the PnP checks"
                    fail[int(i)] = f"{name} PnP: {why}"
            intr.append((f, cx, cy))
            poses.append((R, t))

        rmse = np.full(n, np.nan)
        e_ap = np.full(n, np.nan)
        e_lat = np.full(n, np.nan)
        gi = np.array([k for k in range(n) if k not in fail], dtype=np.intp)
        if gi.size:
            sub = (lambda a: a) if gi.size == n else (lambda a: _f64(a[gi]))
            r, ra, rl, why = self._score(
                [self._eval_obs(v, rows, gi, fit_obs[v]) for v in range(2)],
                [tuple(sub(a) for a in intr[v]) for v in range(2)],
                [tuple(sub(a) for a in poses[v]) for v in range(2)],
            )
            rmse[gi], e_ap[gi], e_lat[gi] = r, ra, rl
            for k in np.flatnonzero(why):
                fail[int(gi[k])] = _SCORE_REASONS[int(why[k])]
        return rmse, e_ap, e_lat, fail

    def _eval_obs(self, v: int, rows: np.ndarray, gi: np.ndarray, fit_obs: np.ndarray) -> np.ndarray:
        """Observations of the points to triangulate in view ``v``: the evaluation points, then
        (registration on the fit BBs) the registration BBs, whose observations are the trial's
        fit detections; (M_all, 2) shared or (G, M_all, 2) for the trials ``gi``."""
        pair = self.pair
        ev = pair.eval_ap_px if v == 0 else pair.eval_lat_px
        if self.noise is not None:
            ev = ev + (self.noise.eval_ap_px if v == 0 else self.noise.eval_lat_px)[rows[gi]]
        if pair.registration != "fit":
            return _f64(ev)
        idx = pair.reg_index[v]
        reg = fit_obs[..., idx, :] if fit_obs.ndim == 2 else fit_obs[gi][:, idx, :]
        if ev.ndim != reg.ndim:  # one per trial, the other shared: both per trial
            ev = np.broadcast_to(ev, (gi.size, *ev.shape[-2:]))
            reg = np.broadcast_to(reg, (gi.size, *reg.shape[-2:]))
        return _f64(np.concatenate([ev, reg], axis=-2))

    def _score(self, obs, intr, poses):
        T = intr[0][0].shape[0]
        M = self.X_true.shape[0]
        rmse, ra, rl = np.empty(T), np.empty(T), np.empty(T)
        why = np.empty(T, dtype=np.int64)
        (fa, cxa, cya), (fl, cxl, cyl) = intr
        (Ra, ta), (Rl, tl) = poses
        _kernel.score(
            T, obs[0].shape[-2], M, self.k0, self.nk, obs[0].ndim == 3, obs[1].ndim == 3,
            obs[0], obs[1], fa, cxa, cya, _f64(Ra), _f64(ta), fl, cxl, cyl, _f64(Rl), _f64(tl),
            self.X_true, self.Qc, self.q0, rmse, ra, rl, why,
        )
        return rmse, ra, rl, why
