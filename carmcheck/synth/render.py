"""Physically based synthetic radiographs of a BB phantom, with their ground truth.

A ray runs from the focal spot (the camera centre) through the centre of every pixel (pixel
convention of docs/conventions.md). Along it the renderer integrates the attenuation of the
radiolucent body (analytic chord through a box or cylinder) and of every BB (analytic chord through
a sphere), applies Beer-Lambert, and then models the imaging chain of an image-intensifier C-arm:

1. line integrals ``A = mu_body * L_body + sum_i mu_bb * L_i`` (+ distractors, + smooth anatomy);
2. transmission ``T = exp(-A)``, supersampled over every BB's shadow (steep at the rim);
3. focal-spot (geometric) blur, Gaussian, scaled by the magnification at the phantom;
4. the circular II field with vignetting: fluence ``dose * T * v(r)`` inside, a faint leak outside;
5. Poisson quantum noise at that fluence, then the II / camera blur (so the noise is correlated);
6. automatic brightness (the median of the field is mapped to a fixed level) and 12-bit output.

Only each BB's (and distractor's) bounding box is traced, so a 1024 x 1024 render costs about one
full-image pass for the body plus a few hundred thousand rays (see benchmarks/render.py).

Pure: numpy and OpenCV filters in, arrays and pydantic models out; no file I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.geometry.projection import camera_centre_mm
from carmcheck.match.phantom import Phantom

__all__ = [
    "RenderSettings",
    "BBTruth",
    "DistractorTruth",
    "RenderTruth",
    "Rendered",
    "render",
    "distort_points",
    "undistort_normalised",
    "MAX_LEVEL",
]

MAX_LEVEL = 4095  # 12-bit output
EDGE_BAND = 1.5  # supersample pixels whose ray passes within this many footprints of a BB

#: linear attenuation relative to steel / acrylic (effective energy of a ~70 kVp C-arm beam)
_BB_MU_SCALE = {"steel": 1.0, "tungsten": 3.5, "lead": 3.2}
_BODY_MU_SCALE = {"acrylic": 1.0, "polycarbonate": 0.95, "foam": 0.03}


class RenderSettings(BaseModel):
    """Acquisition and imaging-chain parameters of one synthetic radiograph."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dose: float = Field(3000.0, gt=0, description="photons per pixel at the unattenuated field centre")
    mu_steel_per_mm: float = Field(0.80, ge=0, description="effective linear attenuation of steel")
    mu_acrylic_per_mm: float = Field(0.020, ge=0, description="effective linear attenuation of acrylic")
    pixel_spacing_mm: float = Field(0.21, gt=0, description="detector pixel pitch (ImagerPixelSpacing)")
    focal_spot_mm: float = Field(0.6, ge=0, description="nominal focal spot size (FWHM)")
    detector_blur_px: float = Field(0.6, ge=0, description="II / camera blur, Gaussian sigma")
    field_radius_px: float = Field(490.0, gt=0, description="radius of the circular II field")
    field_centre_px: tuple[float, float] | None = Field(
        None, description="(x, y) centre of the II field; None = image centre"
    )
    vignetting: float = Field(0.25, ge=0, lt=1, description="relative brightness loss at the field edge")
    outside_field_level: float = Field(
        0.0, ge=0, le=1, description="relative fluence leaking outside the II field"
    )
    black_level: float = Field(24.0, ge=0, lt=MAX_LEVEL, description="camera offset, output levels")
    electronic_noise: float = Field(0.0, ge=0, description="camera read noise, std in output levels")
    background_amplitude: float = Field(
        0.25, ge=0, description="std of the anatomy-like background, in attenuation (line-integral) units"
    )
    background_scale_px: float = Field(90.0, gt=0, description="correlation length of the background")
    distortion_k1: float = Field(0.0, description="radial (pincushion > 0) distortion on normalised coordinates")
    distractors: int = Field(0, ge=0, le=50, description="dense elongated objects (screws, clips)")
    dead_pixels: int = Field(0, ge=0, le=10000, description="isolated stuck-dark / stuck-bright pixels")
    polarity: Literal["dark", "bright"] = "dark"
    supersample: int = Field(4, ge=1, le=16, description="sub-samples per axis at BB edges")
    noise: bool = True
    scatter_to_primary: float = Field(
        0.4, ge=0, description="scatter-to-primary ratio behind the body (broad, smooth veiling)"
    )
    brightness_level: float = Field(
        1600.0, gt=0, lt=MAX_LEVEL, description="ABC target for the median of the central field"
    )
    knee_level: float = Field(
        3200.0, gt=0, le=MAX_LEVEL, description="video white compression starts here (soft clip)"
    )


