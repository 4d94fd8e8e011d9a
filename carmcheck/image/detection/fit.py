"""Forward-model fit of BB shadows (sphere chord, blur, cubic background, scatter), vectorised over BBs."""

from __future__ import annotations

import functools
import math

import numpy as np

from carmcheck.image.detection.refine import _masked_median


#: background terms of the fit: 6 = quadratic, 10 = cubic (a quadratic leaves the anatomy's
#: curvature: noise-free floor 0.018 px against 0.011)
_FIT_BG_TERMS = 10

#: when a dict, each fit group appends its final Jacobian, mask and model (benchmarks: CRLB)
_FIT_TRACE: dict | None = None

#: when a list, the fit uses the whole Jacobian for its normal equations and appends the block
#: and the dense ones (tests: the block form is the same system)
_FIT_DENSE_NORMAL: list | None = None

#: Levenberg-Marquardt trials per iteration (damping raised after a rejected step)
_LM_TRIALS = 3

#: fit window radius, multiples of the BB radius (plus 2 px)
FIT_WINDOW = 1.8

#: fit iterations that start by reweighting with the model and dropping outliers
_FIT_REWEIGHT = (1, 3)

#: from the last reweighting on, a BB whose centre step is below this (px) and whose radius step
#: is below _FIT_TOL_R_PX (the radius sets the touching gaps) has converged and leaves the fit
_FIT_TOL_PX = 1e-3

_FIT_TOL_R_PX = 1e-2

#: step of the fit's radial profile grid, px
_FIT_STEP_U = 0.2

#: outliers of a fit window that form a cluster of at least this many pixels (8-connected) beyond
#: the BB's rim + _OBJECT_FAR_PX are an object's shadow: they are grown by _OBJECT_GROW_PX (its
#: blurred edge, ~3 blur sigmas), not into the BB's own rim + _OBJECT_NEAR_PX. On the tuning
#: renders with distractors: recall 99.0 -> 99.8 %, RMS 0.0555 -> 0.0511 px (tilted), the same
#: without distractors
_OBJECT_MIN_PX = 6

_OBJECT_GROW_PX = 5

_OBJECT_FAR_PX = 1.5

_OBJECT_NEAR_PX = 0.5


def _fit_profile(
    sig: np.ndarray, c0: np.ndarray, r0: np.ndarray, *, zero_level: float | None,
    inside: np.ndarray | None, others_xy: np.ndarray, others_r: np.ndarray, iters: int = 6,
    window: float = FIT_WINDOW, others_shape: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Least-squares fit of a BB shadow forward model, vectorised over BBs (Levenberg-Marquardt).

    The model of the fluence-like signal ``d = zero_level - sig`` (``-sig`` when additive) is

        d(p) = a(p) (1 - Q) + S Q,
        Q(rho) = G_sigma * q0,   q0(rho) = 1 - exp(-k sqrt(1 - rho^2 / R^2))   (rho < R)

    i.e. the local background ``a`` (a cubic surface: primary plus scatter) times the
    Beer-Lambert transmission of a sphere's chord ``2 sqrt(R^2 - rho^2)``, blurred by a Gaussian
    (focal spot, detector, pixel area; applied along the radius on a fine grid by FFT, exact for
    the centre by symmetry), where the BB removes the primary ``a - S`` but not the scatter ``S``
    (locally constant: scatter is far smoother than a BB). One scatter level instead of a free
    plane of contrast keeps the Cramer-Rao bound low (the plane's slope trades against the
    centre) while still following a fluence gradient across the BB, which biases a centroid.
    Parameters: centre, R, sigma, k, 10 background terms, S, by Levenberg-Marquardt from the
    centroid's estimate (at most ``iters`` iterations; a BB leaves the fit once its steps are
    below ``_FIT_TOL_PX`` / ``_FIT_TOL_R_PX`` after the last reweighting). Pixels are weighted
    by their Poisson variance (proportional to ``d``, from the model after the first pass);
    pixels outside the field, on a neighbouring candidate's shadow, or outliers (a screw
    crossing the window; 4.5 robust sigma, twice; a cluster of them grown by its blurred
    edge, ``_OBJECT_MIN_PX``) have weight 0.

    Parameters
    ----------
    sig : (H, W) ndarray
        BB-positive signal.
    c0 : (N, 2) ndarray
        Starting centres (x, y), px.
    r0 : (N,) ndarray
        Starting radii, px (window size).
    zero_level : float or None
        BB-positive signal where no X-rays arrive (multiplicative model), or None (additive).
    inside : (H, W) bool ndarray, optional
        Pixels usable as background (inside the field).
    others_xy, others_r : (K, 2), (K,) ndarray
        Every candidate's centre and radius; those near a BB (not itself) are masked out (a disc
        of ``1.05 r + 3`` px).
    iters : int
        Largest number of iterations.
    window : float
        Fit window radius, multiples of the BB's radius (plus 2 px).
    others_shape : ((K,) ndarray, (K, 2) ndarray), optional
        The candidates' roundness (sqrt(minor / major) second moment) and unit major axis
        (x, y): those less round than ``ELLIPSE_ROUNDNESS`` are masked as the ellipse of
        :func:`_ellipse_axes` (its semi-axes ``1.05 a + 3``, ``1.05 b + 3`` px) instead.

    Returns
    -------
    dict with centre (N, 2), radius, sigma, k, ok (finite, moved < 1.5 px, positive primary),
    chi (weighted RMS residual), amp (the primary the BB removes at its centre, in the units
    of chi) and swallowed (the fraction of the BB's own disc a neighbour's mask covers), all (N,).
    """
    n = len(c0)
    half_of = np.ceil(FIT_WINDOW * np.asarray(r0) + 4.0).astype(int)
    cls = np.ceil(half_of / 4.0).astype(int) * 4
    out = {"centre": np.array(c0, dtype=float, copy=True), "radius": np.array(r0, dtype=float, copy=True),
           "sigma": np.full(n, np.nan), "k": np.full(n, np.nan), "ok": np.zeros(n, bool),
           "chi": np.full(n, np.nan), "amp": np.full(n, np.nan), "swallowed": np.zeros(n),
           "rim": np.full(n, np.nan)}
    # one group per window size, a size within 20 % of a larger group's joining it (a group's
    # fixed cost exceeds fitting a few BBs in a slightly larger window)
    groups = []
    for hs in np.unique(cls)[::-1]:
        if groups and hs >= 0.8 * groups[-1][0]:
            groups[-1][1].append(hs)
        else:
            groups.append((hs, [hs]))
    for hs, members in groups:
        idx = np.nonzero(np.isin(cls, members))[0]
        part = _fit_group(sig, c0[idx], r0[idx], idx, half=int(hs), zero_level=zero_level, inside=inside,
                          others_xy=others_xy, others_r=others_r, iters=iters, window=window,
                          others_shape=others_shape)
        for key, v in part.items():
            out[key][idx] = v
    return out


#: neighbours less round than this (sqrt(minor / major) second moment) are masked out of a BB's fit
#: as an ellipse along their major axis (:func:`_ellipse_axes`), rounder ones as a disc
ELLIPSE_ROUNDNESS = 0.9


def _ellipse_axes(r: np.ndarray, roundness: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Semi-axes (a, b) = (r, q r) of an elongated blob: its disc narrowed across its major axis.

    ``r`` (N,) the half-maximum radius, ``q`` (N,) its roundness (sqrt(minor / major) second
    moment inside 0.9 r), clipped at 0.3. A band (a piece of a screw) crossing that window has a
    roundness of 0.9-1.04 times its half-width over r (uniform to elliptical cross-section), so
    b is about its half-width. Along the axis nothing is known beyond the blob's windows: the disc's
    r, as before. (Measured on 264 tuning renders and the held-out ones, with distractors: the
    ellipse of the moments' own axes ratio, b = sqrt(q) r, was 20-40 % wider than the screws; the
    one with the disc's area, a = r / q, reached past a screw's end onto 2 held-out BBs.)
    """
    return np.asarray(r, dtype=float), r * np.clip(roundness, 0.3, 1.0)


