"""BB detection in a radiograph, refined to sub-pixel accuracy, with quality figures and rejections.

Pure: arrays in, pydantic out. The pipeline (:func:`detect_bbs`):

1. **Sanity**: a blank (constant) or saturated (>= 95 % of pixels at the minimum or maximum value)
   image raises :class:`~carmcheck.errors.InputError` here, not in the loader.
2. **Exposed field** (:func:`find_field`): on a ~256-pixel overview, a flat region at either end of
   the grey range that touches the image border is the unexposed (collimated / shuttered) part;
   the rest is the field, described as a circle when a circle fits its edge, else as a polygon.
3. **Polarity** (``auto``): the sign of the strongest blob-sized extrema of a difference of
   Gaussians inside the field (metal BBs are the most compact strong features of the image).
4. **Candidates**: scikit-image ``blob_dog`` (scales ``DOG_RATIO`` apart) on a block-mean
   downsampled, noise-normalised copy, over the sigma range implied by ``diameter_px_range``,
   without its pruning (a large-scale response around a small BB would swallow the BB's own
   blob). Each blob's scale and position
   are re-picked by contrast over smaller scales and one-step shifts; blobs the trials put on
   one spot are merged; weak ones (a tenth of the 5th strongest contrast, step edges, a small
   fraction of the local fluence) are dropped. Each start gets a sub-pixel overview centroid and
   a half-maximum radius measured at no less than the smallest BB scale.
4b. **Response** (multiplicative model, :mod:`carmcheck.image.detection.response`): a white knee of the
   video chain, measured from the image's noise (photon transfer), is undone on the full-resolution
   signal; pixels too flat to undo (clipped white) are excluded from every background and fit, and
   a blob on a clipped background is rejected as "saturated".
5. **Refinement** at full resolution, vectorised over candidates of similar size: a cubic
   background fitted to an annulus (two passes of one-sided outlier rejection: 2.5 sigma above,
   4 sigma below), then an intensity-weighted centroid of the background-subtracted signal
   inside a soft circular window re-centred on each estimate, iterated to a fixed point (for a
   symmetric profile the fixed point is the profile's centre). The BB radius used for the window
   is re-estimated from the half-maximum area. Pixels are taken in order of distance from each
   patch centre, so every step reads only the disc or annulus it uses. Candidates are grouped in
   size classes (the round candidates of a class stop and re-centre together; an elongated one
   stops on its own), several classes to a batch; noise (contrast under twice the annulus RMS
   after the second background fit), elongated candidates with no round candidate near them
   (roundness under ``_ROUND_FREEZE`` there: pieces of wires and screws) and runaways stop early.
6. **Quality and rejection**: contrast, SNR, roundness (second moments), fit residual (against the
   blob's own radially symmetric profile), saturation; blobs outside the field or at its edge,
   of the wrong size, low contrast (also: removing less than ``min_fraction`` of the fluence,
   multiplicative model), saturated, elongated, touching another blob, or irregular
   are returned in ``rejected`` with that reason and never in ``bbs``.
7. **Forward-model fit** (:func:`carmcheck.image.detection.fit._fit_profile`): the final centre of every accepted BB is a
   Poisson-weighted least-squares fit of the physics of its shadow (Beer-Lambert transmission of
   a sphere's chord, Gaussian blur, local cubic background of which a constant scatter level is
   not attenuated), vectorised over BBs, with neighbouring shadows and outliers masked out (a
   cluster of outliers beyond the rim, a dense object, with its blurred edge). It
   halves the centroid's systematic error and comes within ~5-15 % of the Cramer-Rao bound (see
   docs/benchmarks.md). BBs that step 6 called touching are fitted too and kept when the fitted
   shadows leave at least ``TOUCH_GAP_PX`` of background between them. A BB the model fits more
   than ``MISFIT_RATIO`` times worse than the image's median BB (a screw's or a body's edge in
   its window), and worse than that ratio times ``MODEL_ERROR_FRACTION`` of its own contrast (the
   model's own misfit, which rules in a very clean image), is rejected as "irregular"; one whose
   own disc a neighbour's mask covers over ``SWALLOWED_MAX`` as "touching another blob" (a
   candidate whose refinement ran away is masked where it was found). A neighbour less round
   than ``fit.ELLIPSE_ROUNDNESS`` (a piece of a screw or wire) is masked, and its gap measured,
   as its disc narrowed across its major axis to about its half-width (from its second
   moments). A BB the fit calls irregular is fitted once more in a window of ``RETRY_WINDOW``
   radii (a dense object's edge in the outer band of the first window can bend its background
   without standing out as outliers) and kept when that fit passes the same test. A BB with more
   than ``RIM_MAX`` of its own contrast in the ring just outside its rim, off the known
   neighbours (``fit._rim_excess``: a screw's end or a wire that no candidate stands for), is
   rejected as "touching another blob".

The result is deterministic: no randomness, stable sorts, bbs ordered by (y, x).

The stages live in :mod:`carmcheck.image.detection`: ``field`` (2), ``candidates`` (3-4), ``refine`` (5),
``response`` (4b), ``classify`` (6, and the rules applied to the fit), ``fit`` (7), with the result models in
``models`` and shared image operations in ``imageops``; this module is the pipeline.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from carmcheck.image.detection.candidates import (
    MAX_CANDIDATES,
    _log_noise,
    _merge_duplicates,
    _overview_contrast,
    _overview_start,
    _polarity_score,
    _ring_step,
)
from carmcheck.image.detection.classify import _classify, _refit
from carmcheck.image.detection.field import _field_downsample, _field_from_overview, find_field
from carmcheck.image.detection.imageops import _block_mean, _ds_to_full, _erode, _gauss, _nearest_index, _robust_noise
from carmcheck.image.detection.models import (
    REJECTION_REASONS,
    Detection,
    DetectionResult,
    FieldMask,
    Polarity,
    Rejection,
)
from carmcheck.image.detection.refine import _ROUND_FREEZE, _refine
from carmcheck.image.detection.response import estimate_response, linearise
from carmcheck.errors import InputError
from carmcheck.threads import single_threaded

#: scale step of the candidates' difference of Gaussians (scikit-image ``blob_dog``): 1.6 found
#: the same BBs as ``blob_log`` with 1.5 steps on 264 tuning renders (22 against 21 misses of
#: 9 015), in 0.88x the detection time
DOG_RATIO = 1.6

#: the candidates' overview is block-mean downsampled so that the smallest BB stays at least this
#: many overview pixels across. 2.0 (5 x 5 blocks for the fleet's 10.5 px BBs instead of 4 x 4)
#: detects 9 % faster with the same RMS on 264 tuning renders, but finds 0.2-0.5 % fewer of the
#: BBs beside screws (docs/benchmarks.md, "Fifth session")
OVERVIEW_BB_PX = 2.5

__all__ = [
    "FieldMask",
    "Detection",
    "Rejection",
    "DetectionResult",
    "detect_bbs",
    "find_field",
    "expected_diameter_px",
    "expected_diameter_range_px",
    "REJECTION_REASONS",
]


def expected_diameter_px(diameter_mm: float | np.ndarray, f_px: float, source_object_mm: float | np.ndarray):
    """Diameter of a BB's shadow on the detector, pixels: ``diameter_mm * f_px / source_object_mm``.

    ``f_px`` is the source-to-detector distance in pixels; ``source_object_mm`` the distance from the
    source to the BB. (The exact shadow of a sphere is an ellipse slightly larger than this off the
    axis; at C-arm cone angles the difference is far below a pixel.)
    """
    return np.asarray(diameter_mm, dtype=float) * float(f_px) / np.asarray(source_object_mm, dtype=float)


def expected_diameter_range_px(
    diameters_mm: np.ndarray,
    f_px: float,
    *,
    source_object_mm_range: tuple[float, float],
    tolerance: float = 0.25,
) -> tuple[float, float]:
    """(min, max) shadow diameter for BBs of ``diameters_mm`` anywhere in ``source_object_mm_range``.

    ``tolerance`` widens the range both ways (uncertain f, blur, the half-maximum estimate).
    """
    d = np.asarray(diameters_mm, dtype=float)
    near, far = float(min(source_object_mm_range)), float(max(source_object_mm_range))
    if near <= 0:
        raise ValueError("source_object_mm_range must be positive")
    lo = float(expected_diameter_px(d.min(), f_px, far)) * (1.0 - tolerance)
    hi = float(expected_diameter_px(d.max(), f_px, near)) * (1.0 + tolerance)
    return lo, hi


def _check_image(pixels: np.ndarray) -> None:
    if pixels.ndim != 2:
        raise InputError(f"expected a 2-D grey image, got an array of shape {pixels.shape}")
    vmin, vmax = float(pixels.min()), float(pixels.max())
    # (a NaN makes both NaN, an infinity one of them: no pass of its own over the pixels)
    if not (math.isfinite(vmin) and math.isfinite(vmax)):
        raise InputError("the image has NaN or infinite pixel values", hint="export the image again")
    if vmax == vmin:
        raise InputError(
            f"the image is blank (every pixel is {vmin:g})",
            hint="check that the exposure reached the detector and that the right file was exported",
        )
    n = pixels.size
    at_ends = (np.count_nonzero(pixels == vmin) + np.count_nonzero(pixels == vmax)) / n
    if at_ends >= 0.95:
        raise InputError(
            f"the image is saturated ({100 * at_ends:.0f}% of pixels at its minimum or maximum value)",
            hint="acquire again with lower dose, or export the unprocessed image",
        )


@single_threaded
def detect_bbs(
    pixels: np.ndarray,
    *,
    diameter_px_range: tuple[float, float],
    polarity: Literal["auto", "dark", "bright"] = "auto",
    field: FieldMask | None = None,
    snr_min: float = 6.0,
    roundness_min: float = 0.92,
    shape_excess_max: float = 0.07,
    edge_margin_px: float = 4.0,
    max_iter: int = 12,
    background: Literal["multiplicative", "additive"] = "multiplicative",
    min_fraction: float = 0.12,
    response: Literal["auto", "linear"] = "auto",
) -> DetectionResult:
    """Detect BBs and refine their centres to sub-pixel accuracy.

    Parameters
    ----------
    pixels : (H, W) ndarray
        Grey image, MONOCHROME2 display order (see :mod:`carmcheck.image.load`).
    diameter_px_range : (float, float)
        Smallest and largest BB shadow diameter expected, pixels
        (:func:`expected_diameter_range_px`, or ``--bb-diameter-px MIN,MAX``).
    polarity : {"auto", "dark", "bright"}
        ``dark``: BBs darker than the background (fluoroscopy display).
    field : FieldMask, optional
        The exposed field (e.g. from a DICOM shutter); found with :func:`find_field` when omitted.
    snr_min : float
        Blobs with contrast / noise below this are rejected as "low contrast".
    roundness_min : float
        Blobs with sqrt(minor/major) second moment below this are "elongated".
    shape_excess_max : float
        Blobs whose profile departs from radial symmetry by more than this fraction of their
        contrast (noise removed) are "irregular".
    edge_margin_px : float
        Extra clearance from the field edge, beyond the BB radius, for a blob to be used.
    max_iter : int
        Centroid iterations (a size class stops earlier when every centre in it moves less than
        0.02 px: the forward-model fit takes over from there).
    background : {"multiplicative", "additive"}
        ``multiplicative`` (default, right for linear detector data such as raw frames and
        rendered images): a BB removes a fraction of the local fluence, so its background-subtracted
        signal is divided by the local background above the zero-signal level (the unexposed
        level outside the field, else 0 for dark polarity or the image maximum for bright). Without
        this, a background gradient across a BB (vignetting, anatomy) biases its centroid toward
        the brighter side by ~0.1-0.4 px. ``additive``: plain subtraction, right for log-processed
        (attenuation-like) images.
    min_fraction : float
        With the multiplicative model, candidates that remove less than this fraction of the
        local fluence on the overview (anatomy, tissue edges) are dropped before refinement and
        not reported. Steel BBs of 1.5-4 mm remove 30-80 %.
    response : {"auto", "linear"}
        ``auto`` (multiplicative model only): a white knee of the response is measured from the
        image's noise (:func:`carmcheck.image.detection.response.estimate_response`) and undone before
        refinement; the result's ``response`` says what was found. ``linear``: taken as linear.

    Returns
    -------
    DetectionResult

    Raises
    ------
    InputError
        Blank or saturated image, or an impossible diameter range.
    """
    from skimage.feature import blob_dog

    pixels = np.asarray(pixels)
    _check_image(pixels)
    if response not in ("auto", "linear"):
        raise InputError(f"response {response!r} is not one of auto, linear")
    dmin, dmax = (float(v) for v in diameter_px_range)
    if not (math.isfinite(dmin) and math.isfinite(dmax) and 2.0 <= dmin <= dmax):
        raise InputError(
            f"BB diameter range {dmin:g}..{dmax:g} px is impossible",
            hint="give MIN,MAX with 2 <= MIN <= MAX pixels (--bb-diameter-px)",
        )
    h, w = pixels.shape
    if dmax > 0.5 * min(h, w):
        raise InputError(
            f"BB diameter up to {dmax:g} px does not fit a {w} x {h} image",
            hint="check --bb-diameter-px, the pixel spacing and the phantom file",
        )
    img = pixels.astype(np.float32, copy=False)

    # overview for candidates: a BB stays >= OVERVIEW_BB_PX overview pixels across
    s = int(max(1, min(8, math.floor(dmin / OVERVIEW_BB_PX))))
    ov = _block_mean(img, s).astype(np.float64)
    if field is None:
        s_field = _field_downsample((h, w))
        ov_field = ov if s_field == s else _block_mean(img, s_field).astype(np.float64)
        field = _field_from_overview(ov_field, s_field, (h, w))
    ov_inside = field.overview_mask((h, w), s)
    if ov_inside.sum() < 16:
        ov_inside = np.ones_like(ov_inside)
    noise_ov = _robust_noise(ov, ov_inside)
    spread = float(np.subtract(*np.percentile(ov[ov_inside], [99.0, 1.0])))
    noise_ov = max(noise_ov, 1e-4 * max(spread, 1e-12))

    sig_lo = max(0.8, 0.8 * dmin / 2.0 / math.sqrt(2.0) / s)
    sig_hi = max(sig_lo * 1.01, 1.25 * dmax / 2.0 / math.sqrt(2.0) / s)

    if polarity == "auto":
        sig_mid = math.sqrt(sig_lo * sig_hi)
        dark_score, bright_score = _polarity_score(ov, ov_inside, sig_mid, noise_ov)
        pol: Polarity = "dark" if dark_score >= bright_score else "bright"
        pol_source: Literal["auto", "given"] = "auto"
    elif polarity in ("dark", "bright"):
        pol, pol_source = polarity, "given"
    else:
        raise InputError(f"polarity {polarity!r} is not one of auto, dark, bright")

    sign = -1.0 if pol == "dark" else 1.0
    # noise-normalised, BB-positive overview; outside the field set to the field median so that
    # the field edge does not look like a blob
    med_in = float(np.median(ov[ov_inside]))
    norm = sign * (ov - med_in) / noise_ov
    # continue the field outward from its nearest pixels, so the field edge (and the partly
    # exposed band along it) does not look like a ring of blobs
    core = _erode(ov_inside, int(math.ceil(6.0 / s)) + 1)
    if core.any() and not core.all():
        cm = core.astype(np.float64)
        wide = 2.0 * sig_hi
        smooth = _gauss(norm * cm, wide) / np.maximum(
            _gauss(cm, wide), 1e-6
        )
        norm = np.where(core, norm, np.ravel(smooth).take(_nearest_index(core)))
    # threshold on the scale-normalised response, in noise units of the LoG's at the smallest
    # scale and never below 2 % of the field's grey range (noise-free or very clean images)
    in_vals = norm[ov_inside]
    range_n = float(np.subtract(*np.percentile(in_vals, [99.5, 0.5]))) if in_vals.size else 0.0
    thr = max(_log_noise(sig_lo) * 5.0, 0.02 * range_n)
    blobs = blob_dog(
        norm.astype(np.float32), min_sigma=sig_lo, max_sigma=sig_hi, sigma_ratio=DOG_RATIO,
        # overlap=1.0: no pruning. The top scale answers background structure around a small BB
        # and its blob would swallow the BB's own; duplicates of one BB merge after refinement
        threshold=thr, overlap=1.0, exclude_border=False,
    )
    if len(blobs):
        # a difference of the Gaussians at sigma and DOG_RATIO sigma is the LoG between them
        blobs[:, 2] *= math.sqrt(DOG_RATIO)
    zero_level = None
    if background == "multiplicative":
        z = field.unexposed_level
        med_field = float(np.median(ov[ov_inside]))
        if z is None or sign * (z - med_field) <= 0:  # unexposed level not on the BB side
            z = min(0.0, float(img.min())) if pol == "dark" else float(img.max())
        zero_level = sign * z
    elif background != "additive":
        raise InputError(f"background {background!r} is not one of multiplicative, additive")
    if len(blobs):
        # metal BBs are among the strongest compact features of a phantom image: candidates with
        # a tenth of the contrast of the 5th strongest are anatomy or noise, not BBs (a tenth, not
        # more: screws and clips are denser than the BBs and may hold the top five places)
        # the blob filter can pick too large a scale for a small BB on a dark patch of anatomy: take the
        # scale (down to the smallest searched) at which the blob has most contrast
        # (a centre found at the wrong scale may be off by an overview pixel or two)
        best = _overview_contrast(norm, blobs)
        base = blobs.copy()
        prev = None
        for f in (0.7, 0.5, 0.35):
            sig_f = np.maximum(base[:, 2] * f, sig_lo)
            step_f = np.maximum(1.0, f * base[:, 2])
            # a blob whose scale and shifts are those of the previous factor (both floored: most
            # blobs are noise at the smallest scale) would repeat the same trials: skipped
            todo = np.flatnonzero(np.ones(len(base), bool) if prev is None
                                  else (sig_f != prev[0]) | (step_f != prev[1]))
            prev = (sig_f, step_f)
            if todo.size == 0:
                continue
            # the 9 shifts of one scale in one call (the same sizes: masks shared)
            trials = []
            for oy in (-1, 0, 1):
                for ox in (-1, 0, 1):
                    trial = base[todo].copy()
                    trial[:, 2] = sig_f[todo]
                    trial[:, 0] += oy * step_f[todo]
                    trial[:, 1] += ox * step_f[todo]
                    trials.append(trial)
            con_all = _overview_contrast(norm, trials[0], centres=np.stack([t[:, :2] for t in trials]))
            for t, trial in enumerate(trials):
                con_f = con_all[t]
                better = con_f > best[todo]
                best[todo] = np.where(better, con_f, best[todo])
                blobs[todo[better]] = trial[better]
        con = best
        ref_con = float(np.sort(con)[::-1][min(4, len(con) - 1)])
        # ... and at least half the per-pixel contrast-to-noise a BB needs (the overview's noise
        # is between sqrt(s) and s times lower than a pixel's, depending on its correlation)
        keep = con >= max(0.1 * ref_con, 0.5 * snr_min * math.sqrt(s), 3.0)
        # step edges (body, tissue) are not blobs: their ring does not fit a plane. Strong
        # candidates stay (a touching BB pair fails the ring test too, and must be reported)
        # (the tests below only on the blobs still kept: most fail the contrast test)
        tst = np.flatnonzero(keep & (con < 0.6 * ref_con))
        if tst.size:
            edge_like = _ring_step(norm, blobs[tst]) > 0.25 * np.maximum(con[tst], 1e-12) + 2.0
            keep[tst[edge_like]] = False
        if zero_level is not None and min_fraction > 0 and np.any(keep):
            # a metal BB removes a good part of the local fluence; anatomy-sized blobs of tissue
            # do not (multiplicative model only: the zero-signal level is needed)
            tst = np.flatnonzero(keep)
            ring = _overview_contrast(norm, blobs[tst], ring_only=True)
            level = sign * (med_in + sign * ring * noise_ov)  # BB-positive local background
            frac = con[tst] * noise_ov / np.maximum(np.abs(zero_level - level), 1e-12)
            keep[tst[frac < min_fraction]] = False
        blobs, con = blobs[keep], con[keep]
        blobs, con = _merge_duplicates(blobs, con)
        if len(blobs) > MAX_CANDIDATES:  # bound the work on pathological images
            top = np.sort(np.argsort(-con, kind="stable")[:MAX_CANDIDATES])
            blobs = blobs[top]
    if len(blobs) == 0:
        return DetectionResult(
            shape=(h, w), polarity=pol, polarity_source=pol_source, field=field,
            diameter_px_range=(dmin, dmax), downsample=s, noise=float(noise_ov * s), bbs=[], rejected=[],
        )
    # a white knee in the video chain flattens the BBs' rims on bright backgrounds unevenly: found
    # in the noise and undone before refinement; clipped pixels take no part in the fits
    curve, clipped, inside_px = None, None, None
    if zero_level is not None and response == "auto":
        usable = inside_px = field.shrunk_mask((h, w), 3.0) if field.kind != "full" else None
        # the fluence-like level zero_level - sig (0 = no X-rays): for dark BBs the image itself
        # less the constant -zero_level (no copy), for bright ones its mirror
        if sign < 0:
            lev, offset = img, float(zero_level)
        else:
            lev, offset = np.subtract(np.float32(zero_level), img), 0.0
        curve = estimate_response(lev, usable)
        if curve is not None:
            lev, clipped = linearise(lev, curve)
            sig_img = np.negative(lev, out=lev) if sign < 0 else np.subtract(np.float32(zero_level), lev, out=lev)
            knee, clip = curve.knee_level, curve.clipped_above  # (levels of lev)
            curve = curve.model_copy(update={
                "knee_level": knee + offset, "clipped_above": clip + offset,
                "knee_grey_level": float(knee if sign < 0 else zero_level - knee),
                "clipped_grey_level": float(clip if sign < 0 else zero_level - clip),
            })
    if curve is None:
        sig_img = sign * img  # BB-positive full-resolution signal (with a knee: from its undoing)
    order = np.lexsort((blobs[:, 1], blobs[:, 0]))
    blobs = blobs[order]
    # the blob scale is coarse (steps of 1.5) and its centre an overview pixel: start from the
    # half-maximum radius and a sub-pixel centre on the overview
    start_rc, r_ov, round_ov = _overview_start(norm, blobs, 0.5 * dmin / s, roundness=True)
    cy0 = _ds_to_full(start_rc[:, 0], s)
    cx0 = _ds_to_full(start_rc[:, 1], s)
    r0 = np.clip(r_ov * s, 0.75 * dmin / 2.0, 1.25 * dmax / 2.0)

    # blobs centred outside the field, or closer to its edge than their radius plus the margin,
    # are not analysed and not reported: the (vignetted, blurred) field edge itself answers the
    # blob filter all along its length, and a BB there could not be used anyway
    keep = field.inside_distance_px(np.column_stack([cx0, cy0]), (h, w)) >= r0 + edge_margin_px
    cx0, cy0, r0, round_ov = cx0[keep], cy0[keep], r0[keep], round_ov[keep]
    if len(r0) == 0:
        return DetectionResult(
            shape=(h, w), polarity=pol, polarity_source=pol_source, field=field,
            diameter_px_range=(dmin, dmax), downsample=s, noise=float(noise_ov * s), bbs=[], rejected=[],
        )
    # background annuli use only pixels well inside the field (its edge is blurred)
    if inside_px is None and field.kind != "full":
        inside_px = field.shrunk_mask((h, w), 3.0)
    if clipped is not None and clipped.any():
        inside_px = ~clipped if inside_px is None else inside_px & ~clipped
    ref = _refine(
        sig_img, np.column_stack([cx0, cy0]), r0, max_iter=max_iter, zero_level=zero_level, inside=inside_px,
        round_freeze=min(_ROUND_FREEZE, 0.8 * roundness_min), round_ov=round_ov,
    )
    result = _classify(
        ref, img, sig_img, field, (h, w), pol, pol_source, (dmin, dmax), s, noise_ov,
        snr_min=snr_min, roundness_min=roundness_min, shape_excess_max=shape_excess_max,
        edge_margin_px=edge_margin_px, min_fraction=min_fraction if zero_level is not None else 0.0,
        clipped=clipped,
    )
    result = _refit(result, ref, sig_img, zero_level=zero_level, inside=inside_px)
    return result.model_copy(update={"response": curve}) if curve is not None else result
