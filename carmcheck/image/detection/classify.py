"""Which refined candidates are BBs and why the others are rejected; final centres from the forward-model fit."""

from __future__ import annotations

import math

import numpy as np

from carmcheck.image.detection.fit import _fit_profile, directional_radius
from carmcheck.image.detection.models import Detection, DetectionResult, Rejection
from carmcheck.image.detection.refine import _core_fraction_at


def _refit(result: DetectionResult, ref: dict, sig: np.ndarray, *, zero_level, inside) -> DetectionResult:
    """Final centres of the accepted BBs from the forward-model fit (:func:`_fit_profile`).

    BBs rejected as "touching another blob" by the conservative pre-fit test (radii from the
    half-maximum, which run 5-10 % high) are fitted too, with the neighbour's shadow masked out,
    and accepted when the fitted shadows leave at least 1 px of background between them
    (``TOUCH_GAP_PX``) and the fit is as good as the accepted BBs' fits (``TOUCH_MISFIT_RATIO``).
    Where the fit succeeds for at least 5 and half of the accepted BBs, an accepted BB whose fit
    residual is more than ``MISFIT_RATIO`` times their median (and times ``MODEL_ERROR_FRACTION``
    of its own contrast) is moved to the rejections as
    "irregular", and one whose fit failed (moved > 1.5 px, non-finite) as "did not converge";
    otherwise a BB whose fit failed keeps its centroid centre (``centre_method="centroid"``).
    An irregular BB is fitted once more in a ``RETRY_WINDOW`` window first, and kept when that fit
    passes. Elongated candidates are masked, and their gaps measured, as ellipses along their
    major axes (:func:`carmcheck.image.detection.fit.directional_radius`).
    """
    fin = np.all(np.isfinite(ref["centre"]), axis=1)
    cand_c = ref["centre"][fin]
    cand_r = ref["radius"][fin]
    # the neighbours masked out of each fit: a candidate whose refinement ran away (a blob on a
    # clipped or structured background) is masked where it was found, not where it ran to (it
    # once ran onto a BB and masked the BB's own shadow: 1.1 px off)
    ran = np.hypot(*(cand_c - ref["start"][fin]).T) > np.maximum(cand_r, 3.0)
    cand_c = np.where(ran[:, None], ref["start"][fin], cand_c)
    cand_r = np.where(ran, ref["r0"][fin], cand_r)
    # (a runaway's shape is not known where it was found: a disc there)
    cand_shape = (np.where(ran, 1.0, ref["roundness"][fin]), ref["axis"][fin])
    touching = [r for r in result.rejected if r.reason == "touching another blob"]
    if not result.bbs and not touching:
        return result
    c0 = np.vstack([result.points_px(), np.array([[r.x, r.y] for r in touching]).reshape(-1, 2)])
    r0 = np.concatenate([result.diameters_px() / 2.0, [r.diameter_px / 2.0 for r in touching]])
    fit = _fit_profile(sig, c0, r0, zero_level=zero_level, inside=inside, others_xy=cand_c, others_r=cand_r,
                       others_shape=cand_shape)
    nb = len(result.bbs)
    ok_nb = fit["ok"][:nb]
    chi_ref = float(np.median(fit["chi"][:nb][ok_nb])) if np.any(ok_nb) else math.nan
    # where the BB model fits most of the image's BBs, a shadow it fits much worse, or not at all,
    # has something else in its window (a screw's edge, a body edge): its centre is not trusted.
    # Where it fits few, the image is unlike the model and every BB keeps its centroid (flagged).
    n_ok = int(np.count_nonzero(ok_nb))
    model_holds = n_ok >= 5 and n_ok >= 0.5 * nb
    lim = MISFIT_RATIO * np.maximum(chi_ref, MODEL_ERROR_FRACTION * np.abs(fit["amp"][:nb]))
    misfit = ok_nb & (fit["chi"][:nb] > lim) if model_holds else np.zeros(nb, bool)
    if np.any(misfit) and RETRY_WINDOW is not None:
        # a dense object's edge in the outer band of the window bends the background, and the
        # fit may not find it as outliers; in a smaller window that band lies elsewhere (a
        # screw 6 px beyond the rim: chi 1.1-6 in the 1.8 R window by 0.1 px of its radius,
        # 1.0-1.3 in 1.4 R). The refit is kept only where it passes the same test
        redo = np.flatnonzero(misfit)
        alt = _fit_profile(sig, c0[redo], r0[redo], zero_level=zero_level, inside=inside, others_xy=cand_c,
                           others_r=cand_r, others_shape=cand_shape, window=RETRY_WINDOW)
        good = alt["ok"] & (alt["chi"] <= lim[redo])
        for key in fit:
            fit[key][redo[good]] = alt[key][good]
        misfit[redo[good]] = False
    failed = ~ok_nb if model_holds else np.zeros(nb, bool)
    # a neighbour's shadow over a good part of the BB's own disc: the two overlap, and what is
    # left of the BB cannot place it
    swallowed = fit["swallowed"][:nb] > SWALLOWED_MAX
    # a dense object that no candidate stands for (a screw's end, a wire) touching the rim
    snr_all = np.array([b.snr for b in result.bbs] + [r.snr for r in touching], dtype=float)
    rim_hit = fit["rim"] > np.maximum(RIM_MAX, RIM_EDGE + RIM_NOISE / np.maximum(snr_all, 1e-9))
    bbs = []
    rejected = [r for r in result.rejected if r.reason != "touching another blob"]
    for i, b in enumerate(result.bbs):
        if swallowed[i] or rim_hit[i]:
            rejected.append(Rejection(x=b.x, y=b.y, reason="touching another blob", diameter_px=b.diameter_px,
                                      snr=b.snr))
            continue
        if misfit[i] or failed[i]:
            x, y = (fit["centre"][i] if misfit[i] else (b.x, b.y))
            rejected.append(Rejection(x=float(x), y=float(y), reason="irregular" if misfit[i] else "did not converge",
                                      diameter_px=b.diameter_px, snr=b.snr))
            continue
        if fit["ok"][i]:
            b = b.model_copy(update={"x": float(fit["centre"][i, 0]), "y": float(fit["centre"][i, 1]),
                                     "centre_method": "fit"})
        bbs.append(b)
    if touching:
        # every candidate's radius: the fitted one where there is a fit, else the half-maximum one
        # scaled to the geometric radius (it runs up to 10 % high)
        fc, fr = fit["centre"], np.where(fit["ok"], fit["radius"], r0)
        for j, r in enumerate(touching):
            i = nb + j
            near_fit = np.hypot(*(fc - fc[i]).T)
            near_cand = np.hypot(*(cand_c - c0[i]).T)
            own = np.argmin(near_cand) if len(near_cand) else -1
            gaps_fit = np.delete(near_fit - fr - fr[i], i)
            # candidates that were not fitted (rejected for another reason, or weak)
            unfitted = np.ones(len(cand_c), bool)
            if own >= 0:
                unfitted[own] = False
            for k in range(len(fc)):
                unfitted &= np.hypot(*(cand_c - fc[k]).T) > 0.5 * fr[k]
            # (an elongated candidate's extent toward this one, not its disc: see fit.directional_radius)
            r_dir = directional_radius(cand_r, cand_shape[0], cand_shape[1], c0[i] - cand_c)
            gaps_cand = (near_cand - r_dir / 1.1 - fr[i])[unfitted]
            gap = min(gaps_fit.min(initial=math.inf), gaps_cand.min(initial=math.inf))
            good = bool(fit["ok"][i]) and math.isfinite(chi_ref) and fit["chi"][i] <= TOUCH_MISFIT_RATIO * chi_ref
            if good and gap >= TOUCH_GAP_PX and not rim_hit[i]:
                k = own
                peak = float(ref["peak"][fin][k])
                bbs.append(Detection(
                    x=float(fc[i, 0]), y=float(fc[i, 1]), diameter_px=float(r.diameter_px), contrast=peak,
                    snr=float(r.snr), roundness=float(ref["roundness"][fin][k]),
                    fit_residual=float(ref["fit_rms"][fin][k] / max(abs(peak), 1e-12)),
                    shape_excess=0.0,
                    field_distance_px=float(result.field.inside_distance_px(fc[i:i + 1], result.shape)[0]),
                    centre_method="fit",
                ))
            else:
                rejected.append(r)
    bbs.sort(key=lambda b: (b.y, b.x))
    rejected.sort(key=lambda r: (r.y, r.x))
    return result.model_copy(update={"bbs": bbs, "rejected": rejected})


