"""Rigid motions that map a phantom's BB set onto itself (symmetries) or onto most of it.

A symmetry of the BB set is a proper rotation (with a translation) that puts every BB on a BB
within a tolerance; no image can tell a pose from its twin under such a motion unless the BB
sizes differ where the motion moves them. A *near-symmetry* maps only part of the set (a helix
shifted by one turn step, a grid by one pitch): its twin explains most of the detections. The
matcher evaluates the twin of its answer under every motion listed here (docs/matching.md);
``carmcheck phantom validate`` and ``show`` report them (docs/phantom.md).

Every motion with a support of at least ``min_support`` BBs is found: it maps three BBs of any
``M - min_support + 3`` of them onto BBs, so all congruent triangle pairs with a corner triple
among those are tried. Pure numpy (no scipy: ``phantom show`` stays light); results are cached
per phantom geometry. The triangle frames here serve the matcher's P3P too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from carmcheck.geometry.projection import kabsch

__all__ = [
    "SYMMETRY_TOL_MM",
    "NEAR_FRACTION",
    "Motion",
    "Symmetry",
    "SymmetryReport",
    "near_symmetries",
    "symmetry_report",
    "describe_motion",
    "spread_order",
    "symmetric_reason",
    "symmetric_under",
]

#: a BB "lands on" another when the motion puts its centre within this distance (mm)
SYMMETRY_TOL_MM = 0.5
#: a near-symmetry reported by ``phantom validate`` maps at least this fraction of the BBs
NEAR_FRACTION = 0.75
#: triangles thinner than this (mm, smallest height) do not fix a rotation well enough to try
_MIN_HEIGHT_MM = 3.0
_CHUNK = 2048


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays (np.cross is slow on small arrays)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _frames(P: np.ndarray) -> np.ndarray:
    """Orthonormal frames (B, 3, 3) (columns) built on triangles P (B, 3, 3)."""
    # cross products and norms written out (np.cross and np.linalg.norm are slow on small
    # arrays); the same operations in the same order, so the same bits
    e1 = P[:, 1] - P[:, 0]
    e1 /= np.sqrt(e1[:, 0] * e1[:, 0] + e1[:, 1] * e1[:, 1] + e1[:, 2] * e1[:, 2])[:, None]
    e3 = _cross(e1, P[:, 2] - P[:, 0])
    e3 /= np.sqrt(e3[:, 0] * e3[:, 0] + e3[:, 1] * e3[:, 1] + e3[:, 2] * e3[:, 2])[:, None]
    e2 = _cross(e3, e1)
    return np.stack([e1, e2, e3], axis=2)


@dataclass(frozen=True, eq=False)
class Motion:
    """``X -> R @ X + t`` mapping BB ``i`` onto BB ``perm[i]`` (-1: onto no BB)."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    perm: np.ndarray  # (M,) int
    err_mm: np.ndarray  # (M,) distance from R X_i + t to BB perm[i] (inf when unmapped)

    @property
    def support(self) -> int:
        """BBs mapped onto a BB."""
        return int((self.perm >= 0).sum())

    def size_breaks(self, diameters_mm: np.ndarray) -> int:
        """Mapped BBs that land on a BB of another diameter."""
        m = self.perm >= 0
        return int((np.abs(diameters_mm[m] - diameters_mm[self.perm[m]]) > 1e-6).sum())