def directional_radius(r: np.ndarray, roundness: np.ndarray, axis: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """A blob's extent from its centre along ``towards`` (N, 2), (N,) ndarray.

    The disc's ``r`` for blobs at least ``ELLIPSE_ROUNDNESS`` round, else the radius of the
    ellipse of :func:`_ellipse_axes` (major axis ``axis`` (N, 2), unit (x, y)) in that direction.
    Never more than ``r``.
    """
    r = np.asarray(r, dtype=float)
    out = r.copy()
    ell = np.asarray(roundness) < ELLIPSE_ROUNDNESS
    if np.any(ell):
        a, b = _ellipse_axes(r[ell], np.asarray(roundness)[ell])
        t = np.asarray(towards, dtype=float)[ell]
        n = np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-12)
        u = np.asarray(axis, dtype=float)[ell]
        cu = (t[:, 0] * u[:, 0] + t[:, 1] * u[:, 1]) / n
        cv = (t[:, 1] * u[:, 0] - t[:, 0] * u[:, 1]) / n
        out[ell] = a * b / np.sqrt((b * cu) ** 2 + (a * cv) ** 2)
    return out


def _grow_objects(bad, gx, gy, ogx, ogy, half, ox, oy, R) -> np.ndarray:
    """The pixels of a fit window next to an object's outliers (see ``_OBJECT_MIN_PX``).

    Parameters
    ----------
    bad : (N, M) bool ndarray
        Outlier pixels of each BB's window, in the window's pixel order (``gx, gy`` (M,) offsets
        from the window's centre pixel, ``ogx, ogy`` the same as integers, within ``half``).
    ox, oy, R : (N,) ndarray
        The BBs' current centres (relative to the window's centre pixel) and radii, px.

    Returns
    -------
    (N, M) bool ndarray
        Pixels within ``_OBJECT_GROW_PX`` of a cluster of at least ``_OBJECT_MIN_PX`` outliers
        beyond ``R + _OBJECT_FAR_PX``, and beyond ``R + _OBJECT_NEAR_PX`` themselves.
    """
    import cv2

    grown = np.zeros_like(bad)
    rows = np.nonzero(np.count_nonzero(bad, axis=1) >= _OBJECT_MIN_PX)[0]  # (most windows have none)
    if len(rows) == 0:
        return grown
    rho = np.hypot(gx[None] - ox[rows, None], gy[None] - oy[rows, None])
    seed = bad[rows] & (rho > (R[rows] + _OBJECT_FAR_PX)[:, None])
    big_rows = np.count_nonzero(seed, axis=1) >= _OBJECT_MIN_PX
    rows, rho, seed = rows[big_rows], rho[big_rows], seed[big_rows]
    if len(rows) == 0:
        return grown
    # the windows' squares stacked into one image, each padded by the growth: no cluster or
    # growth crosses from one BB's window into the next
    g = _OBJECT_GROW_PX
    P = 2 * (half + g) + 1
    flat = (ogy + half + g) * P + (ogx + half + g)
    G = np.zeros((len(rows), P * P), np.uint8)
    G[:, flat] = seed
    G = G.reshape(len(rows) * P, P)
    _, lab, stats, _ = cv2.connectedComponentsWithStats(G, connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= _OBJECT_MIN_PX
    big[0] = False  # (the background)
    G = big[lab].astype(np.uint8)
    G = cv2.dilate(G, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * g + 1, 2 * g + 1)),
                   borderType=cv2.BORDER_CONSTANT, borderValue=0)
    grown[rows] = G.reshape(len(rows), P * P)[:, flat].astype(bool) & (rho > (R[rows] + _OBJECT_NEAR_PX)[:, None])
    return grown