def _classify(
    ref, img, sig_img, field, shape, pol, pol_source, drange, s, noise_ov, *,
    snr_min, roundness_min, shape_excess_max, edge_margin_px, min_fraction, clipped=None,
) -> DetectionResult:
    h, w = shape
    dmin, dmax = drange
    c = ref["centre"]
    R = ref["radius"]
    peak = ref["peak"]
    sd = np.maximum(ref["noise"], 1e-6 * np.abs(peak) + 1e-12)
    snr = ref["peak_abs"] / np.maximum(ref["noise_abs"], 1e-6 * np.abs(ref["peak_abs"]) + 1e-12)
    diam = 2.0 * R
    fdist = field.inside_distance_px(np.where(np.isfinite(c), c, ref["start"]), shape)
    fit = ref["fit_rms"] / np.maximum(np.abs(peak), 1e-12)
    excess = np.sqrt(np.maximum(ref["fit_rms"] ** 2 - sd**2, 0.0)) / np.maximum(np.abs(peak), 1e-12)
    moved = np.hypot(*(c - ref["start"]).T)
    # saturation: the BB's core sits at the image's extreme value (clipped)
    vext = float(sig_img.max())
    sat_frac = _core_fraction_at(ref["patch"], ref["rho"], R, vext)

    n = len(c)
    reason: list[str | None] = [None] * n
    finite = np.all(np.isfinite(c), axis=1)
    # candidates with less than half the contrast a BB needs are noise, not blobs: not reported
    noise_only = ~(np.isfinite(snr) & (snr >= 0.5 * snr_min))
    # a dark blob on a background the video chain clipped white (see detection.response): its
    # background is unknown, so is its contrast; reported, never measured
    on_clipped = _on_clipped(clipped, np.where(np.isfinite(c), c, ref["start"]),
                             np.where(np.isfinite(R), R, 0.5 * dmin))
    for i in range(n):
        if on_clipped[i]:
            reason[i] = "saturated"
        elif noise_only[i]:
            reason[i] = "noise"
        elif fdist[i] < 0:
            reason[i] = "outside field"
        elif fdist[i] < R[i] + edge_margin_px:
            reason[i] = "at field edge"
        elif not finite[i] or not ref["ok"][i] or moved[i] > max(R[i], 3.0):
            reason[i] = "did not converge"
        elif sat_frac[i] > 0.25:
            reason[i] = "saturated"
        elif ref["roundness"][i] < roundness_min:  # before contrast: a screw crossing the
            reason[i] = "elongated"  # background annulus loses contrast but stays elongated
        elif snr[i] < snr_min or peak[i] < min_fraction:  # (a faint blob in a clean image)
            reason[i] = "low contrast"
        elif not (0.75 * dmin <= diam[i] <= 1.25 * dmax):
            reason[i] = "wrong size"
    # centre distances between all candidates (NaN for a lost centre: never close)
    dmat = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    # duplicates: two candidates that converged onto one blob
    alive = [i for i in range(n) if reason[i] is None]
    alive.sort(key=lambda i: (-snr[i], i))
    kept: list[int] = []
    dup: set[int] = set()
    for i in alive:
        if kept and np.any(dmat[i, kept] < 0.5 * np.maximum(R[i], R[kept])):
            dup.add(i)
        else:
            kept.append(i)
    # touching: any other blob of real contrast (accepted or not) closer than the radii allow
    strong = finite & (snr >= snr_min) & ref["ok"] & (moved <= np.maximum(R, 3.0))
    strong[list(dup)] = False
    # R runs ~5-10 % above the geometric radius (half-maximum estimate); a neighbour's shadow
    # closer than this reaches into the centroid window
    near = dmat < 1.05 * (R[:, None] + R[None, :]) + 1.0
    np.fill_diagonal(near, False)
    touching = {a for a in kept if np.any(near[a] & strong)}
    for i in kept:
        if i in touching:
            reason[i] = "touching another blob"
        elif excess[i] > shape_excess_max:
            reason[i] = "irregular"

    bbs: list[Detection] = []
    rejected: list[Rejection] = []
    for i in range(n):
        if i in dup or reason[i] == "noise":
            continue
        x, y = float(c[i, 0]), float(c[i, 1])
        if reason[i] is None:
            bbs.append(Detection(
                x=x, y=y, diameter_px=float(diam[i]), contrast=float(peak[i]), snr=float(snr[i]),
                roundness=float(ref["roundness"][i]), fit_residual=float(fit[i]),
                shape_excess=float(excess[i]), field_distance_px=float(fdist[i]),
            ))
        else:
            if not finite[i]:
                x, y = float(ref["start"][i, 0]), float(ref["start"][i, 1])
            rejected.append(Rejection(
                x=x, y=y, reason=reason[i],
                diameter_px=float(diam[i]) if math.isfinite(diam[i]) else None,
                snr=float(snr[i]) if math.isfinite(snr[i]) else None,
            ))
    bbs.sort(key=lambda b: (b.y, b.x))
    rejected.sort(key=lambda r: (r.y, r.x))
    return DetectionResult(
        shape=(h, w), polarity=pol, polarity_source=pol_source, field=field,
        diameter_px_range=(float(dmin), float(dmax)), downsample=s, noise=float(noise_ov * s),
        bbs=bbs, rejected=rejected,
    )


