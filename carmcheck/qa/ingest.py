"""One image file through load -> detect -> match: the :class:`Acquisition` every command shares.

``calibrate``, ``check`` and ``perturb`` read phantom images the same way: the loader gives the
pixels and the non-identifying header facts, the detector the sub-pixel BB centres, the matcher
the phantom id of each. This module strings them together for one file and returns one pydantic
model; it imports neither the registry nor the CLI. Matching failure is a value
(``Acquisition.ok`` is False with the matcher's reason); :meth:`Acquisition.require_matched`
turns it into an :class:`~carmcheck.errors.AnalysisError` for commands that cannot go on.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from carmcheck.image.detection.models import ResponseCurve
from carmcheck.errors import AnalysisError, InputError
from carmcheck.image.load import ImageMeta
from carmcheck.match.phantom import MIN_BBS, Phantom

__all__ = [
    "MatchedBB",
    "Acquisition",
    "ingest_image",
    "ingest_loaded",
    "diameter_range_px",
    "SOURCE_OBJECT_FRACTION",
]

#: without DistanceSourceToPatient, the phantom is taken to lie between these fractions of the SID
SOURCE_OBJECT_FRACTION = (0.50, 0.85)


class MatchedBB(BaseModel):
    """A detection assigned to a phantom BB."""

    model_config = ConfigDict(frozen=True)

    id: str
    x_px: float
    y_px: float
    diameter_px: float
    #: residual to the matcher's projection of the BB (pose + focal length fitted), pixels
    residual_px: float | None = None


class Acquisition(BaseModel):
    """One phantom image after detection and matching. Holds no patient identifier.

    ``meta`` is the loader's :class:`~carmcheck.image.load.ImageMeta` (device and acquisition tags
    only). ``view`` and ``pixel_spacing_mm`` are the values in force: the caller's explicit choice
    (``view_source`` / ``spacing_source`` = "option") or the header's ("tags").
    """

    model_config = ConfigDict(frozen=True)

    path: str
    sha256: str
    meta: ImageMeta
    view: Literal["AP", "LAT"] | None
    view_source: Literal["option", "tags"] | None
    pixel_spacing_mm: float | None
    spacing_source: Literal["option", "tags"] | None
    #: the focal length guess used for sizes and matching (SID / spacing or the 9" default), px
    f_guess_px: float
    diameter_px_range: tuple[float, float]
    polarity: Literal["dark", "bright"]
    n_detected: int
    n_rejected: int
    rejected_reasons: dict[str, int]
    ok: bool
    reason: str | None = None
    hint: str | None = None
    matched: list[MatchedBB]
    missing: list[str]
    match_rms_px: float | None = None
    unmatched_detections: list[tuple[float, float]]
    #: the view the matched pose is closest to (a hint only: ``view`` never comes from it)
    match_view: Literal["AP", "LAT"] | None = None
    #: the white knee the detector measured in the image's noise and undone (None: linear)
    response: ResponseCurve | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the image."""
        return tuple(self.meta.shape)

    @property
    def ids(self) -> list[str]:
        return [m.id for m in self.matched]

    def points_px(self) -> np.ndarray:
        """Matched centres, (N, 2) ndarray, in the order of :attr:`ids`."""
        return np.array([[m.x_px, m.y_px] for m in self.matched], dtype=float).reshape(-1, 2)

    def require_matched(self, *, min_bbs: int = MIN_BBS) -> Acquisition:
        """Self, or :class:`AnalysisError` when matching failed or found fewer than ``min_bbs``."""
        if not self.ok:
            raise AnalysisError(
                f"{self.path}: {self.reason or 'the BBs could not be matched to the phantom'}",
                hint=self.hint or "check the phantom file and the image",
            )
        if len(self.matched) < min_bbs:
            raise AnalysisError(
                f"{self.path}: {len(self.matched)} BBs matched; at least {min_bbs} are needed",
                hint="retake the image with the whole phantom in the field",
            )
        return self

    def observation(self, phantom: Phantom):
        """The :class:`~carmcheck.geometry.calibrate.ViewObservation` of this image (after
        :meth:`require_matched`), labelled with the file path."""
        from carmcheck.geometry.calibrate import ViewObservation

        self.require_matched()
        return ViewObservation.from_phantom(phantom, self.ids, self.points_px(), source=self.path)

    def registry_tags(self) -> dict:
        """The non-identifying header facts to store with the acquisition."""
        d = self.meta.model_dump(mode="json", exclude={"path", "sha256", "notes"})
        d["view_source"] = self.view_source
        d["spacing_source"] = self.spacing_source
        return d

    def registry_detections(self) -> dict:
        """Detections and their assignment, to store with the acquisition."""
        return {
            "polarity": self.polarity,
            "diameter_px_range": list(self.diameter_px_range),
            "n_detected": self.n_detected,
            "n_rejected": self.n_rejected,
            "rejected_reasons": self.rejected_reasons,
            "matched": [m.model_dump() for m in self.matched],
            "missing": self.missing,
            "match_rms_px": self.match_rms_px,
            "unmatched": [list(p) for p in self.unmatched_detections],
            "response": None if self.response is None else self.response.model_dump(mode="json"),
        }


