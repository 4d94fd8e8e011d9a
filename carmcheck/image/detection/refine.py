"""Centroid refinement of the candidates at full resolution, vectorised by size class, and its quality figures.

A cubic background fitted to an annulus, then an intensity-weighted centroid inside a soft window
re-centred on each estimate, iterated to a fixed point.
"""

from __future__ import annotations

import functools
import math

import numpy as np


#: the refined radius may grow to this multiple of the overview estimate (patch size)
RADIUS_GROWTH = 1.2

#: centroid window: 1 inside this many R, tapering to 0 over the next 0.2 R
WINDOW_START = 0.95

#: background annulus from 1.35 R out to (1.35 + this) R
ANNULUS_WIDTH = 0.6

#: half maximum of a sphere's chord profile sqrt(1 - s^2) is at s = sqrt(3)/2
_HALF_MAX_S = math.sqrt(3.0) / 2.0

#: refinement classes: patch half sizes rounded up to a multiple of this many px
_CLASS_STEP = 6

#: fixed cost of a refinement batch, in candidates refined on half-size-64 patches
_BATCH_COST = 3.0

#: a candidate whose contrast is below this many times its annulus noise after the second
#: background fit is noise (a BB needs snr_min, 6 by default, and half of it to be reported)
_NOISE_FREEZE_SNR = 2.0

#: a candidate whose roundness after the second background fit is below this (or below 0.8
#: roundness_min, when smaller) is elongated, a piece of a wire or a screw: on the 72 tuning
#: renders every BB was >= 0.94 there, the elongated rejections 0.52-0.9
_ROUND_FREEZE = 0.75

#: candidates at least this round on the overview (second moments of the start centroid's
#: weights: every BB >= 0.72 on the tuning renders, most elongated rejections < 0.6) count as
#: neighbours that keep an elongated candidate near them from stopping early
_ROUND_NEIGHBOUR = 0.6

#: a centre that moved less than this (pixels) has converged: the forward-model fit takes it from there
_CONV_PX = 0.02