#: shadows closer than this (fitted radii) are touching: their blurred rims overlap
TOUCH_GAP_PX = 1.0

#: an accepted BB whose fit's weighted RMS residual exceeds this multiple of the median over the
#: image's accepted BBs is rejected as "irregular" (its window holds something the BB model does
#: not: a screw's or a body's edge). On the 72 tuning renders, 2.0 cost up to 1.6 % recall with
#: distractors for no better RMS than 2.5; without the rule such BBs went out 0.1-0.2 px off
MISFIT_RATIO = 2.5

#: ... and over this fraction of its own contrast (in the fit's noise units) times the same
#: ratio: the BB model's own misfit on a clean shadow (noise-free renders: 99th percentile 0.8 %),
#: which would make every BB of a very clean image "irregular" against a median near zero
MODEL_ERROR_FRACTION = 0.01

#: the fit window (multiples of the BB radius, plus 2 px) of the second fit of a BB the first
#: calls irregular (``fit.FIT_WINDOW`` is the first's)
RETRY_WINDOW = 1.4

#: a touching candidate is kept only when its fit is within this multiple of that median
TOUCH_MISFIT_RATIO = 1.5

#: an accepted BB whose own disc a neighbour's mask covers over this fraction is "touching
#: another blob" (a real touching pair covers a few % of the rim: the gap test decides those)
SWALLOWED_MAX = 0.25