def _run_medians(flat: np.ndarray, cnt: np.ndarray, width: int) -> np.ndarray:
    """Medians of consecutive runs of ``flat``, ``cnt`` values each, (N,) float64.

    The runs are the masked entries of the rows (``width`` wide) of a float64 array, row by
    row; the values are those of :func:`_masked_median` on that array and mask (NaNs sort after
    the +inf that stands for each unmasked entry).
    """
    out = np.full(len(cnt), np.nan)
    e = 0
    for i, c in enumerate(cnt.tolist()):
        if c:
            seg = flat[e:e + c]
            kl, kh = (c - 1) // 2, c // 2
            part = np.partition(seg, (kl, kh))  # (a pair of kth: ~3x faster than one, numpy 2.4)
            lo, hi = part[kl], part[kh]
            if np.isnan(hi):  # past the row's numbers: the unmasked entries' +inf, then its NaNs
                nn = int(np.count_nonzero(np.isnan(seg)))
                lo, hi = ((v if not np.isnan(v) else (np.inf if kk < width - nn else np.nan))
                          for v, kk in ((lo, kl), (hi, kh)))
            out[i] = (lo + hi) / 2.0
        e += c
    return out


def _fit_noise(z: np.ndarray, mod: np.ndarray, mask: np.ndarray, *, squared: bool) -> tuple[np.ndarray, np.ndarray]:
    """The outlier test's scales: ``_masked_mad(z, mask)`` and the level floor, (N,) each.

    The level is ``sqrt(|median of mod|)`` over ``mask`` (squared when ``squared``); it only
    matters where 0.01 of it exceeds the robust sigma, so it is 0 (the same maximum) where
    0.01 of the same of ``max |mod|`` does not, and the median is taken on the other rows only.
    Both medians of the MAD read one gather of the masked values of ``z``.
    """
    n, width = z.shape
    cnt = np.count_nonzero(mask, axis=1)
    sel = np.flatnonzero(mask)  # row-major: each row's masked entries in turn
    zf = z.ravel().take(sel)
    med = _run_medians(zf, cnt, width)
    dev = np.abs(zf - np.repeat(np.nan_to_num(med), cnt))
    sd = np.nan_to_num(1.4826 * _run_medians(dev, cnt, width), nan=0.0)
    top = np.sqrt(np.max(np.where(mask, np.abs(mod), 0.0), axis=1, initial=0.0))
    if squared:
        top = top**2
    lvl = np.zeros(n)
    need = ~(sd >= 0.01 * top)  # (and NaN levels)
    if np.any(need):
        lv = np.sqrt(np.abs(np.nan_to_num(_masked_median(mod[need], mask[need]))))
        lvl[need] = lv**2 if squared else lv
    return sd, lvl


def _fft_size(n: int) -> int:
    """The smallest even 5-smooth integer >= n (a fast FFT length)."""
    m = max(int(n) + (int(n) & 1), 2)
    while True:
        r = m
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        if r == 1:
            return m
        m += 2


def _fit_basis(half: int):
    """Pixel offsets and basis matrices of a fit window of half-size ``half``, read-only.

    Cached for the window sizes of ordinary BBs (the same few recur in every image); the very
    large windows of an extreme diameter range are built each time.
    """
    if half <= 72:  # <= 7 MB each
        return _fit_basis_cached(half)
    return _fit_basis_cached.__wrapped__(half)


