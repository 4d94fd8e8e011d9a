"""Detection results: the exposed field, the accepted BBs and the rejected blobs (pydantic models)."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.image.detection.imageops import _block_mean, _ds_to_full, _erode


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


class ResponseCurve(BaseModel):
    """The detector's white compression (a soft knee), measured from the image's noise.

    Levels are fluence-like (more X-rays = higher: the image for dark-BB polarity, its mirror
    about the zero-signal level for bright). Above ``knee_level`` the measured level is
    ``knee + room tanh((v - knee) / room)`` of the linear level ``v``; below it the response is
    linear and untouched.
    """

    model_config = ConfigDict(frozen=True)

    knee_level: float = Field(description="level where the response starts to compress")
    knee_room: float = Field(description="the knee's room: the measured level tends to knee + room")
    clipped_above: float = Field(
        description="level from which the response is too flat to linearise: such pixels are not used"
    )
    misfit: float = Field(description="RMS misfit of the knee to the measured noise ratios (0 = exact)")
    noise_alpha: float = Field(description="slope of the linear range's noise variance against level (relative)")
    noise_beta: float = Field(description="its intercept (relative)")
    knee_grey_level: float | None = Field(None, description="knee_level as the image's grey level")
    clipped_grey_level: float | None = Field(None, description="clipped_above as the image's grey level")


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
    response: ResponseCurve | None = Field(
        None, description="white compression found in the noise and undone before refinement (None: linear)"
    )

    def points_px(self) -> np.ndarray:
        """Accepted centres, (N, 2) ndarray (x, y)."""
        return np.array([[b.x, b.y] for b in self.bbs], dtype=float).reshape(-1, 2)

    def diameters_px(self) -> np.ndarray:
        """Accepted diameters, (N,) ndarray."""
        return np.array([b.diameter_px for b in self.bbs], dtype=float)
