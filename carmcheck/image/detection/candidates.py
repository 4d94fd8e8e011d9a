"""Candidate blobs on the overview: polarity, contrast, scale and shift trials, merging, step edges, starts."""

from __future__ import annotations

import math

import numpy as np

from carmcheck.image.detection.imageops import _erode, _gauss, _max_filter
from carmcheck.image.detection.refine import _HALF_MAX_S


#: at most this many blob candidates are refined (the strongest)
MAX_CANDIDATES = 400


def _polarity_score(sig: np.ndarray, inside: np.ndarray, sigma: float, noise: float) -> tuple[float, float]:
    """Strength of the strongest dark and bright blob-sized features, noise units."""
    dog = _gauss(sig, sigma) - _gauss(sig, 1.6 * sigma)
    dog = dog / max(noise, 1e-12)
    # the field edge makes a ring of false bright (or dark) responses: keep well inside it
    n_in = inside.sum()
    for it in range(int(math.ceil(3.5 * sigma)) + 1, 0, -1):
        core = _erode(inside, it)
        if core.sum() >= 0.4 * n_in:  # a small field keeps more of itself
            inside = core
            break
    out = []
    for r in (-dog, dog):  # dark BBs are minima of the pixels
        mx = _max_filter(r, max(3, int(2 * sigma) | 1))
        peaks = r[(r == mx) & inside & (r > 0)]
        top = np.sort(peaks)[::-1][:3]
        out.append(float(top.sum()))
    return out[0], out[1]