@functools.lru_cache(maxsize=16)
def _fit_basis_cached(half: int):
    """:func:`_fit_basis`, built.

    The P*P pixels of the square are ordered by distance from its centre (ties in raster order),
    so that a disc about the centre is a prefix of them. Returns ``dist`` (P*P,) float64, their
    distances (ascending); ``gx, gy`` (P*P,) float64 and ``ogx, ogy`` (P*P,) int64, their
    offsets; the background basis ``A`` (P*P, na) (cubic, coordinates scaled by ``half`` for
    conditioning), the monomials ``AA`` (P*P, nm) its products of pairs of columns are, and the
    map ``pmap`` from the upper triangle's pairs ``(tri_i, tri_j)`` to those monomials; the
    radial grid: its length ``L`` and, in FFT order, ``au`` (L,) radii and ``fq`` (L // 2 + 1,)
    frequencies (step ``_FIT_STEP_U`` px).
    """
    off = np.arange(-half, half + 1)
    gy, gx = np.meshgrid(off.astype(float), off.astype(float), indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    order = np.argsort(gx * gx + gy * gy, kind="stable")
    gx, gy = gx[order], gy[order]
    dist = np.hypot(gx, gy)
    # (1, u, v, u^2, u v, v^2, u^3, u^2 v, u v^2, v^3)[:_FIT_BG_TERMS], (P*P, na)
    u, v = gx / half, gy / half
    up = np.cumprod(np.vstack([np.ones_like(u), np.repeat(u[None], 6, axis=0)]), axis=0)  # u^0 .. u^6
    vp = np.cumprod(np.vstack([np.ones_like(v), np.repeat(v[None], 6, axis=0)]), axis=0)
    ex = np.array([(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3)])[:_FIT_BG_TERMS]
    A = np.ascontiguousarray((up[ex[:, 0]] * vp[ex[:, 1]]).T)
    tri_i, tri_j = np.triu_indices(A.shape[1])
    # products of basis pairs are the monomials u^i v^j up to twice the degree: A^T W A from
    # (N, M) x (M, 28) and a gather, (M, na (na + 1) / 2) never formed
    pe = ex[tri_i] + ex[tri_j]
    mono, pmap = np.unique(pe[:, 0] * 16 + pe[:, 1], return_inverse=True)
    AA = np.ascontiguousarray((up[mono // 16] * vp[mono % 16]).T)  # (P*P, number of monomials)
    # the grid's period: the profile is read out to the shadow's pixels (r0 + 8 px, + a centre
    # move); there the periodic images of the disc (R <= 1.5 r0) blurred by the widest Gaussian
    # (sigma <= 4 px) are below 8 sigma of tail (exp(-32)); r0 <= (half - 4) / FIT_WINDOW
    r0m = max(half - 4.0, 1.0) / FIT_WINDOW
    L = _fft_size(math.ceil(max(2.5 * r0m + 42.0, 3.0 * r0m + 2.0) / _FIT_STEP_U))
    au = np.abs((np.arange(L) - L * (np.arange(L) >= L // 2)) * _FIT_STEP_U)  # FFT order: 0, h, ..., -h
    fq = np.fft.rfftfreq(L, d=_FIT_STEP_U)
    ogx, ogy = gx.astype(np.int64), gy.astype(np.int64)
    for a in (dist, gx, gy, ogx, ogy, A, AA, tri_i, tri_j, pmap, au, fq):
        a.flags.writeable = False
    return dist, gx, gy, ogx, ogy, A, AA, tri_i, tri_j, pmap, L, au, fq


#: the ring just outside a BB's rim that :func:`_rim_excess` reads, px beyond its half-maximum
#: radius, and the ring of its local background
RIM_RING_PX = (1.5, 2.5)

_RIM_BACKGROUND_PX = (5.0, 10.0)


def _rim_excess(d, mask, gx, gy, dist, ox, oy, r0) -> np.ndarray:
    """How much of a BB's own contrast lies just outside its rim: a dense object touching it.

    The 90th percentile, over the pixels of ``mask`` in the ring ``RIM_RING_PX`` beyond ``r0``
    (the half-maximum radius) about the centre ``(ox, oy)``, of the signal above the local
    background (the median of the ring ``_RIM_BACKGROUND_PX``) in units of the BB's contrast
    (the background minus the mean inside 0.35 ``r0``). A BB's own blurred edge gives up to ~0.3
    there (tuning renders); a screw's end or a wire touching the rim, 0.4-0.9, while the fit's
    cubic background may absorb it without any outlier. Pixels on a known neighbour are not in
    ``mask``: that case is the touching test's. NaN where the rings hold too few pixels.

    Parameters
    ----------
    d : (N, M) ndarray
        Fluence-like signal of each BB's window (a BB lowers it), pixels in ``gx, gy`` (M,) order,
        at distances ``dist`` (M,) (ascending) from the window's centre pixel.
    mask : (N, M) bool ndarray
    ox, oy, r0 : (N,) ndarray
        Centres relative to the window's centre pixel, and half-maximum radii, px.
    """
    off = float(np.max(np.hypot(ox, oy), initial=0.0)) + 0.01

    def cols(lo, hi):  # the run of pixels that can lie between lo and hi (N,) from the centres
        k0 = int(np.searchsorted(dist, float(np.min(lo)) - off, side="left"))
        return k0, max(int(np.searchsorted(dist, float(np.max(hi)) + off, side="right")), k0)

    def rho(k0, k1):
        return np.hypot(gx[None, k0:k1] - ox[:, None], gy[None, k0:k1] - oy[:, None])

    k0, k1 = cols(r0 + RIM_RING_PX[0], r0 + RIM_RING_PX[1])
    b0, b1 = cols(r0 + _RIM_BACKGROUND_PX[0], r0 + _RIM_BACKGROUND_PX[1])
    c1 = cols(0.0, np.maximum(0.35 * r0, 1.0))[1]
    rr = rho(k0, k1)
    ring = mask[:, k0:k1] & (rr > (r0 + RIM_RING_PX[0])[:, None]) & (rr < (r0 + RIM_RING_PX[1])[:, None])
    rb = rho(b0, b1)
    bgm = mask[:, b0:b1] & (rb > (r0 + _RIM_BACKGROUND_PX[0])[:, None]) & (rb < (r0 + _RIM_BACKGROUND_PX[1])[:, None])
    core = rho(0, c1) <= np.maximum(0.35 * r0, 1.0)[:, None]
    bg = _masked_median(d[:, b0:b1], bgm)
    contrast = bg - np.sum(d[:, :c1] * core, axis=1) / np.maximum(np.count_nonzero(core, axis=1), 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(ring, (bg[:, None] - d[:, k0:k1]) / contrast[:, None], -np.inf)
    cnt = np.count_nonzero(ring, axis=1)
    srt = np.sort(v, axis=1)  # each row's ring values last
    k = srt.shape[1] - cnt + np.floor(0.9 * np.maximum(cnt - 1, 0)).astype(int)
    if srt.shape[1] == 0:
        return np.full(len(srt), np.nan)
    out = srt[np.arange(len(srt)), np.clip(k, 0, srt.shape[1] - 1)]
    return np.where((cnt >= 8) & (np.count_nonzero(bgm, axis=1) >= 8) & (contrast > 0), out, np.nan)


def _fit_group(sig, c0, r0, idx, *, half, zero_level, inside, others_xy, others_r, iters, window=FIT_WINDOW,
               others_shape=None):
    h, w = sig.shape
    n = len(c0)
    dist, gx, gy, ogx, ogy, A, AA, tri_i, tri_j, pmap, L, au, fq = _fit_basis(half)
    # pixels by distance from the centre: the widest window (+ a centre move) is a prefix of
    # them; the shadow (Q > 0) is within the first Mi, beyond them (6 blur sigmas and a centre
    # move out) the model is the background alone
    M = int(np.searchsorted(dist, float(np.max(window * r0 + 2.0)) + 1.5, side="right"))
    Mi = min(int(np.searchsorted(dist, float(np.max(r0)) + 8.0, side="right")), M)  # (of the window's pixels)
    gx, gy, ogx, ogy, A, AA = gx[:M], gy[:M], ogx[:M], ogy[:M], A[:M], AA[:M]
    gxi, gyi = gx[:Mi], gy[:Mi]
    ix = np.clip(np.rint(c0[:, 0]).astype(np.int64), 0, w - 1)
    iy = np.clip(np.rint(c0[:, 1]).astype(np.int64), 0, h - 1)
    rows = np.clip(iy[:, None] + ogy[None, :], 0, h - 1)
    cols = np.clip(ix[:, None] + ogx[None, :], 0, w - 1)
    fi = rows * w + cols
    s = (sig.take(fi) if sig.flags.c_contiguous else sig[rows, cols]).astype(np.float64)
    d = (zero_level - s) if zero_level is not None else -s
    ox0 = c0[:, 0] - ix
    oy0 = c0[:, 1] - iy
    dx0, dy0 = gx[None] - ox0[:, None], gy[None] - oy0[:, None]
    m = dx0 * dx0 + dy0 * dy0 <= ((window * r0 + 2.0) ** 2)[:, None]
    if inside is not None:
        m &= inside.take(fi) if inside.flags.c_contiguous else inside[rows, cols]
    # neighbouring candidates' shadows (and their blur) are no part of this BB's background
    oxy = np.asarray(others_xy, dtype=float).reshape(-1, 2)
    orr = np.asarray(others_r, dtype=float)
    dj = np.hypot(oxy[:, 0, None] - c0[None, :, 0], oxy[:, 1, None] - c0[None, :, 1])  # (K, N)
    ell = None
    if others_shape is not None:
        rnd, axis = (np.asarray(v, dtype=float) for v in others_shape)
        ell = rnd < ELLIPSE_ROUNDNESS
    near = (dj > 0.5 * r0[None, :]) & (dj < half + orr[:, None] + 4.0)
    pj, pi = np.nonzero(near)  # (neighbour, BB) pairs
    if len(pi):
        px = (ix[pi, None] + gx[None, :]) - oxy[pj, 0, None]
        py = (iy[pi, None] + gy[None, :]) - oxy[pj, 1, None]
        covered = np.hypot(px, py) <= (1.05 * orr[pj] + 3.0)[:, None]
        if ell is not None and ell[pj].any():
            # an elongated neighbour (a piece of a screw or wire) as its disc narrowed across its
            # axis to about its half-width (_ellipse_axes): the disc reached far beside it
            e = np.flatnonzero(ell[pj])
            k = pj[e]
            a, b = _ellipse_axes(orr[k], rnd[k])
            u = axis[k]
            pu = px[e] * u[:, 0, None] + py[e] * u[:, 1, None]
            pv = py[e] * u[:, 0, None] - px[e] * u[:, 1, None]
            A_, B_ = (1.05 * a + 3.0)[:, None], (1.05 * b + 3.0)[:, None]
            covered[e] = (pu / A_) ** 2 + (pv / B_) ** 2 <= 1.0
        hit = np.zeros_like(m)
        np.logical_or.at(hit, pi, covered)
        m &= ~hit
        own = dx0 * dx0 + dy0 * dy0 <= (r0 * r0)[:, None]
        swallowed = np.count_nonzero(hit & own, axis=1) / np.maximum(np.count_nonzero(own, axis=1), 1)
    else:
        swallowed = np.zeros(n)
    m_free = m.copy()  # the window's pixels in the field and off the neighbours (for _rim_excess)
    # background basis: cubic a(p), A (M, na); parameter order: x, y, R, sigma, k, the na
    # background terms, S; "V" rows: x, y, R, sigma, k, S
    na = A.shape[1]
    npar = 6 + na
    pv = np.array([0, 1, 2, 3, 4, 5 + na])
    pa = np.arange(5, 5 + na)

    # the blurred radial profile on a fine grid (FFT convolution, the Gaussian's transform is
    # analytic), interpolated at each pixel's radius: exact up to the 1-D (radial) blur
    step_u = _FIT_STEP_U
    Lh = L // 2  # the tables keep u >= 0: radii up to (Lh - 1) step_u
    # the sphere's profile is 0 beyond R <= 1.5 r0: computed on the first K grid radii only (the
    # grid is even: sample L - j is sample j)
    K = min(int(np.searchsorted(au[:Lh + 1], 1.5 * float(np.max(r0)), side="right")) + 1, Lh + 1)
    auk = au[:K]
    rows_l = np.arange(n) * Lh

    def even(hp):
        # (N, K) samples at u = 0 .. (K - 1) step_u -> the (N, L) even sequence, 0 elsewhere
        full = np.zeros((len(hp), L))
        full[:, :K] = hp
        full[:, L - K + 1:] = hp[:, :0:-1]
        return full

    def table(T):
        # (N, L) real table -> (N, Lh) complex: value + 1j (next value - value), so that one
        # take() per pixel reads both ends of its interval
        P = np.empty((len(T), Lh), complex)
        P.real = T[:, :Lh]
        np.subtract(T[:, 1:Lh + 1], T[:, :Lh], out=P.imag)
        return P.ravel()

    def shape(ox, oy, R, sg, k):
        # Q over the shadow's pixels and what its derivatives reuse, (N, Mi), (N, K) and (N, L)
        dx = gxi[None] - ox[:, None]
        dy = gyi[None] - oy[:, None]
        rho = dx * dx
        rho += dy * dy
        np.sqrt(rho, out=rho)  # (np.hypot is ~2x slower; no overflow or underflow here)
        qn = auk[None, :] / R[:, None]
        ch = np.sqrt(np.clip(1.0 - qn * qn, 0.0, None))
        e = np.exp(-k[:, None] * ch)
        disk = qn < 1.0
        G = np.exp(-2.0 * math.pi**2 * (sg[:, None] * fq[None, :]) ** 2)
        F0 = np.fft.rfft(even(np.where(disk, 1.0 - e, 0.0)), axis=1) * G
        T0 = table(np.fft.irfft(F0, n=L, axis=1))
        pos = rho / step_u
        i0 = np.minimum(pos.astype(np.int64), Lh - 2)
        fr = pos - i0
        v = T0.take(i0 + rows_l[:len(ox), None])  # flat take() is several times faster than 2-D indexing
        # (dx, dy and G are cheaper to recompute for the Jacobian than to carry through steps)
        return {"rho": rho, "i0": i0, "fr": fr, "Q": v.real + v.imag * fr, "F0": F0,
                "ke": np.where(disk, ch * e, 0.0)}

    def jacobian(st, bq, ox, oy, R, sg, out):
        # the 5 shape columns -bq dQ/dp (p = x, y, R, sigma, k) into out (N, 5, Mi)
        F0 = st["F0"]
        nr = len(R)
        G = np.exp(-2.0 * math.pi**2 * (sg[:, None] * fq[None, :]) ** 2)
        # the radial, blur and k derivatives' spectra, (3 N, L // 2 + 1): one inverse FFT, one
        # table and one take() for the three (per-call overhead dominates at these sizes)
        spec = np.empty((3 * nr, F0.shape[1]), complex)
        np.multiply(F0, 2j * math.pi * fq[None, :], out=spec[:nr])
        np.multiply(F0, -4.0 * math.pi**2 * sg[:, None] * fq[None, :] ** 2, out=spec[nr:2 * nr])
        np.multiply(np.fft.rfft(even(st["ke"]), axis=1), G, out=spec[2 * nr:])
        tabs = table(np.fft.irfft(spec, n=L, axis=1))
        flat = st["i0"] + rows_l[:nr, None]
        v = tabs.take(np.stack([flat, flat + nr * Lh, flat + 2 * nr * Lh]))
        Qr, Qs, Qk = v.real + v.imag * st["fr"][None]
        rho = st["rho"]
        c = bq * Qr / np.maximum(rho, 1e-9)
        np.multiply(c, np.subtract(gxi[None], ox[:, None], out=out[:, 0]), out=out[:, 0])
        np.multiply(c, np.subtract(gyi[None], oy[:, None], out=out[:, 1]), out=out[:, 1])
        o2 = np.multiply(rho, Qr, out=out[:, 2])  # -bq dQ/dR (Q depends on rho / R, sigma / R)
        o2 += sg[:, None] * Qs
        o2 *= bq
        o2 /= R[:, None]
        nbq = -bq
        np.multiply(nbq, Qs, out=out[:, 3])
        np.multiply(nbq, Qk, out=out[:, 4])
        return out

    def evaluate(d_, lin, Q, Wt_):
        # background a, primary a - S, residual and cost at given parameters
        # (N, M) background and residual; Q and the primary (N, Mi)
        a = lin[:, :na] @ A.T
        bq = a[:, :Mi] - lin[:, na:]
        res = np.subtract(d_, a, out=a)
        res[:, :Mi] += bq * Q  # model a (1 - Q) + S Q
        return bq, res, np.vecdot(Wt_ * res, res)

    def weights(m_, level, floor_):
        if zero_level is None:
            return m_.astype(float)
        return m_ / np.maximum(level, floor_)

    # initial linear parameters: weighted LS with the initial profile
    R = np.asarray(r0, dtype=float) * 0.95
    sg = np.full(n, 1.0)
    k = np.full(n, 2.0)
    ox, oy = ox0.copy(), oy0.copy()
    dpos = np.where(m, d, np.nan)
    floor = 1e-3 * np.nanmax(np.abs(dpos), axis=1, initial=0.0)[:, None] + 1e-12 if zero_level is not None \
        else np.zeros((n, 1))
    Wt = weights(m, d, floor)
    st = shape(ox, oy, R, sg, k)
    Q = np.zeros_like(d)
    Q[:, :Mi] = st["Q"]
    P1 = 1.0 - Q
    w1 = Wt * P1
    Hl = np.empty((n, na + 1, na + 1))
    hh = ((w1 * P1) @ AA)[:, pmap]
    Hl[:, tri_i, tri_j] = hh
    Hl[:, tri_j, tri_i] = hh
    Hl[:, :na, na] = Hl[:, na, :na] = (w1 * Q) @ A
    Hl[:, na, na] = np.vecdot(Wt * Q, Q)
    gl = np.concatenate([(w1 * d) @ A, np.vecdot(Wt * Q, d)[:, None]], axis=1)
    lin = np.linalg.solve(Hl + np.eye(na + 1)[None] * 1e-9, gl[..., None])[..., 0]
    bq, res, cur = evaluate(d, lin, st["Q"], Wt)
    lam = np.full(n, 1e-3)
    hh_out = Wt[:, Mi:] @ AA[Mi:]  # the background block's part beyond the shadow (P1 = 1)

    # the BBs still iterating: their rows of every working array; the others are final in out_*
    act = np.arange(n)
    dA, mA, fA, r0A = d, m.copy(), floor, np.asarray(r0, dtype=float)
    fin = {"ox": ox.copy(), "oy": oy.copy(), "R": R.copy(), "sg": sg.copy(), "k": k.copy(),
           "lin": lin.copy(), "cur": cur.copy()}
    last_rw = max(r for r in _FIT_REWEIGHT if r < iters) if any(r < iters for r in _FIT_REWEIGHT) else 0
    eye = np.eye(npar)[None]
    buf = None
    for it in range(iters):
        na_ = len(act)
        if na_ == 0:
            break
        if it in _FIT_REWEIGHT:
            # reweight with the model (unbiased variance), and drop outliers (dense objects,
            # the edge of a neighbouring shadow) at 4.5 robust sigma; the floor (1 % of the
            # background) keeps a noise-free image from clipping the profile's own small misfit
            mod = dA - res
            Wt = weights(mA, mod, fA)
            z = res * np.sqrt(Wt)
            sd, lvl = _fit_noise(z, mod, mA, squared=zero_level is None)
            bad = np.abs(z) > 4.5 * np.maximum(sd, 0.01 * lvl)[:, None]
            # a dense object in the window (screw, clip): its blurred edge is no outlier pixel by
            # pixel but bends the background; its outliers, grown, take the edge out too
            bad |= _grow_objects(bad & mA, gx, gy, ogx, ogy, half, ox, oy, R) & mA
            mA &= ~bad
            Wt[bad] = 0.0  # = weights(mA, mod, fA)
            hh_out = Wt[:, Mi:] @ AA[Mi:]
            cur = np.vecdot(Wt * res, res)
            m[act] = mA
        Q = st["Q"]
        # normal equations by blocks (the (N, M, 16) Jacobian is never formed): the rows V = shape
        # columns and Q (the S column), and the background columns A (1 - Q)
        if buf is None or buf.shape[0] != na_:
            buf = np.empty((na_, 7, Mi))
            vw = np.empty((na_, 6, Mi))  # (reused: no fresh pages for the largest temporaries)
        jacobian(st, bq, ox, oy, R, sg, buf[:, :5])
        buf[:, 5] = Q
        buf[:, 6] = res[:, :Mi]
        Wi = Wt[:, :Mi]
        VW = np.multiply(buf[:, :6], Wi[:, None, :], out=vw)
        HV = VW @ buf.transpose(0, 2, 1)  # (N, 6, 7): V W V^T and V W r
        P1 = 1.0 - Q
        VW *= P1[:, None, :]
        hva = VW @ A[:Mi]  # (N, 6, na)
        w1 = Wi * P1
        hh = ((w1 * P1) @ AA[:Mi] + hh_out)[:, pmap]
        H = np.empty((na_, npar, npar))
        H[:, pv[:, None], pv[None, :]] = HV[:, :, :6]
        H[:, pv[:, None], pa[None, :]] = hva
        H[:, pa[:, None], pv[None, :]] = hva.transpose(0, 2, 1)
        H[:, 5 + tri_i, 5 + tri_j] = hh
        H[:, 5 + tri_j, 5 + tri_i] = hh
        g = np.empty((na_, npar))
        g[:, pv] = HV[:, :, 6]
        g[:, pa] = (w1 * buf[:, 6]) @ A[:Mi] + (Wt[:, Mi:] * res[:, Mi:]) @ A[Mi:]
        if _FIT_DENSE_NORMAL is not None:  # reference: the whole Jacobian (tests compare the two)
            J = np.zeros((na_, len(gx), npar))
            J[:, :Mi, :5] = buf[:, :5].transpose(0, 2, 1)
            J[:, :, 5:5 + na] = A[None]
            J[:, :Mi, 5:5 + na] *= P1[..., None]
            J[:, :Mi, 5 + na] = Q
            JWt = (J * Wt[..., None]).transpose(0, 2, 1)
            H_ref, g_ref = JWt @ J, (JWt @ res[..., None])[..., 0]
            _FIT_DENSE_NORMAL.append((H, g, H_ref, g_ref))
            H, g = H_ref, g_ref
        dg = np.einsum("nii->ni", H)
        final = it >= last_rw  # the weights are final: a BB whose step is negligible has converged
        conv = np.zeros(na_, bool)
        sub = np.arange(na_)  # the BBs whose step was not taken yet
        for trial in range(_LM_TRIALS):
            Hd = H[sub] + (lam[sub, None] * np.maximum(dg[sub], 1e-12))[:, :, None] * eye + eye * 1e-12
            step = np.linalg.solve(Hd, g[sub][..., None])[..., 0]
            mv = np.maximum(np.hypot(step[:, 0], step[:, 1]), np.abs(step[:, 2]) * (_FIT_TOL_PX / _FIT_TOL_R_PX))
            if final and trial == 0:
                # no trial for a negligible step: it changes the cost at rounding level
                small = mv < _FIT_TOL_PX
                conv[sub[small]] = True
                sub, step, mv = sub[~small], step[~small], mv[~small]
                if len(sub) == 0:
                    break
            nox, noy = ox[sub] + step[:, 0], oy[sub] + step[:, 1]
            nR = np.clip(R[sub] + step[:, 2], 0.5 * r0A[sub], 1.5 * r0A[sub])
            nsg = np.clip(sg[sub] + step[:, 3], 0.3, 4.0)
            nk = np.clip(k[sub] + step[:, 4], 0.05, 8.0)
            nlin = lin[sub] + step[:, 5:]
            nst = shape(nox, noy, nR, nsg, nk)
            whole = len(sub) == na_  # (every BB: no (N, M) copies)
            nbq, nres, new = evaluate(dA if whole else dA[sub], nlin, nst["Q"], Wt if whole else Wt[sub])
            better = new <= cur[sub]
            b, ok_ = sub[better], better
            if len(b):
                if len(b) == na_:  # every BB took its first step: the trial's arrays are the state
                    st, bq, res = nst, nbq, nres
                else:
                    for key, val in nst.items():
                        st[key][b] = val[ok_]
                    bq[b] = nbq[ok_]
                    res[b] = nres[ok_]
                ox[b], oy[b], R[b], sg[b], k[b] = nox[ok_], noy[ok_], nR[ok_], nsg[ok_], nk[ok_]
                lin[b] = nlin[ok_]
                cur[b] = new[ok_]
                lam[b] = np.maximum(lam[b] / 4.0, 1e-7)
                if final:
                    conv[b[mv[ok_] < _FIT_TOL_PX]] = True
            lam[sub[~better]] *= 8.0
            sub = sub[~better]
            if len(sub) == 0:
                break
        if final:
            conv[sub] = True  # no step taken after the last trial: it did not move
        if it == iters - 1:
            conv[:] = True
        if np.any(conv):
            # converged BBs leave the working arrays
            fi = act[conv]
            for key, val in (("ox", ox), ("oy", oy), ("R", R), ("sg", sg), ("k", k), ("lin", lin), ("cur", cur)):
                fin[key][fi] = val[conv]
            keep = ~conv
            act = act[keep]
            ox, oy, R, sg, k, lin, cur, lam = ox[keep], oy[keep], R[keep], sg[keep], k[keep], lin[keep], \
                cur[keep], lam[keep]
            dA, mA, fA, r0A, Wt, bq, res = dA[keep], mA[keep], fA[keep], r0A[keep], Wt[keep], bq[keep], res[keep]
            hh_out = hh_out[keep]
            st = {key: val[keep] for key, val in st.items()}
    ox, oy, R, sg, k, lin, cur = (fin[key] for key in ("ox", "oy", "R", "sg", "k", "lin", "cur"))
    if _FIT_TRACE is not None:
        # the Jacobian at a blur reduced by "deblur" (the part applied after the quantum noise)
        sg = np.sqrt(np.maximum(sg**2 - _FIT_TRACE.get("deblur", 0.0) ** 2, 0.04))
        st = shape(ox, oy, R, sg, k)
        bq, res, _ = evaluate(d, lin, st["Q"], np.ones_like(d))
        Jn = np.zeros((n, 5, len(gx)))
        jacobian(st, bq, ox, oy, R, sg, Jn[:, :, :Mi])
        Q = np.zeros_like(d)
        Q[:, :Mi] = st["Q"]
        J = np.concatenate([Jn.transpose(0, 2, 1), A[None] * (1.0 - Q)[..., None], Q[..., None]],
                           axis=2)
        _FIT_TRACE.setdefault("fits", []).append({"J": J, "m": m, "d": d, "model": d - res})
    centre = np.column_stack([ix + ox, iy + oy])
    moved = np.hypot(centre[:, 0] - c0[:, 0], centre[:, 1] - c0[:, 1])
    chi = np.sqrt(cur / np.maximum(m.sum(axis=1), 1))
    ok = np.all(np.isfinite(centre), axis=1) & (moved < 1.5) & (lin[:, 0] - lin[:, na] > 0)
    # the primary the BB removes at its centre, in the units of chi (the weights' square root)
    amp = lin[:, 0] - lin[:, na]
    if zero_level is not None:
        amp = amp / np.sqrt(np.maximum(lin[:, 0], 1e-12))
    rim = _rim_excess(d, m_free, gx, gy, dist[:M], centre[:, 0] - ix, centre[:, 1] - iy, np.asarray(r0, dtype=float))
    return {"centre": centre, "radius": R, "sigma": sg, "k": k, "ok": ok, "chi": chi, "amp": amp,
            "swallowed": swallowed, "rim": rim}
