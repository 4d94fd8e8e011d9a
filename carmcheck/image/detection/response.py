"""The detector's response from the image's own noise (photon transfer): a white knee, linearised.

A linear detector's quantum noise has a variance that grows linearly with the fluence-like level
``d`` (``var = alpha d + beta``: Poisson plus electronic noise). A video chain that compresses the
whites (a soft knee before the converter) keeps the levels' order but shrinks their steps by the
slope ``h'`` of its response, and the measured noise with them: the ratio of the measured variance
to the linear line is ``h'^2``. A soft knee ``v' = K + m tanh((v - K) / m)`` has the slope
``1 - ((v' - K) / m)^2`` at the measured level ``v'``; its two parameters are fitted to the
ratios of the levels above the linear range, and the knee is undone with ``atanh``. It is used
only when the noise shows it (several levels well below the line) and the knee fits the ratios;
levels where the slope is below ``CLIP_SLOPE`` carry too little signal to linearise (near the
top, none): those pixels are clipped and take no part in the BBs' fits.

Why it matters: a BB on a compressed background has its rim flattened more on the brighter side
when the background slopes across it, which biases its centre by up to 0.2-0.3 px (the rendered
tilted phantoms, see docs/benchmarks.md).

Pure: arrays in, a :class:`~carmcheck.image.detection.models.ResponseCurve` (or None) out.
"""

from __future__ import annotations

import math

import numpy as np

from carmcheck.image.detection.models import ResponseCurve

#: fine level bins of the noise histogram; analysis bins merge up to _MERGE of them
_FINE_BINS = 256

_MERGE = 6

#: an analysis bin's noise needs this many sampled pixels
_BIN_MIN_PX = 800

#: a bin's weight counts its pixels up to this many (the clipped top is one huge bin at var ~ 0)
_COUNT_CAP = 4 * _BIN_MIN_PX

#: the width of the plateau of var / level (relative): the linear range's bins lie within twice
#: this of its mode
_PLATEAU_WIDTH = 0.1

#: compression is evident when at least 2 bins above the linear range have a variance ratio
#: below this ...
_COMPRESSED_RATIO = 0.8

#: ... and the knee is used when it fits the ratios to this RMS
_KNEE_MISFIT_MAX = 0.08

#: the bend must be seen in this many bins (variance ratio 0.1-0.9), none of its levels further
#: than this fraction of the knee's room from a measured one
_BEND_BINS = 3

_BEND_GAP = 0.3

#: the response's slope below which a level is clipped (a step of 1 is > 1 / CLIP_SLOPE linear)
CLIP_SLOPE = 0.15


def estimate_response(d: np.ndarray, usable: np.ndarray | None, *, stride: int = 2) -> ResponseCurve | None:
    """The white knee of the response, from the noise, or None when the response looks linear.

    Parameters
    ----------
    d : (H, W) ndarray
        Fluence-like level (more X-rays = higher), e.g. the image for dark-BB polarity.
    usable : (H, W) bool ndarray, optional
        Pixels inside the exposed field (the noise outside it is the unexposed level's).
    stride : int
        Every ``stride``-th pixel in each direction is sampled.

    Returns
    -------
    ResponseCurve or None
        None when the noise follows the linear line to the top (nothing to correct), or when
        it cannot be measured or the knee does not fit it (then nothing is changed).
    """
    return _estimate(d, usable, stride=stride)[0]


