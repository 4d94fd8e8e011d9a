"""Assign each detected BB a phantom BB id, or none: pose hypotheses, gating, optimal assignment.

The method (docs/matching.md explains the why and the thresholds):

1. **Size classes.** When the phantom is size-coded and diameters are given, the image
   magnification (px per mm) is voted from ``diameter_px / diameter_mm`` and each detection is
   marked compatible with the phantom BBs whose size it can be (ratios only: robust to an unknown
   source distance and to a systematic bias in the detector's diameter estimate).
2. **Minimal-set hypotheses.** Triples of detections, rarest size class first, are paired with
   every size-compatible ordered triple of phantom BBs and solved by a vectorised P3P (Grunert's
   quartic). Every orientation is allowed (the phantom file's frame is arbitrary); the poses are
   scored by how many phantom BBs project within a coarse gate of a detection of their size.
3. **Refinement.** The best hypotheses are refined by alternating optimal assignment
   (``scipy.optimize.linear_sum_assignment`` with a gate) and a Levenberg-Marquardt fit of pose +
   focal length, the gate shrinking to the final one.
4. **Verification.** Rivals are the best other hypotheses of the search and the twins of the
   answer under every symmetry and near-symmetry of the phantom (carmcheck.match.symmetry).
   Every BB-like detection is evidence: a hypothesis that puts BBs of another size on detections
   the answer explains is refuted; any other that explains nearly as many detections makes the
   match ambiguous. The result is refused (``ok=False``) then, and when too few BBs match or the
   residual is too large. Detections that two BBs (or BBs that two detections) could claim inside
   the gate are left unassigned rather than guessed.
5. **View.** When the phantom file declares its AP and LAT beams, the view the pose is nearest
   is checked against the view given; a mismatch is a refusal, never a narrower search.

Pure numpy/scipy/OpenCV; no I/O.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.errors import AnalysisError
from carmcheck.image.detection.classify import TOUCH_GAP_PX
from carmcheck.match.phantom import MIN_BBS, Phantom
from carmcheck.match.symmetry import (
    SYMMETRY_TOL_MM,
    Motion,
    _cross,
    _frames,
    describe_motion,
    near_symmetries,
    spread_order,
    symmetric_reason,
    symmetric_under,
)
from carmcheck.threads import single_threaded

__all__ = [
    "MatchResult",
    "match_bbs",
    "p3p",
    "DEFAULT_MAX_RMS_PX",
    "DEFAULT_GATE_PX",
    "DEFAULT_MIN_GATE_PX",
    "DEFAULT_MIN_FRACTION",
    "DEFAULT_AMBIGUITY_RATIO",
    "SIZE_REFUTES",
    "EARLY_SHARE",
    "TWIN_FRACTION",
]

#: refuse when the RMS residual of the matched set (pose + focal length fitted) exceeds this
DEFAULT_MAX_RMS_PX = 1.5
#: a detection further than this from a BB's projection (final pose) is not that BB
DEFAULT_GATE_PX = 4.0
#: the gate never shrinks below this, however small the residuals (detection bias, rounding)
DEFAULT_MIN_GATE_PX = 1.5
#: at least this fraction of the phantom's BBs (and never fewer than six) must match
DEFAULT_MIN_FRACTION = 0.5
#: a different assignment matching at least this fraction as many BBs makes the match ambiguous
DEFAULT_AMBIGUITY_RATIO = 0.7
#: a hypothesis putting BBs of another size on this many more detections than the answer does
#: is refuted by the sizes: under it such a detection would be a blob of BB size sitting, to a
#: few pixels, where one of its BBs should be and is not seen
SIZE_REFUTES = 1
#: the search stops at a fit that accounts for at least this fraction of the BB-sized detections
#: (and contradicts none); the truth accounts for 70 % or more in the benchmark's envelope
EARLY_SHARE = 0.6
#: the twin of the answer is evaluated under every motion mapping at least this fraction of
#: the phantom's BBs onto BBs: a twin of fewer, even with 10 distractors where its other BBs
#: project, accounts for less than EARLY_SHARE of the detections when 24 or more BBs show, so
#: the search goes on to the truth
TWIN_FRACTION = 0.25
#: half-width (natural log) of the magnification window a size class may take: BB depth spread
#: across the phantom (about +-12 % at 650 mm), f error and diameter measurement error
_SIZE_LOG_TOL = math.log(1.3)
#: a pose must put each BB of its minimal set within this factor of the depth at which the BB
#: casts a shadow of its detection's size (f D / d): detector bias and f_guess error cancel in
#: part (both scale the P3P depths too); the factor leaves room for a diameter bias of 50 %
_DEPTH_LOG_TOL = math.log(1.6)
_MAX_HYPOTHESES = 60_000  # phantom-triple pairings tried before giving up
_BATCH = 4000
_ALTERNATION_LM_ITERS = 6


class MatchResult(BaseModel):
    """Outcome of :func:`match_bbs` (one image).

    ``ids[k]`` is the phantom BB id of detection ``k`` or None (distractor, unmatched, or left
    out because two candidates were equally close). When ``ok`` is False the ids are all None;
    the pose and figures of the best attempt are kept for diagnosis.
    """

    model_config = ConfigDict(extra="forbid")

    ok: bool
    reason: str | None = None
    hint: str | None = None
    ids: list[str | None]
    matched: int = 0
    missing: list[str] = Field(default_factory=list)
    #: RMS / largest reprojection residual of the matched set after the final refinement of
    #: pose and focal length (K_guess's principal point kept), pixels
    rms_px: float = math.nan
    max_px: float = math.nan
    #: RMS residual of the same set with K_guess held fixed (pose only), pixels
    rms_px_fixed_k: float = math.nan
    #: focal length of the matching model, pixels (a by-product, not a calibration)
    f_px: float = math.nan
    R: list[list[float]] = Field(default_factory=list)
    t: list[float] = Field(default_factory=list)
    #: the declared view (phantom ``views``) whose beam axis the pose's beam is nearest, and the
    #: angle between the two axes; None and NaN when the phantom declares no views
    view: Literal["AP", "LAT"] | None = None
    tilt_deg: float = math.nan
    source_distance_mm: float = math.nan
    #: residual of each detection to its BB's projection (None when unassigned), pixels
    residuals_px: list[float | None] = Field(default_factory=list)
    #: projection of every phantom BB under the final pose, in phantom order, pixels
    projected_px: list[list[float]] = Field(default_factory=list)
    #: phantom BB ids left unassigned because two detections (or two BBs) fell inside the gate
    conflicts: list[str] = Field(default_factory=list)
    #: phantom BB ids left unassigned because, under the pose, their shadow comes within
    #: ``carmcheck.image.detection.classify.TOUCH_GAP_PX`` of another BB's: a centre measured there is not trusted
    #: (the detector cannot always see it, e.g. a small BB's shadow inside a large one's)
    touching: list[str] = Field(default_factory=list)
    min_matched: int = 0
    gate_px: float = DEFAULT_GATE_PX
    hypotheses: int = 0
    #: twins of the answer evaluated (one per symmetry or near-symmetry of the phantom)
    twins: int = 0
    #: hypotheses (twins and search rivals) refuted by the sizes of the detections
    size_refuted: int = 0
    runner_up_matched: int = 0
    runner_up_rms_px: float | None = None

    def raise_for_failure(self) -> MatchResult:
        """Return self when ok, else raise :class:`~carmcheck.errors.AnalysisError`."""
        if not self.ok:
            raise AnalysisError(
                self.reason or "the BBs could not be matched to the phantom", hint=self.hint
            )
        return self


# --------------------------------------------------------------------------------------------
# P3P (vectorised)
# --------------------------------------------------------------------------------------------


def _polymul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Product of polynomials stored lowest degree first, batched over the first axis."""
    out = np.zeros((p.shape[0], p.shape[1] + q.shape[1] - 1))
    for i in range(p.shape[1]):
        for j in range(q.shape[1]):
            out[:, i + j] += p[:, i] * q[:, j]
    return out


