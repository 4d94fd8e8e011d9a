"""The batched Monte Carlo engine: every trial of a level at once, in numpy.

The reference engine (:mod:`carmcheck.study.montecarlo`, ``engine="opencv"``) runs one OpenCV PnP per
view and trial. This module computes the same quantities for a batch of trials with array
operations over trials ``T`` and points ``N``:

* :func:`project_batch` -- pinhole projection with per-trial intrinsics and poses;
* :func:`solve_pnp_batch` -- the pose of one view for every trial: Levenberg-Marquardt on the
  reprojection error (the objective of OpenCV's ``solvePnPRefineLM``) over the 6-dof pose, with
  analytic Jacobians, per-trial damping and a per-trial convergence test, started from the
  baseline pose (the solution moves continuously with K);
* :func:`triangulate_batch` -- the DLT of :func:`carmcheck.geometry.projection.triangulate` (unit-norm rows,
  smallest right singular vector), in closed form for all trials and points;
* :func:`kabsch_batch` -- rigid alignment without scaling or reflection (polar decomposition by
  Newton's iteration; SVD with the reflection guard where that is not safe);
* :func:`rmse_batch`, :func:`reprojection_batch` -- the scores; with
  ``PairData.registration == "fit"`` (held-out targets) the registration BBs are triangulated
  after the targets and the rigid fit is estimated on them alone, then applied to the targets;
* :func:`run_level_batched`, :func:`run_levels_batched` -- one level (or several sharing the
  draws, in one batch) of the tolerance study, returning the reference engine's
  :class:`~carmcheck.study.montecarlo.TrialMetrics`; trials the batch cannot vouch for are re-solved by
  the reference PnP, so failures and their reasons are the reference's.

Why the solve is cheap: with the camera-frame update ``R <- exp([dw]x) R``,
``t <- exp([dw]x) t + d * dtau`` (``d`` the mean depth at the start) and normalised image
coordinates ``a = x/z``, ``b = y/z``, a point's Jacobian depends on ``(a, b, d/z)`` only (the
image Jacobian of visual servoing), so the 6x6 normal equations are 17 sums of short polynomials
over the points. With a trial's fixed focal length ``f`` the pixel error ``f (a - m)`` has the
same minimiser as the normalised error ``a - m``, whose targets ``m = (u - c) / f`` carry the
trial's perturbed intrinsics. When every trial starts from the same baseline pose, the first
Gauss-Newton step shares its Jacobian (one 6 x 2N matrix for all trials).

Layout and reproducibility: inside the engine per-point arrays are point-major, (N, T), so a
trial's parameters broadcast along the long contiguous axis. Sums over points are added row by
row in point order (:func:`_sum_points`), products are written out rather than left to BLAS, settled
trials and points are frozen and no batch is ever a single trial: a trial's result is then the
same bits whatever batch, chunk or process it runs in, which is what makes ``--jobs N`` return
exactly what ``--jobs 1`` returns.

Everything is float64. :func:`run_level_batched` processes trials in chunks to bound memory.
Speed: the work is thousands of elementwise passes over (points x trials) arrays, so what counts
is fewer passes and no page faults per temporary (:func:`_tune_allocator`); the 6x6 solves are a
hand-written batched LDL^T, the shared first step is perspective-corrected (fewer iterations).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np


if TYPE_CHECKING:  # pragma: no cover
    from carmcheck.study.montecarlo import ObservationNoise, PairData, TrialMetrics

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
    "DEFAULT_MAX_ITER",
    "DEFAULT_STEP_TOL",
]

#: Levenberg-Marquardt iterations after the shared first step (the paper's worst level needs ~4)
DEFAULT_MAX_ITER = 30
#: convergence: the scaled pose step (radians, and translation over depth) falls below this
DEFAULT_STEP_TOL = 1e-9
#: Marquardt damping (relative to diag(J^T J)): start, floor, and the ceiling past which a trial
#: counts as stalled; small steps count as convergence only while the damping is below _MU_GN
_MU0, _MU_MIN, _MU_MAX, _MU_GN = 1e-6, 1e-15, 1e8, 1e-2
#: rounding allowance when comparing a trial's cost before and after a step (normalised units)
_COST_RTOL, _COST_ATOL = 1e-10, 1e-28
#: triangulation: fixed-point updates until a point moves less than this (mm). They contract by
#: ~lambda |C^-1| per step (tiny when the rays nearly meet: 3-4 steps), and at 1e-8 mm the point
#: kept is ~1e-12 mm from the SVD answer of geometry.triangulate (1e-6 mm left ~2e-10 mm)
_TRI_MAX_ITER, _TRI_TOL_MM = 12, 1e-8
#: steps every point takes before the test (all settle at the third in the paper's study)
_TRI_MIN_ITER = 3
#: trials x points per chunk, so the working arrays stay in cache
_CHUNK_POINTS = 64_000
#: a 2D point set counts as possibly collinear below this singular-value ratio; the reference's
#: own test (carmcheck.geometry.pnp, 1e-3) then decides, so this only has to be the looser of the two
_COLLINEAR_SCREEN = 2e-3


# --------------------------------------------------------------------------------------------
# helpers

#: glibc mallopt parameters (malloc.h) and the values the engine sets (bytes)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MALLOC_TUNING = ((_M_MMAP_THRESHOLD, 32 << 20), (_M_TRIM_THRESHOLD, 128 << 20), (_M_TOP_PAD, 64 << 20))
_allocator_tuned = False


def _tune_allocator() -> None:
    """Keep freed numpy temporaries in the heap instead of handing them back to the kernel.

    The engine makes thousands of short-lived arrays of ~100 kB - 1 MB per batch. With glibc's
    defaults each one above 128 kB is a fresh ``mmap`` (or the heap top is trimmed after it is
    freed and grown again), so every temporary pays page faults and zeroing: measured here, the
    elementwise arithmetic ran ~5x slower per element at 500 trials x 32 points than at 250.
    Raising the mmap and trim thresholds (once per process, best effort, glibc only) removes that;
    the arithmetic -- and so every result bit -- is unchanged. The process keeps up to ~64 MB of
    freed heap for reuse.
    """
    global _allocator_tuned
    if _allocator_tuned:
        return
    _allocator_tuned = True
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt): nothing to tune
        return
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    for param, value in _MALLOC_TUNING:
        mallopt(param, value)



def _as_batch(a: np.ndarray, T: int, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` of shape ``shape`` or ``(T, *shape)`` as ``(T, *shape)`` float64 (broadcast view)."""
    a = np.asarray(a, dtype=float)
    if a.shape == shape:
        return np.broadcast_to(a, (T, *shape))
    if a.shape != (T, *shape):
        raise ValueError(f"expected shape {shape} or {(T, *shape)}, got {a.shape}")
    return a


def _camera_points(R: np.ndarray, t: np.ndarray, XT: np.ndarray) -> np.ndarray:
    """``R @ X + t`` for every trial, (T, 3, N), from R (T, 3, 3), t (T, 3) and XT (3, N).

    Written out elementwise rather than as one matrix product: faster for an inner dimension of
    3, and every trial's numbers are then computed the same way wherever it sits in the batch
    (a BLAS kernel may round a row differently at a tile edge), so results do not depend on how
    trials are batched, chunked or spread over processes.
    """
    T, N = R.shape[0], XT.shape[1]
    P = np.empty((T, 3, N))
    for i in range(3):
        p = P[:, i]
        np.multiply(R[:, i, 0, None], XT[0], out=p)
        p += R[:, i, 1, None] * XT[1]
        p += R[:, i, 2, None] * XT[2]
        p += t[:, i, None]
    return P