class BBTruth(BaseModel):
    """Where one BB lands in the image."""

    model_config = ConfigDict(frozen=True)

    id: str
    x: float | None  # projected centre (with distortion when it is on), pixels; None if behind
    y: float | None
    x_pinhole: float | None = None  # the same without distortion (equal to x, y when k1 = 0)
    y_pinhole: float | None = None
    diameter_px: float  # projected diameter at the BB's depth (small-angle), pixels
    inside_field: bool  # the whole shadow lies inside the circular II field
    occluded: bool = False  # a distractor's shadow covers part of the BB's shadow
    overlapped: bool = False  # another BB's shadow touches this one


class DistractorTruth(BaseModel):
    """A dense elongated object (screw, clip) and its image bounding box."""

    model_config = ConfigDict(frozen=True)

    kind: Literal["screw", "clip"]
    centre_mm: tuple[float, float, float]  # phantom frame
    length_mm: float
    diameter_mm: float
    box_px: tuple[float, float, float, float]  # x0, y0, x1, y1 (pixel centres, inclusive)


class RenderTruth(BaseModel):
    """Everything true about a rendered image (written next to it as ``<image>.truth.json``)."""

    model_config = ConfigDict(frozen=True)

    K: list[list[float]]
    R: list[list[float]]
    t: list[float]
    shape: tuple[int, int]  # (H, W)
    pixel_spacing_mm: float
    distortion_k1: float
    field_centre_px: tuple[float, float]
    field_radius_px: float
    polarity: Literal["dark", "bright"]
    phantom_name: str
    phantom_sha256: str
    bbs: list[BBTruth]
    distractors: list[DistractorTruth] = []
    settings: RenderSettings
    # filled by whoever knows them (fleet, CLI); the renderer leaves them empty
    view: Literal["AP", "LAT"] | None = None
    serial: str | None = None
    seed: int | None = None

    def points_px(self, *, only_inside: bool = False) -> np.ndarray:
        """Projected BB centres, (N, 2) ndarray, in phantom order."""
        rows = [
            (np.nan, np.nan) if b.x is None or b.y is None else (b.x, b.y)
            for b in self.bbs
            if b.inside_field or not only_inside
        ]
        return np.array(rows, dtype=float).reshape(-1, 2)

    def K_array(self) -> np.ndarray:
        """K as a (3, 3) ndarray."""
        return np.array(self.K, dtype=float)


@dataclass(frozen=True)
class Rendered:
    """A rendered radiograph and its truth."""

    image: np.ndarray  # (H, W) uint16, 0..4095
    truth: RenderTruth


# --- distortion ---------------------------------------------------------------------------------