#: a BB with more than this of its own contrast just outside its rim (fit._rim_excess), and more
#: than RIM_EDGE + RIM_NOISE / SNR (its own blurred edge, and the ring's 90th percentile of noise
#: with a margin), has a dense object touching it that no candidate stands for (a screw's end, a
#: wire) and is rejected as "touching another blob". On the tuning renders BBs clear of objects
#: reach 0.32 and those touching one 0.6-0.95 (0.26-0.88 px off, with ids); 1 of ~9 000 usable
#: BBs was lost (next to a screw, 0.84); held out: the 3 BBs with ids 0.48-0.74 px off, 0.42-0.84
RIM_MAX = 0.4

RIM_EDGE = 0.1

RIM_NOISE = 2.5


def _on_clipped(clipped: np.ndarray | None, c: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Candidates whose ring (R + 1 to R + 4 px) is mostly clipped and whose centre is not, (N,) bool.

    Parameters
    ----------
    clipped : (H, W) bool ndarray or None
        Pixels too bright to linearise (None: none).
    c : (N, 2) ndarray
        Centres (x, y), px.
    R : (N,) ndarray
        Radii, px.
    """
    n = len(c)
    if clipped is None or n == 0 or not clipped.any():
        return np.zeros(n, bool)
    h, w = clipped.shape
    ang = np.linspace(0.0, 2.0 * math.pi, 32, endpoint=False)
    rad = R[:, None, None] + np.array([1.0, 2.5, 4.0])[None, :, None]
    xs = np.clip(np.rint(c[:, 0, None, None] + rad * np.cos(ang)), 0, w - 1).astype(np.int64)
    ys = np.clip(np.rint(c[:, 1, None, None] + rad * np.sin(ang)), 0, h - 1).astype(np.int64)
    ring = clipped[ys, xs].reshape(n, -1).mean(axis=1)
    cx = np.clip(np.rint(c[:, 0]), 0, w - 1).astype(np.int64)
    cy = np.clip(np.rint(c[:, 1]), 0, h - 1).astype(np.int64)
    return (ring > 0.5) & ~clipped[cy, cx]