def _sum_points(x: np.ndarray) -> np.ndarray:
    """Sum of (N, T) over the points, (T,), in an order fixed by N alone.

    numpy reduces the outer axis of a C-contiguous (N, T) array with T >= 2 row by row,
    ``((x0 + x1) + x2) + ...``, each trial in its own lane: a trial's sum is the same arithmetic
    whatever batch it is in (checked bit for bit by the tests). Along a contiguous axis numpy
    sums pairwise in blocks chosen from the length, so a lone column (T == 1) is added up row by
    row here explicitly.
    """
    if x.ndim != 2 or x.shape[1] < 2:
        acc = x[0].copy()
        for i in range(1, x.shape[0]):
            acc += x[i]
        return acc
    return np.add.reduce(np.ascontiguousarray(x), axis=0)


def _camera_points_pm(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``R @ X + t`` point-major: (3, N, T) from R (T, 3, 3), t (T, 3) and X (N, 3).

    The engine keeps per-point arrays as (points, trials): a trial's parameter then broadcasts
    along the long contiguous axis, and sums over points are additions of whole rows, done in
    the same order for every trial (no BLAS, so a trial's bits do not depend on its batch).
    """
    T, N = R.shape[0], X.shape[0]
    Rc = np.ascontiguousarray(R.reshape(T, 9).T)
    tc = np.ascontiguousarray(t.T)
    P = np.empty((3, N, T))
    tmp = np.empty((N, T))
    for i in range(3):
        p = P[i]
        np.multiply(X[:, 0, None], Rc[3 * i], out=p)
        np.multiply(X[:, 1, None], Rc[3 * i + 1], out=tmp)
        p += tmp
        np.multiply(X[:, 2, None], Rc[3 * i + 2], out=tmp)
        p += tmp
        p += tc[i]
    return P


def _camera_points_any(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """:func:`_camera_points` for X (N, 3) shared or (T, N, 3) per trial."""
    if X.ndim == 2:
        return _camera_points(R, t, np.ascontiguousarray(X.T))
    P = np.empty((X.shape[0], 3, X.shape[1]))
    for i in range(3):
        P[:, i] = R[:, i, 0, None] * X[:, :, 0] + R[:, i, 1, None] * X[:, :, 1]
        P[:, i] += R[:, i, 2, None] * X[:, :, 2]
        P[:, i] += t[:, i, None]
    return P


def _twice(a, batch_ndim: int):
    """A one-trial batch doubled along the trial axis; shared (unbatched) arrays unchanged."""
    a = np.asarray(a, dtype=float)
    if a.ndim < batch_ndim:
        return a
    return np.concatenate([a, a], axis=0)


# --------------------------------------------------------------------------------------------
# projection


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
    P = _camera_points_any(
        np.ascontiguousarray(_as_batch(R, T, (3, 3))), _as_batch(t, T, (3,)), np.asarray(X_mm, float)
    )
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.stack(
            [f[:, None] * (P[:, 0] / z) + cx[:, None], f[:, None] * (P[:, 1] / z) + cy[:, None]],
            axis=-1,
        )
    out[~(z > 0)] = np.nan
    return out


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
        Converged and passed the checks of :func:`carmcheck.geometry.pnp.solve_pnp` (finite pose, every
        point in front of the source, RMS and largest residual within the limits).
    reasons : tuple of (str or None), length T
        Why a trial is not ``ok``, in :func:`carmcheck.geometry.pnp.solve_pnp`'s words where it has them.
    """

    R: np.ndarray
    t: np.ndarray
    rms_px: np.ndarray
    max_px: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    ok: np.ndarray
    reasons: tuple[str | None, ...]


class _Batch:
    """The Levenberg-Marquardt state of a set of trials.

    Per-trial arrays have the trials first; per-point arrays are point-major, (N, T).
    """

    trial_fields = ("R", "t", "depth", "cost", "damp", "prev", "H", "converged", "its")
    point_fields = ("mu_t", "mv_t", "a", "b", "w", "eu", "ev")

    def __init__(self, **kw: np.ndarray) -> None:
        self.__dict__.update(kw)

    def evaluate(self, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> dict[str, np.ndarray]:
        """Normalised coordinates, residuals and cost of poses ``(R, t)`` for these trials."""
        P = _camera_points_pm(R, t, X)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # in place in P: a, b and w are its three planes (fewer fresh temporaries)
            inv = np.divide(1.0, P[2], out=P[2])
            a = np.multiply(P[0], inv, out=P[0])
            b = np.multiply(P[1], inv, out=P[1])
            inv *= self.depth
            eu = a - self.mu_t
            ev = b - self.mv_t
            e2 = eu * eu
            e2 += ev * ev
            cost = _sum_points(e2)
        # points behind the source are not tested here: a step through z = 0 has a huge cost
        # and is rejected; the final check of solve_pnp_batch catches anything left
        cost[~np.isfinite(cost)] = np.inf
        return {"R": R, "t": t, "a": a, "b": b, "w": inv, "eu": eu, "ev": ev, "cost": cost}

    def evaluate_shared(self, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`evaluate` when every trial has the same pose (and so the same depth).

        The camera-frame points are computed for two trials and copied to the rest: the same
        operations on the same numbers, so the same bits as :meth:`evaluate` for every trial.
        """
        T = R.shape[0]
        P = _camera_points_pm(R[:2], t[:2], X)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / P[2]
            a2 = P[0] * inv
            b2 = P[1] * inv
            inv *= self.depth[:2]
            shape = (a2.shape[0], T)
            a = np.ascontiguousarray(np.broadcast_to(a2[:, :1], shape))
            b = np.ascontiguousarray(np.broadcast_to(b2[:, :1], shape))
            w = np.ascontiguousarray(np.broadcast_to(inv[:, :1], shape))
            eu = a - self.mu_t
            ev = b - self.mv_t
            e2 = eu * eu
            e2 += ev * ev
            cost = _sum_points(e2)
        cost[~np.isfinite(cost)] = np.inf
        return {"R": R, "t": t, "a": a, "b": b, "w": w, "eu": eu, "ev": ev, "cost": cost}

    def accept(self, cand: dict[str, np.ndarray], better: np.ndarray) -> None:
        """Take ``cand``'s values for the trials ``better``."""
        if better.all():
            for k, v in cand.items():
                setattr(self, k, v)
        elif better.any():
            for k, v in cand.items():
                dst = getattr(self, k)
                if k in self.point_fields:
                    np.copyto(dst, v, where=better)  # (N, T): the mask broadcasts over points
                elif dst.ndim == 1:
                    np.copyto(dst, v, where=better)
                else:
                    dst[better] = v[better]

    def take(self, idx: np.ndarray) -> _Batch:
        kw = {k: getattr(self, k)[idx] for k in self.trial_fields}
        kw.update({k: getattr(self, k)[:, idx] for k in self.point_fields})
        return _Batch(**kw)

    def put(self, idx: np.ndarray, other: _Batch) -> None:
        for k in self.trial_fields:
            getattr(self, k)[idx] = getattr(other, k)
        for k in self.point_fields:
            getattr(self, k)[:, idx] = getattr(other, k)


#: packed upper triangle of a symmetric 6x6 matrix, row by row: _PACK[i][j] is the column index
_PACK = [[0] * 6 for _ in range(6)]
for _i, _j in ((i, j) for i in range(6) for j in range(i, 6)):
    _PACK[_i][_j] = _PACK[_j][_i] = sum(6 - k for k in range(_i)) + (_j - _i)
del _i, _j
#: J^T J entries as (row, col, sum index, sign) of the sums built in _normal_equations;
#: the entries (2, 5) and (3, 4) are zero
_H_ENTRIES = (
    (0, 0, 0, 1), (1, 1, 1, 1), (0, 1, 2, -1), (0, 2, 3, -1), (1, 2, 4, -1), (2, 2, 5, 1),
    (0, 3, 6, -1), (1, 4, 6, 1), (0, 4, 7, -1), (1, 3, 8, 1), (0, 5, 9, 1), (1, 5, 10, -1),
    (2, 3, 11, -1), (2, 4, 12, 1), (3, 3, 13, 1), (4, 4, 13, 1), (3, 5, 14, -1),
    (4, 5, 15, -1), (5, 5, 16, 1),
)


def _normal_equations(
    a: np.ndarray, b: np.ndarray, w: np.ndarray, eu: np.ndarray, ev: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``J^T J`` packed (T, 21) and ``J^T e`` (T, 6) from (N, T) per-point arrays.

    Columns of J: rotation (3, radians), translation over depth (3). Per point, with
    ``c1 = 1 + a^2``, ``c2 = 1 + b^2``, ``w = d / z``:
    ``J_u = [-ab, c1, -b, w, 0, -aw]``, ``J_v = [-c2, ab, a, 0, w, -bw]``. ``J^T J`` has 17
    distinct sums of short polynomials over the points, ``J^T e`` 6; each term is formed in one
    scratch array (kept in cache) and summed over the points at once.
    """
    T = a.shape[1]
    S = np.empty((17, T))
    tmp = np.empty_like(a)

    def put(k: int, x: np.ndarray) -> None:
        S[k] = _sum_points(x)

    ab = a * b
    c1 = a * a
    c2 = b * b
    s = c1 + c2
    put(5, s)
    c1 += 1.0
    c2 += 1.0
    abab = ab * ab
    np.multiply(c2, c2, out=tmp)
    tmp += abab
    put(0, tmp)
    np.multiply(c1, c1, out=tmp)
    tmp += abab
    put(1, tmp)
    np.add(c1, c2, out=tmp)
    tmp *= ab
    put(2, tmp)
    put(3, a)
    put(4, b)
    np.multiply(ab, w, out=tmp)
    put(6, tmp)
    np.multiply(c2, w, out=tmp)
    put(7, tmp)
    np.multiply(c1, w, out=tmp)
    put(8, tmp)
    bw = b * w
    aw = a * w
    put(11, bw)
    put(12, aw)
    s += 1.0
    np.multiply(bw, s, out=tmp)
    put(9, tmp)
    np.multiply(aw, s, out=tmp)
    put(10, tmp)
    np.multiply(w, w, out=tmp)
    put(13, tmp)
    np.multiply(aw, w, out=tmp)
    put(14, tmp)
    np.multiply(bw, w, out=tmp)
    put(15, tmp)
    np.multiply(aw, aw, out=tmp)  # s w^2 = (aw)^2 + (bw)^2
    np.multiply(bw, bw, out=abab)
    tmp += abab
    put(16, tmp)
    Hp = np.zeros((T, 21))
    for i, j, k, sign in _H_ENTRIES:
        Hp[:, _PACK[i][j]] = S[k] if sign > 0 else -S[k]
    return Hp, _gradient(a, b, w, eu, ev, ab=ab, c1=c1, c2=c2, aw=aw, bw=bw)


def _gradient(a, b, w, eu, ev, *, ab=None, c1=None, c2=None, aw=None, bw=None) -> np.ndarray:
    """``J^T e`` (T, 6) from (N, T) per-point arrays (see :func:`_normal_equations`).

    The products ``ab``, ``c1 = 1 + a^2``, ``c2 = 1 + b^2``, ``aw``, ``bw`` may be passed in
    (computed by the same operations, so the result is the same bits either way: a trial's
    gradient must not depend on whether its batch also needed ``J^T J``).
    """
    if ab is None:
        ab = a * b
        c1 = a * a
        c1 += 1.0
        c2 = b * b
        c2 += 1.0
        aw = a * w
        bw = b * w
    S = np.empty((6, a.shape[1]))
    tmp = np.empty_like(a)
    t2 = np.empty_like(a)
    np.multiply(ab, eu, out=tmp)
    np.multiply(c2, ev, out=t2)
    tmp += t2
    S[0] = _sum_points(tmp)
    np.multiply(c1, eu, out=tmp)
    np.multiply(ab, ev, out=t2)
    tmp += t2
    S[1] = _sum_points(tmp)
    np.multiply(a, ev, out=tmp)
    np.multiply(b, eu, out=t2)
    tmp -= t2
    S[2] = _sum_points(tmp)
    np.multiply(w, eu, out=tmp)
    S[3] = _sum_points(tmp)
    np.multiply(w, ev, out=tmp)
    S[4] = _sum_points(tmp)
    np.multiply(aw, eu, out=tmp)
    np.multiply(bw, ev, out=t2)
    tmp += t2
    S[5] = _sum_points(tmp)
    return _gradient_from_sums(S)


def _gradient_from_sums(S: np.ndarray) -> np.ndarray:
    """``J^T e`` (T, 6) from its six sums (6, T) (see :func:`_normal_equations`)."""
    return np.stack([-S[0], S[1], S[2], S[3], S[4], -S[5]], axis=1)


def _jacobian_rows(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The (2N, 6) Jacobian of one pose (u rows, then v rows); see :func:`_normal_equations`."""
    z = np.zeros_like(a)
    Ju = np.stack([-a * b, 1 + a * a, -b, w, z, -a * w], axis=1)
    Jv = np.stack([-(1 + b * b), a * b, a, z, w, -b * w], axis=1)
    return np.concatenate([Ju, Jv], axis=0)


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrices ``exp([w]x)`` of (T, 3) axis-angle vectors (Rodrigues' formula).

    ``cos(th) I + sin(th)/th [w]x + (1 - cos(th))/th^2 w w^T``, with the series of both
    coefficients below 1e-4 rad (where the closed forms lose digits).
    """
    th2 = np.einsum("ti,ti->t", w, w)
    th = np.sqrt(th2)
    small = th < 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        A = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
        B = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / th2)
    c = np.where(small, 1.0 - th2 / 2.0 + th2 * th2 / 24.0, np.cos(th))
    x, y, z = w[:, 0], w[:, 1], w[:, 2]
    E = np.empty((w.shape[0], 3, 3))
    Bx, By = B * x, B * y
    E[:, 0, 0] = c + Bx * x
    E[:, 1, 1] = c + By * y
    E[:, 2, 2] = c + B * z * z
    Bxy, Bxz, Byz = Bx * y, Bx * z, By * z
    Ax, Ay, Az = A * x, A * y, A * z
    E[:, 0, 1] = Bxy - Az
    E[:, 1, 0] = Bxy + Az
    E[:, 0, 2] = Bxz + Ay
    E[:, 2, 0] = Bxz - Ay
    E[:, 1, 2] = Byz - Ax
    E[:, 2, 1] = Byz + Ax
    return E


def _apply_step(
    R: np.ndarray, t: np.ndarray, step: np.ndarray, depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``R <- exp([dw]x) R``, ``t <- exp([dw]x) t + depth * dtau`` for every trial."""
    E = _exp_so3(step[:, :3])
    R_new = E @ R
    t_new = np.einsum("tij,tj->ti", E, t)
    t_new += depth[:, None] * step[:, 3:]
    return R_new, t_new


#: index map from the packed upper triangle (21) to the full row-major 6x6 (36)
_UNPACK = np.array([_PACK[i][j] for i in range(6) for j in range(6)])


def _solve_damped(Hp: np.ndarray, g: np.ndarray, damp: np.ndarray) -> np.ndarray:
    """``-(H + damp diag(H))^-1 g`` per trial from the packed ``H`` (T, 21).

    A hand-written LDL^T (Cholesky without square roots) on the 21 packed entries as (T,) rows:
    about 130 elementwise operations on short contiguous arrays instead of a LAPACK call per
    trial (4x less time), and each trial's arithmetic is the same wherever it sits in the batch.
    ``H`` is a Gauss-Newton matrix ``J^T J`` (positive semi-definite), damped, so no pivoting
    is needed. A non-finite system, or one with a pivot that is not positive (singular), gives a
    NaN step; the caller rejects NaN steps and raises the damping.
    """
    T = Hp.shape[0]
    a = np.ascontiguousarray(Hp.T)  # (21, T)
    gc = np.ascontiguousarray(g.T)  # (6, T)
    scale = 1.0 + damp
    P = _PACK
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        d = [None] * 6
        inv_d = [None] * 6
        L = [[None] * 6 for _ in range(6)]  # L[i][k], i > k
        for j in range(6):
            # v_k = L_jk d_k, d_j = A_jj - sum_k L_jk v_k
            v = [L[j][k] * d[k] for k in range(j)]
            dj = a[P[j][j]] * scale
            for k in range(j):
                dj = dj - L[j][k] * v[k]
            d[j] = dj
            inv_d[j] = 1.0 / dj
            for i in range(j + 1, 6):
                x = a[P[i][j]]
                for k in range(j):
                    x = x - L[i][k] * v[k]
                L[i][j] = x * inv_d[j]
        z = [None] * 6
        for i in range(6):
            x = gc[i]
            for k in range(i):
                x = x - L[i][k] * z[k]
            z[i] = x
        out = np.empty((6, T))
        for i in range(5, -1, -1):
            x = z[i] * inv_d[i]
            for k in range(i + 1, 6):
                x = x - L[k][i] * out[k]
            out[i] = x
        pos = d[0] > 0
        for j in range(1, 6):
            pos &= d[j] > 0
    step = -out.T
    bad = ~(pos & np.isfinite(out).all(axis=0))
    step[bad] = np.nan
    return step


def _try_step(st: _Batch, step: np.ndarray, X: np.ndarray, step_tol: float,
              active: np.ndarray | None = None) -> None:
    """Apply ``step`` where it does not raise the cost; update damping, convergence (in place).

    ``active`` marks the trials this step is for; the others (already converged) ride along in
    the arithmetic but keep their state untouched, so a trial's result never depends on which
    other trials share its batch.
    """
    finite = np.all(np.isfinite(step), axis=1)
    step = np.where(finite[:, None], step, 0.0)
    cand = st.evaluate(*_apply_step(st.R, st.t, step, st.depth), X)
    # "not worse" up to rounding: at the minimum a short step can leave the sum unchanged or a
    # few ulps higher, and rejecting it would stall the trial at a needlessly high damping
    better = finite & (cand["cost"] <= st.cost * (1.0 + _COST_RTOL) + _COST_ATOL)
    if active is not None:
        better &= active
    st.accept(cand, better)
    size = np.sqrt(np.einsum("ti,ti->t", step, step))
    gn = finite & (st.damp <= _MU_GN)  # a Gauss-Newton-like step, not a damped crawl
    # converged: the step is below the tolerance, or it was accepted and the linear rate seen
    # over the last two steps says that what is left (size * rate / (1 - rate)) is below it
    with np.errstate(divide="ignore", invalid="ignore"):
        rate = size / st.prev
        left = size * rate / (1.0 - rate)
    done = gn & (size <= step_tol)
    done |= gn & better & np.isfinite(st.prev) & (rate < 0.5) & (left <= step_tol)
    damp = np.where(better, np.maximum(st.damp * 0.1, _MU_MIN), st.damp * 10.0)
    if active is None:
        st.converged |= done
        st.its += 1
        st.damp = damp
    else:
        st.converged |= done & active
        st.its += active
        st.damp = np.where(active, damp, st.damp)
    st.prev = np.where(better, size, st.prev)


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
    damping raised tenfold, an accepted one lowers it tenfold. A trial has
    converged when a Gauss-Newton-like step (damping <= 1e-2) is shorter than ``step_tol``, or
    when the rate at which its steps shrink says the remaining distance is. The pixels are square
    (one focal length per trial).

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

    _tune_allocator()
    max_rms_px = DEFAULT_MAX_RMS_PX if max_rms_px is None else float(max_rms_px)
    max_err_px = DEFAULT_MAX_ERR_PX if max_err_px is None else float(max_err_px)
    f = np.asarray(f_px, float).reshape(-1)
    T = f.shape[0]
    if T == 1:
        # numpy picks other loops for a batch of one (a trivial axis), which round differently;
        # solve two copies so a trial gives the same bits alone as in any batch
        two = solve_pnp_batch(
            X_mm, _twice(points_px, 3), _twice(f, 1), _twice(cx_px, 1), _twice(cy_px, 1),
            _twice(R0, 3), _twice(t0, 2), max_iter=max_iter, step_tol=step_tol,
            max_rms_px=max_rms_px, max_err_px=max_err_px,
        )
        return PoseBatch(
            two.R[:1], two.t[:1], two.rms_px[:1], two.max_px[:1], two.iterations[:1],
            two.converged[:1], two.ok[:1], two.reasons[:1],
        )
    cx = np.broadcast_to(np.asarray(cx_px, float), (T,))
    cy = np.broadcast_to(np.asarray(cy_px, float), (T,))
    X = np.ascontiguousarray(np.asarray(X_mm, float).reshape(-1, 3))
    N = X.shape[0]
    obs = np.asarray(points_px, float)
    if obs.shape == (N, 2):
        ox, oy = obs[:, 0, None], obs[:, 1, None]
    elif obs.shape == (T, N, 2):
        ox, oy = obs[:, :, 0].T, obs[:, :, 1].T
    else:
        raise ValueError(f"points_px must be (N, 2) or (T, N, 2), got {obs.shape}")
    shared_start = np.asarray(R0).ndim == 2 and np.asarray(t0).ndim == 1
    R = np.array(_as_batch(R0, T, (3, 3)))
    t = np.array(_as_batch(t0, T, (3,)))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_f = 1.0 / f
        mu_t = (ox - cx) * inv_f  # (N, T)
        mv_t = (oy - cy) * inv_f
        first = slice(0, 2) if shared_start else slice(None)
        depth = np.abs(_sum_points(_camera_points_pm(R[first], t[first], X)[2]) / N)
    depth = np.array(np.broadcast_to(depth[0], (T,))) if shared_start else depth
    depth[~(depth > 0) | ~np.isfinite(depth)] = 1.0

    st = _Batch(
        depth=depth, mu_t=mu_t, mv_t=mv_t, damp=np.full(T, _MU0), prev=np.full(T, np.inf),
        H=np.zeros((T, 21)), converged=np.zeros(T, dtype=bool),
        its=np.zeros(T, dtype=int),
    )
    for k, v in (st.evaluate_shared(R, t, X) if shared_start else st.evaluate(R, t, X)).items():
        setattr(st, k, v)

    if shared_start and np.isfinite(st.cost[0]):
        # same start for every trial: one Jacobian, the trials differ only in their residuals
        J = _jacobian_rows(st.a[:, 0], st.b[:, 0], st.w[:, 0])
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            try:  # (2N, 6): the Gauss-Newton step is -[eu | ev] @ G
                G = np.linalg.solve(J.T @ J, J.T).T
            except np.linalg.LinAlgError:
                G = np.linalg.pinv(J).T
        step = np.empty((T, 6))
        for k in range(6):  # written out, not BLAS (see _camera_points_pm)
            acc = G[:N, k, None] * st.eu
            acc += G[N:, k, None] * st.ev
            step[:, k] = -_sum_points(acc)
        # the linear model moves image points by -a dtau_z where the projection gives
        # a / (1 + dtau_z) - a: scaling the translation step by 1 / (1 - dtau_z) makes a point
        # at the mean depth land where the linear model put it. A focal-length change is mostly
        # a change of depth, so this halves the error left by the shared step
        with np.errstate(divide="ignore", invalid="ignore"):
            q = 1.0 / (1.0 - step[:, 5])
        step[:, 3:] *= q[:, None]
        damp = st.damp.copy()
        _try_step(st, step, X, step_tol)
        st.damp = damp  # the shared step is undamped: it says nothing about the damping

    for _ in range(max_iter):
        active = ~st.converged & (st.damp <= _MU_MAX)
        n_active = int(np.count_nonzero(active))
        if n_active == 0:
            break
        # a few trials left: gather them; otherwise the converged ones ride along
        idx = np.flatnonzero(active) if n_active < T // 2 else None
        if idx is not None and idx.size == 1:
            idx = np.repeat(idx, 2)  # never a batch of one (see above)
        sub = st if idx is None else st.take(idx)
        sub.H, g = _normal_equations(sub.a, sub.b, sub.w, sub.eu, sub.ev)
        step = _solve_damped(sub.H, g, sub.damp)
        _try_step(sub, step, X, step_tol, None if idx is not None else active)
        if idx is not None:
            st.put(idx, sub)

    R, t, converged = st.R, st.t, st.converged
    e2 = st.eu * st.eu + st.ev * st.ev
    with np.errstate(invalid="ignore", over="ignore"):
        rms = f * np.sqrt(_sum_points(e2) / N)
        mx = f * np.sqrt(e2.max(axis=0))
    finite_pose = np.all(np.isfinite(R.reshape(T, 9)), axis=1) & np.all(np.isfinite(t), axis=1)
    behind = np.sum(~(st.w > 0), axis=0)  # w = depth / z of the final pose, depth > 0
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
    return PoseBatch(R, t, rms, mx, st.its.copy(), converged.copy(), ok, tuple(reasons))


# --------------------------------------------------------------------------------------------
# triangulation


def triangulate_batch(P: list[np.ndarray], points_px: list[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of M points in V >= 2 views for T trials.

    The same estimator as :func:`carmcheck.geometry.projection.triangulate`: rows ``x P3 - P1`` and
    ``y P3 - P2`` of every view scaled to unit norm, homogeneous solution = the eigenvector of the
    smallest eigenvalue of ``A^T A`` (the smallest right singular vector of ``A``). With
    ``A^T A = [[C, c], [c^T, beta]]`` the eigenvector is ``(x, 1)`` with ``(C - lambda I) x = -c``;
    starting from plain inhomogeneous least squares (``lambda = 0``, which differs from the DLT's
    answer by up to ~0.5 mm when the rays do not meet), ``x <- x0 + lambda C^-1 x`` with
    ``lambda`` the Rayleigh quotient is iterated until the points stop moving (3-4 steps of one
    symmetric 3x3 product each, ``C^-1`` formed once). It converges when ``lambda`` is small
    against ``C``'s eigenvalues -- rays that nearly meet, as in every scored trial; for wildly
    inconsistent rays compare with :func:`carmcheck.geometry.projection.triangulate`.

    Parameters
    ----------
    P : list of V (T, 3, 4) ndarray
        Projection matrices ``K [R | t]`` of each view and trial.
    points_px : list of V (M, 2) or (T, M, 2) ndarray
        The observations in each view, shared or per trial.

    Returns
    -------
    X_mm : (T, M, 3) ndarray
        Non-finite where the system is degenerate.
    """
    if len(P) < 2 or len(P) != len(points_px):
        raise ValueError("triangulation needs at least two views, one observation set each")
    obs = [_obs_pm(np.asarray(x, float)) for x in points_px]
    x0, x1, x2 = _triangulate_pm([np.asarray(p, float) for p in P], obs)
    return np.stack([x0.T, x1.T, x2.T], axis=-1)


def _obs_pm(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Observations (M, 2) or (T, M, 2) as point-major columns: (M, 1) or (M, T) each."""
    if x.ndim == 2:
        return x[:, 0, None], x[:, 1, None]
    return np.ascontiguousarray(x[:, :, 0].T), np.ascontiguousarray(x[:, :, 1].T)


def _triangulate_pm(P: list[np.ndarray], obs: list[tuple[np.ndarray, np.ndarray]]):
    """:func:`triangulate_batch` on point-major arrays: the three coordinates, (M, T) each."""
    B: dict[tuple[int, int], np.ndarray] = {}
    tmp = None
    for Pv, (ox, oy) in zip(P, obs):
        T = Pv.shape[0]
        Pc = np.ascontiguousarray(Pv.reshape(T, 12).T)  # (12, T): row-major entries of P
        for x, base in ((ox, 0), (oy, 1)):
            # in place where possible: fewer fresh temporaries, the same arithmetic
            r = []
            for j in range(4):
                rj = x * Pc[8 + j]
                rj -= Pc[4 * base + j]
                r.append(rj)
            if tmp is None:
                tmp = np.empty_like(r[0])
            n2 = r[0] * r[0]
            for j in range(1, 4):
                np.multiply(r[j], r[j], out=tmp)
                n2 += tmp
            with np.errstate(divide="ignore", invalid="ignore"):
                np.sqrt(n2, out=n2)
                np.divide(1.0, n2, out=n2)
            for rj in r:
                rj *= n2
            for i in range(4):
                for j in range(i, 4):
                    if (i, j) in B:
                        np.multiply(r[i], r[j], out=tmp)
                        B[i, j] += tmp
                    else:
                        B[i, j] = r[i] * r[j]
    c00, c01, c02, c03 = B[0, 0], B[0, 1], B[0, 2], B[0, 3]
    c11, c12, c13 = B[1, 1], B[1, 2], B[1, 3]
    c22, c23, c33 = B[2, 2], B[2, 3], B[3, 3]
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        # K = C^-1 once (symmetric: six entries), then the homogeneous point (y, 1) is the fixed
        # point of y = y0 + lam K y (i.e. (C - lam I) y = -c) with lam the Rayleigh quotient,
        # which is stationary there: the iteration contracts by ~lam |K|, tiny when the rays
        # nearly meet, and each step is one symmetric 3x3 product instead of a 3x3 solve
        k00 = c11 * c22 - c12 * c12
        k01 = c02 * c12 - c01 * c22
        k02 = c01 * c12 - c02 * c11
        k11 = c00 * c22 - c02 * c02
        k12 = c01 * c02 - c00 * c12
        k22 = c00 * c11 - c01 * c01
        inv = 1.0 / (c00 * k00 + c01 * k01 + c02 * k02)
        for k in (k00, k01, k02, k11, k12, k22):
            k *= inv
        # y0 = -K c: the inhomogeneous least-squares point (lam = 0)
        b0 = -(k00 * c03 + k01 * c13 + k02 * c23)
        b1 = -(k01 * c03 + k11 * c13 + k12 * c23)
        b2 = -(k02 * c03 + k12 * c13 + k22 * c23)
        x0, x1, x2 = b0, b1, b2
        lam = (c03 * b0 + c13 * b1 + c23 * b2 + c33) / (b0 * b0 + b1 * b1 + b2 * b2 + 1.0)
        done = None
        for it in range(_TRI_MAX_ITER):
            l0, l1, l2 = lam * x0, lam * x1, lam * x2
            y0 = k00 * l0 + k01 * l1 + k02 * l2
            y0 += b0
            y1 = k01 * l0 + k11 * l1 + k12 * l2
            y1 += b1
            y2 = k02 * l0 + k12 * l1 + k22 * l2
            y2 += b2
            # Rayleigh quotient of (y, 1): C y = -c + lam x, so y^T C y = lam x.y - c.y
            num = l0 * y0 + l1 * y1 + l2 * y2 + c03 * y0 + c13 * y1 + c23 * y2 + c33
            lam_new = num / (y0 * y0 + y1 * y1 + y2 * y2 + 1.0)
            if it + 1 < _TRI_MIN_ITER:  # every point takes these: no test, nothing to freeze
                x0, x1, x2, lam = y0, y1, y2, lam_new
                continue
            change = np.abs(y0 - x0) + np.abs(y1 - x1) + np.abs(y2 - x2)
            # a point that has settled stays as it is (its value then depends on its own
            # iterates only, never on how long the rest of the batch takes); NaN counts as settled
            if done is None:
                x0, x1, x2, lam = y0, y1, y2, lam_new
                done = ~(change > _TRI_TOL_MM)
            else:
                x0 = np.where(done, x0, y0)
                x1 = np.where(done, x1, y1)
                x2 = np.where(done, x2, y2)
                lam = np.where(done, lam, lam_new)
                done |= ~(change > _TRI_TOL_MM)
            if done.all():
                break
        if not done.all():
            # not settled (rays far from meeting: the iteration contracts too slowly or not at
            # all): the smallest eigenvector of those points' 4x4 A^T A, one LAPACK call each
            m, k = np.nonzero(~done)
            A = np.empty((m.size, 4, 4))
            for i in range(4):
                for j in range(i, 4):
                    A[:, i, j] = A[:, j, i] = np.broadcast_to(B[i, j], done.shape)[m, k]
            x0, x1, x2 = (np.array(np.broadcast_to(c, done.shape)) for c in (x0, x1, x2))
            fin = np.isfinite(A).all(axis=(1, 2))
            v = np.full((m.size, 4), np.nan)
            if fin.any():
                v[fin] = np.linalg.eigh(A[fin])[1][:, :, 0]
            for c, xi in zip((x0, x1, x2), range(3)):
                c[m, k] = v[:, xi] / v[:, 3]
    return x0, x1, x2


# --------------------------------------------------------------------------------------------
# rigid alignment and scores


def _kabsch_svd(H: np.ndarray) -> np.ndarray:
    """Kabsch rotation from H = source^T target (K, 3, 3), with the reflection guard."""
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))
    d[d == 0] = 1.0
    U = U.copy()
    V = V.copy()
    V[:, :, 2] *= d[:, None]
    return V @ np.swapaxes(U, 1, 2)


def kabsch_batch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transforms (no scaling, no reflection) mapping each trial's ``source`` onto ``target``.

    The batched :func:`carmcheck.geometry.projection.kabsch`: ``R`` is the polar factor of ``H^T`` (with
    ``H = sum (p - p_bar)(q - q_bar)^T``), computed by Newton's iteration with determinant
    scaling; trials where ``det H <= 0`` (a reflection would fit better) or the iteration does not
    settle take the SVD with the reflection guard instead.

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
    Qt = np.asarray(target, float)
    T, M, _ = S.shape
    if Qt.ndim == 2:
        return _kabsch_pm([np.ascontiguousarray(S[:, :, i].T) for i in range(3)], Qt)
    p0 = S.mean(axis=1)  # per-trial targets (not used by the engine): plain numpy
    q0 = Qt.mean(axis=1)
    H = np.einsum("tmi,tmj->tij", S - p0[:, None], Qt - q0[:, None])
    R = _polar(np.swapaxes(H, 1, 2))
    bad = ~np.all(np.isfinite(R.reshape(T, 9)), axis=1)
    if bad.any():
        Hb = H[bad]
        ok_b = np.all(np.isfinite(Hb.reshape(-1, 9)), axis=1)
        Rb = np.full((Hb.shape[0], 3, 3), np.nan)
        if ok_b.any():
            Rb[ok_b] = _kabsch_svd(Hb[ok_b])
        R[bad] = Rb
    t = q0 - np.einsum("tij,tj->ti", R, p0)
    return R, t


def _polar(Y: np.ndarray, *, max_iter: int = 30) -> np.ndarray:
    """Orthogonal polar factor of each 3x3 ``Y`` (T, 3, 3) with ``det Y > 0``; NaN elsewhere.

    Newton's iteration ``Y <- (z Y + Y^-T / z) / 2`` with ``z = |det Y|^(-1/3)`` (Higham), on the
    nine entries as separate (T,) arrays (``Y^-T`` is the cofactor matrix over the determinant).
    """
    T = Y.shape[0]
    y = [np.array(Y[:, i, j], dtype=float) for i in range(3) for j in range(3)]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        det0 = _det9(y)
        good = np.isfinite(det0) & (det0 > 0)
        done = np.zeros(T, dtype=bool)
        for k in range(max_iter + 1):
            cof = _cofactors9(y)
            det = y[0] * cof[0] + y[1] * cof[1] + y[2] * cof[2]
            if k == max_iter or done.all():
                # one unscaled step polishes the orthogonality to rounding
                inv = 0.5 / det
                y = [0.5 * a + c * inv for a, c in zip(y, cof)]
                break
            zeta = np.abs(det) ** (-1.0 / 3.0)
            half_z = 0.5 * zeta
            inv = 0.5 / (det * zeta)
            new = [half_z * a + c * inv for a, c in zip(y, cof)]
            change = np.max(np.abs(np.stack(new) - np.stack(y)), axis=0)
            # a settled trial stays as it is, whatever the rest of the batch still needs;
            # NaN rows (bad input) count as settled so they do not hold the loop up
            y = [np.where(done, a, b) for a, b in zip(y, new)]
            done |= ~(change >= 1e-14)
    R = np.stack(y, axis=1).reshape(T, 3, 3)
    R[~(good & done)] = np.nan
    return R


def _cofactors9(y: list[np.ndarray]) -> list[np.ndarray]:
    """Cofactor matrix (row-major, 9 arrays) of the row-major 3x3 entries ``y``."""
    a, b, c, d, e, f, g, h, i = y
    return [e * i - f * h, f * g - d * i, d * h - e * g,
            c * h - b * i, a * i - c * g, b * g - a * h,
            b * f - c * e, c * d - a * f, a * e - b * d]


def _det9(y: list[np.ndarray]) -> np.ndarray:
    a, b, c, d, e, f, g, h, i = y
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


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
    """Per-trial (f, cx, cy) of one view, (T,) each, as :func:`montecarlo.perturbed_intrinsics`."""
    if not (K[0, 0] == K[1, 1] and K[0, 1] == 0 and K[1, 0] == 0):
        raise ValueError("the batched engine needs square pixels and no skew (K[0,0] == K[1,1])")
    return K[0, 0] + u[:, 0] * focal_px, K[0, 2] + u[:, 1] * pp_px, K[1, 2] + u[:, 2] * pp_px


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
    fallback: bool = True,
    max_iter: int = DEFAULT_MAX_ITER,
    step_tol: float = DEFAULT_STEP_TOL,
) -> TrialMetrics:
    """Every trial of one level with the batched engine (``run_level(..., engine="batched")``).

    Same inputs, draws, noise and outputs as the reference loop of :mod:`carmcheck.study.montecarlo`.
    Trials the batched solve cannot vouch for -- not converged, residual over the limits, points
    behind the source, or inputs the reference rejects before solving (non-positive focal length,
    collinear points, non-finite values, too few points) -- are handed to the reference
    :func:`carmcheck.geometry.pnp.solve_pnp` one by one when ``fallback`` is true (the default), so a
    failure and its reason are exactly the reference's; with ``fallback=False`` they fail with the
    batched solve's reason. Fallbacks are rare: none in the paper's study.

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
        Trials per batch (default: about 64 000 points per batch).
    fallback : bool
        Re-solve the trials the batch flags with the reference PnP.
    max_iter, step_tol : see :func:`solve_pnp_batch`.

    Returns
    -------
    TrialMetrics
    """
    return run_levels_batched(
        pair, [(focal_px, pp_px)], draws, noise=noise, max_rms_px=max_rms_px,
        max_err_px=max_err_px, chunk=chunk, fallback=fallback, max_iter=max_iter,
        step_tol=step_tol,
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
    fallback: bool = True,
    max_iter: int = DEFAULT_MAX_ITER,
    step_tol: float = DEFAULT_STEP_TOL,
) -> list[TrialMetrics]:
    """:func:`run_level_batched` for several levels sharing the draws, in one batch.

    The trials of all levels go through the engine together, in chunks of ``chunk`` trials
    whatever level they belong to: fewer, larger array operations (a level of a few hundred
    trials alone leaves numpy's per-call overhead dominant). Each level's result is exactly what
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
    max_rms_px, max_err_px, chunk, fallback, max_iter, step_tol
        See :func:`run_level_batched`.

    Returns
    -------
    list of TrialMetrics
        One per level, in order.
    """
    from carmcheck.study.montecarlo import TrialMetrics

    draws = np.asarray(draws, dtype=float)
    T = draws.shape[0]
    L = len(levels)
    if L == 0:
        return []
    fp = np.array([float(f) for f, _ in levels])
    cp = np.array([float(c) for _, c in levels])
    # trial k of the flat batch is trial k % T of level k // T
    trial = np.tile(np.arange(T), L)
    focal = np.repeat(fp, T)
    pp = np.repeat(cp, T)
    out = _run_trials(
        pair, draws, trial, focal, pp, noise=noise, max_rms_px=max_rms_px,
        max_err_px=max_err_px, chunk=chunk, fallback=fallback, max_iter=max_iter,
        step_tol=step_tol,
    )
    rmse, e_ap, e_lat, failed, reasons = out
    return [
        TrialMetrics(
            rmse[i * T:(i + 1) * T], e_ap[i * T:(i + 1) * T], e_lat[i * T:(i + 1) * T],
            failed[i * T:(i + 1) * T], tuple(reasons[i * T:(i + 1) * T]),
        )
        for i in range(L)
    ]


def _run_trials(
    pair: PairData,
    draws: np.ndarray,
    trial: np.ndarray,
    focal: np.ndarray,
    pp: np.ndarray,
    *,
    noise: ObservationNoise | None,
    max_rms_px: float | None,
    max_err_px: float | None,
    chunk: int | None,
    fallback: bool,
    max_iter: int,
    step_tol: float,
):
    """The engine on a flat batch: row k is draw ``trial[k]`` at scales ``focal[k], pp[k]``."""
    from carmcheck.geometry.pnp import DEFAULT_MAX_ERR_PX, DEFAULT_MAX_RMS_PX, MIN_POINTS, _collinear

    _tune_allocator()
    max_rms_px = DEFAULT_MAX_RMS_PX if max_rms_px is None else float(max_rms_px)
    max_err_px = DEFAULT_MAX_ERR_PX if max_err_px is None else float(max_err_px)
    n_all = trial.shape[0]
    views = (pair.ap, pair.lat)
    names = ("AP", "LAT")
    reg_fit = pair.registration == "fit"
    ia, ib = pair.reg_index
    n_max = max(pair.ap.X_mm.shape[0], pair.lat.X_mm.shape[0],
                pair.eval_X_mm.shape[0] + ia.size)
    if chunk is None:
        chunk = max(64, _CHUNK_POINTS // max(n_max, 1))
    # per view, once: what the reference rejects for every trial alike
    static_bad = []
    for view in views:
        X = view.X_mm
        static_bad.append(
            X.shape[0] < MIN_POINTS
            or not (np.all(np.isfinite(X)) and np.all(np.isfinite(view.K)))
            or bool(_collinear(X))
        )
    # without noise the 2D point sets are the same in every trial: screen them once
    static_collinear = [bool(_screen_collinear_2d(v.points_px[None])[0]) for v in views]

    rmse = np.full(n_all, np.nan)
    e_ap = np.full(n_all, np.nan)
    e_lat = np.full(n_all, np.nan)
    failed = np.zeros(n_all, dtype=bool)
    reasons: list[str | None] = [None] * n_all
    for lo in range(0, n_all, chunk):
        hi = min(n_all, lo + chunk)
        n = hi - lo
        rows = trial[lo:hi]
        u_all = draws[rows]
        fail_why: list[str | None] = [None] * n
        fs, cxs, cys, Rs, ts, fit_obs = [], [], [], [], [], []
        for v, (name, view) in enumerate(zip(names, views)):
            f, cx, cy = _view_intrinsics(view.K, u_all[:, v], focal[lo:hi], pp[lo:hi])
            obs = view.points_px
            if noise is not None:
                obs = obs + (noise.fit_ap_px if v == 0 else noise.fit_lat_px)[rows]
            fit_obs.append(obs)
            pre = np.full(n, static_bad[v]) | ~(f > 0) | ~np.isfinite(f)
            pre |= ~np.isfinite(cx) | ~np.isfinite(cy)
            if obs.ndim == 3:
                pre |= ~np.all(np.isfinite(obs.reshape(n, -1)), axis=1) | _screen_collinear_2d(obs)
            else:
                pre |= static_collinear[v]
            f_safe = np.where(pre, 1.0, f)
            pose = solve_pnp_batch(
                view.X_mm, obs, f_safe, cx, cy, view.R0, view.t0,
                max_iter=max_iter, step_tol=step_tol, max_rms_px=max_rms_px, max_err_px=max_err_px,
            )
            R, t = pose.R, pose.t
            for i in np.flatnonzero(pre | ~pose.ok):
                if fail_why[i] is not None:
                    continue  # the AP view already failed this trial
                if fallback:
                    from carmcheck.study.montecarlo import perturbed_intrinsics
                    from carmcheck.geometry.pnp import solve_pnp

                    K = perturbed_intrinsics(view.K, u_all[i, v], focal[lo + i], pp[lo + i])
                    res = solve_pnp(
                        K, view.X_mm, obs if obs.ndim == 2 else obs[i], R0=view.R0, t0=view.t0,
                        max_rms_px=max_rms_px, max_err_px=max_err_px,
                    )
                    if res.ok:
                        R[i], t[i] = res.R, res.t
                        continue
                    fail_why[i] = f"{name} PnP: {res.reason}"
                else:
                    why = pose.reasons[i] if not pre[i] else "the input is rejected by the PnP checks"
                    fail_why[i] = f"{name} PnP: {why}"
            fs.append(f)
            cxs.append(cx)
            cys.append(cy)
            Rs.append(R)
            ts.append(t)

        gi = np.array([k for k, w in enumerate(fail_why) if w is None], dtype=int)
        if gi.size:
            ev = [pair.eval_ap_px, pair.eval_lat_px]
            if noise is not None:
                ev = [ev[0] + noise.eval_ap_px[rows[gi]], ev[1] + noise.eval_lat_px[rows[gi]]]
            reg = None
            if reg_fit:
                # the registration BBs' observations are the trial's fit detections
                reg = [o[..., idx, :] if o.ndim == 2 else o[gi][:, idx, :]
                       for o, idx in zip(fit_obs, (ia, ib))]
            r, r_ap, r_lat, why = _score(
                pair.eval_X_mm, ev, [f[gi] for f in fs], [c[gi] for c in cxs],
                [c[gi] for c in cys], [R[gi] for R in Rs], [t[gi] for t in ts],
                reg=None if reg is None else (pair.reg_X_mm, reg),
            )
            rmse[lo + gi] = r
            e_ap[lo + gi] = r_ap
            e_lat[lo + gi] = r_lat
            for k in np.flatnonzero(why):
                fail_why[gi[k]] = _SCORE_REASONS[why[k]]
        for i, w in enumerate(fail_why):
            if w is not None:
                failed[lo + i] = True
                reasons[lo + i] = w
                rmse[lo + i] = e_ap[lo + i] = e_lat[lo + i] = np.nan
    return rmse, e_ap, e_lat, failed, reasons


#: why a reconstruction could not be scored (codes of :func:`_score`), the reference's words
_SCORE_REASONS = {1: "triangulation gave non-finite points", 2: "triangulated points lie behind a source"}


def _kabsch_pm(x: list[np.ndarray], X_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`kabsch_batch` of point-major source coordinates (3 of (M, T)) onto (M, 3)."""
    M, T = x[0].shape
    p0 = [_sum_points(c) / M for c in x]
    q0 = X_true.mean(axis=0)
    Qc = X_true - q0
    xc = [c - p for c, p in zip(x, p0)]
    H = np.empty((T, 3, 3))
    for i in range(3):
        for j in range(3):
            H[:, i, j] = _sum_points(xc[i] * Qc[:, j, None])
    R = _polar(np.swapaxes(H, 1, 2))
    bad = ~np.all(np.isfinite(R.reshape(T, 9)), axis=1)
    if bad.any():
        Hb = H[bad]
        ok_b = np.all(np.isfinite(Hb.reshape(-1, 9)), axis=1)
        Rb = np.full((Hb.shape[0], 3, 3), np.nan)
        if ok_b.any():
            Rb[ok_b] = _kabsch_svd(Hb[ok_b])
        R[bad] = Rb
    p0a = np.stack(p0, axis=1)
    return R, q0 - np.einsum("tij,tj->ti", R, p0a)


def _rigid_pm(R: np.ndarray, t: np.ndarray, x: list[np.ndarray]) -> list[np.ndarray]:
    """``R x + t`` for point-major coordinates (3 of (M, T)), per-trial R (T, 3, 3), t (T, 3)."""
    T = R.shape[0]
    Rc = np.ascontiguousarray(R.reshape(T, 9).T)  # contiguous rows broadcast faster
    tc = np.ascontiguousarray(t.T)
    out = []
    tmp = np.empty(np.broadcast_shapes(x[0].shape, (T,)))
    for i in range(3):
        y = x[0] * Rc[3 * i]
        np.multiply(x[1], Rc[3 * i + 1], out=tmp)
        y += tmp
        np.multiply(x[2], Rc[3 * i + 2], out=tmp)
        y += tmp
        y += tc[i]
        out.append(y)
    return out


def _score(X_true, ev, fs, cxs, cys, Rs, ts, reg=None):
    """Triangulate, align and score a batch of trials (the reference's ``score_trial``).

    ``reg``: None (the rigid fit on the evaluation points), or ``(X_reg (R, 3), [AP, LAT]
    observations (R, 2) or (T, R, 2))`` of the registration points: they are triangulated after
    the evaluation points, the rigid fit is estimated from them and applied to the evaluation
    points (``registration == "fit"``).

    Returns RMSE (mm), AP and LAT mean reprojection (px), each (T,), and a failure code per
    trial (0 scored, 1 non-finite triangulation, 2 a point behind a source).
    """
    n = fs[0].shape[0]
    if n == 1:  # never a batch of one (see solve_pnp_batch)
        out = _score(
            X_true, [_twice(e, 3) for e in ev], [_twice(x, 1) for x in fs],
            [_twice(x, 1) for x in cxs], [_twice(x, 1) for x in cys],
            [_twice(x, 3) for x in Rs], [_twice(x, 2) for x in ts],
            reg=None if reg is None else (reg[0], [_twice(o, 3) for o in reg[1]]),
        )
        return tuple(o[:1] for o in out)
    if reg is not None:
        return _score_fit_registration(X_true, ev, fs, cxs, cys, Rs, ts, *reg)
    M = X_true.shape[0]
    Ps = []
    for v in range(2):
        P = np.empty((n, 3, 4))
        P[:, :, :3] = Rs[v]
        P[:, :, 3] = ts[v]
        # K [R | t] with K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]
        P[:, 0] = fs[v][:, None] * P[:, 0] + cxs[v][:, None] * P[:, 2]
        P[:, 1] = fs[v][:, None] * P[:, 1] + cys[v][:, None] * P[:, 2]
        Ps.append(P)
    obs = [_obs_pm(np.asarray(e, float)) for e in ev]
    x = list(_triangulate_pm(Ps, obs))
    finite = np.isfinite(x[0]).all(axis=0) & np.isfinite(x[1]).all(axis=0) & np.isfinite(x[2]).all(axis=0)
    reproj, in_front = [], np.ones(n, dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        for v in range(2):
            px, py, pz = _rigid_pm(Rs[v], ts[v], x)
            in_front &= (pz > 0).all(axis=0)
            inv = fs[v] / pz
            du = px * inv
            du += cxs[v]
            du -= obs[v][0]
            dv = py * inv
            dv += cys[v]
            dv -= obs[v][1]
            du *= du
            dv *= dv
            du += dv
            reproj.append(_sum_points(np.sqrt(du, out=du)) / M)  # np.hypot is ~7x slower
    scored = finite & in_front
    if not scored.all():
        x = [np.where(scored, c, X_true[:, i, None]) for i, c in enumerate(x)]
    Ra, ta = _kabsch_pm(x, X_true)
    aligned = _rigid_pm(Ra, ta, x)
    d2 = (aligned[0] - X_true[:, 0, None]) ** 2
    d2 += (aligned[1] - X_true[:, 1, None]) ** 2
    d2 += (aligned[2] - X_true[:, 2, None]) ** 2
    r = np.sqrt(_sum_points(d2) / M)
    why = np.where(~finite, 1, np.where(~in_front, 2, 0))
    return r, reproj[0], reproj[1], why


def _score_fit_registration(X_true, ev, fs, cxs, cys, Rs, ts, X_reg, reg_obs):
    """:func:`_score` with the rigid fit estimated on registration points (n >= 2 trials)."""
    n = fs[0].shape[0]
    M = X_true.shape[0]
    obs = []
    for e, r in zip(ev, reg_obs):
        e = np.asarray(e, float)
        r = np.asarray(r, float)
        if e.ndim != r.ndim:  # one per trial, the other shared: both per trial
            e = np.broadcast_to(e, (n, *e.shape[-2:]))
            r = np.broadcast_to(r, (n, *r.shape[-2:]))
        obs.append(_obs_pm(np.concatenate([e, r], axis=-2)))
    Ps = []
    for v in range(2):
        P = np.empty((n, 3, 4))
        P[:, :, :3] = Rs[v]
        P[:, :, 3] = ts[v]
        P[:, 0] = fs[v][:, None] * P[:, 0] + cxs[v][:, None] * P[:, 2]
        P[:, 1] = fs[v][:, None] * P[:, 1] + cys[v][:, None] * P[:, 2]
        Ps.append(P)
    x = list(_triangulate_pm(Ps, obs))
    finite = np.isfinite(x[0]).all(axis=0) & np.isfinite(x[1]).all(axis=0) & np.isfinite(x[2]).all(axis=0)
    reproj, in_front = [], np.ones(n, dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        for v in range(2):
            px, py, pz = _rigid_pm(Rs[v], ts[v], x)
            in_front &= (pz > 0).all(axis=0)
            # reprojection of the evaluation points (the first M rows) only
            inv = fs[v] / pz[:M]
            du = px[:M] * inv
            du += cxs[v]
            du -= obs[v][0][:M]
            dv = py[:M] * inv
            dv += cys[v]
            dv -= obs[v][1][:M]
            du *= du
            dv *= dv
            du += dv
            reproj.append(_sum_points(np.sqrt(du, out=du)) / M)  # np.hypot is ~7x slower
    scored = finite & in_front
    X_both = np.vstack([X_true, X_reg])
    if not scored.all():
        x = [np.where(scored, c, X_both[:, i, None]) for i, c in enumerate(x)]
    # the phantom registration from the fit BBs only, applied to the targets
    Ra, ta = _kabsch_pm([c[M:] for c in x], X_reg)
    aligned = _rigid_pm(Ra, ta, [c[:M] for c in x])
    d2 = (aligned[0] - X_true[:, 0, None]) ** 2
    d2 += (aligned[1] - X_true[:, 1, None]) ** 2
    d2 += (aligned[2] - X_true[:, 2, None]) ** 2
    r = np.sqrt(_sum_points(d2) / M)
    why = np.where(~finite, 1, np.where(~in_front, 2, 0))
    return r, reproj[0], reproj[1], why