def _refine(
    sig: np.ndarray, c0: np.ndarray, r0: np.ndarray, *, max_iter: int, zero_level: float | None = None,
    inside: np.ndarray | None = None, round_freeze: float | None = None, round_ov: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Refine candidates in classes of similar size, several classes to a batch.

    A candidate's class is its patch half size rounded up to ``_CLASS_STEP`` px; the round
    candidates of one class share their stopping and re-centring decisions
    (:func:`_refine_group`), and classes are batched (:func:`_batch_classes`) so that the fixed
    cost of a batch is paid once for several small classes. An elongated candidate (roundness
    under ``round_freeze`` after the second background fit) stops there when no round candidate
    (``round_ov``, the overview roundness, at least ``_ROUND_NEIGHBOUR``; every candidate when
    not given) is within 1.3 times their summed radii plus 6 px (where it ends up decides a
    neighbour's touching test), else once it does not move.

    ``patch`` and ``rho`` of the result are, per candidate, the (K,) pixels of its patch nearest
    the patch centre (a disc holding the final background annulus) and their distances from the
    refined centre.
    """
    n = len(c0)
    # room for the background annulus when R grows to RADIUS_GROWTH r0
    half_of = np.ceil((1.4 + ANNULUS_WIDTH) * RADIUS_GROWTH * np.asarray(r0) + 3.0).astype(int)
    cls = np.ceil(half_of / _CLASS_STEP).astype(int) * _CLASS_STEP
    # only a candidate with no round one near it may be frozen as elongated: where it ends up
    # decides the neighbour's touching test (other pieces of the same wire do not count)
    rr = np.asarray(r0, dtype=float)
    dj = np.hypot(c0[:, None, 0] - c0[None, :, 0], c0[:, None, 1] - c0[None, :, 1])
    np.fill_diagonal(dj, np.inf)
    far = dj > 1.3 * (rr[:, None] + rr[None, :]) + 6.0
    if round_ov is not None:
        far |= (np.asarray(round_ov) < _ROUND_NEIGHBOUR)[None, :]
    alone = np.all(far, axis=1)
    out: dict[str, np.ndarray] = {}
    for members in _batch_classes(*np.unique(cls, return_counts=True)):
        idx = np.nonzero(np.isin(cls, members))[0]
        part = _refine_group(
            sig, c0[idx], r0[idx], half=int(members[-1]), max_iter=max_iter, zero_level=zero_level,
            inside=inside, classes=cls[idx], round_freeze=round_freeze, may_freeze=alone[idx],
        )
        for k, v in part.items():
            if k not in out:
                out[k] = np.empty((n,) + v.shape[1:], dtype=v.dtype) if k not in ("patch", "rho") else [None] * n
            if k in ("patch", "rho"):
                for j, i in enumerate(idx):
                    out[k][i] = v[j]
            else:
                out[k][idx] = v
    out["r0"] = np.asarray(r0, dtype=float).copy()
    return out


def _batch_classes(halves: np.ndarray, counts: np.ndarray) -> list[np.ndarray]:
    """Partition the size classes (ascending half sizes, (G,)) into runs refined together.

    A batch works on patches of its largest class, so a candidate of a smaller class costs
    about ``(largest half / its half)^2`` times as much there; a batch has a fixed cost of
    ``_BATCH_COST`` candidates of half size 64. The partition into contiguous runs of least
    total cost (dynamic programming over the few classes).
    """
    g = len(halves)
    area = (np.asarray(halves, float) / 64.0) ** 2
    cum = np.concatenate([[0.0], np.cumsum(counts)])
    best = np.zeros(g + 1)
    cut = np.zeros(g + 1, int)
    for j in range(1, g + 1):
        costs = [best[i] + _BATCH_COST + area[j - 1] * (cum[j] - cum[i]) for i in range(j)]
        cut[j] = int(np.argmin(costs))
        best[j] = costs[cut[j]]
    runs = []
    j = g
    while j > 0:
        runs.append(np.asarray(halves[cut[j]:j]))
        j = cut[j]
    return runs[::-1]


class _Rows:
    """Per-candidate arrays (first axis) of the candidates still being iterated."""

    def __init__(self, **arrays):
        self.__dict__.update(arrays)

    def keep(self, m: np.ndarray) -> None:
        """Keep the rows where ``m`` (bool) is true."""
        for k, v in self.__dict__.items():
            if v is not None:
                setattr(self, k, v[m])


def _patch_basis(half: int, background_order: int):
    """Pixel offsets and basis matrices of a (2 half + 1)^2 refinement patch, read-only.

    Cached for the patch sizes of ordinary BBs (the same few recur in every image); the very
    large patches of an extreme diameter range (up to hundreds of MB) are built each time.
    """
    if half <= 72:  # <= 5 MB each
        return _patch_basis_cached(half, background_order)
    return _patch_basis_cached.__wrapped__(half, background_order)


@functools.lru_cache(maxsize=16)
def _patch_basis_cached(half: int, background_order: int):
    """:func:`_patch_basis`, built.

    The P*P pixels of the square are ordered by distance from its centre (ties in raster
    order), so that a disc about the centre is a prefix of them and an annulus a contiguous run.
    Returns ``dist`` (P*P,) float64, their distances (ascending); ``ox, oy`` (P*P,) int64, their
    offsets; ``gx, gy`` (P*P,) float32, the same; the centroid basis [1, x, y] (P*P, 3), the
    second-moment basis (P*P, 6), the background polynomial basis (coordinates scaled by
    ``half`` for conditioning; a plane leaves the curvature of anatomy-like backgrounds, whose
    odd part biases large BBs) (P*P, nb) and the monomials of up to twice its degree
    (P*P, nm), all float32; and ``gram`` (nb, nb) int, the monomial that is the product of two
    basis columns (the normal matrix of a masked fit is the mask's sums of the monomials).
    """
    F = np.float32
    off_i = np.arange(-half, half + 1)
    oy, ox = np.meshgrid(off_i, off_i, indexing="ij")
    ox, oy = ox.ravel(), oy.ravel()
    d2 = ox * ox + oy * oy
    order = np.argsort(d2, kind="stable")
    ox, oy, d2 = ox[order], oy[order], d2[order]
    dist = np.sqrt(d2.astype(np.float64))
    gx, gy = ox.astype(F), oy.astype(F)
    basis = np.stack([np.ones_like(gx), gx, gy], axis=1)
    quad = np.stack([np.ones_like(gx), gx, gy, gx * gx, gx * gy, gy * gy], axis=1)
    # u = gx / half and v take only the P values of ou: their powers are taken there and
    # gathered (the same values as elementwise over the P*P pixels, ~20x faster for a large patch)
    ou = off_i.astype(F) / half
    iu, iv = ox + half, oy + half
    terms = [np.ones_like(gx)]
    for deg in range(1, background_order + 1):
        terms += [(ou ** (deg - k))[iu] * (ou**k)[iv] for k in range(deg + 1)]
    bmodel = np.stack(terms, axis=1)
    expo = [(deg - k, k) for deg in range(background_order + 1) for k in range(deg + 1)]
    mono_expo = [(deg - k, k) for deg in range(2 * background_order + 1) for k in range(deg + 1)]
    ou64 = ou.astype(np.float64)
    mono = np.stack([(ou64**a)[iu] * (ou64**b)[iv] for a, b in mono_expo], axis=1).astype(F)
    where = {e: i for i, e in enumerate(mono_expo)}
    gram = np.array([[where[(a + c, b + d)] for c, d in expo] for a, b in expo])
    for a in (dist, ox, oy, gx, gy, basis, quad, bmodel, mono, gram):
        a.flags.writeable = False
    return dist, ox, oy, gx, gy, basis, quad, bmodel, mono, gram


def _refine_group(
    sig: np.ndarray, c0: np.ndarray, r0: np.ndarray, *, half: int, max_iter: int,
    zero_level: float | None = None, background_order: int = 3,
    inside: np.ndarray | None = None, classes: np.ndarray | None = None, round_freeze: float | None = None,
    may_freeze: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Iterated background-plane + weighted-centroid refinement, vectorised over candidates.

    Every step only reads the pixels it can use: a candidate centred ``off`` from its patch
    centre sees nothing farther than ``r + off`` from it when it looks out to ``r``, so each
    step takes the prefix of the patch's distance-ordered pixels (:func:`_patch_basis`) that
    covers the widest reach of the candidates it works on, and the background fit the run
    that covers their annuli.

    The round candidates of one class stop together (once each of them moved less than 0.02 px,
    or could not be updated) and all of a class are re-centred together (at most twice: when
    one of them is more than 2.5 px off its patch centre; their backgrounds are then fitted
    again). A candidate whose roundness after the second background fit is below
    ``round_freeze`` is elongated: it does not hold its class, and stops on its own once it does
    not move, or there, when ``may_freeze`` allows it (no round candidate near it). A candidate
    that wandered off its start (farther than max(R, 3 px): not a BB) or whose contrast-to-noise
    after the second background fit is below ``_NOISE_FREEZE_SNR`` (noise) is not iterated
    further. Candidates leave the working arrays as they stop.

    Parameters
    ----------
    sig : (H, W) ndarray
        BB-positive signal.
    c0 : (N, 2) ndarray
        Initial centres (x, y).
    r0 : (N,) ndarray
        Initial radii, px.
    half : int
        Patch half size, px (patches are (2 half + 1)^2 pixels around the rounded centre).
    zero_level : float, optional
        The BB-positive signal where no X-rays arrive; given, the background is treated as
        multiplicative (the signal is divided by the local background above this level).
    inside : (H, W) bool ndarray, optional
        Pixels usable as background (inside the field).
    classes : (N,) int ndarray, optional
        Each candidate's class, the patch half size it was sized for (<= ``half``; it caps
        the radius so that the annulus fits that patch). Default: all ``half``.
    round_freeze : float, optional
        Roundness (:func:`_roundness`) below which a candidate is elongated. Default: none is.
    may_freeze : (N,) bool ndarray, optional
        Which elongated candidates stop after the second background fit. Default: all.
    """
    h, w = sig.shape
    n = len(c0)
    cls_half = np.full(n, half) if classes is None else np.minimum(np.asarray(classes), half)
    _, lab = np.unique(cls_half, return_inverse=True)
    n_cls = int(lab.max()) + 1 if n else 0
    r_cap = (cls_half - 2.0) / (1.4 + ANNULUS_WIDTH)
    F = np.float32  # pixel arrays in single precision (memory bandwidth); sums and solves in double
    dist, oxi, oyi, gx, gy, basis, quad, bmodel, mono, gram = _patch_basis(half, background_order)
    ntot = dist.size
    flat_sig = np.ravel(sig)
    flat_in = None if inside is None else np.ravel(inside)

    def reach(r: np.ndarray, off: np.ndarray) -> int:
        # prefix holding every pixel within r of each centre (rounding margin: rho is float32)
        return min(int(np.searchsorted(dist, float(np.max(r + off)) + 0.01, side="right")), ntot)

    foff = oyi * w + oxi  # flat offsets of the pixels in the image

    def gather(ix, iy, k0, k1):
        if np.all((ix >= half) & (ix < w - half) & (iy >= half) & (iy < h - half)):
            flat = (iy * w + ix)[:, None] + foff[None, k0:k1]  # the whole square is in the image
        else:
            rows = np.clip(iy[:, None] + oyi[None, k0:k1], 0, h - 1)  # edge padding
            cols = np.clip(ix[:, None] + oxi[None, k0:k1], 0, w - 1)
            flat = rows * w + cols
        p = flat_sig.take(flat).astype(F, copy=False)
        return p, (None if flat_in is None else flat_in.take(flat))

    def rounded(cc):
        return (np.clip(np.rint(cc[:, 0]).astype(np.int64), 0, w - 1),
                np.clip(np.rint(cc[:, 1]).astype(np.int64), 0, h - 1))

    def sq_dist(cc, jx, jy, k0, k1):
        # squared distances of pixels k0:k1 from the centres cc (patches centred jx, jy), (M, k1 - k0)
        ox = (cc[:, 0] - jx).astype(F)[:, None]
        oy = (cc[:, 1] - jy).astype(F)[:, None]
        dx = gx[None, k0:k1] - ox
        dy = gy[None, k0:k1] - oy
        dx *= dx
        dy *= dy
        dx += dy
        return dx

    def geometry(cc, jx, jy, k0, k1):
        # distances of pixels k0:k1 from the centres cc, (M, k1 - k0)
        d2 = sq_dist(cc, jx, jy, k0, k1)
        return np.sqrt(d2, out=d2)

    def annulus(Rad, off):
        # the run of pixels that can fall in the background annuli
        r_in = 1.35 * Rad
        r_out = r_in + np.maximum(3.0, ANNULUS_WIDTH * Rad)
        k0 = int(np.searchsorted(dist, float(np.min(r_in - off)) - 0.01, side="left"))
        return k0, max(reach(r_out, off), k0)

    nb = bmodel.shape[1]
    eye = np.eye(nb)[None]

    def solve(mom, bvec):
        # normal equations from the mask's monomial sums (M, nm), float64
        A = mom[:, gram]
        # scale-free regularisation keeps a thin annulus well posed
        A += eye * (1e-9 * np.maximum(mom[:, :1], 1.0))[:, :, None]
        return np.linalg.solve(A, bvec[..., None])[..., 0].astype(F)

    def background(patch, in_f, cc, jx, jy, Rad, k, ring=False):
        """Background fitted on the annuli of candidates at cc, evaluated on pixels :k.

        ``patch`` (M, >= k and the annulus run) are their pixels, ``in_f`` their field flags.
        Returns the absolute and (multiplicative) relative residuals (M, k), with ``ring`` the
        absolute residuals on the annulus run and its final mask (else None), (coef, floor) to
        extend the residuals, and the clipped RMS of the annulus residuals (M,).
        """
        off = np.hypot(cc[:, 0] - jx, cc[:, 1] - jy)
        k0, k1 = annulus(Rad, off)
        r_in = 1.35 * Rad
        r_out = r_in + np.maximum(3.0, ANNULUS_WIDTH * Rad)
        pp, bm, mo = patch[:, k0:k1], bmodel[k0:k1], mono[k0:k1]
        d2 = sq_dist(cc, jx, jy, k0, k1)
        ann = (d2 >= (r_in * r_in).astype(F)[:, None]) & (d2 <= (r_out * r_out).astype(F)[:, None])
        if in_f is not None:
            ann &= in_f[:, k0:k1]
        mf = ann.astype(F)
        mom = (mf @ mo).astype(np.float64)
        bvec = ((mf * pp) @ bm).astype(np.float64)
        coef = solve(mom, bvec)
        res = pp - coef @ bm.T
        # outlier rejection (a neighbouring BB, a screw or an edge in the annulus): dense objects
        # only add signal, so the cut is one-sided above and loose below; twice, as a strong
        # object drags the first fit toward itself
        m = ann
        # floor: a noise-free (or quantisation-only) image must not clip its own rounding
        scale = _rowdot(mf, np.abs(pp)) / np.maximum(mom[:, 0], 1)
        for p in range(2):
            cnt = np.maximum(mom[:, 0], 1)  # the mask's pixel count (monomial 1)
            sd = np.sqrt(_rowdot(res * mf, res) / cnt)
            sd = np.maximum(sd, 2e-3 * scale)
            hi = (2.5 * sd + 1e-12).astype(F)[:, None]
            lo = (-4.0 * sd - 1e-12).astype(F)[:, None]
            m_new = ann & (res <= hi) & (res >= lo)
            # a pass drops (or restores) a few pixels: update the normal equations by the
            # columns where any mask changed
            cols = np.flatnonzero(np.any(m_new != m, axis=0))
            if cols.size:
                dm = m_new[:, cols].astype(F) - m[:, cols].astype(F)
                mom += dm @ mo[cols]
                bvec += (dm * pp[:, cols]) @ bm[cols]
                coef = solve(mom, bvec)
                if p == 0 or ring:  # the last residuals only for the ring's noise
                    res = pp - coef @ bm.T
            m = m_new
            if p == 0:
                mf = m.astype(F)
        bg = coef @ bmodel[:k].T
        res_abs = patch[:, :k] - bg
        out_ring = (res, m) if ring else None
        if zero_level is None:
            return res_abs, res_abs, out_ring, (coef, None), sd
        # multiplicative background: the BB removes a fraction of the local fluence, so its
        # signal is divided by the local background above the zero-signal level
        den = zero_level - bg
        floor = floor_bound(coef)
        exact_floor(den, coef, floor)
        return res_abs, res_abs / np.maximum(den, floor), out_ring, (coef, floor), sd

    # the floor of the multiplicative denominator is 1e-3 of its largest magnitude over the whole
    # square patch (the background's extrapolation to the corners included). It only acts where
    # the denominator falls below it, so it is evaluated on the whole square only for those rows
    # whose pixels in use come below an upper bound of it (|u|, |v| <= 1 on the square)
    def floor_bound(coef):
        cf = coef.astype(np.float64)
        top = np.abs(zero_level - cf[:, 0]) + np.sum(np.abs(cf[:, 1:]), axis=1)
        return (1e-3 * np.maximum(top * (1.0 + 1e-5), 1e-12))[:, None]

    def exact_floor(den, coef, floor):
        low = np.nonzero(np.min(den, axis=1) < floor[:, 0])[0]
        if low.size:
            full = zero_level - coef[low] @ bmodel.T
            floor[low] = 1e-3 * np.maximum(np.abs(full).max(axis=1, keepdims=True), 1e-12)

    def extend(patch, res, coef, floor, k):
        # residuals of the current background out to k pixels (a centre that moved far)
        k_have = res.shape[1]
        if k <= k_have:
            return res
        bg = coef @ bmodel[k_have:k].T
        ext = patch[:, k_have:k] - bg
        if floor is not None:
            den = zero_level - bg
            exact_floor(den, coef, floor)
            ext = ext / np.maximum(den, floor)
        return np.concatenate([res, ext], axis=1)

    c = c0.astype(np.float64).copy()
    R = np.minimum(r0.astype(np.float64), r_cap)
    start = c.copy()
    ok = np.ones(n, bool)
    converged = np.zeros(n, bool)
    ix, iy = rounded(c)
    # the candidates being iterated; patch: their pixels read so far, nearest the patch centre
    # first; res, coef, floor: their background-subtracted signal and its background
    W = _Rows(
        row=np.arange(n), c=c.copy(), R=R.copy(), start=start, cap=r_cap, ix=ix, iy=iy,
        ok=ok.copy(), conv=converged.copy(), snr=np.zeros(n), lab=lab, again=np.zeros(n, bool),
        alone=np.ones(n, bool) if may_freeze is None else np.asarray(may_freeze, bool), el=np.zeros(n, bool),
        patch=np.empty((n, 0), F),
        in_f=None if flat_in is None else np.empty((n, 0), bool), res=None, coef=None, floor=None,
    )

    def ensure(k):
        kp = W.patch.shape[1]
        if k > kp:
            p, m = gather(W.ix, W.iy, kp, k)
            W.patch = np.concatenate([W.patch, p], axis=1)
            if m is not None:
                W.in_f = np.concatenate([W.in_f, m], axis=1)

    def leave(m):
        # candidates m (bool over W) stop: their figures so far are final
        rows = W.row[m]
        c[rows], R[rows], ok[rows], converged[rows] = W.c[m], W.R[m], W.ok[m], W.conv[m]
        W.keep(~m)

    recentred = np.zeros(n_cls, int)
    w_reach = WINDOW_START + 0.2  # the window is 0 beyond this many R
    for it in range(max_iter):
        if len(W.row) == 0:
            break
        # the background hardly changes once the centre is within ~1 px: it is fitted on the
        # first two steps and after a re-centring
        fresh = np.ones(len(W.row), bool) if it < 2 else W.again
        if np.any(fresh):
            s = slice(None) if np.all(fresh) else np.flatnonzero(fresh)
            cs, xs, ys, Rs = W.c[s], W.ix[s], W.iy[s], W.R[s]
            off = np.hypot(cs[:, 0] - xs, cs[:, 1] - ys)
            # residuals out to 1.3 R (half-maximum area, and the window after R grows)
            k = reach(np.maximum(1.3 * Rs, 1.0), off)
            ensure(max(k, annulus(Rs, off)[1]))
            rho = geometry(cs, xs, ys, 0, k)
            res_abs, res, _, (coef, floor), sd = background(
                W.patch[s], None if W.in_f is None else W.in_f[s], cs, xs, ys, Rs, k)
            peak = _central_mean(res, rho, Rs)
            above = (res >= 0.5 * peak[:, None]) & (rho <= 1.3 * Rs[:, None])
            r50 = np.sqrt(np.count_nonzero(above, axis=1) / math.pi)
            W.R[s] = np.where(peak > 0, np.clip(r50 / _HALF_MAX_S, 1.0, W.cap[s]), Rs)
            if isinstance(s, slice):
                W.res, W.coef, W.floor = res, coef, floor
            else:  # merge into the others' residuals, all to the same width
                k_all = max(k, W.res.shape[1])
                W.res = extend(W.patch, W.res, W.coef, W.floor, k_all)
                W.res[s] = extend(W.patch[s], res, coef, floor, k_all)
                W.coef[s] = coef
                if floor is not None:
                    W.floor[s] = floor
            # contrast-to-noise (relative to the annulus RMS)
            W.snr[s] = _central_mean(res_abs, rho, Rs) / np.maximum(sd, 1e-30)
        if it == 1:
            # noise: far below the contrast a BB needs to be reported at all
            noise = W.snr < _NOISE_FREEZE_SNR
            if round_freeze is not None:
                # elongated (a wire's or a screw's piece): its window will not become round
                W.el = _roundness(res, rho, W.R, quad[:rho.shape[1]]) < round_freeze
                noise |= W.el & W.alone
            if np.any(noise):
                leave(noise)
                if len(W.row) == 0:
                    break
        off = np.hypot(W.c[:, 0] - W.ix, W.c[:, 1] - W.iy)
        kw = reach(w_reach * W.R, off)
        ensure(kw)
        W.res = extend(W.patch, W.res, W.coef, W.floor, kw)
        # the window is 1 on the pixels nearer than WINDOW_START R to every centre: only the
        # taper beyond needs distances, and its part is taken off the plain sums
        k_in = int(np.searchsorted(dist, float(np.min(WINDOW_START * W.R - off)) - 0.01, side="left"))
        k_in = min(k_in, kw)
        rho = geometry(W.c, W.ix, W.iy, k_in, kw)
        taper = 1.0 - _window(rho, W.R)
        taper *= W.res[:, k_in:kw]
        sums = W.res[:, :kw] @ basis[:kw]
        sums -= taper @ basis[k_in:kw]
        sums = sums.astype(np.float64)  # (M, 3): sum w, sum w gx, sum w gy
        W.ok = sums[:, 0] > 0
        safe = np.where(W.ok, sums[:, 0], 1.0)
        new = np.column_stack([W.ix + sums[:, 1] / safe, W.iy + sums[:, 2] / safe])
        new[~W.ok] = W.c[~W.ok]
        shift = np.hypot(*(new - W.c).T)
        W.c = new
        # a candidate that wandered off its start is not a BB: stop iterating it
        lost = np.hypot(*(W.c - W.start).T) > np.maximum(W.R, 3.0)
        # re-centre the patches of a class (at most twice) when one of its candidates is far off
        far = ~lost & (np.hypot(W.c[:, 0] - W.ix, W.c[:, 1] - W.iy) > 2.5)
        again = (np.bincount(W.lab[far], minlength=n_cls) > 0) & (recentred < 2)
        W.again = again[W.lab]
        if np.any(again):
            recentred += again
            sel = np.flatnonzero(W.again)
            nx, ny = rounded(W.c[sel])
            moved = (nx != W.ix[sel]) | (ny != W.iy[sel])
            W.ix[sel], W.iy[sel] = nx, ny
            mv = sel[moved]
            if mv.size:  # re-read the patches whose rounded centre moved
                p, m = gather(W.ix[mv], W.iy[mv], 0, W.patch.shape[1])
                W.patch[mv] = p
                if m is not None:
                    W.in_f[mv] = m
        W.conv = (shift < _CONV_PX) & W.ok  # the forward-model fit takes it from here
        stop = lost | (it == max_iter - 1)
        if it >= 2:
            # a class stops when none of its round candidates moved (or could move); an elongated
            # one (its wander decides a neighbour's touching test) stops on its own
            idle = W.conv | ~W.ok
            busy = np.bincount(W.lab[~idle & ~W.el], minlength=n_cls) > 0
            stop |= np.where(W.el, idle, ~busy[W.lab])
        if np.any(stop):
            leave(stop)
    if len(W.row):
        leave(np.ones(len(W.row), bool))

    # final figures at the final centre
    ix, iy = rounded(c)
    off = np.hypot(c[:, 0] - ix, c[:, 1] - iy)
    # residuals out to 1.2 R (radial misfit; window, moments and core inside it)
    k = reach(np.maximum(1.2 * R, 1.0), off)
    patch, in_f = gather(ix, iy, 0, max(k, annulus(R, off)[1]))
    rho = geometry(c, ix, iy, 0, k)
    res_abs, res, (ring_abs, bg_mask), _, _ = background(patch, in_f, c, ix, iy, R, k, ring=True)
    sd = _masked_mad(ring_abs, bg_mask)
    peak_abs = _central_mean(res_abs, rho, R)
    peak = _central_mean(res, rho, R)
    noise_rel = sd * np.where(peak_abs != 0, peak / np.where(peak_abs != 0, peak_abs, 1.0), 0.0)
    ok = ok & ((res * _window(rho, R)).sum(axis=1) > 0)
    roundness, axis = _roundness(res, rho, R, quad[:k], axis=True)
    fit_rms = _radial_misfit(res, rho, R)
    return {
        "centre": c, "start": start, "radius": R, "peak": peak, "peak_abs": peak_abs,
        "noise_abs": sd, "noise": noise_rel, "ok": ok,
        "converged": converged, "roundness": roundness, "axis": axis, "fit_rms": fit_rms,
        "patch": patch[:, :k], "rho": rho,
    }


def _roundness(res: np.ndarray, rho: np.ndarray, R: np.ndarray, quad: np.ndarray, *, axis: bool = False):
    """sqrt(minor / major) second moment of the positive signal inside 0.9 R, (N,) ndarray.

    ``res`` (N, K) signal and ``rho`` (N, K) distances from the centres of the first K pixels of
    the patches, ``quad`` (K, 6) their second-moment basis. The 0.9 R window excludes a touching
    neighbour and keeps a screw crossing the blob. With ``axis``, also the major axis (N, 2),
    unit (x, y) vectors.
    """
    wp = np.where(rho <= 0.9 * R[:, None], np.clip(res, 0, None), 0.0)
    mom = (wp @ quad).astype(np.float64)  # sums of w, w x, w y, w xx, w xy, w yy (patch-centred)
    m0 = np.maximum(mom[:, 0], 1e-12)
    mx, my = mom[:, 1] / m0, mom[:, 2] / m0
    sxx = mom[:, 3] / m0 - mx**2
    syy = mom[:, 5] / m0 - my**2
    sxy = mom[:, 4] / m0 - mx * my
    tr = sxx + syy
    det = sxx * syy - sxy**2
    disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0.0))
    lmax, lmin = tr / 2 + disc, np.maximum(tr / 2 - disc, 0.0)
    roundness = np.sqrt(lmin / np.maximum(lmax, 1e-12))
    if not axis:
        return roundness
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return roundness, np.column_stack([np.cos(theta), np.sin(theta)])


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of two (N, M) arrays, (N,) (one BLAS dot per row)."""
    return np.matmul(a[:, None, :], b[:, :, None])[:, 0, 0]


def _window(rho: np.ndarray, R: np.ndarray) -> np.ndarray:
    """1 inside 1.1 R, smooth (cubic) taper to 0 at 1.3 R; rho (N, M), R (N,)."""
    a = (WINDOW_START * R).astype(rho.dtype)[:, None]
    t = np.clip((rho - a) / (0.2 * R).astype(rho.dtype)[:, None], 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


def _central_mean(res: np.ndarray, rho: np.ndarray, R: np.ndarray) -> np.ndarray:
    m = rho <= np.maximum(0.35 * R, 1.0)[:, None]
    return np.sum(res * m, axis=1) / np.maximum(m.sum(axis=1), 1)


def _masked_median(v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median of ``v`` over ``mask`` per row, NaN for an empty row, (N,) ndarray.

    The order statistics of each row's masked values by selection (``np.partition``) on wide
    rows, by one sort of the whole array on narrow ones (``np.nanmedian`` along an axis loops over
    rows in Python). The same values either way: those of sorting each row with its unmasked
    entries set to +inf (NaNs last).
    """
    cnt = mask.sum(axis=1)
    n, m = v.shape
    lo_k = np.maximum(cnt - 1, 0) // 2
    hi_k = np.minimum(cnt // 2, m - 1)
    if m < 256 or n == 0:
        srt = np.sort(np.where(mask, v, np.inf), axis=1)
        rows = np.arange(n)
        lo, hi = srt[rows, lo_k], srt[rows, hi_k]
    else:
        dt = np.where(mask[:, :0], v[:, :0], np.inf).dtype  # that of the +inf-filled array
        flat = np.ravel(v).take(np.flatnonzero(mask)).astype(dt, copy=False)  # masked values, by row
        nan = np.isnan(flat)
        nnan = np.bincount(np.repeat(np.arange(n), cnt)[nan], minlength=n) if nan.any() else np.zeros(n, int)
        lo_l, hi_l = [], []
        e = 0
        for c_i, nn, kl, kh in zip(cnt.tolist(), nnan.tolist(), lo_k.tolist(), hi_k.tolist()):
            seg = flat[e:e + c_i]
            e += c_i
            a = c_i - nn  # sorted, the row holds its a numbers, m - c_i infs, then its NaNs
            if a > kh:
                part = np.partition(seg, (kl, kh) if kh > kl else kl)
                lo_l.append(part[kl])
                hi_l.append(part[kh])
            else:
                vals_ = []
                for k in (kl, kh):
                    vals_.append(np.partition(seg, k)[k] if k < a else (np.inf if k < m - nn else np.nan))
                lo_l.append(vals_[0])
                hi_l.append(vals_[1])
        lo = np.array(lo_l, dtype=dt)
        hi = np.array(hi_l, dtype=dt)
    return np.where(cnt > 0, (lo + hi) / 2.0, np.nan)


def _masked_mad(res: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Robust std (1.4826 MAD) of ``res`` over ``mask`` per candidate, (N,) ndarray."""
    med = _masked_median(res, mask)
    mad = _masked_median(np.abs(res - np.nan_to_num(med)[:, None]), mask)
    return np.nan_to_num(1.4826 * mad, nan=0.0)


def _radial_misfit(res: np.ndarray, rho: np.ndarray, R: np.ndarray) -> np.ndarray:
    """RMS of the signal about its own azimuthal-mean profile inside 1.2 R (0.5 px bins)."""
    n = len(res)
    binw = 0.5
    m = rho <= 1.2 * R[:, None]
    nb = int(math.ceil(float((1.2 * R).max()) / binw)) + 2
    b = np.minimum((rho / binw).astype(np.int64), nb - 1)
    flat = np.arange(n)[:, None] * nb + b
    fm = flat[m]
    cnt = np.bincount(fm, minlength=n * nb).reshape(n, nb)
    tot = np.bincount(fm, weights=res[m], minlength=n * nb).reshape(n, nb)
    prof = tot / np.maximum(cnt, 1)
    # empty bins take the previous bin's value (forward fill: the last non-empty bin at or
    # before each one, bin 0 keeping its own)
    src = np.where(cnt > 0, np.arange(nb)[None, :], 0)
    src[:, 0] = 0
    src = np.maximum.accumulate(src, axis=1)
    prof = np.take_along_axis(prof, src, axis=1)
    t = np.clip(rho / binw - 0.5, 0, nb - 1.000001)
    i0 = np.floor(t).astype(np.int64)
    fr = t - i0
    base = np.arange(n)[:, None] * nb
    pf = prof.ravel()  # (flat take() is several times faster than 2-D indexing)
    model = pf.take(base + i0) * (1 - fr) + pf.take(base + np.minimum(i0 + 1, nb - 1)) * fr
    model = np.where(rho < binw, prof[:, :1], model)
    e = np.where(m, res - model, 0.0)
    return np.sqrt(np.sum(e**2, axis=1) / np.maximum(m.sum(axis=1), 1))


def _core_fraction_at(patches: list, rhos: list, R: np.ndarray, vext: float) -> np.ndarray:
    """Fraction of each blob's core (rho <= max(R / 2, 1)) at the value ``vext``, (N,) ndarray.

    Patches of one size are stacked (the same comparisons as blob by blob: radii in double,
    values in the patches' precision).
    """
    n = len(patches)
    out = np.zeros(n)
    by_shape: dict[tuple, list[int]] = {}
    for i, p in enumerate(patches):
        by_shape.setdefault((p.shape, p.dtype), []).append(i)
    for (_, pdt), idx in by_shape.items():
        P = np.stack([patches[i] for i in idx])
        Rh = np.stack([rhos[i] for i in idx])
        core = Rh <= np.maximum(0.5 * R[idx], 1.0)[:, None]
        cnt = core.sum(axis=1)
        hit = (core & (P >= pdt.type(vext))).sum(axis=1)
        out[idx] = np.where(cnt > 0, hit / np.maximum(cnt, 1), 0.0)
    return out