def _overview_contrast(
    norm: np.ndarray, blobs: np.ndarray, *, ring_only: bool = False, centres: np.ndarray | None = None,
) -> np.ndarray:
    """Mean of ``norm`` inside each blob minus the mean on a ring around it (or the ring's mean
    alone with ``ring_only``), (N,) ndarray.

    With ``centres`` (S, N, 2) (row, col), the blobs' sizes are evaluated at S sets of centres
    at once (the masks are shared), (S, N) ndarray. Single precision: the means only rank and
    threshold candidates, and the gather of (S, N, P, P) pixels is most of the cost.
    """
    oh, ow = norm.shape
    r = blobs[:, 2] * math.sqrt(2.0)
    half = int(math.ceil(2.2 * r.max())) + 1
    off = np.arange(-half, half + 1)
    cen = blobs[None, :, :2] if centres is None else centres
    iy = np.rint(cen[..., 0]).astype(np.int64)
    ix = np.rint(cen[..., 1]).astype(np.int64)
    S, N = iy.shape
    P = off.size
    # (N, S, P, P) patches, edge pixels repeated outside the image: blocks of a padded copy
    # (a trial shift puts a centre at most a few pixels off the image)
    m = max(0, -int(min(iy.min(), ix.min())), int(iy.max()) - (oh - 1), int(ix.max()) - (ow - 1))
    pad = half + m
    src = np.pad(np.asarray(norm, dtype=np.float32), pad, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(src, (P, P))  # win[i, j] = src[i:i + P, j:j + P]
    p = win[iy.T + m, ix.T + m].reshape(N, S, P * P)
    # the masks of each distinct radius (the trials share few)
    ru, inv = np.unique(r, return_inverse=True)
    rho = (np.hypot(off[None, :, None], off[None, None, :]) / ru[:, None, None]).reshape(len(ru), P * P)
    inner = rho <= 0.7
    ring = (rho >= 1.5) & (rho <= 2.2)
    # both means as one product per blob: (N, S, P*P) @ (N, P*P, 2)
    wu = np.empty((len(ru), P * P, 2), np.float32)
    wu[..., 0] = inner / np.maximum(inner.sum(axis=1), 1)[:, None]
    wu[..., 1] = ring / np.maximum(ring.sum(axis=1), 1)[:, None]
    means = np.matmul(p, wu[inv.ravel()]).astype(np.float64)  # (N, S, 2)
    mi, mo = means[..., 0].T, means[..., 1].T
    out = mo if ring_only else mi - mo
    return out[0] if centres is None else out


def _merge_duplicates(blobs: np.ndarray, con: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop candidates that the scale trials put on the same blob as a stronger one.

    ``blobs`` (N, 3) rows (row, col, sigma), ``con`` (N,) contrast. Centres closer than 0.6 of
    the larger radius (sigma sqrt 2) are one blob: two BBs that close would overlap. Stable:
    ties keep the earlier candidate.
    """
    if len(blobs) < 2:
        return blobs, con
    order = np.argsort(-con, kind="stable")
    b = blobs[order]
    r = b[:, 2] * math.sqrt(2.0)
    d = np.hypot(b[:, None, 0] - b[None, :, 0], b[:, None, 1] - b[None, :, 1])
    close = d < 0.6 * np.maximum(r[:, None], r[None, :])
    keep = np.ones(len(b), bool)
    for i in range(len(b)):
        if keep[i]:
            later = close[i].copy()
            later[: i + 1] = False
            keep &= ~later
    kept = np.sort(order[keep])
    return blobs[kept], con[kept]


def _overview_patches(norm: np.ndarray, blobs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Square patches of the overview around each blob, out to 2.2 blob radii.

    Returns ``r`` (N,) blob radii, ``off`` (P,) pixel offsets and ``p`` (N, P, P) patches (edge
    pixels repeated outside the image).
    """
    oh, ow = norm.shape
    r = blobs[:, 2] * math.sqrt(2.0)
    half = int(math.ceil(2.2 * r.max())) + 1
    off = np.arange(-half, half + 1)
    iy = np.rint(blobs[:, 0]).astype(np.int64)
    ix = np.rint(blobs[:, 1]).astype(np.int64)
    rows = np.clip(iy[:, None] + off[None, :], 0, oh - 1)
    cols = np.clip(ix[:, None] + off[None, :], 0, ow - 1)
    return r, off, norm[rows[:, :, None], cols[:, None, :]]


def _ring_step(norm: np.ndarray, blobs: np.ndarray) -> np.ndarray:
    """RMS of the ring around each blob about a fitted plane, (N,) ndarray (``norm`` units).

    Large for a step edge (tissue or body edges answer the blob filter all along them), small
    for a BB, even one sitting on a gradient.
    """
    r, off, p = _overview_patches(norm, blobs)
    n = len(blobs)
    p = p.reshape(n, -1)
    gy, gx = np.meshgrid(off.astype(float), off.astype(float), indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    rho = np.hypot(gx, gy)[None, :] / r[:, None]
    ring = ((rho >= 1.5) & (rho <= 2.2)).astype(float)
    B = np.stack([np.ones_like(gx), gx, gy], axis=1)
    # normal equations as matrix products (a three-operand einsum runs a naive loop)
    BB = (B[:, :, None] * B[:, None, :]).reshape(-1, 9)
    A = (ring @ BB).reshape(n, 3, 3) + np.eye(3)[None] * 1e-9
    b = (ring * p) @ B
    coef = np.linalg.solve(A, b[..., None])[..., 0]
    e = (p - coef @ B.T) * ring
    return np.sqrt(np.sum(e**2, axis=1) / np.maximum(ring.sum(axis=1), 1))


def _overview_start(norm: np.ndarray, blobs: np.ndarray, r_floor: float, *, roundness: bool = False):
    """Sub-pixel start centre and half-maximum radius of each blob on the overview.

    The blob's centre is an overview pixel (up to ~0.7 overview pixel, i.e. 2-3 image pixels,
    off) and its scale may be the smallest searched, whose window holds a single pixel: both
    are measured here at a scale of at least ``r_floor`` (the smallest BB radius expected,
    overview pixels). The centre moves by the background-subtracted centroid inside that radius
    (at most one overview pixel); the radius is the half-maximum area's, assuming a sphere's
    chord profile (the blob's own radius where that cannot be measured).

    Returns
    -------
    centres : (N, 2) ndarray
        (row, col) on the overview.
    radius : (N,) ndarray
        Overview pixels.
    roundness : (N,) ndarray
        With ``roundness``: sqrt(minor / major) second moment of the centroid's weights (1 for a
        blob without signal).
    """
    r_blob = blobs[:, 2] * math.sqrt(2.0)
    r = np.maximum(r_blob, r_floor)
    _, off, p = _overview_patches(norm, np.column_stack([blobs[:, :2], r / math.sqrt(2.0)]))
    dist = np.hypot(off[None, :, None], off[None, None, :])
    rho = dist / r[:, None, None]
    # the window and the ring reach one pixel further than the radius: the blob is off the
    # pixel it was found at by up to ~0.7 pixel
    rr = (dist - 1.0) / r[:, None, None]
    ring = (rr >= 1.5) & (rr <= 2.2)
    bg = np.sum(p * ring, axis=(1, 2)) / np.maximum(ring.sum(axis=(1, 2)), 1)
    w = np.clip(p - bg[:, None, None], 0.0, None) * (rr <= 1.2)
    tot = w.sum(axis=(1, 2))
    safe = np.where(tot > 0, tot, 1.0)
    dy = np.where(tot > 0, np.einsum("npq,p->n", w, off.astype(float)) / safe, 0.0)
    dx = np.where(tot > 0, np.einsum("npq,q->n", w, off.astype(float)) / safe, 0.0)
    centres = blobs[:, :2] + np.clip(np.column_stack([dy, dx]), -1.0, 1.0)
    core = dist <= np.maximum(0.35 * r, 1.0)[:, None, None]
    pk = np.sum(p * core, axis=(1, 2)) / np.maximum(core.sum(axis=(1, 2)), 1)
    above = (p - bg[:, None, None] >= 0.5 * (pk - bg)[:, None, None]) & (rho <= 1.5)
    r50 = np.sqrt(np.count_nonzero(above, axis=(1, 2)) / math.pi)
    out = r50 / _HALF_MAX_S
    radius = np.where((pk > bg) & (out > 0), out, r_blob)
    if not roundness:
        return centres, radius
    o = off.astype(float)
    sxx = np.where(tot > 0, np.einsum("npq,q->n", w, o * o) / safe, 0.0) - dx * dx
    syy = np.where(tot > 0, np.einsum("npq,p->n", w, o * o) / safe, 0.0) - dy * dy
    sxy = np.where(tot > 0, np.einsum("npq,q->n", w * o[None, :, None], o) / safe, 0.0) - dx * dy
    disc = np.sqrt(np.maximum((sxx - syy) ** 2 / 4 + sxy**2, 0.0))
    lmax, lmin = (sxx + syy) / 2 + disc, np.maximum((sxx + syy) / 2 - disc, 0.0)
    return centres, radius, np.where(lmax > 0, np.sqrt(lmin / np.maximum(lmax, 1e-12)), 1.0)


def _log_noise(sigma: float) -> float:
    """Std of sigma^2 * LoG of unit white noise at ``sigma`` (the scale-normalised response that
    ``blob_dog`` approximates)."""
    from scipy import ndimage as ndi

    n = int(math.ceil(4 * sigma)) * 2 + 1
    delta = np.zeros((n, n))
    delta[n // 2, n // 2] = 1.0
    k = ndi.gaussian_laplace(delta, sigma, mode="constant") * sigma**2
    return float(np.sqrt(np.sum(k**2)))