class Symmetry(BaseModel):
    """One symmetry or near-symmetry of a phantom, described for people (phantom frame)."""

    model_config = ConfigDict(extra="forbid")

    #: "rotation" (about an axis), "screw" (rotation and a shift along the axis), "translation"
    kind: Literal["rotation", "screw", "translation"]
    angle_deg: float
    #: unit axis of the rotation, or the direction of a translation
    axis: tuple[float, float, float]
    #: the point of the axis nearest the BBs' centroid, millimetres
    point_mm: tuple[float, float, float]
    #: translation along the axis, millimetres (0 for a rotation)
    shift_mm: float
    #: n when the rotation is 360/n degrees (a rotation only), else None
    order: int | None
    #: BBs put on a BB within the tolerance, of all BBs
    mapped: int
    of: int
    #: mapped BBs that land on a BB of another diameter (0: the sizes do not break it)
    size_breaks: int
    #: largest distance of a mapped BB from the BB it lands on, millimetres
    max_error_mm: float
    #: the BBs it moves, as (id, id of the BB it lands on), phantom order
    moves: list[tuple[str, str]]

    def label(self) -> str:
        """One phrase: ``2-fold rotation (180 deg) about (0.00, 0.00, 1.00) through (0.0, 0.0, 0.0) mm``."""
        ax = "(" + ", ".join(f"{v:.2f}" for v in self.axis) + ")"
        pt = "(" + ", ".join(f"{v:.1f}" for v in self.point_mm) + ") mm"
        if self.kind == "translation":
            return f"translation by {self.shift_mm:.1f} mm along {ax}"
        turn = f"{self.order}-fold rotation ({self.angle_deg:.0f} deg)" if self.order else f"{self.angle_deg:.1f} deg rotation"
        if self.kind == "screw":
            return f"{self.angle_deg:.1f} deg screw about {ax} through {pt}, {self.shift_mm:.1f} mm along it"
        return f"{turn} about {ax} through {pt}"


class SymmetryReport(BaseModel):
    """A phantom's symmetries and near-symmetries within ``tol_mm`` (``phantom validate``)."""

    model_config = ConfigDict(extra="forbid")

    tol_mm: float
    #: every BB onto a BB of its own size: no image can tell the twins apart
    with_sizes: list[Symmetry]
    #: every BB onto a BB, but some onto one of another size: the sizes alone break it
    geometry_only: list[Symmetry]
    #: at least NEAR_FRACTION (not all) of the BBs onto BBs, as a fraction of all BBs
    near_fraction: float
    near: list[Symmetry]

    def size_broken(self) -> list[Symmetry]:
        """Symmetries and near-symmetries that only the BB sizes break."""
        return [s for s in self.geometry_only + self.near if s.size_breaks > 0]


# --------------------------------------------------------------------------------------------


def spread_order(X: np.ndarray) -> np.ndarray:
    """All indices of X in farthest-point order, starting from the point farthest from the
    centroid (depends on the distances only, so on no frame)."""
    d = np.linalg.norm(X - X.mean(axis=0), axis=1)
    first = int(np.argmax(d))
    order = [first]
    dmin = np.linalg.norm(X - X[first], axis=1)
    dmin[first] = -1.0
    for _ in range(len(X) - 1):
        nxt = int(np.argmax(dmin))
        order.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(X - X[nxt], axis=1))
        dmin[order] = -1.0
    return np.array(order)


def _landing(X: np.ndarray, R: np.ndarray, t: np.ndarray, tol: float):
    """Where each BB lands under (R, t): perm (M,) (-1 none, one-to-one) and error (M,)."""
    Y = X @ R.T + t
    d = np.sqrt(((Y[:, None, :] - X[None, :, :]) ** 2).sum(axis=2))
    j = np.argmin(d, axis=1)
    err = d[np.arange(len(X)), j]
    perm = np.where(err <= tol, j, -1)
    # one-to-one: a BB claimed twice keeps the nearer claimant
    for k in np.unique(perm[perm >= 0]):
        who = np.nonzero(perm == k)[0]
        if who.size > 1:
            keep = who[np.argmin(err[who])]
            perm[who[who != keep]] = -1
    return perm, np.where(perm >= 0, err, np.inf)