def distort_points(points_px: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """Apply radial distortion ``x_d = x_n (1 + k1 r^2)`` on normalised coordinates.

    Parameters
    ----------
    points_px : (N, 2) ndarray
        Ideal (pinhole) pixel positions.
    K : (3, 3) ndarray
    k1 : float

    Returns
    -------
    distorted_px : (N, 2) ndarray
    """
    p = np.asarray(points_px, float).reshape(-1, 2)
    if k1 == 0:
        return p.copy()
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    xn, yn = (p[:, 0] - cx) / f, (p[:, 1] - cy) / f
    s = 1.0 + k1 * (xn * xn + yn * yn)
    return np.column_stack([cx + f * xn * s, cy + f * yn * s])


def undistort_normalised(xd: np.ndarray, yd: np.ndarray, k1: float) -> tuple[np.ndarray, np.ndarray]:
    """Invert ``x_d = x_n (1 + k1 r_n^2)`` on normalised coordinates (Newton on the radius).

    Solves ``r + k1 r^3 = r_d`` per point; converges to machine precision in a few steps while
    ``1 + 3 k1 r^2 > 0`` (any realistic image-intensifier distortion).
    """
    if k1 == 0:
        return xd, yd
    rd = np.hypot(xd, yd)
    r = rd.copy()
    for _ in range(8):
        r = r - (r + k1 * r**3 - rd) / (1.0 + 3.0 * k1 * r * r)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(rd > 0, r / np.where(rd > 0, rd, 1.0), 1.0)
    return xd * scale, yd * scale


# --- ray geometry -------------------------------------------------------------------------------


class _Rays:
    """Maps pixel coordinates to phantom-frame ray directions from the source."""

    def __init__(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, k1: float) -> None:
        self.f = float(K[0, 0])
        self.fy = float(K[1, 1])
        self.cx = float(K[0, 2])
        self.cy = float(K[1, 2])
        self.R = np.asarray(R, float)
        self.C = camera_centre_mm(self.R, t)
        self.k1 = float(k1)

    def directions(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unnormalised phantom-frame directions ``R.T @ (x_n, y_n, 1)`` for pixel positions."""
        xn, yn = undistort_normalised((x - self.cx) / self.f, (y - self.cy) / self.fy, self.k1)
        Rt = self.R.T
        dx = Rt[0, 0] * xn + Rt[0, 1] * yn + Rt[0, 2]
        dy = Rt[1, 0] * xn + Rt[1, 1] * yn + Rt[1, 2]
        dz = Rt[2, 0] * xn + Rt[2, 1] * yn + Rt[2, 2]
        return dx, dy, dz


def _box_chord(C, d, centre, half) -> np.ndarray:
    """Chord length (mm) of rays ``C + s d`` through an axis-aligned box (slab method)."""
    dnorm = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    smin = np.full(d[0].shape, -np.inf)
    smax = np.full(d[0].shape, np.inf)
    for k in range(3):
        dk = np.where(np.abs(d[k]) < 1e-15, 1e-15, d[k])
        a = (centre[k] - half[k] - C[k]) / dk
        b = (centre[k] + half[k] - C[k]) / dk
        smin = np.maximum(smin, np.minimum(a, b))
        smax = np.minimum(smax, np.maximum(a, b))
    smin = np.maximum(smin, 0.0)  # nothing behind the source counts (source inside the body)
    return np.clip(smax - smin, 0.0, None) * dnorm


def _cylinder_chord(C, d, centre, radius, half_height) -> np.ndarray:
    """Chord length (mm) through a cylinder whose axis is the phantom z axis through ``centre``."""
    dnorm = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    ox, oy = C[0] - centre[0], C[1] - centre[1]
    a = d[0] ** 2 + d[1] ** 2
    b = 2 * (ox * d[0] + oy * d[1])
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - 4 * a * c
    axial = a <= 1e-15  # ray parallel to the axis: inside the radius everywhere or nowhere
    ok = (disc > 0) & ~axial
    sq = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(ok, a, 1.0)
    inside = axial & (c <= 0)
    s1 = np.where(ok, (-b - sq) / (2 * a_safe), np.where(inside, -np.inf, np.inf))
    s2 = np.where(ok, (-b + sq) / (2 * a_safe), np.where(inside, np.inf, -np.inf))
    dz = np.where(np.abs(d[2]) < 1e-15, 1e-15, d[2])
    za = (centre[2] - half_height - C[2]) / dz
    zb = (centre[2] + half_height - C[2]) / dz
    smin = np.maximum(np.maximum(s1, np.minimum(za, zb)), 0.0)
    smax = np.minimum(s2, np.maximum(za, zb))
    return np.clip(smax - smin, 0.0, None) * dnorm


def _sphere_chord(C, d, P, r) -> tuple[np.ndarray, np.ndarray]:
    """Chord length (mm) through a sphere and the ray-to-centre distance (mm)."""
    dnorm = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    wx, wy, wz = P[0] - C[0], P[1] - C[1], P[2] - C[2]
    # |w x d| / |d| is the distance of P from the ray; the cross product avoids cancellation
    cx_ = wy * d[2] - wz * d[1]
    cy_ = wz * d[0] - wx * d[2]
    cz_ = wx * d[1] - wy * d[0]
    q = (cx_ * cx_ + cy_ * cy_ + cz_ * cz_) / (dnorm * dnorm)
    return 2.0 * np.sqrt(np.clip(r * r - q, 0.0, None)), np.sqrt(q)


def _ellipsoid_chord(C, d, P, axes_R, semi) -> np.ndarray:
    """Chord length (mm) through an ellipsoid with principal axes ``axes_R`` (columns) and semi-axes."""
    dnorm = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    w = [C[k] - P[k] for k in range(3)]
    # into the ellipsoid's unit-sphere frame
    ow = [sum(axes_R[k, j] * w[k] for k in range(3)) / semi[j] for j in range(3)]
    dw = [sum(axes_R[k, j] * d[k] for k in range(3)) / semi[j] for j in range(3)]
    a = dw[0] ** 2 + dw[1] ** 2 + dw[2] ** 2
    b = 2 * (ow[0] * dw[0] + ow[1] * dw[1] + ow[2] * dw[2])
    c = ow[0] ** 2 + ow[1] ** 2 + ow[2] ** 2 - 1.0
    disc = np.clip(b * b - 4 * a * c, 0.0, None)
    return np.sqrt(disc) / a * dnorm


# --- helpers ------------------------------------------------------------------------------------


def _project_box(K, R, t, k1, centre, half_extent) -> tuple[float, float, float, float] | None:
    """Image bounding box of an axis-aligned 3D box (its 8 corners projected), or None if behind."""
    corners = np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float
    ) * np.asarray(half_extent, float) + np.asarray(centre, float)
    xc = corners @ np.asarray(R, float).T + np.reshape(t, (1, 3))
    if np.any(xc[:, 2] <= 1e-6):
        return None
    uv = xc @ np.asarray(K, float).T
    p = distort_points(uv[:, :2] / uv[:, 2:3], K, k1)
    return float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max())


def _clip_box(box, W, H, margin: float) -> tuple[int, int, int, int] | None:
    x0 = max(0, int(math.floor(box[0] - margin)))
    y0 = max(0, int(math.floor(box[1] - margin)))
    x1 = min(W - 1, int(math.ceil(box[2] + margin)))
    y1 = min(H - 1, int(math.ceil(box[3] + margin)))
    if x1 < x0 or y1 < y0:
        return None
    return x0, y0, x1, y1


def _anatomy(shape, amplitude, scale_px, rng) -> np.ndarray:
    """Smooth, anatomy-like attenuation field (low-pass Gaussian random field, std ``amplitude``)."""
    import cv2

    H, W = shape
    step = max(4.0, scale_px / 2.0)
    gh, gw = int(math.ceil(H / step)) + 3, int(math.ceil(W / step)) + 3
    coarse = rng.standard_normal((gh, gw)).astype(np.float32)
    coarse = cv2.GaussianBlur(coarse, (0, 0), 1.0)
    fine = cv2.resize(coarse, (int(gw * step), int(gh * step)), interpolation=cv2.INTER_CUBIC)
    oy, ox = int(step), int(step)
    field = fine[oy : oy + H, ox : ox + W].astype(np.float64)
    field -= field.mean()
    sd = field.std()
    if sd > 0:
        field *= amplitude / sd
    return field


def _gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0.05:
        return img
    import cv2

    return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)


# --- the renderer -------------------------------------------------------------------------------


def render(
    phantom: Phantom,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    *,
    shape: tuple[int, int] = (1024, 1024),
    settings: RenderSettings | None = None,
    rng: np.random.Generator,
) -> Rendered:
    """Render one radiograph of ``phantom`` seen with intrinsics ``K`` from pose ``(R, t)``.

    Parameters
    ----------
    phantom : Phantom
    K : (3, 3) ndarray
        Intrinsics, pixels.
    R : (3, 3) ndarray
    t : (3,) ndarray
        Pose ``T_cam_phantom`` (millimetres).
    shape : (H, W)
        Image size, pixels.
    settings : RenderSettings, optional
        Imaging-chain parameters; defaults to ``RenderSettings()``.
    rng : numpy.random.Generator
        The only source of randomness (background, distractors, noise, dead pixels, in that order),
        so the same seed gives the same image bit for bit.

    Returns
    -------
    Rendered
        ``image`` (H, W) uint16 in 0..4095 and its ``truth``.
    """
    s = settings or RenderSettings()
    K = np.asarray(K, float)
    R = np.asarray(R, float)
    t = np.asarray(t, float).reshape(3)
    H, W = int(shape[0]), int(shape[1])
    if H < 1 or W < 1:
        raise ValueError(f"image shape must be positive, got {shape}")
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K must be a finite 3 x 3 intrinsic matrix with positive focal lengths")
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not np.all(np.isfinite(t)):
        raise ValueError("R must be a rotation matrix and t a finite 3-vector")
    k1 = float(s.distortion_k1)
    rays = _Rays(K, R, t, k1)
    C = rays.C
    fcx, fcy = s.field_centre_px if s.field_centre_px is not None else ((W - 1) / 2, (H - 1) / 2)

    # 1. body: one full-image pass (float64: chords of ~100 mm must stay exact to < 1e-6)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    A = np.zeros((H, W), dtype=np.float64)
    if phantom.body is not None:
        body = phantom.body
        d = rays.directions(xx, yy)
        mu_b = s.mu_acrylic_per_mm * _BODY_MU_SCALE[body.material]
        if body.shape == "box":
            L = _box_chord(C, d, body.center_mm, [v / 2 for v in body.size_mm])
        else:
            L = _cylinder_chord(C, d, body.center_mm, body.size_mm[0] / 2, body.size_mm[2] / 2)
        A += mu_b * L
        del d, L
    del yy, xx

    # 2. anatomy-like background (drawn first from rng, whatever else is switched on)
    if s.background_amplitude > 0:
        A += _anatomy((H, W), s.background_amplitude, s.background_scale_px, rng)

    # 3. distractors: dense prolate ellipsoids (screws) and flat ones (clips)
    distractors: list[DistractorTruth] = []
    A_dis = np.zeros((H, W), dtype=np.float64) if s.distractors else None
    centre_ph = phantom.xyz_mm.mean(axis=0)
    span = float(np.max(np.abs(phantom.xyz_mm - centre_ph))) + 10.0
    for _ in range(s.distractors):
        kind = "screw" if rng.random() < 0.6 else "clip"
        P = centre_ph + rng.uniform(-span, span, 3)
        if kind == "screw":
            length, diam = rng.uniform(12.0, 40.0), rng.uniform(2.5, 5.0)
            semi = np.array([length / 2, diam / 2, diam / 2])
        else:
            length, diam = rng.uniform(6.0, 12.0), rng.uniform(1.0, 2.0)
            semi = np.array([length / 2, diam / 2, diam / 4])
        axes_R, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        ext = np.abs(axes_R) @ semi  # half extents of the axis-aligned bounding box
        box = _project_box(K, R, t, k1, P, ext)
        if box is None:
            continue
        clip = _clip_box(box, W, H, 1.0)
        if clip is not None:
            x0, y0, x1, y1 = clip
            gy, gx = np.mgrid[y0 : y1 + 1, x0 : x1 + 1].astype(np.float64)
            L = _ellipsoid_chord(C, rays.directions(gx, gy), P, axes_R, semi)
            A_dis[y0 : y1 + 1, x0 : x1 + 1] += s.mu_steel_per_mm * L
        distractors.append(
            DistractorTruth(
                kind=kind,
                centre_mm=tuple(float(v) for v in P),
                length_mm=float(length),
                diameter_mm=float(diam),
                box_px=box,
            )
        )
    if A_dis is not None:
        A += A_dis

    # scatter: produced where the body and background attenuate (source ~ T (1 - T)), spread by a
    # broad kernel (sigma 60 px ~ 13 mm at the detector), scaled to the requested scatter-to-
    # primary ratio at the field centre. The BBs' own scatter is negligible and is left out.
    scatter = None
    if s.scatter_to_primary > 0:
        import cv2

        T0 = np.exp(-A)
        src = (T0 * (1.0 - T0)).astype(np.float32)
        small = cv2.resize(src, (max(1, W // 8), max(1, H // 8)), interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small, (0, 0), 60.0 / 8, borderType=cv2.BORDER_REPLICATE)
        scatter = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC).astype(np.float64)
        np.clip(scatter, 0.0, None, out=scatter)  # cubic overshoot near zero (air) must not go negative
        ic = (min(H - 1, max(0, int(round(fcy)))), min(W - 1, max(0, int(round(fcx)))))
        norm = scatter[ic] if scatter[ic] > 1e-9 else max(float(scatter.max()), 1e-9)
        scatter *= s.scatter_to_primary * T0[ic] / norm
        del T0, src

    # 4. BBs over their bounding boxes, supersampled where the ray grazes the sphere's edge
    T = np.exp(-A)
    X = phantom.xyz_mm
    centres = X @ R.T + t
    uv = centres @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = uv[:, :2] / uv[:, 2:3]
    pinhole = proj
    proj = distort_points(proj, K, k1)
    ss = int(s.supersample)
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    boxes: list[tuple[int, int, int, int] | None] = []
    for i, bb in enumerate(phantom.bbs):
        r = bb.diameter_mm / 2
        mu = s.mu_steel_per_mm * _BB_MU_SCALE[bb.material]
        box = _project_box(K, R, t, k1, X[i], (r, r, r))
        clip = None if box is None else _clip_box(box, W, H, 1.0)
        boxes.append(clip)
        if clip is None:
            continue
        x0, y0, x1, y1 = clip
        gy, gx = np.mgrid[y0 : y1 + 1, x0 : x1 + 1].astype(np.float64)
        L, q = _sphere_chord(C, rays.directions(gx, gy), X[i], r)
        trans = np.exp(-mu * L)
        # a pixel's footprint at the BB's distance, mm. Every pixel the shadow touches is
        # supersampled: the chord 2 sqrt(r^2 - q^2) is steep over the whole outer rim, and
        # sampling only the edge pixels leaves errors of ~1 % of the level just inside it
        foot = float(np.linalg.norm(X[i] - C)) / rays.f
        edge = q < r + EDGE_BAND * foot
        if ss > 1 and np.any(edge):
            ey, ex = np.nonzero(edge)
            px = (gx[ey, ex][:, None, None] + sub[None, None, :]).repeat(ss, axis=1)
            py = (gy[ey, ex][:, None, None] + sub[None, :, None]).repeat(ss, axis=2)
            Ls, _ = _sphere_chord(C, rays.directions(px, py), X[i], r)
            trans[ey, ex] = np.exp(-mu * Ls).mean(axis=(1, 2))
        T[y0 : y1 + 1, x0 : x1 + 1] *= trans
    del A
    if scatter is not None:
        T += s.scatter_to_primary * scatter
        del scatter

    # 5b. focal-spot blur: geometric unsharpness at the phantom's magnification
    dist_src = float(np.linalg.norm(centre_ph - C))
    sid_mm = rays.f * s.pixel_spacing_mm
    mag = sid_mm / max(dist_src, 1e-6)
    sigma_geo = s.focal_spot_mm * max(mag - 1.0, 0.0) / s.pixel_spacing_mm / 2.3548
    T = _gaussian(T, sigma_geo)

    # 6. circular II field with vignetting
    gy, gx = np.mgrid[0:H, 0:W]
    rr2 = ((gx - fcx) ** 2 + (gy - fcy) ** 2) / (s.field_radius_px**2)
    del gx, gy
    inside = rr2 <= 1.0
    shade = np.where(inside, 1.0 - s.vignetting * rr2, s.outside_field_level)
    fluence = s.dose * T * shade
    del T, shade

    # 7. quantum noise, then the intensifier / camera blur that correlates it
    counts = rng.poisson(fluence).astype(np.float64) if s.noise else fluence
    del fluence
    counts = _gaussian(counts, s.detector_blur_px)

    # 8. automatic brightness: the median of the central half of the field goes to a fixed level;
    #    the video chain compresses whites softly above the knee; 12-bit
    central = rr2 <= 0.25
    ref = counts[central] if np.any(central) else counts
    med = float(np.median(ref))
    gain = s.brightness_level / med if med > 0 else 1.0
    v = counts * gain + s.black_level
    if s.noise and s.electronic_noise > 0:
        v = v + rng.normal(0.0, s.electronic_noise, v.shape)
    knee = float(s.knee_level)
    if knee < MAX_LEVEL:
        room = MAX_LEVEL - knee
        v = np.where(v > knee, knee + room * np.tanh((v - knee) / room), v)
    img = np.clip(np.rint(v), 0, MAX_LEVEL)
    if s.dead_pixels:
        n = int(s.dead_pixels)
        ys = rng.integers(0, H, n)
        xs = rng.integers(0, W, n)
        img[ys, xs] = np.where(rng.random(n) < 0.5, 0.0, float(MAX_LEVEL))
    if s.polarity == "bright":
        img = MAX_LEVEL - img
    image = img.astype(np.uint16)

    # truth
    z = centres[:, 2]
    diam_px = rays.f * phantom.diameters_mm / np.where(z > 0, z, np.nan)
    dfield = np.hypot(proj[:, 0] - fcx, proj[:, 1] - fcy)
    finite = np.all(np.isfinite(proj), axis=1) & (z > 0)
    in_field = finite & (dfield + diam_px / 2 <= s.field_radius_px)
    in_field &= (proj[:, 0] - diam_px / 2 >= -0.5) & (proj[:, 0] + diam_px / 2 <= W - 0.5)
    in_field &= (proj[:, 1] - diam_px / 2 >= -0.5) & (proj[:, 1] + diam_px / 2 <= H - 0.5)
    occluded = np.zeros(len(phantom.bbs), bool)
    if A_dis is not None:
        for i, clip in enumerate(boxes):
            if clip is None or not finite[i]:
                continue
            x0, y0, x1, y1 = clip
            gy, gx = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
            disc = np.hypot(gx - proj[i, 0], gy - proj[i, 1]) <= diam_px[i] / 2 + 1.0
            occluded[i] = bool(np.any(A_dis[y0 : y1 + 1, x0 : x1 + 1][disc] > 0.05))
    overlapped = np.zeros(len(phantom.bbs), bool)
    if finite.any():
        P2 = np.where(finite[:, None], proj, 1e12)
        dd = np.hypot(P2[:, None, 0] - P2[None, :, 0], P2[:, None, 1] - P2[None, :, 1])
        rsum = (np.nan_to_num(diam_px[:, None], nan=0) + np.nan_to_num(diam_px[None, :], nan=0)) / 2
        np.fill_diagonal(dd, np.inf)
        overlapped = np.any(dd <= rsum + 1.0, axis=1)
    bbs = [
        BBTruth(
            id=bb.id,
            x=float(proj[i, 0]) if finite[i] else None,
            y=float(proj[i, 1]) if finite[i] else None,
            x_pinhole=float(pinhole[i, 0]) if finite[i] else None,
            y_pinhole=float(pinhole[i, 1]) if finite[i] else None,
            diameter_px=float(diam_px[i]) if finite[i] else 0.0,
            inside_field=bool(in_field[i]),
            occluded=bool(occluded[i]),
            overlapped=bool(overlapped[i]),
        )
        for i, bb in enumerate(phantom.bbs)
    ]
    truth = RenderTruth(
        K=K.tolist(),
        R=R.tolist(),
        t=t.tolist(),
        shape=(H, W),
        pixel_spacing_mm=s.pixel_spacing_mm,
        distortion_k1=k1,
        field_centre_px=(float(fcx), float(fcy)),
        field_radius_px=float(s.field_radius_px),
        polarity=s.polarity,
        phantom_name=phantom.name,
        phantom_sha256=phantom.sha256(),
        bbs=bbs,
        distractors=distractors,
        settings=s,
    )
    return Rendered(image=image, truth=truth)