def diameter_range_px(
    phantom: Phantom, f_px: float, sid_mm: float, *, source_object_mm: float | None = None
) -> tuple[float, float]:
    """Shadow diameters the phantom's BBs can have, pixels.

    With ``source_object_mm`` (DistanceSourceToPatient, to the isocentre) the phantom is taken to
    lie within 0.85x to 1.2x of it; without, anywhere from 50 % to 85 % of the SID (where C-arms
    put the isocentre). A wider range finds the same BBs but costs the detector much more time.

    Parameters
    ----------
    phantom : Phantom
    f_px : float
        Focal length guess (SID over pixel pitch), pixels.
    sid_mm : float
        Source-to-detector distance the guess assumes, millimetres.
    source_object_mm : float, optional
        Source-to-isocentre distance from the header, millimetres.
    """
    from carmcheck.image.detect import expected_diameter_range_px

    if source_object_mm is not None and 0 < source_object_mm < sid_mm:
        near, far = 0.85 * source_object_mm, min(1.2 * source_object_mm, 0.98 * sid_mm)
    else:
        near, far = SOURCE_OBJECT_FRACTION[0] * sid_mm, SOURCE_OBJECT_FRACTION[1] * sid_mm
    dmin, dmax = expected_diameter_range_px(
        phantom.diameters_mm, f_px, source_object_mm_range=(near, far), tolerance=0.15
    )
    return max(2.0, dmin), max(2.0, dmax)


def ingest_image(
    path: str | Path,
    *,
    phantom: Phantom,
    view: Literal["AP", "LAT"] | None = None,
    pixel_spacing_mm: float | None = None,
    frame: int | None = None,
    polarity: Literal["auto", "dark", "bright"] = "auto",
    diameter_px_range: tuple[float, float] | None = None,
) -> Acquisition:
    """Load one image file, detect its BBs and match them to ``phantom``.

    Parameters
    ----------
    path : str or Path
    phantom : Phantom
    view : {"AP", "LAT"}, optional
        The view when the caller knows it (``--ap`` / ``--lat``); otherwise the header's
        positioner angles decide, and None when they do not say.
    pixel_spacing_mm : float, optional
        Detector pixel pitch overriding ImagerPixelSpacing (``--pixel-spacing``).
    frame : int, optional
        Frame of a multi-frame file (first when omitted).
    polarity : {"auto", "dark", "bright"}
        ``auto``: the detector's vote; when that polarity gives no accepted match, the other one
        is tried once and kept if the matcher accepts it.
    diameter_px_range : (float, float), optional
        BB shadow diameters to look for; from the phantom and the SID / spacing guess when
        omitted.

    Returns
    -------
    Acquisition
        ``ok`` False (with ``reason``) when the matcher refused; never raises for that.

    Raises
    ------
    InputError
        The file cannot be loaded or is blank / saturated (from the loader and the detector).
    """
    from carmcheck.image.load import load_image

    return ingest_loaded(
        load_image(path, frame=frame), phantom=phantom, view=view,
        pixel_spacing_mm=pixel_spacing_mm, polarity=polarity, diameter_px_range=diameter_px_range,
    )