def _refit(X: np.ndarray, R: np.ndarray, t: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares motion on the BBs it maps (a three-point motion is off by up to ~2 tol at
    the far BBs): a few rounds of landing and Kabsch; returns R, t, perm, err at ``tol``."""
    for _ in range(3):
        perm, _ = _landing(X, R, t, 2.0 * tol)
        m = perm >= 0
        if m.sum() < 3:
            break
        R, t = kabsch(X[m], X[perm[m]])
    perm, err = _landing(X, R, t, tol)
    return R, t, perm, err


_CACHE: dict[tuple, list[Motion]] = {}


def near_symmetries(X_mm: np.ndarray, *, tol_mm: float = SYMMETRY_TOL_MM, min_support: int) -> list[Motion]:
    """Every rigid motion other than the identity putting at least ``min_support`` BBs on BBs.

    Parameters
    ----------
    X_mm : (M, 3) ndarray
        BB centres, millimetres.
    tol_mm : float
        A BB lands on another when its moved centre is within this distance.
    min_support : int
        Fewest BBs a motion must map (at least 3).

    Returns
    -------
    list of Motion
        Largest support first; each motion refitted (least squares) on the BBs it maps. Cached
        per ``(X_mm, tol_mm, min_support)``.
    """
    X = np.ascontiguousarray(X_mm, dtype=float)
    # the motions are a property of the BBs' distances: the same phantom in another file frame
    # (X' = Q X + s) has the same ones, conjugated, so the cache is keyed on the distances
    D = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(axis=2))
    key = (np.round(D, 4).tobytes(), X.shape, float(tol_mm), int(min_support))
    hit = _CACHE.get(key)
    if hit is not None:
        X0, motions = hit
        if np.array_equal(X0, X):
            return motions
        Q, s = kabsch(X0, X)
        if np.abs(X0 @ Q.T + s - X).max() <= 1e-6:
            return [_conjugate(g, Q, s) for g in motions]
    k_min = max(3, int(min_support))
    M = len(X)
    found: list[Motion] = []
    if M >= k_min:
        found = _search(X, float(tol_mm), k_min)
    # largest support first, then by the permutation: an order that depends on no frame
    out = sorted(found, key=lambda g: (-g.support, tuple(g.perm.tolist())))
    if len(_CACHE) > 16:
        _CACHE.clear()
    _CACHE[key] = (X.copy(), out)
    return out


def _conjugate(g: Motion, Q: np.ndarray, s: np.ndarray) -> Motion:
    """The motion ``g`` seen in the frame ``X' = Q X + s``: ``X' -> Q (R Q^T (X' - s) + t) + s``."""
    R = Q @ g.R @ Q.T
    return Motion(R, Q @ g.t + s - R @ s, g.perm, g.err_mm)


def _search(X: np.ndarray, tol: float, k_min: int) -> list[Motion]:
    """The motions of :func:`near_symmetries`, from congruent triangles with corners in a base set.

    A motion mapping at least ``k_min`` BBs maps at least three of any ``M - k_min + 3`` BBs; two
    more in the base set leave room for thin triangles, which are skipped. Every triangle of the
    base set is paired with every congruent triangle (side lengths within 2 tol); the motions
    they give are grouped by where they put three reference points (a motion found from many
    triangles of its support is tried once), counted, and the large ones refitted.
    """
    from itertools import combinations

    M = len(X)
    D = np.linalg.norm(X[:, None, :] - X[None, :, :], axis=2)
    tau = 2.0 * tol
    base = spread_order(X)[: min(M, M - k_min + 5)]
    tri = np.array(list(combinations(range(len(base)), 3)), dtype=np.intp).reshape(-1, 3)
    A, B, C = base[tri[:, 0]], base[tri[:, 1]], base[tri[:, 2]]
    # well-conditioned base triangles only: the smallest height fixes the rotation
    area2 = np.linalg.norm(np.cross(X[B] - X[A], X[C] - X[A]), axis=1)
    longest = np.maximum(D[A, B], np.maximum(D[A, C], D[B, C]))
    good = area2 / np.maximum(longest, 1e-9) >= _MIN_HEIGHT_MM
    A, B, C = A[good], B[good], C[good]
    # image pairs (i, j) of each base side (a, b): all ordered pairs sorted by length
    pi, pj = np.nonzero(~np.eye(M, dtype=bool))
    po = np.argsort(D[pi, pj], kind="stable")
    pd_sorted, pi, pj = D[pi, pj][po], pi[po], pj[po]
    lo = np.searchsorted(pd_sorted, D[A, B] - tau)
    n = np.searchsorted(pd_sorted, D[A, B] + tau, side="right") - lo
    t_of = np.repeat(np.arange(A.size), n)
    at = np.arange(t_of.size) - np.repeat(np.cumsum(n) - n, n) + lo[t_of]
    a, b, c, i, j = A[t_of], B[t_of], C[t_of], pi[at], pj[at]
    # images l of corner c: |X_l - X_i| = |X_c - X_a| (one searchsorted over every row's sorted
    # distances laid end to end), then |X_l - X_j| = |X_c - X_b|
    big = float(D.max()) + 4 * tau + 1.0
    order = np.argsort(D, axis=1)
    flat = (np.take_along_axis(D, order, axis=1) + big * np.arange(M)[:, None]).ravel()
    target = big * i + D[a, c]
    lo = np.searchsorted(flat, target - tau)
    n = np.searchsorted(flat, target + tau, side="right") - lo
    r = np.repeat(np.arange(a.size), n)
    l = order.ravel()[np.arange(r.size) - np.repeat(np.cumsum(n) - n, n) + lo[r]]
    a, b, c, i, j = a[r], b[r], c[r], i[r], j[r]
    ok = (np.abs(D[j, l] - D[b, c]) <= tau) & (l != i) & (l != j) & ~((i == a) & (j == b) & (l == c))
    a, b, c, i, j, l = a[ok], b[ok], c[ok], i[ok], j[ok], l[ok]
    if a.size == 0:
        return []
    Fb = _frames(np.stack([X[a], X[b], X[c]], axis=1))
    Fi = _frames(np.stack([X[i], X[j], X[l]], axis=1))
    R = Fi @ np.transpose(Fb, (0, 2, 1))
    t = X[i] - np.einsum("bij,bj->bi", R, X[a])
    # one representative per motion: where it puts three reference points, to 2 tol
    span = max(float(np.ptp(X, axis=0).max()), 1.0)
    ref = X.mean(axis=0) + span * np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    sig = np.round((np.einsum("bij,rj->bri", R, ref) + t[:, None, :]).reshape(-1, 9) / tau).astype(np.int64)
    # rows to one integer (wrapping multiply-add): a sort of integers, not of rows
    key = sig @ np.array([1, 1_000_003, 998_244_353, 1_000_000_007, 7_919, 104_729, 1_299_709, 15_485_863, 179_424_673], np.int64)
    _, rep = np.unique(key, return_index=True)
    R, t = R[rep], t[rep]
    found: list[Motion] = []
    idx = np.arange(M)
    X2 = (X * X).sum(axis=1)
    for s in range(0, R.shape[0], _CHUNK):
        Rs, ts = R[s : s + _CHUNK], t[s : s + _CHUNK]
        Y = np.einsum("bij,mj->bmi", Rs, X) + ts[:, None, :]
        # squared distances of every moved BB to every BB: |y|^2 + |x|^2 - 2 y.x
        d2 = (Y * Y).sum(axis=2)[:, :, None] + X2[None, None, :] - 2.0 * (Y @ X.T)
        support = (d2.min(axis=2) <= (2.0 * tol) ** 2).sum(axis=1)
        for kk in np.nonzero(support >= k_min)[0]:
            Rk, tk, perm, err = _refit(X, Rs[kk], ts[kk], tol)
            if (perm >= 0).sum() < k_min or np.array_equal(perm, idx):
                continue
            dup = next((q for q, g in enumerate(found) if np.array_equal(perm, g.perm)), None)
            if dup is None:
                found.append(Motion(Rk, tk, perm, err))
            elif err[perm >= 0].max() < found[dup].err_mm[perm >= 0].max():
                found[dup] = Motion(Rk, tk, perm, err)
    return found


def symmetric_under(X_mm: np.ndarray, diameters_mm: np.ndarray) -> Motion | None:
    """A motion other than the identity putting every BB on a BB of its own size within
    SYMMETRY_TOL_MM, if there is one (then no image can tell the phantom from its twin)."""
    keep = [g for g in near_symmetries(X_mm, tol_mm=SYMMETRY_TOL_MM, min_support=len(X_mm))
            if g.size_breaks(diameters_mm) == 0]
    # the smallest rotation names the symmetry best (a 4-fold axis, not its 2-fold subgroup)
    return min(keep, key=lambda g: float(np.trace(-g.R)), default=None)


def symmetric_reason(name: str, g: Motion, X_mm: np.ndarray, diameters_mm: np.ndarray, ids: list[str]) -> tuple[str, str]:
    """The refusal (reason, hint) of phantom ``name``, symmetric under ``g`` sizes included."""
    sym = describe_motion(g, X_mm, diameters_mm, ids)
    a, b = sym.moves[0]
    return (
        f"phantom {name!r} is symmetric: a {sym.label()} puts every BB on a BB of its size "
        f"({a} on {b}, ...), so no image can tell the two assignments apart",
        "use a phantom without this symmetry, or give its BBs different sizes (docs/phantom.md)",
    )


def describe_motion(g: Motion, X_mm: np.ndarray, diameters_mm: np.ndarray, ids: list[str]) -> Symmetry:
    """The people-facing description of ``g`` (axis, angle, order, the BBs it moves)."""
    R, t = g.R, g.t
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
    centroid = X_mm.mean(axis=0)
    if angle < 1e-3:
        n = float(np.linalg.norm(t))
        axis = t / n if n > 0 else np.array([0.0, 0.0, 1.0])
        kind, point, shift = "translation", centroid, n
    else:
        w, V = np.linalg.eig(R)
        axis = np.real(V[:, int(np.argmin(np.abs(w - 1)))])
        axis = axis / np.linalg.norm(axis)
        # the sign making the rotation right-handed by +angle; the largest component positive
        # when the angle is 180 deg (either sign is right then)
        skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        if skew @ axis < 0:
            axis = -axis
        if abs(angle - 180.0) < 1e-3 and axis[np.argmax(np.abs(axis))] < 0:
            axis = -axis
        shift = float(t @ axis)
        # a point p on the axis: (I - R) p = t - shift axis, least squares, nearest the centroid
        A = np.eye(3) - R
        p0 = np.linalg.lstsq(A, t - shift * axis, rcond=None)[0]
        point = p0 + ((centroid - p0) @ axis) * axis
        kind = "screw" if abs(shift) > SYMMETRY_TOL_MM else "rotation"
        if kind == "rotation":
            shift = 0.0
    order = None
    if kind == "rotation":
        n = round(360.0 / angle)
        if n >= 2 and abs(360.0 / n - angle) < 1.0:
            order = int(n)
    m = g.perm >= 0
    moves = [(ids[i], ids[int(g.perm[i])]) for i in range(len(ids)) if m[i] and g.perm[i] != i]
    return Symmetry(
        kind=kind,
        angle_deg=float(angle),
        axis=tuple(float(round(v, 6)) + 0.0 for v in axis),
        point_mm=tuple(float(round(v, 4)) + 0.0 for v in point),
        shift_mm=float(shift),
        order=order,
        mapped=g.support,
        of=len(ids),
        size_breaks=g.size_breaks(diameters_mm),
        max_error_mm=float(g.err_mm[m].max()) if m.any() else math.inf,
        moves=moves,
    )


def symmetry_report(X_mm: np.ndarray, diameters_mm: np.ndarray, ids: list[str], *, tol_mm: float = SYMMETRY_TOL_MM) -> SymmetryReport:
    """The symmetries (all BBs) and near-symmetries (>= NEAR_FRACTION of them) within ``tol_mm``."""
    M = len(ids)
    motions = near_symmetries(X_mm, tol_mm=tol_mm, min_support=max(3, math.ceil(NEAR_FRACTION * M)))
    full = [describe_motion(g, X_mm, diameters_mm, ids) for g in motions if g.support == M]
    near = [describe_motion(g, X_mm, diameters_mm, ids) for g in motions if g.support < M]
    return SymmetryReport(
        tol_mm=tol_mm,
        with_sizes=[s for s in full if s.size_breaks == 0],
        geometry_only=[s for s in full if s.size_breaks > 0],
        near_fraction=NEAR_FRACTION,
        near=near,
    )