def _estimate(d: np.ndarray, usable: np.ndarray | None, *, stride: int = 2) -> tuple[ResponseCurve | None, str]:
    """:func:`estimate_response`, with why there is no curve ("" when there is one)."""
    d = np.asarray(d, dtype=np.float32)
    h, w = d.shape
    if h < 8 or w < 8:
        return None, "image too small"
    # the noise: each sampled pixel minus the mean of its 4 neighbours (smooth structure cancels;
    # edges are a minority that the median ignores); its level: the mean of the 5 (uncorrelated
    # with the residual for white noise, so binning by it does not bias the bins' noise)
    c = d[1:-1:stride, 1:-1:stride]
    nb = d[0:-2:stride, 1:-1:stride] + d[2::stride, 1:-1:stride]
    nb += d[1:-1:stride, 0:-2:stride]
    nb += d[1:-1:stride, 2::stride]
    hh, ww = nb.shape
    c = c[:hh, :ww]
    level = (c + nb) * 0.2
    nb *= -0.25
    nb += c
    r = np.abs(nb, out=nb).ravel()
    level = level.ravel()
    keep = None
    if usable is not None:
        keep = np.asarray(usable, bool)[1:-1:stride, 1:-1:stride][:hh, :ww].ravel()
    if (r.size if keep is None else np.count_nonzero(keep)) < 16 * _BIN_MIN_PX:
        return None, "too few pixels"
    lo = float(np.min(level, where=keep, initial=np.inf)) if keep is not None else float(level.min())
    hi = float(np.max(level, where=keep, initial=-np.inf)) if keep is not None else float(level.max())
    if not hi > lo:
        return None, "flat image"
    centre, n, var = _bin_noise(level, r, lo, hi, keep=keep)
    have = (n >= _BIN_MIN_PX) & (centre > 0)
    if np.count_nonzero(have) < 6:
        return None, "too few levels"
    # the linear range: the plateau of var / level (Poisson: constant), the count-weighted mode of
    # its logarithm over the bins (edges and texture lift a few bins above it, the knee takes the
    # top ones below it)
    rho = np.where(have, var / np.maximum(centre, 1e-300), 0.0)
    lr = np.log(np.maximum(rho[have], 1e-300))
    grid = np.linspace(lr.min(), lr.max(), 128)
    cap = np.minimum(n[have], _COUNT_CAP)
    dens = np.sum(cap * np.exp(-0.5 * ((grid[:, None] - lr[None, :]) / _PLATEAU_WIDTH) ** 2), axis=1)
    plateau = math.exp(float(grid[int(np.argmax(dens))]))
    sel = have & (np.abs(rho / plateau - 1.0) < 2.0 * _PLATEAU_WIDTH)
    if np.count_nonzero(sel) < 4:
        return None, "too few levels in the linear range"
    # the linear line var = alpha d + beta over the plateau's bins, by their counts
    X = np.column_stack([centre[sel], np.ones(np.count_nonzero(sel))])
    wts = np.sqrt(n[sel])
    alpha, beta = (float(v) for v in np.linalg.lstsq(X * wts[:, None], var[sel] * wts, rcond=None)[0])
    if not alpha > 0:
        return None, "noise falls with level"
    base = float(np.median(centre[sel]))  # (the knee is looked for above the plateau's middle)
    up = have & (centre > base) & ~(rho > plateau * (1.0 + 2.0 * _PLATEAU_WIDTH))  # (no edge bins)
    pred = alpha * centre[up] + beta
    if not np.all(pred > 0):
        return None, "noise falls with level"
    ratio = var[up] / pred
    if np.count_nonzero(ratio < _COMPRESSED_RATIO) < 2:
        return None, "linear"
    # the knee (K, m) on a grid, by the squared misfit of the ratio (1 below K, (1 - t^2)^2 at
    # t = (v' - K) / m, 0 from t = 1) weighted by the counts (a median's relative variance is
    # ~(2.3 / sqrt(n))^2, more for correlated noise)
    x, wn = centre[up], np.minimum(n[up], _COUNT_CAP).astype(float)
    top = float(x.max())
    span = max(top - base, 1e-9)

    def search(Ks, ms):
        t = np.clip((x[None, None, :] - Ks[:, None, None]) / ms[None, :, None], 0.0, 1.0)
        t *= t
        cost = np.sum(wn * ((1.0 - t) ** 2 - ratio) ** 2, axis=2) / np.sum(wn)
        i, j = np.unravel_index(int(np.argmin(cost)), cost.shape)
        return float(Ks[i]), float(ms[j]), float(cost[i, j])

    # a coarse grid, then a finer one about its best (steps of ~1 % of the span in K, 3 % in m)
    K, m, _ = search(np.linspace(base, top, 24), np.geomspace(0.02, 4.0, 24) * span)
    dK, fm = (top - base) / 23.0, (4.0 / 0.02) ** (1.0 / 23.0)
    K, m, cost = search(np.linspace(max(K - dK, base), min(K + dK, top), 9),
                        m * np.geomspace(1.0 / fm, fm, 9))
    misfit = math.sqrt(cost)
    # (bins of fewer pixels scatter more: the limit holds for 1000 and grows as 1 / sqrt(count))
    allowed = _KNEE_MISFIT_MAX * max(1.0, math.sqrt(1000.0 / float(np.mean(wn))))
    if misfit > allowed:
        return None, f"the knee does not fit the noise (misfit {misfit:.3f})"
    # the knee's shape must be seen, not bridged: levels across its bend (a bright exposure with
    # nothing between mid-grey and white fits any knee in the gap)
    clip = K + m * math.sqrt(1.0 - CLIP_SLOPE)
    bend = (ratio > 0.1) & (ratio < 0.9)
    inner = np.sort(np.concatenate([x[(x >= K) & (x <= K + m)], [K, clip]]))
    gap = float(np.max(np.diff(inner))) if len(inner) > 1 else math.inf
    if np.count_nonzero(bend) < _BEND_BINS or gap > _BEND_GAP * m:
        return None, "the knee's bend is not measured (too few levels across it)"
    return ResponseCurve(
        knee_level=K, knee_room=m, clipped_above=clip, misfit=misfit,
        noise_alpha=alpha, noise_beta=beta,
    ), ""