def ingest_loaded(
    loaded,
    *,
    phantom: Phantom,
    view: Literal["AP", "LAT"] | None = None,
    pixel_spacing_mm: float | None = None,
    polarity: Literal["auto", "dark", "bright"] = "auto",
    diameter_px_range: tuple[float, float] | None = None,
) -> Acquisition:
    """:func:`ingest_image` for an image already in memory (a :class:`~carmcheck.image.load.LoadedImage`).

    ``loaded.meta.path`` labels the result.
    """
    from carmcheck.image.detect import detect_bbs
    from carmcheck.image.load import DEFAULT_SID_MM, approximate_K

    if pixel_spacing_mm is not None and not (pixel_spacing_mm > 0 and math.isfinite(pixel_spacing_mm)):
        raise InputError(f"pixel spacing must be a positive number of mm, got {pixel_spacing_mm}")
    meta = loaded.meta
    if pixel_spacing_mm is not None:
        spacing, spacing_source = float(pixel_spacing_mm), "option"
    elif meta.pixel_spacing_mm is not None:
        spacing, spacing_source = float(meta.pixel_spacing_mm), "tags"
    else:
        spacing, spacing_source = None, None
    if view is not None:
        the_view, view_source = view, "option"
    elif meta.view is not None:
        the_view, view_source = meta.view, "tags"
    else:
        the_view, view_source = None, None

    K_guess = approximate_K(meta, pixel_spacing_mm=spacing)
    f_guess = float(K_guess[0, 0])
    if diameter_px_range is None:
        # the SID the guess assumes: f_guess = SID / spacing
        sid = meta.sid_mm if meta.sid_mm else DEFAULT_SID_MM
        diameter_px_range = diameter_range_px(
            phantom, f_guess, sid, source_object_mm=meta.source_patient_mm
        )
    common = dict(
        path=str(meta.path),
        sha256=meta.sha256,
        meta=meta,
        view=the_view,
        view_source=view_source,
        pixel_spacing_mm=spacing,
        spacing_source=spacing_source,
        f_guess_px=f_guess,
        diameter_px_range=(float(diameter_px_range[0]), float(diameter_px_range[1])),
    )

    def attempt(pol: str) -> Acquisition:
        try:
            det = detect_bbs(loaded.pixels, diameter_px_range=diameter_px_range, polarity=pol)
        except InputError as exc:  # blank / saturated: name the file (calibrate takes many)
            raise InputError(f"{meta.path}: {exc.message}", hint=exc.hint) from exc
        return _match(det, phantom, K_guess, the_view, tuple(meta.shape), common)

    acq = attempt(polarity)
    if polarity == "auto" and not acq.ok:
        # the polarity vote can lose to bright anatomy or a dark collimator edge; the other
        # polarity is tried once and kept only if the matcher accepts it
        other = attempt("bright" if acq.polarity == "dark" else "dark")
        if other.ok:
            return other
    return acq


def _match(det, phantom: Phantom, K_guess: np.ndarray, view, shape, common: dict) -> Acquisition:
    from carmcheck.match.matcher import match_bbs

    pts = det.points_px()
    diam = det.diameters_px()
    reasons: dict[str, int] = {}
    for r in det.rejected:
        reasons[r.reason] = reasons.get(r.reason, 0) + 1
    common = dict(
        common, polarity=det.polarity, n_detected=len(det.bbs), n_rejected=len(det.rejected),
        rejected_reasons=reasons, response=det.response,
    )
    if len(pts) < MIN_BBS:
        return Acquisition(
            **common, ok=False,
            reason=f"{len(pts)} BBs detected; at least {MIN_BBS} are needed",
            hint="check the exposure and that the phantom is in the field",
            matched=[], missing=phantom.ids, unmatched_detections=[tuple(p) for p in pts.tolist()],
        )
    m = match_bbs(pts, phantom, K_guess, diameters_px=diam, view_hint=view, image_shape=shape)
    if not m.ok:
        return Acquisition(
            **common, ok=False, reason=m.reason, hint=m.hint, matched=[], missing=phantom.ids,
            unmatched_detections=[tuple(p) for p in pts.tolist()],
        )
    res = list(m.residuals_px) if m.residuals_px else [None] * len(pts)
    matched = [
        MatchedBB(id=i, x_px=float(p[0]), y_px=float(p[1]), diameter_px=float(d),
                  residual_px=None if r is None else float(r))
        for i, p, d, r in zip(m.ids, pts, diam, res)
        if i is not None
    ]
    order = {bb_id: k for k, bb_id in enumerate(phantom.ids)}
    matched.sort(key=lambda b: order[b.id])
    return Acquisition(
        **common, ok=True, matched=matched, missing=list(m.missing),
        match_rms_px=float(m.rms_px) if math.isfinite(m.rms_px) else None,
        match_view=m.view,
        unmatched_detections=[tuple(p) for p, i in zip(pts.tolist(), m.ids) if i is None],
    )