def _triangle_pose(Xw: np.ndarray, Pc: np.ndarray, Fw: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transforms mapping congruent triangles Xw[b] onto Pc[b]: (B, 3, 3), (B, 3).

    ``Fw``, when given, is ``_frames(Xw)`` computed beforehand.
    """
    if Fw is None:
        Fw = _frames(Xw)
    R = _frames(Pc) @ np.transpose(Fw, (0, 2, 1))
    t = Pc[:, 0] - np.einsum("bij,bj->bi", R, Xw[:, 0])
    return R, t


def p3p(X_mm: np.ndarray, bearings: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All poses putting three phantom points on three viewing rays (Grunert), batched.

    Parameters
    ----------
    X_mm : (B, 3, 3) ndarray
        Three phantom points per problem, millimetres.
    bearings : (B, 3, 3) ndarray
        Unit viewing rays (camera frame) of the three observations.

    Returns
    -------
    R : (S, 3, 3) ndarray
    t : (S, 3) ndarray
        Up to four solutions per problem, ``x_cam = R @ X + t``.
    problem : (S,) ndarray of int
        Index of the problem each solution belongs to.
    """
    X = np.asarray(X_mm, float)
    j = np.asarray(bearings, float)
    B = X.shape[0]
    a2 = np.sum((X[:, 1] - X[:, 2]) ** 2, axis=1)
    b2 = np.sum((X[:, 0] - X[:, 2]) ** 2, axis=1)
    c2 = np.sum((X[:, 0] - X[:, 1]) ** 2, axis=1)
    ca = np.sum(j[:, 1] * j[:, 2], axis=1)
    cb = np.sum(j[:, 0] * j[:, 2], axis=1)
    cg = np.sum(j[:, 0] * j[:, 1], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        A = a2 / b2
        C = c2 / b2
    one = np.ones(B)
    # s2 = u s1, s3 = v s1; eliminating s1 gives two quadratics in u whose difference is linear:
    # u = D(v) / E(v); substituting back gives a quartic in v
    C1 = np.stack([1 - C, 2 * C * cb, -C], axis=1)
    C2 = np.stack([-A, 2 * A * cb, 1 - A], axis=1)
    Dp = C2 - C1
    Ep = np.stack([-2 * cg, 2 * ca], axis=1)
    quart = (
        _polymul(Dp, Dp)
        - 2 * cg[:, None] * _pad(_polymul(Dp, Ep), 5)
        + _polymul(C1, _polymul(Ep, Ep))
    )
    good = np.all(np.isfinite(quart), axis=1) & (b2 > 0)
    scale = np.max(np.abs(quart), axis=1)
    good &= scale > 0
    lead = quart[:, 4] / np.where(scale > 0, scale, 1.0)
    good &= np.abs(lead) > 1e-12
    idx = np.nonzero(good)[0]
    if idx.size == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, int)
    q = quart[idx] / quart[idx, 4:5]
    roots = _quartic_roots(q[:, 3], q[:, 2], q[:, 1], q[:, 0])  # (n, 4) complex
    rr = roots.real
    real = np.abs(roots.imag) <= 1e-6 * np.maximum(1.0, np.abs(rr))
    prob = np.repeat(idx, 4)
    v = rr.ravel()
    keep = real.ravel() & (v > 0)
    prob, v = prob[keep], v[keep]
    Dv = Dp[prob, 0] + Dp[prob, 1] * v + Dp[prob, 2] * v * v
    Ev = Ep[prob, 0] + Ep[prob, 1] * v
    with np.errstate(divide="ignore", invalid="ignore"):
        # u = D/E is 0/0 when the rays are nearly symmetric; then a root of the first quadratic
        # (u^2 - 2 cg u + C1(v) = 0) is the stable choice: take whichever satisfies both best
        c1v = C1[prob, 0] + C1[prob, 1] * v + C1[prob, 2] * v * v
        c2v = C2[prob, 0] + C2[prob, 1] * v + C2[prob, 2] * v * v
        sq = np.sqrt(np.maximum(cg[prob] ** 2 - c1v, 0.0))
        cand = np.stack([Dv / Ev, cg[prob] + sq, cg[prob] - sq], axis=1)
        q1 = cand * cand - 2 * cg[prob, None] * cand + c1v[:, None]
        q2 = cand * cand - 2 * ca[prob, None] * v[:, None] * cand + c2v[:, None]
        bad = np.abs(q1) + np.abs(q2)
        bad[~np.isfinite(bad)] = np.inf
        u = cand[np.arange(cand.shape[0]), np.argmin(bad, axis=1)]
        w = one[prob] + v * v - 2 * cb[prob] * v
        s1 = np.sqrt(b2[prob] / w)
    keep = np.isfinite(u) & (u > 0) & np.isfinite(s1) & (s1 > 0)
    prob, u, v, s1 = prob[keep], u[keep], v[keep], s1[keep]
    s = np.stack([s1, u * s1, v * s1], axis=1)
    Pc = j[prob] * s[:, :, None]
    # spurious roots (E(v) = 0 was divided out) and round-off: check the three side lengths
    dc = np.empty((Pc.shape[0], 3))
    for k, (i0, i1) in enumerate(((1, 2), (0, 2), (0, 1))):
        e = Pc[:, i0] - Pc[:, i1]
        dc[:, k] = np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2])
    dw = np.sqrt(np.stack([a2[prob], b2[prob], c2[prob]], axis=1))
    keep = np.all(np.abs(dc - dw) <= 1e-4 * np.maximum(dw, 1e-9), axis=1)
    sel = np.flatnonzero(keep)
    prob, Pc = prob[sel], Pc[sel]
    Xw = X[prob]
    if prob.size == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, int)
    # the phantom triangles' frames once per problem, not once per solution
    with np.errstate(divide="ignore", invalid="ignore"):
        Fw = _frames(X[idx])
    pos = np.empty(B, np.intp)
    pos[idx] = np.arange(idx.size)
    R, t = _triangle_pose(Xw, Pc, Fw[pos[prob]])
    return R, t, prob


