"""The seed paper's synthetic AP/LAT scene and its Monte Carlo study ("Simulation Environment Setup").

Scene (docs/conventions.md, "AP and LAT geometry"): AP pose ``R = I, t = (0, 0, d)``, LAT pose
``R = R_y(-90 deg), t = (0, 0, d)``, ``d = source_iso_mm``; square pixels, principal point at the
image centre ``((W-1)/2, (H-1)/2)``; ``n_points`` points uniform in a cube of side ``cube_mm``
centred at the isocentre.

Point filters, as this module reads the paper's two "RMS distance" criteria:

* edge exclusion: a point is kept only if its projection lies at least ``edge_margin_px`` inside
  the image in *both* views, measured from the image border (the outer edge of the border
  pixels, ``-0.5`` and ``W - 0.5`` in the pixel convention) to the projected position, on each of
  the four sides: ``min(x + 0.5, W - 0.5 - x, y + 0.5, H - 0.5 - y) >= edge_margin_px``;
* separation: the Euclidean distance between the point's AP and LAT pixel positions must be at
  least ``min_disparity_px`` (for one point the "RMS" of its 2D offset is read as its length).

With the defaults (d = 400 mm) this keeps about 74-80 of 500 points, as the paper reports 74; the
paper does not state the source-to-isocentre distance and 400 mm is the value that matches.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from carmcheck.geometry.projection import intrinsics, project, rotation_y
from carmcheck.study.montecarlo import (
    LevelResult,
    PairData,
    ViewData,
    draw_noise,
    draw_perturbations,
    run_levels,
    study_rngs,
)
from carmcheck.geometry.pnp import MIN_POINTS

__all__ = [
    "SimulationParams",
    "SimulationScene",
    "SimulationResult",
    "DEFAULT_FOCAL_LEVELS_PX",
    "DEFAULT_PP_LEVELS_PX",
    "ap_pose",
    "lat_pose",
    "build_scene",
    "filter_points",
    "levels_of",
    "run_simulation",
    "TooFewPointsError",
]

DEFAULT_FOCAL_LEVELS_PX = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0)
DEFAULT_PP_LEVELS_PX = (20.0, 50.0, 100.0, 200.0)


class SimulationParams(BaseModel):
    """Everything that determines a simulation run (the ``params`` of its JSON)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    f_ap_px: float = Field(4500.0, gt=0, description="AP focal length, pixels")
    f_lat_px: float = Field(4550.0, gt=0, description="LAT focal length, pixels")
    width_px: int = Field(1024, ge=2, description="image width, pixels")
    height_px: int = Field(1024, ge=2, description="image height, pixels")
    pixel_spacing_mm: float = Field(0.21, gt=0, description="detector pixel pitch, mm (reporting only)")
    cube_mm: float = Field(150.0, gt=0, description="side of the test cube centred at the isocentre, mm")
    n_points: int = Field(500, ge=MIN_POINTS, description="points sampled in the cube")
    edge_margin_px: float = Field(40.0, ge=0, description="minimum distance to the image border, px")
    min_disparity_px: float = Field(40.0, ge=0, description="minimum AP-LAT pixel distance, px")
    source_iso_mm: float = Field(400.0, gt=0, description="source-to-isocentre distance, mm")
    trials: int = Field(200, ge=1, description="Monte Carlo trials per level")
    seed: int = Field(0, ge=0, description="study seed (points, perturbations, noise)")
    focal_levels_px: tuple[float, ...] = Field(DEFAULT_FOCAL_LEVELS_PX, min_length=1)
    pp_levels_px: tuple[float, ...] = Field(DEFAULT_PP_LEVELS_PX, min_length=1)
    noise_px: float = Field(0.0, ge=0, description="Gaussian observation noise sigma, px")
    engine: Literal["opencv", "batched"] = "opencv"

    @model_validator(mode="after")
    def _geometry(self) -> SimulationParams:
        for name in ("focal_levels_px", "pp_levels_px"):
            if any(not np.isfinite(v) or v < 0 for v in getattr(self, name)):
                raise ValueError(f"{name} must be finite and >= 0")
        if max(self.focal_levels_px) >= min(self.f_ap_px, self.f_lat_px):
            raise ValueError("every focal level must be below the smaller focal length")
        if self.source_iso_mm <= self.cube_mm / 2:
            raise ValueError("source_iso_mm must put the source outside the cube")
        return self

    @property
    def principal_point_px(self) -> tuple[float, float]:
        """Image centre ``((W-1)/2, (H-1)/2)``."""
        return ((self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0)

    @property
    def sid_ap_mm(self) -> float:
        return self.f_ap_px * self.pixel_spacing_mm

    @property
    def sid_lat_mm(self) -> float:
        return self.f_lat_px * self.pixel_spacing_mm


def ap_pose(source_iso_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """AP pose ``(I, (0, 0, d))``: source at ``(0, 0, -d)``, beam along phantom +z."""
    return np.eye(3), np.array([0.0, 0.0, float(source_iso_mm)])


def lat_pose(source_iso_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """LAT pose ``(R_y(-90 deg), (0, 0, d))``: source at ``(-d, 0, 0)``, beam along phantom +x."""
    R = np.round(rotation_y(-np.pi / 2), 15)  # exact 0/+-1 entries
    return R + 0.0, np.array([0.0, 0.0, float(source_iso_mm)])


@dataclass(frozen=True)
class SimulationScene:
    """The sampled scene: every sampled point, which were kept, and the kept points' projections.

    Attributes
    ----------
    params : SimulationParams
    samples_mm : (n_points, 3) ndarray
        All sampled points.
    kept : (n_points,) bool ndarray
        Passed both filters.
    X_mm : (N, 3) ndarray
        Kept points.
    ap_px, lat_px : (N, 2) ndarray
        Their exact projections.
    K_ap, K_lat : (3, 3) ndarray
    R_ap, R_lat : (3, 3) ndarray
    t_ap, t_lat : (3,) ndarray
    """

    params: SimulationParams
    samples_mm: np.ndarray
    kept: np.ndarray
    X_mm: np.ndarray
    ap_px: np.ndarray
    lat_px: np.ndarray
    K_ap: np.ndarray
    K_lat: np.ndarray
    R_ap: np.ndarray
    t_ap: np.ndarray
    R_lat: np.ndarray
    t_lat: np.ndarray

    @property
    def n_kept(self) -> int:
        return int(self.X_mm.shape[0])

    def pair(self) -> PairData:
        """The scene as Monte Carlo input: fit and evaluation points are the kept points."""
        ap = ViewData(self.K_ap, self.X_mm, self.ap_px, self.R_ap, self.t_ap)
        lat = ViewData(self.K_lat, self.X_mm, self.lat_px, self.R_lat, self.t_lat)
        return PairData.same_points(ap, lat)


def _edge_distance_px(points_px: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Distance from each position to the nearest image border, (N,) (NaN stays NaN)."""
    x, y = points_px[:, 0], points_px[:, 1]
    return np.minimum.reduce([x + 0.5, width_px - 0.5 - x, y + 0.5, height_px - 0.5 - y])


def filter_points(
    params: SimulationParams, ap_px: np.ndarray, lat_px: np.ndarray
) -> np.ndarray:
    """The paper's edge and separation filters, (N,) bool (see the module docstring)."""
    with np.errstate(invalid="ignore"):
        inside = (_edge_distance_px(ap_px, params.width_px, params.height_px) >= params.edge_margin_px) & (
            _edge_distance_px(lat_px, params.width_px, params.height_px) >= params.edge_margin_px
        )
        separated = np.linalg.norm(ap_px - lat_px, axis=1) >= params.min_disparity_px
    return inside & separated


def build_scene(params: SimulationParams, rng: np.random.Generator | None = None) -> SimulationScene:
    """Sample and filter the scene.

    Parameters
    ----------
    params : SimulationParams
    rng : numpy Generator, optional
        Defaults to ``study_rngs(params.seed).points``.
    """
    if rng is None:
        rng = study_rngs(params.seed).points
    half = params.cube_mm / 2.0
    samples = rng.uniform(-half, half, size=(params.n_points, 3))
    cx, cy = params.principal_point_px
    K_ap = intrinsics(params.f_ap_px, cx, cy)
    K_lat = intrinsics(params.f_lat_px, cx, cy)
    R_ap, t_ap = ap_pose(params.source_iso_mm)
    R_lat, t_lat = lat_pose(params.source_iso_mm)
    ap_all = project(K_ap, R_ap, t_ap, samples)
    lat_all = project(K_lat, R_lat, t_lat, samples)
    kept = filter_points(params, ap_all, lat_all)
    return SimulationScene(
        params=params,
        samples_mm=samples,
        kept=kept,
        X_mm=samples[kept],
        ap_px=ap_all[kept],
        lat_px=lat_all[kept],
        K_ap=K_ap,
        K_lat=K_lat,
        R_ap=R_ap,
        t_ap=t_ap,
        R_lat=R_lat,
        t_lat=t_lat,
    )


class SimulationResult(BaseModel):
    """``carmcheck simulate`` result (the JSON contract in docs/cli.md)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["simulation"] = "simulation"
    points: int = Field(description="points kept by the filters (fit and scored)")
    params: SimulationParams
    levels: list[LevelResult]


class TooFewPointsError(ValueError):
    """The geometry keeps fewer than :data:`carmcheck.geometry.pnp.MIN_POINTS` points."""

    def __init__(self, kept: int, sampled: int) -> None:
        super().__init__(f"the geometry keeps {kept} of {sampled} points, at least {MIN_POINTS} are needed")
        self.kept = kept
        self.sampled = sampled


def levels_of(params: SimulationParams) -> list[tuple[float, float]]:
    """``(focal_px, pp_px)`` pairs in output order: principal-point level outer, focal inner."""
    return [(f, c) for c in params.pp_levels_px for f in params.focal_levels_px]


def run_simulation(
    params: SimulationParams,
    *,
    on_level: Callable[[], None] | None = None,
    map_fn: Callable[[Callable[[Any], Any], list[Any]], list[Any]] | None = None,
) -> SimulationResult:
    """Build the scene and run every level.

    ``map_fn`` runs the levels (e.g. in parallel processes; see :func:`montecarlo.run_levels`);
    the result does not depend on it.

    Raises
    ------
    TooFewPointsError
        When the filters keep fewer than :data:`carmcheck.geometry.pnp.MIN_POINTS` points.
    """
    rngs = study_rngs(params.seed)
    scene = build_scene(params, rngs.points)
    if scene.n_kept < MIN_POINTS:
        raise TooFewPointsError(scene.n_kept, params.n_points)
    pair = scene.pair()
    draws = draw_perturbations(rngs.perturbations, params.trials)
    noise = draw_noise(rngs.noise, params.trials, pair, params.noise_px)
    levels = run_levels(
        pair, levels_of(params), draws, noise=noise, engine=params.engine, on_level=on_level,
        map_fn=map_fn,
    )
    return SimulationResult(points=scene.n_kept, params=params, levels=levels)