def _bin_noise(level: np.ndarray, r: np.ndarray, lo: float, hi: float, *, keep: np.ndarray | None = None):
    """The median absolute residual of level bins, from a histogram (no sorting).

    Parameters
    ----------
    level, r : (M,) float ndarray
        Samples' levels (within ``[lo, hi]`` where kept) and absolute noise residuals.
    keep : (M,) bool ndarray, optional
        The samples to use (all when None).

    Returns
    -------
    centre : (B,) ndarray
        Mean level of each bin, its samples counted at their fine bin's centre: ``_FINE_BINS``
        equal bins over ``[lo, hi]``, consecutive ones merged until they hold ``_BIN_MIN_PX``
        samples (at most ``_MERGE`` of them).
    n : (B,) int ndarray
        Samples per bin.
    var : (B,) ndarray
        Squared median of ``r`` per bin (a fixed multiple of the noise variance), to within a
        quantum of 1/16 of the overall median (linear within the quantum's cell).
    """
    width = (hi - lo) / _FINE_BINS
    sub = r[::16] if keep is None else r[::16][keep[::16]]
    q = max(float(np.median(sub)) / 16.0 if sub.size else 0.0, 1e-6 * max(abs(hi), 1.0))
    nq = 16 * 12  # (residuals beyond 12 medians share the top cell: they never move a median)
    # one cell index per sample: fine level bin * nq + residual quantum; samples not kept go to
    # an extra row that is dropped
    fb = np.clip((level - np.float32(lo)) * np.float32(1.0 / width), np.float32(0.0), np.float32(_FINE_BINS - 1))
    np.floor(fb, out=fb)
    qf = np.minimum(r * np.float32(1.0 / q), np.float32(nq - 1))
    np.floor(qf, out=qf)
    fb *= np.float32(nq)
    fb += qf
    cell = fb.astype(np.intp)  # (bincount's own index type: no conversion copy)
    if keep is not None:
        cell[~keep] = _FINE_BINS * nq
    hist = np.bincount(cell, minlength=(_FINE_BINS + 1) * nq)[:_FINE_BINS * nq].reshape(_FINE_BINS, nq)
    fn = hist.sum(axis=1)
    fsum = fn * (lo + (np.arange(_FINE_BINS) + 0.5) * width)  # (levels at fine-bin centres)
    cuts = _merge_bins(fn)
    H = np.add.reduceat(hist, cuts, axis=0)
    n = H.sum(axis=1)
    centre = np.add.reduceat(fsum, cuts) / np.maximum(n, 1)
    cum = np.cumsum(H, axis=1)
    half = n / 2.0
    rows = np.arange(len(n))
    k = np.argmax(cum >= half[:, None], axis=1)  # the cell holding the median
    below = np.where(k > 0, cum[rows, np.maximum(k - 1, 0)], 0)
    inc = np.maximum(H[rows, k], 1)
    var = (q * (k + np.clip((half - below) / inc, 0.0, 1.0))) ** 2
    return centre, n, var


def _merge_bins(fn: np.ndarray) -> np.ndarray:
    """First fine bin of each analysis bin (see :func:`_bin_noise`), (B,) int ndarray."""
    cuts, acc = [0], 0
    for i, c in enumerate(fn.tolist()):
        acc += c
        if (acc >= _BIN_MIN_PX or i - cuts[-1] + 1 >= _MERGE) and i + 1 < len(fn):
            cuts.append(i + 1)
            acc = 0
    return np.array(cuts)


def linearise(d: np.ndarray, curve: ResponseCurve) -> tuple[np.ndarray, np.ndarray]:
    """Undo a knee: the linear level and the clipped pixels.

    Parameters
    ----------
    d : (H, W) ndarray
        Fluence-like level, as given to :func:`estimate_response`.
    curve : ResponseCurve

    Returns
    -------
    d_lin : (H, W) float32 ndarray
        ``d`` below the knee, ``K + m atanh((d - K) / m)`` above it, held at its value at
        ``curve.clipped_above`` from there up.
    clipped : (H, W) bool ndarray
        Pixels at or above ``curve.clipped_above``.
    """
    d = np.asarray(d, dtype=np.float32)
    K, m = curve.knee_level, curve.knee_room
    out = d.copy()
    hi = np.flatnonzero(d > K)  # (a minority of the pixels: only they are transformed)
    clipped = d >= curve.clipped_above
    if hi.size:
        tt = np.minimum((out.ravel().take(hi) - np.float32(K)) * np.float32(1.0 / m),
                        np.float32((curve.clipped_above - K) / m))
        out.ravel()[hi] = np.float32(K) + np.float32(m) * np.arctanh(tt)
    return out, clipped