def _quartic_roots(a, b, c, d) -> np.ndarray:
    """Roots (n, 4) of ``x^4 + a x^3 + b x^2 + c x + d`` (Ferrari, complex), Newton-polished.

    Closed form instead of companion-matrix eigenvalues: the same answer some 30 times faster
    on thousands of small problems.
    """
    a, b, c, d = (np.asarray(v, complex) for v in (a, b, c, d))
    p = b - 3 * a * a / 8
    q = c - a * b / 2 + a**3 / 8
    r = d - a * c / 4 + a * a * b / 16 - 3 * a**4 / 256
    # resolvent cubic m^3 + p m^2 + (p^2/4 - r) m - q^2/8 = 0; any root m != 0 will do
    A, B, C = p, p * p / 4 - r, -q * q / 8
    P = B - A * A / 3
    Q = 2 * A**3 / 27 - A * B / 3 + C
    disc = np.sqrt(Q * Q / 4 + P**3 / 27)
    u1, u2 = -Q / 2 + disc, -Q / 2 - disc
    u3 = np.where(np.abs(u1) >= np.abs(u2), u1, u2) ** (1 / 3)
    best_m = np.zeros_like(a)
    for k in range(3):
        uk = u3 * np.exp(2j * np.pi * k / 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.where(np.abs(uk) > 0, uk - P / (3 * uk), 0) - A / 3
        best_m = np.where(np.abs(m) > np.abs(best_m), m, best_m)
    s = np.sqrt(2 * best_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.where(np.abs(s) > 0, q / (2 * s), 0)
    out = []
    for sign in (1.0, -1.0):
        # y^2 - sign s y + (p/2 + m + sign h) = 0
        k0 = p / 2 + best_m + sign * h
        dq = np.sqrt(s * s - 4 * k0)
        out += [(sign * s + dq) / 2, (sign * s - dq) / 2]
    x = np.stack(out, axis=1) - a[:, None] / 4
    coef = [np.ones_like(a), a, b, c, d]
    with np.errstate(all="ignore"):
        for _ in range(3):
            f = ((((x + a[:, None]) * x + b[:, None]) * x + c[:, None]) * x) + d[:, None]
            df = ((4 * x + 3 * a[:, None]) * x + 2 * b[:, None]) * x + c[:, None]
            step = np.where(np.abs(df) > 0, f / df, 0)
            x = np.where(np.isfinite(step), x - step, x)
    del coef
    return x


def _pad(p: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((p.shape[0], n))
    out[:, : p.shape[1]] = p
    return out


# --------------------------------------------------------------------------------------------
# Pose + focal length refinement (Levenberg-Marquardt, analytic Jacobian)
# --------------------------------------------------------------------------------------------


def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    Kx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + Kx
    return np.eye(3) + math.sin(th) / th * Kx + (1 - math.cos(th)) / th**2 * (Kx @ Kx)


def _project(R, t, f, c, X):
    P = X @ R.T + t
    return f * P[:, :2] / P[:, 2:3] + c, P


def _refine(
    R: np.ndarray,
    t: np.ndarray,
    f: float,
    c: np.ndarray,
    X: np.ndarray,
    x: np.ndarray,
    *,
    free_f: bool,
    iters: int = 30,
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Least-squares pose (and focal length) of ``X`` -> ``x``; returns R, t, f, residual (n, 2)."""
    lam = 1e-3
    proj, P = _project(R, t, f, c, X)
    r = (proj - x).ravel()
    cost = float(r @ r)
    n = X.shape[0]
    for _ in range(iters):
        if not np.all(P[:, 2] > 0):
            break
        Z = P[:, 2]
        iz = 1.0 / Z
        # d(proj)/d(x_cam): rows u, v
        fz = f * iz
        Ju = np.zeros((n, 3))
        Ju[:, 0], Ju[:, 2] = fz, -f * P[:, 0] * iz * iz
        Jv = np.zeros((n, 3))
        Jv[:, 1], Jv[:, 2] = fz, -f * P[:, 1] * iz * iz
        RX = P - t
        # x_cam(w) = exp([w]x) R X + t, so d/dw of J . x_cam is J . (w x RX) = w . (RX x J)
        J = np.empty((2 * n, 7 if free_f else 6))
        Ju_rows, Jv_rows = J[0::2], J[1::2]
        Ju_rows[:, 0:3], Jv_rows[:, 0:3] = _cross(RX, Ju), _cross(RX, Jv)
        Ju_rows[:, 3:6], Jv_rows[:, 3:6] = Ju, Jv
        if free_f:
            Ju_rows[:, 6], Jv_rows[:, 6] = proj[:, 0] - c[0], proj[:, 1] - c[1]
        JtJ = J.T @ J
        g = J.T @ r
        improved = False
        for _ in range(8):
            A = JtJ + lam * np.diag(np.diag(JtJ) + 1e-9)
            try:
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            R2 = _so3_exp(step[:3]) @ R
            t2 = t + step[3:6]
            f2 = f * math.exp(step[6]) if free_f else f
            proj2, P2 = _project(R2, t2, f2, c, X)
            r2 = (proj2 - x).ravel()
            cost2 = float(r2 @ r2) if np.all(P2[:, 2] > 0) else math.inf
            if cost2 < cost:
                small = cost - cost2 <= 1e-8 * cost + 1e-12
                R, t, f, proj, P, r, cost = R2, t2, f2, proj2, P2, r2, cost2
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or small:
            break
    return R, t, f, (proj - x)


# --------------------------------------------------------------------------------------------
# Matching
# --------------------------------------------------------------------------------------------


class _Scene:
    """Everything fixed for one call: detections, phantom, camera guess, the search grid."""

    def __init__(self, x, X, D, d, K, image_shape):
        self.x = x
        self.X = X
        self.D = D
        self.d = d
        self.M, self.N = X.shape[0], x.shape[0]
        self.f0 = float(0.5 * (K[0, 0] + K[1, 1]))
        self.c = np.array([K[0, 2], K[1, 2]], float)
        Kinv = np.linalg.inv(K)
        rays = np.c_[x, np.ones(self.N)] @ Kinv.T
        self.rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        # the coarse gate for minimal-set hypotheses: a fraction of the typical BB spacing
        if self.N >= 2:
            dd = np.linalg.norm(x[:, None] - x[None], axis=2)
            np.fill_diagonal(dd, np.inf)
            nn = float(np.median(dd.min(axis=1)))
            self.span = float(np.max(dd[np.isfinite(dd)]))
        else:
            nn, self.span = 50.0, 1.0
        self.g_coarse = float(np.clip(0.3 * nn, 6.0, 25.0))
        self._build_grid(image_shape)
        self.probes = _spread_subset(X, 12)

    def _build_grid(self, image_shape):
        from scipy.ndimage import distance_transform_edt

        cell = max(1.0, self.g_coarse / 4.0)
        lo = self.x.min(axis=0) - 2 * self.g_coarse
        hi = self.x.max(axis=0) + 2 * self.g_coarse
        if image_shape is not None:
            lo = np.minimum(lo, [-0.5, -0.5])
            hi = np.maximum(hi, [image_shape[1] - 0.5, image_shape[0] - 0.5])
        shape = (int(math.ceil((hi[1] - lo[1]) / cell)) + 1, int(math.ceil((hi[0] - lo[0]) / cell)) + 1)
        owner = np.full(shape, -1, dtype=np.int64)
        cx = np.clip(np.round((self.x[:, 0] - lo[0]) / cell).astype(int), 0, shape[1] - 1)
        cy = np.clip(np.round((self.x[:, 1] - lo[1]) / cell).astype(int), 0, shape[0] - 1)
        owner[cy, cx] = np.arange(self.N)
        iy, ix = distance_transform_edt(owner < 0, return_distances=False, return_indices=True)
        self.grid = owner[iy, ix]
        self.grid_lo, self.grid_cell = lo, cell

    def nearest(self, pts: np.ndarray) -> np.ndarray:
        """Index of (approximately) the nearest detection of each point, -1 off the grid."""
        gx = np.round((pts[..., 0] - self.grid_lo[0]) / self.grid_cell)
        gy = np.round((pts[..., 1] - self.grid_lo[1]) / self.grid_cell)
        H, W = self.grid.shape
        inside = (gx >= 0) & (gy >= 0) & (gx < W) & (gy < H)  # false for NaN and inf too
        gxi = np.where(inside, gx, 0).astype(np.intp)
        gyi = np.where(inside, gy, 0).astype(np.intp)
        return np.where(inside, self.grid[gyi, gxi], -1)

    def project(self, R, t, f=None):
        """Projections (M, 2) and depths (M,) of the phantom under one pose."""
        f = self.f0 if f is None else f
        P = self.X @ R.T + t
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = f * P[:, :2] / P[:, 2:3] + self.c
        uv[P[:, 2] <= 0] = np.nan
        return uv, P[:, 2]


_SPREAD_CACHE: dict[tuple, np.ndarray] = {}


def _spread_subset(X: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points of X spread out (farthest-point order from the centroid).

    Depends on the phantom alone: cached (a few phantoms per process at most).
    """
    key = (X.tobytes(), X.shape, k)
    hit = _SPREAD_CACHE.get(key)
    if hit is None:
        if len(_SPREAD_CACHE) > 8:
            _SPREAD_CACHE.clear()
        hit = _SPREAD_CACHE[key] = _spread_subset_uncached(X, k)
        hit.setflags(write=False)
    return hit


def _spread_subset_uncached(X: np.ndarray, k: int) -> np.ndarray:
    return np.sort(spread_order(X)[: min(k, X.shape[0])])


def _size_votes(d: np.ndarray, D: np.ndarray) -> list[float]:
    """Candidate log-magnifications (log px per mm), best supported first."""
    classes = np.unique(np.round(D, 6))
    v = np.log(d)[:, None] - np.log(classes)[None, :]  # (N, C)
    cands = np.unique(v.ravel())
    inside = np.abs(v[None, :, :] - cands[:, None, None]) <= _SIZE_LOG_TOL  # (K, N, C)
    support = inside.any(axis=2).sum(axis=1)
    # the values within the window of a candidate are a run of the sorted values (the rounded
    # difference is monotone in the value): their median without a boolean gather per candidate
    vs = np.sort(v.ravel())
    run = np.abs(vs[None, :] - cands[:, None]) <= _SIZE_LOG_TOL  # (K, N C)
    first, size = run.argmax(axis=1).tolist(), run.sum(axis=1).tolist()
    vs = vs.tolist()
    out: list[float] = []
    for k in np.argsort(-support, kind="stable").tolist():
        lo, m = first[k], size[k]
        mu = vs[lo + m // 2] if m % 2 else (vs[lo + m // 2 - 1] + vs[lo + m // 2]) / 2
        if all(abs(mu - o) > _SIZE_LOG_TOL for o in out):
            out.append(mu)
        if len(out) == 3:
            break
    return out


def _compat(scene: _Scene, mu: float | None) -> np.ndarray:
    if mu is None or scene.d is None:
        return np.ones((scene.N, scene.M), bool)
    return np.abs(np.log(scene.d)[:, None] - np.log(scene.D)[None, :] - mu) <= _SIZE_LOG_TOL


def _detection_triples(scene: _Scene, compat: np.ndarray, rng, limit: int = 1500):
    """Detection triples worth a P3P, cheapest (fewest phantom pairings) and widest first.

    Returns the triples (T, 3) in that order and their sort keys (cost in bits, -width bucket).
    """
    usable = np.nonzero(compat.any(axis=1))[0]
    n = usable.size
    if n < 3:
        return np.zeros((0, 3), int), np.zeros(0), np.zeros(0)
    total = n * (n - 1) * (n - 2) // 6
    if total <= limit:
        from itertools import combinations

        tri = np.array(list(combinations(range(n), 3)))
    else:
        r = rng.random((limit, n))
        # the three smallest of each row, in index order: np.sort(np.argsort(r)[:, :3]) when
        # no value ties the third smallest (then exactly three per row pass the threshold)
        below = r <= np.partition(r, 2, axis=1)[:, 2:3]
        rows, cols = np.nonzero(below)
        if rows.size == 3 * limit:
            tri = cols.reshape(limit, 3)
        else:  # pragma: no cover - a tie between two random doubles
            tri = np.sort(np.argsort(r, axis=1)[:, :3], axis=1)
        # np.unique(tri, axis=0) through one integer per triple (same rows, same order)
        code = np.unique((tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2])
        tri = np.stack([code // (n * n), code // n % n, code % n], axis=1)
    tri = usable[tri]
    p = scene.x[tri]
    sides = np.stack(
        [
            np.linalg.norm(p[:, 0] - p[:, 1], axis=1),
            np.linalg.norm(p[:, 0] - p[:, 2], axis=1),
            np.linalg.norm(p[:, 1] - p[:, 2], axis=1),
        ],
        axis=1,
    )
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    # well-conditioned: no short side, not flat (height relative to longest side)
    quality = np.minimum(sides.min(axis=1), 2 * area / np.maximum(sides.max(axis=1), 1e-9)) / max(scene.span, 1e-9)
    keep = quality >= 0.12
    if not np.any(keep):
        keep = quality >= np.quantile(quality, 0.5)
    tri, quality = tri[keep], quality[keep]
    cnt = compat.sum(axis=1)
    cost = np.log2(cnt[tri[:, 0]] * cnt[tri[:, 1]] * cnt[tri[:, 2]])
    jitter = rng.random(tri.shape[0])
    # cost in whole bits first, then prefer wide triangles with a seeded shuffle among equals
    order = np.lexsort((jitter, -np.round(quality, 1), np.floor(cost)))
    return tri[order], np.floor(cost)[order], -np.round(quality, 1)[order]


def _phantom_triples(scene: _Scene, compat: np.ndarray, tri: tuple) -> np.ndarray:
    """Ordered triples (n, 3) of distinct phantom BBs whose sizes detection triple ``tri`` can show.

    Sizes are the only condition: any orientation of the phantom is allowed.
    """
    ia, ib, ic = (np.nonzero(compat[k])[0] for k in tri)
    # on the (ia, ib, ic) grid by broadcasting; np.nonzero gives the pairings in C order
    A, Bv, C = ia[:, None, None], ib[None, :, None], ic[None, None, :]
    i, j, k = np.nonzero((A != Bv) & (A != C) & (Bv != C))
    return np.stack([ia[i], ib[j], ic[k]], axis=1)


def _score(scene: _Scene, compat: np.ndarray, R: np.ndarray, t: np.ndarray, gate: float, bbs=None):
    """Soft inlier score, inlier count and (S, m) detection index (-1 none) of each pose.

    ``bbs`` restricts the scoring to some phantom BBs (default all).
    """
    X = scene.X if bbs is None else scene.X[bbs]
    cols = np.arange(scene.M) if bbs is None else np.asarray(bbs)
    P = np.matmul(X[None], np.transpose(R, (0, 2, 1))) + t[:, None, :]
    z = P[..., 2]
    front = np.all(z > 0, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = scene.f0 * P[..., :2] / z[..., None] + scene.c
    near = scene.nearest(uv)
    has = near >= 0
    safe = np.where(has, near, 0)
    diff = uv - scene.x[safe]
    d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2
    ok = (d2 <= gate * gate) & has
    ok &= compat.ravel()[safe * scene.M + cols]  # compat[safe, cols] with one flat gather
    ok &= front[:, None]
    score = np.where(ok, 1.0 - 0.5 * d2 / (gate * gate), 0.0).sum(axis=1)
    return score, ok.sum(axis=1), np.where(ok, near, -1)


class _Fit:
    """A refined hypothesis: assignment (bb -> detection), pose, focal length, residuals."""

    def __init__(self, pairs, R, t, f, res, conflicts=(), touching=()):
        self.pairs = pairs  # (n, 2) int: bb index, detection index
        self.R, self.t, self.f = R, t, f
        self.res = res  # (n,) px
        self.conflicts = list(conflicts)
        self.touching = list(touching)
        self.k = 0  # contradictions: detections of another size where the pose puts a BB
        self.motion: Motion | None = None  # the phantom motion whose twin of the answer this is

    @property
    def n(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.res**2))) if self.n else math.inf

    def key(self) -> set:
        return {(int(i), int(j)) for i, j in self.pairs}


def _median(a: np.ndarray) -> float:
    """``float(np.median(a))`` of a small 1-D array (the same value, without numpy's overhead)."""
    v = a.tolist()
    if not v or any(e != e for e in v):
        return float(np.median(a))
    v.sort()
    n = len(v)
    return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2


def _assign(scene, compat, R, t, f, gate, size_scale):
    """Optimal one-to-one assignment inside ``gate``; returns (pairs (n,2), dist (M,N))."""
    from scipy.optimize import linear_sum_assignment

    uv, z = scene.project(R, t, f)
    dx = uv[:, 0:1] - scene.x[None, :, 0]
    dy = uv[:, 1:2] - scene.x[None, :, 1]
    dist = np.sqrt(dx * dx + dy * dy)  # np.linalg.norm(..., axis=2), same operations
    valid = np.isfinite(dist) & (dist <= gate) & compat.T
    if scene.d is not None and size_scale is not None:
        pred = scene.D * f / np.where(z > 0, z, np.nan)
        ratio = np.log(scene.d[None, :] / (size_scale * pred[:, None]))
        valid &= np.abs(ratio) <= _SIZE_LOG_TOL
    if not np.any(valid):
        return np.zeros((0, 2), int), dist, valid
    cost = np.where(valid, dist * dist, 1e12)
    rows, cols = linear_sum_assignment(cost)
    keep = valid[rows, cols]
    return np.stack([rows[keep], cols[keep]], axis=1), dist, valid


def _touching_bbs(scene, R, t, f) -> np.ndarray:
    """(M,) bool: phantom BBs whose projected shadow comes within TOUCH_GAP_PX of another's."""
    uv, z = scene.project(R, t, f)
    diam = scene.D * f / np.where(z > 0, z, np.nan)
    gap = np.hypot(uv[:, None, 0] - uv[None, :, 0], uv[:, None, 1] - uv[None, :, 1]) - (diam[:, None] + diam[None, :]) / 2
    np.fill_diagonal(gap, np.inf)
    return np.any(gap <= TOUCH_GAP_PX, axis=1)  # (NaN: behind the source, never touching)


def _refine_hypothesis(scene, compat, R, t, gate_px, min_gate_px, *, iters: int = 10, f: float | None = None) -> _Fit | None:
    f = scene.f0 if f is None else f
    gate = scene.g_coarse
    size_scale = None
    prev = None
    pairs = np.zeros((0, 2), int)
    for _ in range(iters):
        pairs, dist, valid = _assign(scene, compat, R, t, f, gate, size_scale)
        if pairs.shape[0] < 4:
            return None
        # a few LM steps per assignment: the next assignment changes the problem anyway, and the
        # final pose below is iterated to convergence
        R, t, f, r = _refine(
            R, t, f, scene.c, scene.X[pairs[:, 0]], scene.x[pairs[:, 1]], free_f=pairs.shape[0] >= 8,
            iters=_ALTERNATION_LM_ITERS,
        )
        if not (math.isfinite(f) and f > 0):
            return None
        if scene.d is not None:
            _, z = scene.project(R, t, f)
            pred = scene.D[pairs[:, 0]] * f / z[pairs[:, 0]]
            size_scale = float(np.exp(_median(np.log(scene.d[pairs[:, 1]] / pred))))
        key = pairs.tobytes()
        if gate <= gate_px and key == prev:
            break
        prev = key
        rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
        gate = max(gate_px, min(gate / 2, max(4 * rms, gate_px)))
    # final gate: the fit's own residual level sets it (6 sigma, Rayleigh median = 1.177 sigma),
    # between min_gate_px and gate_px, so that a blob a few pixels from where a missing BB should
    # be is not taken for it when the others fit to a tenth of a pixel
    _, dist, _ = _assign(scene, compat, R, t, f, gate, size_scale)
    res_now = dist[pairs[:, 0], pairs[:, 1]]
    sigma = _median(res_now) / 1.1774
    g_final = float(min(gate_px, max(min_gate_px, 6.0 * sigma)))
    pairs, dist, _ = _assign(scene, compat, R, t, f, g_final, size_scale)
    # anything two candidates could claim inside the nominal gate is left out, not guessed
    valid = np.isfinite(dist) & (dist <= gate_px) & compat.T
    conflicts = []
    if pairs.shape[0]:
        per_bb = valid.sum(axis=1)
        per_det = valid.sum(axis=0)
        clash = (per_bb[pairs[:, 0]] > 1) | (per_det[pairs[:, 1]] > 1)
        conflicts = [int(i) for i in pairs[clash, 0]]
        pairs = pairs[~clash]
    touching = []
    if pairs.shape[0]:
        near = _touching_bbs(scene, R, t, f)[pairs[:, 0]]
        touching = [int(i) for i in pairs[near, 0]]
        pairs = pairs[~near]
    if pairs.shape[0] < 4:
        return None
    R, t, f, r = _refine(
        R, t, f, scene.c, scene.X[pairs[:, 0]], scene.x[pairs[:, 1]], free_f=pairs.shape[0] >= 8
    )
    res = np.hypot(r[:, 0], r[:, 1])
    # the fit may have moved: drop any pair now outside the gate (never keep a doubtful id)
    inside = res <= g_final
    if not np.all(inside):
        pairs = pairs[inside]
        if pairs.shape[0] < 4:
            return None
        R, t, f, r = _refine(
            R, t, f, scene.c, scene.X[pairs[:, 0]], scene.x[pairs[:, 1]], free_f=pairs.shape[0] >= 8
        )
        res = np.hypot(r[:, 0], r[:, 1])
    order = np.argsort(pairs[:, 0])
    fit = _Fit(pairs[order], R, t, f, res[order], conflicts, touching)
    fit.gate = g_final
    return fit


def _contradictions(scene, compat, fit: _Fit, gate_px: float) -> int:
    """BB-like detections the fit leaves unexplained although it puts, within ``gate_px``, a BB
    of a size they cannot be (BBs it left out as touching or in conflict do not count: a merged
    shadow is not a size)."""
    uv, _ = scene.project(fit.R, fit.t, fit.f)
    free_bb = np.ones(scene.M, bool)
    free_bb[fit.pairs[:, 0]] = False
    free_bb[fit.touching + fit.conflicts] = False
    free_bb &= np.all(np.isfinite(uv), axis=1)
    free_det = compat.any(axis=1)
    free_det[fit.pairs[:, 1]] = False
    bi, dj = np.nonzero(free_bb)[0], np.nonzero(free_det)[0]
    if bi.size == 0 or dj.size == 0:
        return 0
    d = np.hypot(uv[bi, 0][:, None] - scene.x[dj, 0][None], uv[bi, 1][:, None] - scene.x[dj, 1][None])
    clash = (d <= gate_px) & ~compat[dj][:, bi].T
    return int(clash.any(axis=0).sum())


def _coarse_clashes(scene, compat, R, t, fit: _Fit) -> int:
    """Detections explained by ``fit`` on which pose (R, t) puts, within the coarse gate, a BB
    of a size they cannot be (a cheap test before refining a rival)."""
    uv, _ = scene.project(R, t)
    near = scene.nearest(uv)
    has = near >= 0
    d = np.hypot(*(uv[has] - scene.x[near[has]]).T)
    bb, det = np.nonzero(has)[0][d <= scene.g_coarse], near[has][d <= scene.g_coarse]
    mine = np.zeros(scene.N, bool)
    mine[fit.pairs[:, 1]] = True
    clash = mine[det] & ~compat[det, bb]
    return int(np.unique(det[clash]).size)


def _twin_screen(fit: _Fit, g: Motion, compat: np.ndarray, n_like: int) -> tuple[int, int]:
    """Upper bound of the twin's explained detections, and its contradictions among the fit's.

    Under the twin (pose ``fit`` composed with ``g``) the BB that ``g`` puts on BB ``i`` appears
    where the fit shows BB ``i``: on its detection, of the same size or not.
    """
    inv = np.full(g.perm.shape[0], -1)
    m = g.perm >= 0
    inv[g.perm[m]] = np.nonzero(m)[0]
    src = inv[fit.pairs[:, 0]]
    has = src >= 0
    same = compat[fit.pairs[has, 1], src[has]]
    n_same = int(same.sum())
    return n_same + (n_like - fit.n), int((~same).sum())


def _fail_result(n_det: int, reason: str, hint: str, **kw) -> MatchResult:
    return MatchResult(ok=False, reason=reason, hint=hint, ids=[None] * n_det, **kw)


@single_threaded
def match_bbs(
    points_px: np.ndarray,
    phantom: Phantom,
    K_guess: np.ndarray,
    *,
    diameters_px: np.ndarray | None = None,
    view_hint: Literal["AP", "LAT"] | None = None,
    image_shape: tuple[int, int] | None = None,
    rng_seed: int = 0,
    dist_coeffs: np.ndarray | None = None,
    min_matched: int | None = None,
    min_fraction: float = DEFAULT_MIN_FRACTION,
    max_rms_px: float = DEFAULT_MAX_RMS_PX,
    gate_px: float = DEFAULT_GATE_PX,
    min_gate_px: float = DEFAULT_MIN_GATE_PX,
    ambiguity_ratio: float = DEFAULT_AMBIGUITY_RATIO,
    max_hypotheses: int = _MAX_HYPOTHESES,
) -> MatchResult:
    """Assign each detected BB a phantom BB id, or None; refuse rather than guess.

    Parameters
    ----------
    points_px : (N, 2) ndarray
        Detected BB centres ``(x, y)``, pixels (docs/conventions.md).
    phantom : Phantom
        The phantom the image should show, in any frame.
    K_guess : (3, 3) ndarray
        Approximate intrinsics (from SID and pixel spacing, or defaults). Its focal length may be
        off by several per cent (the matching model fits it) and its principal point by tens of
        pixels.
    diameters_px : (N,) ndarray, optional
        Detected BB diameters, pixels. Used through ratios only, to pair detections with the BBs
        they can be on a size-coded phantom, to reject blobs of the wrong size and to refute
        hypotheses that put BBs of another size on them.
    view_hint : {"AP", "LAT"}, optional
        The view the image is labelled with (tags or ``--view``). Checked against the pose when
        the phantom declares its views; it never restricts the search.
    image_shape : (rows, cols), optional
        Image size, pixels (extends the search grid to the whole image).
    rng_seed : int
        Seed of the minimal-set sampling (the result is deterministic for a given seed).
    dist_coeffs : (2,) or (5,) ndarray, optional
        Radial distortion ``k1, k2`` (OpenCV order); detections are undistorted first.
    min_matched : int, optional
        BBs that must match; default ``max(6, ceil(min_fraction * n_bbs))``.
    min_fraction : float
        See ``min_matched``.
    max_rms_px : float
        Largest RMS residual of the matched set (pose and focal length fitted), pixels.
    gate_px : float
        Largest distance between a detection and the projection of the BB it is assigned; the
        gate used is ``6 sigma`` of the fit's residuals clipped to ``[min_gate_px, gate_px]``.
        Two candidates inside ``gate_px`` of each other's BB leave that BB unassigned.
    min_gate_px : float
        Smallest final gate, pixels.
    ambiguity_ratio : float
        A different assignment matching at least this fraction of the winner's count within
        ``max_rms_px``, and not refuted by the sizes, makes the result ambiguous.
    max_hypotheses : int
        Minimal-set pairings tried before giving up.

    Returns
    -------
    MatchResult
        ``ok`` False with a ``reason`` and a ``hint`` when the match cannot be trusted.
    """
    x_in = np.asarray(points_px, dtype=float)
    if x_in.ndim != 2 or x_in.shape[1] != 2:
        raise ValueError(f"points_px must be (N, 2), got shape {x_in.shape}")
    if not np.all(np.isfinite(x_in)):
        raise ValueError("points_px must be finite")
    N = x_in.shape[0]
    K = np.asarray(K_guess, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K_guess must be a finite (3, 3) intrinsic matrix with positive focal length")
    d_in = None
    if diameters_px is not None:
        d_in = np.asarray(diameters_px, dtype=float).reshape(-1)
        if d_in.shape[0] != N:
            raise ValueError(f"diameters_px has {d_in.shape[0]} values for {N} points")
        if not np.all(np.isfinite(d_in) & (d_in > 0)):
            raise ValueError("diameters_px must be positive and finite")
    if view_hint not in (None, "AP", "LAT"):
        raise ValueError(f"view_hint must be 'AP', 'LAT' or None, got {view_hint!r}")

    M = len(phantom.bbs)
    n_min = int(min_matched) if min_matched is not None else max(MIN_BBS, math.ceil(min_fraction * M))
    base = dict(min_matched=n_min, gate_px=gate_px, missing=list(phantom.ids))
    sym = symmetric_under(phantom.xyz_mm, phantom.diameters_mm)
    if sym is not None:
        return _fail_result(N, *symmetric_reason(phantom.name, sym, phantom.xyz_mm, phantom.diameters_mm, phantom.ids), **base)
    if N < n_min:
        return _fail_result(
            N,
            f"only {N} BB-like blobs were detected but {n_min} of the phantom's {M} BBs must match",
            "check that the phantom is in the field and the detection size range (--bb-diameter-px)",
            **base,
        )

    # canonical order (by position) so that the result cannot depend on the input order
    perm = np.lexsort((x_in[:, 1], x_in[:, 0]))
    x = x_in[perm]
    d = None if d_in is None else d_in[perm]
    if dist_coeffs is not None:
        import cv2

        dc = np.zeros(5)
        dv = np.asarray(dist_coeffs, float).reshape(-1)
        dc[: dv.size] = dv
        x = cv2.undistortPoints(x.reshape(-1, 1, 2), K, dc, P=K).reshape(-1, 2)

    scene = _Scene(x, phantom.xyz_mm, phantom.diameters_mm, d, K, image_shape)
    rng = np.random.default_rng(rng_seed)

    mus: list[float | None] = _size_votes(d, scene.D) if d is not None else [None]
    best: _Fit | None = None
    best_compat = None
    pool: list[tuple] = []  # (score, count, R, t, serial) of the best hypotheses seen
    serials = [0]
    tried = 0
    enumerated: set[tuple] = set()
    early_count = math.ceil(0.7 * min(M, N))
    ph_memo: dict[tuple, np.ndarray] = {}
    compats: list[np.ndarray] = []  # kept alive: the memo is keyed on their id

    def phantom_triples(compat, tri):
        key = (id(compat), tri)
        hit = ph_memo.get(key)
        if hit is None:
            hit = ph_memo[key] = _phantom_triples(scene, compat, tri)
        return hit

    def run(compat, triples, budget):
        """P3P + scoring over the triples' phantom pairings; returns the hypotheses tried."""
        nonlocal pool
        used = 0
        queue_X, queue_j, queue_z = [], [], []
        queued = 0

        def flush():
            nonlocal pool, queue_X, queue_j, queue_z, queued
            if not queued:
                return None
            Xb = np.concatenate(queue_X)
            jb = np.concatenate(queue_j)
            zb = np.concatenate(queue_z) if scene.d is not None else None
            queue_X, queue_j, queue_z, queued = [], [], [], 0
            R, t, prob = p3p(Xb, jb)
            if zb is not None and R.shape[0]:
                # the depth each of the three BBs must have to cast a shadow of its detection's size
                z = np.einsum("sj,skj->sk", R[:, 2, :], Xb[prob]) + t[:, 2:3]
                with np.errstate(divide="ignore", invalid="ignore"):
                    keep = np.all(np.abs(np.log(z / zb[prob])) <= _DEPTH_LOG_TOL, axis=1)
                R, t = R[keep], t[keep]
            if R.shape[0] == 0:
                return None
            if R.shape[0] > 256:
                # probe BBs first, then the full score for the most promising poses only
                pre, _, _ = _score(scene, compat, R, t, scene.g_coarse, scene.probes)
                sel = np.sort(np.argsort(-pre, kind="stable")[:256])
                R, t = R[sel], t[sel]
            score, count, _ = _score(scene, compat, R, t, scene.g_coarse)
            top = np.argsort(-score, kind="stable")[:32]
            for k in top:
                serials[0] += 1
                pool.append((float(score[k]), int(count[k]), R[k], t[k], serials[0]))
            pool.sort(key=lambda p: -p[0])
            del pool[64:]
            return int(count[top[0]])

        for tri in triples:
            if used >= budget:
                break
            ph = phantom_triples(compat, tri)
            if ph.shape[0] == 0:
                continue
            enumerated.add(tri)
            queue_X.append(scene.X[ph])
            queue_j.append(np.broadcast_to(scene.rays[list(tri)], (ph.shape[0], 3, 3)))
            if scene.d is not None:
                queue_z.append(scene.f0 * scene.D[ph] / scene.d[list(tri)])
            queued += ph.shape[0]
            used += ph.shape[0]
            if queued >= _BATCH:
                flush()
        flush()
        return used

    refined: dict[int, _Fit | None] = {}

    def refine_pool(compat, limit=4, exclude=None, min_count=4):
        """Refine the best distinct hypotheses of the pool (cached); returns the fits.

        With ``exclude`` (the answer), the first ``limit`` hypotheses distinct from it are the
        rivals; those whose sizes the answer's detections refute are not refined.
        """
        fits: list[_Fit] = []
        examined = 0
        for score, count, R, t, serial in list(pool):
            if len(fits) >= limit or examined >= limit or count < min_count:
                break
            if serial not in refined:
                _, _, near = _score(scene, compat, R[None], t[None], scene.g_coarse)
                key = {(i, int(j)) for i, j in enumerate(near[0]) if j >= 0}
                if any(len(key & f.key()) >= 0.5 * len(key) for f in fits):
                    continue
                if exclude is not None and len(key & exclude.key()) >= 0.5 * len(key):
                    continue
                if exclude is not None:
                    examined += 1
                    if _coarse_clashes(scene, compat, R, t, exclude) > SIZE_REFUTES:
                        continue  # puts BBs of another size on the answer's detections: refuted
                refined[serial] = _refine_hypothesis(scene, compat, R, t, gate_px, min_gate_px)
            fit = refined[serial]
            if fit is None:
                continue
            if exclude is not None and len(fit.key() & exclude.key()) >= 0.5 * fit.n:
                continue
            if any(len(fit.key() & f.key()) >= 0.5 * fit.n for f in fits):
                continue
            fits.append(fit)
        return fits

    def acceptable(fit: _Fit | None) -> bool:
        return fit is not None and fit.n >= n_min and fit.rms <= max_rms_px

    for mu in mus:
        compat = _compat(scene, mu)
        compats.append(compat)
        if int(compat.any(axis=1).sum()) < 3:
            continue
        pool = []
        early = None
        n_like = int(compat.any(axis=1).sum())
        triples, cost_bits, width = _detection_triples(scene, compat, rng)
        # without size classes one triple has M (M-1) (M-2) pairings: allow a few of them
        per_triple = max((phantom_triples(compat, tuple(int(v) for v in t)).shape[0] for t in triples[:3]), default=0)
        budget = max(max_hypotheses, 3 * per_triple)
        done = np.zeros(len(triples), bool)
        failures = np.zeros(N)
        rank = np.arange(len(triples))
        while not done.all() and tried < budget:
            # the next few triples (about _BATCH / 2 pairings); a detection that was in triples
            # leading nowhere is probably a distractor, so triples without it go first
            rem = np.nonzero(~done)[0]
            rem = rem[np.lexsort((rank[rem], width[rem], failures[triples[rem]].sum(axis=1), cost_bits[rem]))]
            take = max(1, int(np.searchsorted(np.cumsum(2.0 ** cost_bits[rem]), _BATCH / 2)))
            chunk_idx = rem[:take]
            done[chunk_idx] = True
            chunk = [tuple(int(v) for v in triples[k]) for k in chunk_idx]
            tried += run(compat, chunk, budget - tried)
            if pool and pool[0][1] >= max(MIN_BBS, n_min // 2):
                fits = refine_pool(compat, limit=1)
                # an acceptable fit of half the phantom or more is a candidate answer (the
                # verification below looks for every alternative); a fit explaining most of the
                # detections with too large a residual will not get better either. Only a fit
                # that accounts for most of the BB-sized detections and contradicts none ends
                # the search: a twin of the truth fed by distractors where its BBs project
                # explains half the phantom too, and the truth must still be found
                if fits and fits[0].n >= n_min and (fits[0].rms <= max_rms_px or fits[0].n >= early_count):
                    f0 = fits[0]
                    f0.k = _contradictions(scene, compat, f0, gate_px)
                    accounted = f0.n + len(f0.touching) + len(f0.conflicts)
                    if f0.k == 0 and accounted >= EARLY_SHARE * n_like:
                        early = f0
                        break
            np.add.at(failures, triples[chunk_idx].ravel(), 1.0)
        fits = [early] if early is not None else refine_pool(compat, limit=4)
        for fit in fits:
            fit.k = _contradictions(scene, compat, fit, gate_px)
            if best is None or (acceptable(fit), fit.n - fit.k, -fit.rms) > (acceptable(best), best.n - best.k, -best.rms):
                best, best_compat, best_triples = fit, compat, triples
        if acceptable(best):
            break

    if best is None:
        return _fail_result(
            N,
            f"no pose of phantom {phantom.name!r} explains the {N} detections "
            f"(need {n_min} of its {M} BBs)",
            "is this the right phantom file? check the detections (carmcheck detect --overlay)",
            hypotheses=tried,
            **base,
        )

    # the search's rivals: enumerate one more triple made of matched detections (every
    # size-compatible pairing, so that an alternative explaining those three cannot hide), then
    # refine the best hypotheses that disagree with the answer
    compat = best_compat
    if acceptable(best):
        inv = {int(j): int(i) for i, j in best.pairs}
        extra = []
        for tri in best_triples:
            tri = tuple(int(v) for v in tri)
            if all(k in inv for k in tri) and tri not in enumerated:
                extra.append(tri)
                if len(extra) == 1:
                    break
        tried += run(compat, extra, 10 * max_hypotheses)
    rivals = refine_pool(compat, limit=3, exclude=best, min_count=max(4, int(0.5 * ambiguity_ratio * best.n)))
    rivals = [f for f in rivals if len(f.key() & best.key()) < 0.5 * f.n and f.rms <= max_rms_px]
    best, others, n_twins, n_refuted = _verify(
        scene, compat, best, rivals, phantom, gate_px, min_gate_px, ambiguity_ratio, max_rms_px, acceptable
    )
    return _result(
        scene, phantom, perm, K, best, others, tried, n_min, max_rms_px, gate_px, ambiguity_ratio,
        view_hint, n_twins, n_refuted,
    )


# --------------------------------------------------------------------------------------------
# Verification: the answer against the search's rivals and its twins under the phantom's motions
# --------------------------------------------------------------------------------------------


def _twin_motions(phantom: Phantom) -> list[Motion]:
    M = len(phantom.bbs)
    # within SYMMETRY_TOL_MM: a twin whose BBs land further off leaves residuals above
    # max_rms_px at a C-arm's 5-10 px per mm, and is no rival
    return near_symmetries(phantom.xyz_mm, tol_mm=SYMMETRY_TOL_MM, min_support=max(MIN_BBS, math.ceil(TWIN_FRACTION * M)))


def _refuted(fit: _Fit, by: _Fit, ratio: float) -> bool:
    """``fit`` explains far fewer detections than ``by``, or puts BBs of another size on at least
    SIZE_REFUTES more detections than ``by`` does."""
    return fit.n < ratio * by.n or fit.k - by.k >= SIZE_REFUTES


def _verify(scene, compat, best, rivals, phantom, gate_px, min_gate_px, ratio, max_rms_px, acceptable):
    """The answer and every hypothesis not refuted by it (empty: unambiguous).

    The twins of the answer under the phantom's motions are evaluated as well; a twin (or a
    rival) that explains the detections better becomes the answer, and its own twins are
    evaluated in turn.
    """
    n_like = int(compat.any(axis=1).sum())
    motions = _twin_motions(phantom) if acceptable(best) else []
    cands = [best, *rivals]
    for f in cands:
        f.k = _contradictions(scene, compat, f, gate_px)
    n_twins = n_refuted = 0
    seen: set[int] = set()
    for _ in range(3):
        best = max(cands, key=lambda f: (acceptable(f), f.n - f.k, -f.rms))
        if id(best) in seen or not motions:
            break
        seen.add(id(best))
        for g in motions:
            n_twins += 1
            n_up, k_in = _twin_screen(best, g, compat, n_like)
            if n_up < ratio * best.n or k_in - best.k >= SIZE_REFUTES:
                n_refuted += k_in - best.k >= SIZE_REFUTES and n_up >= ratio * best.n
                continue
            R = best.R @ g.R
            t = best.R @ g.t + best.t
            twin = _refine_hypothesis(scene, compat, R, t, gate_px, min_gate_px, f=best.f)
            if twin is None or twin.rms > max_rms_px:
                continue
            if len(twin.key() & best.key()) >= 0.5 * twin.n:
                continue  # the same assignment (the motion moved only BBs it does not explain)
            twin.k = _contradictions(scene, compat, twin, gate_px)
            twin.motion = g
            cands.append(twin)
    best = max(cands, key=lambda f: (acceptable(f), f.n - f.k, -f.rms))
    others = []
    for f in cands:
        if f is best or len(f.key() & best.key()) >= 0.5 * f.n:
            continue
        if _refuted(f, best, ratio):
            n_refuted += f.n >= ratio * best.n
            continue
        others.append(f)
    others.sort(key=lambda f: (f.n - f.k, -f.rms), reverse=True)
    for f in others:
        if f.motion is None:
            f.motion = _which_motion(best, f, motions)
    return best, others, n_twins, n_refuted


def _which_motion(best: _Fit, rival: _Fit, motions: list[Motion]) -> Motion | None:
    """The phantom motion relating a rival found by the search to the answer, if one does: on
    the detections both explain, the motion puts the rival's BB on the answer's."""
    mine = {int(j): int(i) for i, j in best.pairs}
    shared = [(int(i), mine[int(j)]) for i, j in rival.pairs if int(j) in mine]
    if not shared:
        return None
    src, dst = np.array(shared).T
    for g in motions:
        if np.mean(g.perm[src] == dst) >= 0.8:
            return g
    return None


def _nearest_view(phantom: Phantom, R: np.ndarray) -> tuple[str | None, float]:
    """The declared view whose beam axis is nearest the pose's beam, and the angle (deg)."""
    if phantom.views is None:
        return None, math.nan
    beam = R[2]  # the camera's z axis (source to detector) in the phantom frame
    cos = {v: abs(float(beam @ phantom.beam(v))) for v in ("AP", "LAT")}
    view = max(cos, key=cos.get)
    return view, math.degrees(math.acos(min(1.0, cos[view])))


def _result(scene, phantom, perm, K, fit, others, tried, n_min, max_rms_px, gate_px, ratio,
            view_hint, n_twins, n_refuted) -> MatchResult:
    M, N = scene.M, scene.N
    ids_sorted: list[str | None] = [None] * N
    res_sorted: list[float | None] = [None] * N
    for (i, j), r in zip(fit.pairs, fit.res):
        ids_sorted[j] = phantom.bbs[i].id
        res_sorted[j] = float(r)
    ids: list[str | None] = [None] * N
    residuals: list[float | None] = [None] * N
    for k_sorted, k_in in enumerate(perm):
        ids[k_in] = ids_sorted[k_sorted]
        residuals[k_in] = res_sorted[k_sorted]
    matched_bbs = {int(i) for i in fit.pairs[:, 0]}
    missing = [bb.id for i, bb in enumerate(phantom.bbs) if i not in matched_bbs]
    X, x = scene.X[fit.pairs[:, 0]], scene.x[fit.pairs[:, 1]]
    # K held: an independent solve (carmcheck.geometry.pnp, SQPNP start + LM), own LM as the fallback
    from carmcheck.geometry.pnp import solve_pnp

    pnp = solve_pnp(K, X, x, max_rms_px=math.inf, max_err_px=math.inf)
    if pnp.ok and math.isfinite(pnp.rms_px):
        rms_fixed = float(pnp.rms_px)
    else:
        _, _, _, r0 = _refine(fit.R, fit.t, scene.f0, scene.c, X, x, free_f=False)
        rms_fixed = float(np.sqrt(np.mean(np.sum(r0 * r0, axis=1))))
    view, tilt = _nearest_view(phantom, fit.R)
    uv, _ = scene.project(fit.R, fit.t, fit.f)
    runner = others[0] if others else None
    common = dict(
        missing=missing,
        rms_px=fit.rms,
        max_px=float(fit.res.max()),
        rms_px_fixed_k=rms_fixed,
        f_px=float(fit.f),
        R=fit.R.tolist(),
        t=fit.t.tolist(),
        view=view,
        tilt_deg=tilt,
        source_distance_mm=float(np.linalg.norm(fit.R.T @ fit.t)),
        projected_px=[[float(a), float(b)] for a, b in uv],
        conflicts=[phantom.bbs[i].id for i in fit.conflicts],
        touching=[phantom.bbs[i].id for i in fit.touching],
        min_matched=n_min,
        gate_px=fit.gate,
        hypotheses=tried,
        twins=n_twins,
        size_refuted=n_refuted,
        runner_up_matched=runner.n if runner else 0,
        runner_up_rms_px=runner.rms if runner else None,
    )
    reason = hint = None
    if fit.n < n_min:
        reason = f"only {fit.n} of {M} phantom BBs matched (need {n_min})"
        hint = "is this the right phantom file? is the whole phantom in the field?"
    elif fit.rms > max_rms_px:
        reason = f"residual {fit.rms:.2f} px RMS exceeds {max_rms_px:g} px"
        hint = "the image may be distorted (pass distortion coefficients) or the phantom file wrong"
    elif runner is not None and runner.motion is not None:
        sym = describe_motion(runner.motion, phantom.xyz_mm, phantom.diameters_mm, phantom.ids)
        reason = (
            f"ambiguous: a {sym.label()} puts {sym.mapped} of the {M} BBs on BBs (within "
            f"{SYMMETRY_TOL_MM:g} mm), and the twin it gives explains the detections about as well "
            f"({fit.n} and {runner.n} BBs, {fit.rms:.2f} and {runner.rms:.2f} px RMS)"
        )
        hint = (
            "the BBs that would tell the twins apart are hidden or do not differ in size in this "
            "view: tilt the phantom, check the detection sizes (carmcheck detect --overlay)"
        )
    elif runner is not None:
        reason = (
            f"ambiguous: two different assignments explain the detections ({fit.n} and "
            f"{runner.n} BBs, {fit.rms:.2f} and {runner.rms:.2f} px RMS)"
        )
        hint = "the phantom looks symmetric in this view: check the phantom file or tilt the phantom"
    elif view_hint is not None and view is not None and view != view_hint:
        article = "an" if view == "AP" else "a"
        reason = f"the detections match phantom {phantom.name!r} in {article} {view} view, not the {view_hint} view given"
        hint = f"check the view (--view) or the image's positioner angle; {fit.n} BBs matched as {view}"
    if reason is not None:
        return MatchResult(ok=False, reason=reason, hint=hint, ids=[None] * N, matched=0, **common)
    return MatchResult(ok=True, ids=ids, matched=fit.n, residuals_px=residuals, **common)
