"""The ``carmcheck detect --json`` result models (kept out of carmcheck.cli.detect so that
``carmcheck --help`` does not import pydantic or build these schemas at start-up)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict


class DetectedBB(BaseModel):
    model_config = ConfigDict(frozen=True)

    x: float
    y: float
    diameter_px: float
    contrast: float
    snr: float
    id: str | None
    roundness: float
    fit_residual: float
    residual_px: float | None = None
    centre_method: str = "fit"


class RejectedBlob(BaseModel):
    model_config = ConfigDict(frozen=True)

    x: float
    y: float
    reason: str


class MatchSummary(BaseModel):
    model_config = ConfigDict(frozen=True)

    matched: int
    missing: list[str]
    rms_px: float


class DetectOutput(BaseModel):
    """The ``carmcheck detect --json`` document (docs/cli.md)."""

    model_config = ConfigDict(frozen=True)

    image: str
    sha256: str
    shape: tuple[int, int]
    polarity: Literal["dark", "bright"]
    view: Literal["AP", "LAT"] | None
    view_source: Literal["option", "tags", "match"] | None
    field: dict
    diameter_px_range: tuple[float, float]
    f_guess_px: float
    bbs: list[DetectedBB]
    rejected: list[RejectedBlob]
    response: dict | None = None
    match: MatchSummary | None
    notes: list[str]
