"""BB detection in a radiograph, refined to sub-pixel accuracy, with quality figures and rejections.

Pure: arrays in, pydantic out. The pipeline (:func:`detect_bbs`):

1. **Sanity**: a blank (constant) or saturated (>= 95 % of pixels at the minimum or maximum value)
   image raises :class:`~carmcheck.errors.InputError` here, not in the loader.
2. **Exposed field** (:func:`find_field`): on a ~256-pixel overview, a flat region at either end of
   the grey range that touches the image border is the unexposed (collimated / shuttered) part;
   the rest is the field, described as a circle when a circle fits its edge, else as a polygon.
3. **Polarity** (``auto``): the sign of the strongest blob-sized extrema of a difference of
   Gaussians inside the field (metal BBs are the most compact strong features of the image).
4. **Candidates**: scikit-image ``blob_log`` on a block-mean downsampled, noise-normalised copy,
   over the sigma range implied by ``diameter_px_range``, without its pruning (a large-scale
   response around a small BB would swallow the BB's own blob). Each blob's scale and position
   are re-picked by contrast over smaller scales and one-step shifts; blobs the trials put on
   one spot are merged; weak ones (a tenth of the 5th strongest contrast, step edges, a small
   fraction of the local fluence) are dropped. Each start gets a sub-pixel overview centroid and
   a half-maximum radius measured at no less than the smallest BB scale.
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
7. **Forward-model fit** (:func:`_fit_profile`): the final centre of every accepted BB is a
   Poisson-weighted least-squares fit of the physics of its shadow (Beer-Lambert transmission of
   a sphere's chord, Gaussian blur, local cubic background of which a constant scatter level is
   not attenuated), vectorised over BBs, with neighbouring shadows and outliers masked out (a
   cluster of outliers beyond the rim, a dense object, with its blurred edge). It
   halves the centroid's systematic error and comes within ~5-15 % of the Cramer-Rao bound (see
   docs/benchmarks.md). BBs that step 6 called touching are fitted too and kept when the fitted
   shadows leave at least ``TOUCH_GAP_PX`` of background between them. A BB the model fits more
   than ``MISFIT_RATIO`` times worse than the image's median BB (a screw's or a body's edge in
   its window), and worse than that ratio times ``MODEL_ERROR_FRACTION`` of its own contrast (the
   model's own misfit, which rules in a very clean image), is rejected as "irregular".

The result is deterministic: no randomness, stable sorts, bbs ordered by (y, x).
"""

from __future__ import annotations

import functools
import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.errors import InputError
from carmcheck.threads import single_threaded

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

Polarity = Literal["dark", "bright"]

REJECTION_REASONS = (
    "outside field",
    "at field edge",
    "did not converge",
    "saturated",
    "low contrast",
    "wrong size",
    "elongated",
    "touching another blob",
    "irregular",
)

#: the refined radius may grow to this multiple of the overview estimate (patch size)
RADIUS_GROWTH = 1.2
#: at most this many blob candidates are refined (the strongest)
MAX_CANDIDATES = 400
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


# ---------------------------------------------------------------------------------------------
# models


class FieldMask(BaseModel):
    """The exposed field: a circle, a polygon, or the whole image (no collimation found)."""

    model_config = ConfigDict(frozen=True)

    kind: Literal["circle", "polygon", "full"]
    centre_xy: tuple[float, float] | None = None
    radius_px: float | None = None
    vertices_xy: list[tuple[float, float]] | None = None
    #: where it came from: "detected", "dicom shutter", "given"
    source: str = "detected"
    #: grey level of the unexposed region outside the field (None when there is none)
    unexposed_level: float | None = None

    @classmethod
    def full(cls, shape: tuple[int, int], *, source: str = "detected") -> FieldMask:
        h, w = shape
        v = [(-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5)]
        return cls(kind="full", vertices_xy=v, source=source)

    def inside_distance_px(self, points_xy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Signed distance of points to the field edge (positive inside), (N,) ndarray.

        The image border always bounds the field too.
        """
        p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        h, w = shape
        border = np.minimum.reduce([p[:, 0] + 0.5, w - 0.5 - p[:, 0], p[:, 1] + 0.5, h - 0.5 - p[:, 1]])
        if self.kind == "circle":
            c = np.asarray(self.centre_xy, dtype=float)
            d = float(self.radius_px) - np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
        elif self.kind == "polygon":
            import cv2

            poly = np.asarray(self.vertices_xy, dtype=np.float32).reshape(-1, 1, 2)
            d = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in p])
        else:
            d = border
        return np.minimum(d, border)

    def overview_mask(self, shape: tuple[int, int], s: int) -> np.ndarray:
        """Which s x s blocks of a (H, W) image lie wholly inside the field, (H//s, W//s) bool."""
        h, w = shape
        oh, ow = h // s, w // s
        if self.kind == "circle":
            yy = _ds_to_full(np.arange(oh, dtype=float), s)[:, None]
            xx = _ds_to_full(np.arange(ow, dtype=float), s)[None, :]
            cx, cy = self.centre_xy  # type: ignore[misc]
            # a block is inside when its farthest corner is
            reach = float(self.radius_px) - s / math.sqrt(2.0)
            return (xx - cx) ** 2 + (yy - cy) ** 2 <= max(reach, 0.0) ** 2
        if self.kind == "full":
            return np.ones((oh, ow), bool)
        return _block_mean(self.mask(shape).astype(np.float32), s) > 0.999

    def shrunk_mask(self, shape: tuple[int, int], margin_px: float) -> np.ndarray:
        """Boolean (H, W) mask of pixel centres at least ``margin_px`` inside the field."""
        if self.kind == "circle":
            return self.model_copy(update={"radius_px": max(float(self.radius_px) - margin_px, 0.0)}).mask(shape)
        return _erode(self.mask(shape), max(1, int(round(margin_px))))

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """Boolean (H, W) mask of pixel centres inside the field."""
        h, w = shape
        if self.kind == "circle":
            yy, xx = np.ogrid[:h, :w]
            cx, cy = self.centre_xy  # type: ignore[misc]
            # (x - cx)^2 <= r^2 - (y - cy)^2: one (H, W) comparison, no (H, W) sum
            return (xx - cx) ** 2 <= float(self.radius_px) ** 2 - (yy - cy) ** 2
        if self.kind == "polygon":
            import cv2

            m = np.zeros((h, w), np.uint8)
            pts = np.round((np.asarray(self.vertices_xy, dtype=float)) * 16).astype(np.int32)
            cv2.fillPoly(m, [pts.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=4)
            return m.astype(bool)
        return np.ones((h, w), bool)


class Detection(BaseModel):
    """One accepted BB: sub-pixel centre and quality figures."""

    model_config = ConfigDict(frozen=True)

    x: float = Field(description="column of the centre, px (0 = centre of the first pixel)")
    y: float = Field(description="row of the centre, px")
    diameter_px: float = Field(description="from the half-maximum area, assuming a sphere's chord profile")
    contrast: float = Field(description="background-subtracted signal at the centre, image units")
    snr: float = Field(description="contrast / background noise (annulus, robust)")
    roundness: float = Field(description="sqrt(minor/major) second moment, 1 = round")
    fit_residual: float = Field(
        description="RMS misfit to the blob's own radially symmetric profile, relative to contrast"
    )
    shape_excess: float = Field(
        description="fit residual with the noise removed, relative to contrast (0 = perfectly round profile)"
    )
    field_distance_px: float = Field(description="distance of the centre inside the field edge")
    centre_method: Literal["fit", "centroid"] = Field(
        "centroid",
        description="'fit': the forward-model fit gave the centre; 'centroid': the fit failed "
        "(moved > 1.5 px, non-finite or non-positive) and the centre is the refined centroid",
    )


class Rejection(BaseModel):
    """A blob that looked like a candidate but is not passed on."""

    model_config = ConfigDict(frozen=True)

    x: float
    y: float
    reason: str
    diameter_px: float | None = None
    snr: float | None = None


class DetectionResult(BaseModel):
    """Everything :func:`detect_bbs` found; ``bbs`` ordered by (y, x)."""

    model_config = ConfigDict(frozen=True)

    shape: tuple[int, int]
    polarity: Polarity
    polarity_source: Literal["auto", "given"]
    field: FieldMask
    diameter_px_range: tuple[float, float]
    downsample: int
    noise: float = Field(description="robust pixel noise inside the field, image units")
    bbs: list[Detection]
    rejected: list[Rejection]

    def points_px(self) -> np.ndarray:
        """Accepted centres, (N, 2) ndarray (x, y)."""
        return np.array([[b.x, b.y] for b in self.bbs], dtype=float).reshape(-1, 2)

    def diameters_px(self) -> np.ndarray:
        """Accepted diameters, (N,) ndarray."""
        return np.array([b.diameter_px for b in self.bbs], dtype=float)


# ---------------------------------------------------------------------------------------------
# size helpers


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


# ---------------------------------------------------------------------------------------------
# small array helpers


def _block_mean(img: np.ndarray, s: int) -> np.ndarray:
    """Mean over s x s blocks (the ragged last row/column of blocks is dropped), float32."""
    import cv2

    a = np.ascontiguousarray(img, dtype=np.float32)
    if s == 1:
        return a
    h, w = a.shape
    hh, ww = h // s * s, w // s * s
    # INTER_AREA with an integer factor is exactly the block mean
    return cv2.resize(a[:hh, :ww], (ww // s, hh // s), interpolation=cv2.INTER_AREA)


def _gauss(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur, edges replicated, float64 out.

    OpenCV (several times faster than scipy.ndimage) in single precision: its float32 path is
    ~5x faster than float64, and the blurred overviews only feed thresholds and rankings.
    """
    import cv2

    k = 2 * int(math.ceil(4.0 * sigma)) + 1
    out = cv2.GaussianBlur(np.asarray(img, dtype=np.float32), (k, k), sigma, sigma,
                           borderType=cv2.BORDER_REPLICATE)
    return out.astype(np.float64)


def _ds_to_full(idx: np.ndarray, s: int) -> np.ndarray:
    """Pixel index on an s-times block-mean overview -> full-resolution coordinate."""
    return idx * s + (s - 1) / 2.0


def _erode(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """``scipy.ndimage.binary_erosion(mask, iterations=iterations)`` (cross element, outside the
    image False), by OpenCV: the same pixels, ~10x faster."""
    import cv2

    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return cv2.erode(mask.astype(np.uint8), cross, iterations=iterations,
                     borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def _dilate(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """``scipy.ndimage.binary_dilation(mask, iterations=iterations)``, by OpenCV (see :func:`_erode`)."""
    import cv2

    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return cv2.dilate(mask.astype(np.uint8), cross, iterations=iterations,
                      borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def _max_filter(img: np.ndarray, size: int) -> np.ndarray:
    """``scipy.ndimage.maximum_filter(img, size=size, mode="nearest")``, by OpenCV (same values)."""
    import cv2

    return cv2.dilate(np.asarray(img), np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)


def _robust_noise(img: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Pixel noise from neighbour differences (insensitive to smooth structure), image units."""
    d = np.diff(img.astype(np.float64), axis=1)
    if mask is not None:
        m = mask[:, 1:] & mask[:, :-1]
        d = d[m]
    d = d.ravel()
    if d.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


# ---------------------------------------------------------------------------------------------
# field


def find_field(pixels: np.ndarray) -> FieldMask:
    """Find the exposed field (circle or polygon) of a radiograph, or the whole image.

    The unexposed part of an image (outside a collimator or shutter) is a flat region at one end of
    the grey range that touches the image border; both ends are tried, so this does not depend on
    the display polarity.

    Parameters
    ----------
    pixels : (H, W) ndarray

    Returns
    -------
    FieldMask
    """
    s = _field_downsample(pixels.shape)
    return _field_from_overview(_block_mean(pixels, s).astype(np.float64), s, pixels.shape)


def _field_downsample(shape: tuple[int, int]) -> int:
    """Block size of :func:`find_field`'s ~256-pixel overview."""
    return max(1, int(round(max(shape) / 256)))


def _field_from_overview(ov: np.ndarray, s: int, shape: tuple[int, int]) -> FieldMask:
    """:func:`find_field` on its s x s block-mean overview ``ov`` (float64) of an image of ``shape``."""
    from scipy import ndimage as ndi

    h, w = shape
    sm = _gauss(ov, 1.0)
    lo, hi = np.percentile(sm, [1.0, 99.0])
    rng = hi - lo
    if not rng > 0:
        return FieldMask.full((h, w))
    resid = np.abs(ov - sm)
    gy, gx = np.gradient(sm)
    grad = np.hypot(gx, gy)
    outside = np.zeros(ov.shape, bool)
    min_area = 0.01 * ov.size
    for cand in (sm >= hi - 0.15 * rng, sm <= lo + 0.15 * rng):
        lab, n = ndi.label(cand)
        if n == 0:
            continue
        border_labels = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
        border_labels = border_labels[border_labels > 0]
        if border_labels.size == 0:
            continue
        areas = np.bincount(lab.ravel(), minlength=n + 1)[border_labels]
        keep = border_labels[areas >= min_area]
        if keep.size == 0:
            continue
        region = np.isin(lab, keep)
        rest = ~region
        # the field must be able to hold a phantom: at least a quarter of the image
        if rest.mean() < 0.25:
            continue
        # the unexposed region is flat (much less pixel noise than the field) and ends in a step
        # (a steep edge), unlike a dark corner of shading or anatomy
        noise_out = float(np.median(resid[region]))
        noise_in = float(np.median(resid[rest]))
        rim = region & ~_erode(region)
        rim[0, :] = rim[-1, :] = rim[:, 0] = rim[:, -1] = False
        steep = float(np.median(grad[rim])) >= 0.05 * rng if rim.any() else False
        if noise_out <= 0.5 * noise_in + 1e-3 * rng and steep:
            outside |= region
    if not outside.any():
        return FieldMask.full((h, w))
    # the 15 % band above marks the region; its edge is where the grey level is halfway between
    # the unexposed level and the field's
    out_level = float(np.median(ov[outside]))
    in_level = float(np.median(ov[~outside]))
    halfway = 0.5 * (out_level + in_level)
    near = _dilate(outside, 3)
    on_out_side = (ov >= halfway) if out_level > in_level else (ov <= halfway)
    outside = outside | (near & on_out_side)
    outside &= on_out_side | ~near  # the band pixels on the field side of halfway are inside
    inside = ~outside
    lab, n = ndi.label(inside)
    if n == 0:
        return FieldMask.full((h, w))
    areas = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    inside = ndi.binary_fill_holes(lab == (1 + int(np.argmax(areas))))
    if inside.mean() < 0.2:  # scattered pieces, not a field: do not trust the outside region
        return FieldMask.full((h, w))
    return _describe_field(inside, s, (h, w)).model_copy(update={"unexposed_level": out_level})


def _describe_field(inside: np.ndarray, s: int, shape: tuple[int, int]) -> FieldMask:
    import cv2

    hh, ww = inside.shape
    edge = inside & ~_erode(inside)
    yy, xx = np.nonzero(edge)
    on_border = (yy == 0) | (xx == 0) | (yy == hh - 1) | (xx == ww - 1)
    # the boundary between an inside pixel and an outside pixel lies half a pixel outward
    fx, fy = _ds_to_full(xx[~on_border].astype(float), s), _ds_to_full(yy[~on_border].astype(float), s)
    if fx.size >= 20:
        # algebraic circle fit, refitted without the edge points that a BB or an object at the
        # field edge pulled inward; a circle when nearly all edge points lie on it
        use = np.ones(fx.size, bool)
        for _ in range(3):
            A = np.column_stack([fx[use], fy[use], np.ones(use.sum())])
            sol, *_ = np.linalg.lstsq(A, fx[use] ** 2 + fy[use] ** 2, rcond=None)
            cx, cy = sol[0] / 2, sol[1] / 2
            r2 = sol[2] + cx**2 + cy**2
            if r2 <= 0:
                break
            r = math.sqrt(r2)
            dev = np.hypot(fx - cx, fy - cy) - r
            use = np.abs(dev) <= 1.5 * s
            if use.sum() < 20:
                break
        else:
            if use.mean() >= 0.9:
                # notches (BBs at the edge) are inside the circle: they are excluded by the mask
                return FieldMask(kind="circle", centre_xy=(float(cx), float(cy)), radius_px=float(r + 0.5 * s))
    contours, _ = cv2.findContours(inside.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return FieldMask.full(shape)
    c = max(contours, key=cv2.contourArea)
    approx = cv2.approxPolyDP(c, 1.5, True).reshape(-1, 2).astype(float)
    verts = [(float(_ds_to_full(x, s)), float(_ds_to_full(y, s))) for x, y in approx]
    return FieldMask(kind="polygon", vertices_xy=verts)


# ---------------------------------------------------------------------------------------------
# detection


def _check_image(pixels: np.ndarray) -> None:
    if pixels.ndim != 2:
        raise InputError(f"expected a 2-D grey image, got an array of shape {pixels.shape}")
    if not np.all(np.isfinite(pixels)):
        raise InputError("the image has NaN or infinite pixel values", hint="export the image again")
    vmin, vmax = float(pixels.min()), float(pixels.max())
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
) -> DetectionResult:
    """Detect BBs and refine their centres to sub-pixel accuracy.

    Parameters
    ----------
    pixels : (H, W) ndarray
        Grey image, MONOCHROME2 display order (see :mod:`carmcheck.imaging`).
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

    Returns
    -------
    DetectionResult

    Raises
    ------
    InputError
        Blank or saturated image, or an impossible diameter range.
    """
    from scipy import ndimage as ndi
    from skimage.feature import blob_log

    pixels = np.asarray(pixels)
    _check_image(pixels)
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

    # overview for candidates: a BB stays >= ~2.5 overview pixels across
    s = int(max(1, min(8, math.floor(dmin / 2.5))))
    ov = _block_mean(img, s).astype(np.float64)
    if field is None:
        s_field = _field_downsample((h, w))
        ov_field = ov if s_field == s else _block_mean(img, s_field).astype(np.float64)
        field = _field_from_overview(ov_field, s_field, (h, w))
    oh, ow = ov.shape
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
        idx = ndi.distance_transform_edt(~core, return_distances=False, return_indices=True)
        norm = np.where(core, norm, smooth[idx[0], idx[1]])
    num_sigma = int(min(12, max(4, math.ceil(math.log(sig_hi / sig_lo) / math.log(1.5)) + 1)))
    # threshold on the scale-normalised LoG, in noise units of its response at the smallest scale
    # and never below 2 % of the field's grey range (noise-free or very clean images)
    in_vals = norm[ov_inside]
    range_n = float(np.subtract(*np.percentile(in_vals, [99.5, 0.5]))) if in_vals.size else 0.0
    thr = max(_log_noise(sig_lo) * 5.0, 0.02 * range_n)
    blobs = blob_log(
        norm.astype(np.float32), min_sigma=sig_lo, max_sigma=sig_hi, num_sigma=num_sigma,
        # overlap=1.0: no pruning. The top scale answers background structure around a small BB
        # and its blob would swallow the BB's own; duplicates of one BB merge after refinement
        threshold=thr, overlap=1.0, exclude_border=False,
    )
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
        # blob_log can pick too large a scale for a small BB on a dark patch of anatomy: take the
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
    sig_img = sign * img  # BB-positive full-resolution signal
    if len(blobs) == 0:
        return DetectionResult(
            shape=(h, w), polarity=pol, polarity_source=pol_source, field=field,
            diameter_px_range=(dmin, dmax), downsample=s, noise=float(noise_ov * s), bbs=[], rejected=[],
        )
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
    inside_px = None
    if field.kind != "full":
        inside_px = field.shrunk_mask((h, w), 3.0)
    ref = _refine(
        sig_img, np.column_stack([cx0, cy0]), r0, max_iter=max_iter, zero_level=zero_level, inside=inside_px,
        round_freeze=min(_ROUND_FREEZE, 0.8 * roundness_min), round_ov=round_ov,
    )
    result = _classify(
        ref, img, sig_img, field, (h, w), pol, pol_source, (dmin, dmax), s, noise_ov,
        snr_min=snr_min, roundness_min=roundness_min, shape_excess_max=shape_excess_max,
        edge_margin_px=edge_margin_px, min_fraction=min_fraction if zero_level is not None else 0.0,
    )
    return _refit(result, ref, sig_img, zero_level=zero_level, inside=inside_px)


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
    """
    fin = np.all(np.isfinite(ref["centre"]), axis=1)
    cand_c = ref["centre"][fin]
    cand_r = ref["radius"][fin]
    touching = [r for r in result.rejected if r.reason == "touching another blob"]
    if not result.bbs and not touching:
        return result
    c0 = np.vstack([result.points_px(), np.array([[r.x, r.y] for r in touching]).reshape(-1, 2)])
    r0 = np.concatenate([result.diameters_px() / 2.0, [r.diameter_px / 2.0 for r in touching]])
    fit = _fit_profile(sig, c0, r0, zero_level=zero_level, inside=inside, others_xy=cand_c, others_r=cand_r)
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
    failed = ~ok_nb if model_holds else np.zeros(nb, bool)
    bbs = []
    rejected = [r for r in result.rejected if r.reason != "touching another blob"]
    for i, b in enumerate(result.bbs):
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
            gaps_cand = (near_cand - cand_r / 1.1 - fr[i])[unfitted]
            gap = min(gaps_fit.min(initial=math.inf), gaps_cand.min(initial=math.inf))
            good = bool(fit["ok"][i]) and math.isfinite(chi_ref) and fit["chi"][i] <= TOUCH_MISFIT_RATIO * chi_ref
            if good and gap >= TOUCH_GAP_PX:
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
    """Std of sigma^2 * LoG of unit white noise at ``sigma`` (blob_log's response)."""
    from scipy import ndimage as ndi

    n = int(math.ceil(4 * sigma)) * 2 + 1
    delta = np.zeros((n, n))
    delta[n // 2, n // 2] = 1.0
    k = ndi.gaussian_laplace(delta, sigma, mode="constant") * sigma**2
    return float(np.sqrt(np.sum(k**2)))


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
    u, v = gx / half, gy / half
    terms = [np.ones_like(u)]
    for deg in range(1, background_order + 1):
        terms += [u ** (deg - k) * v**k for k in range(deg + 1)]
    bmodel = np.stack(terms, axis=1)
    expo = [(deg - k, k) for deg in range(background_order + 1) for k in range(deg + 1)]
    mono_expo = [(deg - k, k) for deg in range(2 * background_order + 1) for k in range(deg + 1)]
    u64, v64 = u.astype(np.float64), v.astype(np.float64)
    mono = np.stack([u64**a * v64**b for a, b in mono_expo], axis=1).astype(F)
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
        W.conv = (shift < 0.02) & W.ok  # the forward-model fit takes it from here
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
    roundness = _roundness(res, rho, R, quad[:k])
    fit_rms = _radial_misfit(res, rho, R)
    return {
        "centre": c, "start": start, "radius": R, "peak": peak, "peak_abs": peak_abs,
        "noise_abs": sd, "noise": noise_rel, "ok": ok,
        "converged": converged, "roundness": roundness, "fit_rms": fit_rms,
        "patch": patch[:, :k], "rho": rho,
    }


def _roundness(res: np.ndarray, rho: np.ndarray, R: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """sqrt(minor / major) second moment of the positive signal inside 0.9 R, (N,) ndarray.

    ``res`` (N, K) signal and ``rho`` (N, K) distances from the centres of the first K pixels of
    the patches, ``quad`` (K, 6) their second-moment basis. The 0.9 R window excludes a touching
    neighbour and keeps a screw crossing the blob.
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
    return np.sqrt(lmin / np.maximum(lmax, 1e-12))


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
    cnt = np.bincount(flat[m], minlength=n * nb).reshape(n, nb)
    tot = np.bincount(flat[m], weights=res[m], minlength=n * nb).reshape(n, nb)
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
    rows = np.arange(n)[:, None]
    model = prof[rows, i0] * (1 - fr) + prof[rows, np.minimum(i0 + 1, nb - 1)] * fr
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


def _classify(
    ref, img, sig_img, field, shape, pol, pol_source, drange, s, noise_ov, *,
    snr_min, roundness_min, shape_excess_max, edge_margin_px, min_fraction,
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
    for i in range(n):
        if noise_only[i]:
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


# ---------------------------------------------------------------------------------------------
# forward-model fit


#: background terms of the fit: 6 = quadratic, 10 = cubic (a quadratic leaves the anatomy's
#: curvature: noise-free floor 0.018 px against 0.011)
_FIT_BG_TERMS = 10
#: when a dict, each fit group appends its final Jacobian, mask and model (benchmarks: CRLB)
_FIT_TRACE: dict | None = None
#: when a list, the fit uses the whole Jacobian for its normal equations and appends the block
#: and the dense ones (tests: the block form is the same system)
_FIT_DENSE_NORMAL: list | None = None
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
#: a touching candidate is kept only when its fit is within this multiple of that median
TOUCH_MISFIT_RATIO = 1.5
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
        Every candidate's centre and radius; those near a BB (not itself) are masked out.

    Returns
    -------
    dict with centre (N, 2), radius, sigma, k, ok (finite, moved < 1.5 px, positive primary),
    chi (weighted RMS residual) and amp (the primary the BB removes at its centre, in the units
    of chi), all (N,).
    """
    n = len(c0)
    half_of = np.ceil(FIT_WINDOW * np.asarray(r0) + 4.0).astype(int)
    cls = np.ceil(half_of / 4.0).astype(int) * 4
    out = {"centre": np.array(c0, dtype=float, copy=True), "radius": np.array(r0, dtype=float, copy=True),
           "sigma": np.full(n, np.nan), "k": np.full(n, np.nan), "ok": np.zeros(n, bool),
           "chi": np.full(n, np.nan), "amp": np.full(n, np.nan)}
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
                          others_xy=others_xy, others_r=others_r, iters=iters)
        for key, v in part.items():
            out[key][idx] = v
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


def _fit_group(sig, c0, r0, idx, *, half, zero_level, inside, others_xy, others_r, iters):
    h, w = sig.shape
    n = len(c0)
    dist, gx, gy, ogx, ogy, A, AA, tri_i, tri_j, pmap, L, au, fq = _fit_basis(half)
    # pixels by distance from the centre: the widest window (+ a centre move) is a prefix of
    # them; the shadow (Q > 0) is within the first Mi, beyond them (6 blur sigmas and a centre
    # move out) the model is the background alone
    M = int(np.searchsorted(dist, float(np.max(FIT_WINDOW * r0 + 2.0)) + 1.5, side="right"))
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
    m = dx0 * dx0 + dy0 * dy0 <= ((FIT_WINDOW * r0 + 2.0) ** 2)[:, None]
    if inside is not None:
        m &= inside.take(fi) if inside.flags.c_contiguous else inside[rows, cols]
    # neighbouring candidates' shadows (and their blur) are no part of this BB's background
    oxy = np.asarray(others_xy, dtype=float).reshape(-1, 2)
    orr = np.asarray(others_r, dtype=float)
    dj = np.hypot(oxy[:, 0, None] - c0[None, :, 0], oxy[:, 1, None] - c0[None, :, 1])  # (K, N)
    near = (dj > 0.5 * r0[None, :]) & (dj < half + orr[:, None] + 4.0)
    pj, pi = np.nonzero(near)  # (neighbour, BB) pairs
    if len(pi):
        px = (ix[pi, None] + gx[None, :]) - oxy[pj, 0, None]
        py = (iy[pi, None] + gy[None, :]) - oxy[pj, 1, None]
        covered = np.hypot(px, py) <= (1.05 * orr[pj] + 3.0)[:, None]
        hit = np.zeros_like(m)
        np.logical_or.at(hit, pi, covered)
        m &= ~hit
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
        Tr = np.fft.irfft(F0 * (2j * math.pi * fq[None, :]), n=L, axis=1)
        Ts = np.fft.irfft(F0 * (-4.0 * math.pi**2 * sg[:, None] * fq[None, :] ** 2), n=L, axis=1)
        G = np.exp(-2.0 * math.pi**2 * (sg[:, None] * fq[None, :]) ** 2)
        Tk = np.fft.irfft(np.fft.rfft(even(st["ke"]), axis=1) * G, n=L, axis=1)
        flat = st["i0"] + rows_l[:len(R), None]
        fr = st["fr"]

        def at2(tab):  # linear interpolation of (N, L) tables at the pixels' radii
            v = table(tab).take(flat)
            return v.real + v.imag * fr

        Qr, Qs = at2(Tr), at2(Ts)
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
        np.multiply(nbq, at2(Tk), out=out[:, 4])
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
    return {"centre": centre, "radius": R, "sigma": sg, "k": k, "ok": ok, "chi": chi, "amp": amp}
