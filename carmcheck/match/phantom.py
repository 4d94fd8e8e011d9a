"""The phantom model: radiopaque BBs at known positions, and an optional radiolucent body.

A phantom file (JSON or YAML) looks like::

    name: carmcheck-default
    description: ...
    bbs:
      - {id: B01, xyz_mm: [0.0, 0.0, 0.0], diameter_mm: 2.0}
      ...
    body: {shape: box, size_mm: [120, 120, 120], center_mm: [0, 0, 0], material: acrylic}
    views: {AP: {beam: [0, 0, 1]}, LAT: {beam: [1, 0, 0]}}     # optional

Coordinates are the phantom frame in millimetres, in any orientation; the body is used only for
rendering; ``views`` declares the nominal beam directions (source to detector, phantom frame)
against which the matcher checks an image's view label.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from functools import cache, cached_property
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from carmcheck.errors import InputError
from carmcheck.geometry.pnp import MIN_POINTS

__all__ = [
    "BB",
    "Body",
    "ViewBeam",
    "Phantom",
    "PhantomWarning",
    "CoplanarPhantomWarning",
    "MIN_BBS",
    "load_phantom",
    "parse_phantom",
    "default_phantom",
    "default_phantom_path",
]

MIN_BBS = MIN_POINTS  # PnP and DLT need at least six points in general position
MAX_COORD_MM = 10_000.0  # a phantom is not ten metres across: larger values are typos
MAX_DIAMETER_MM = 100.0
#: declared AP and LAT beams closer than this cannot tell the two views apart
MIN_VIEW_SEPARATION_DEG = 45.0


class PhantomWarning(UserWarning):
    """A phantom file that loads but limits what can be done with it (the CLI prints one line)."""


class CoplanarPhantomWarning(PhantomWarning):
    """All BBs lie in one plane: one image of such a phantom cannot give the intrinsics."""


class BB(BaseModel):
    """One radiopaque bead (steel ball)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str = Field(min_length=1)
    xyz_mm: tuple[float, float, float]
    diameter_mm: float
    material: Literal["steel", "tungsten", "lead"] = "steel"

    @field_validator("xyz_mm")
    @classmethod
    def _finite(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) for c in v):
            raise ValueError("coordinates must be finite numbers")
        if not all(abs(c) <= MAX_COORD_MM for c in v):
            raise ValueError(f"coordinates must be within +-{MAX_COORD_MM:g} mm")
        return v

    @field_validator("diameter_mm")
    @classmethod
    def _positive(cls, v: float) -> float:
        if not (math.isfinite(v) and v > 0):
            raise ValueError("must be a positive number of millimetres")
        if v > MAX_DIAMETER_MM:
            raise ValueError(f"must be at most {MAX_DIAMETER_MM:g} mm")
        return v


class Body(BaseModel):
    """The radiolucent housing that holds the BBs (rendering only)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    shape: Literal["box", "cylinder"] = "box"
    #: box: full extents along x, y, z; cylinder: [diameter, diameter, height] with axis along z
    size_mm: tuple[float, float, float]
    center_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: Literal["acrylic", "polycarbonate", "foam"] = "acrylic"

    @field_validator("size_mm")
    @classmethod
    def _positive_size(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) and 0 < c <= MAX_COORD_MM for c in v):
            raise ValueError("sizes must be positive finite millimetres")
        return v

    @field_validator("center_mm")
    @classmethod
    def _finite_centre(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) and abs(c) <= MAX_COORD_MM for c in v):
            raise ValueError(f"coordinates must be finite and within +-{MAX_COORD_MM:g} mm")
        return v


class ViewBeam(BaseModel):
    """A nominal view of the phantom: the beam direction, source to detector, phantom frame."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    beam: tuple[float, float, float]

    @field_validator("beam")
    @classmethod
    def _direction(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) for c in v) or math.hypot(*v) < 1e-9:
            raise ValueError("must be a finite, non-zero direction [x, y, z]")
        return v


class Phantom(BaseModel):
    """A calibration phantom: at least six BBs with unique ids, none overlapping another."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(min_length=1)
    description: str = ""
    bbs: list[BB]
    body: Body | None = None
    #: nominal beams of the AP and LAT views (both or none); without them the matcher cannot
    #: tell an AP image from a LAT one and takes the view from the image's tags or --view
    views: dict[Literal["AP", "LAT"], ViewBeam] | None = None

    @model_validator(mode="after")
    def _check(self) -> Phantom:
        seen: set[str] = set()
        for bb in self.bbs:
            if bb.id in seen:
                raise ValueError(f"duplicate BB id {bb.id!r}")
            seen.add(bb.id)
        if len(self.bbs) < MIN_BBS:
            raise ValueError(f"has {len(self.bbs)} BBs; at least {MIN_BBS} are needed")
        problem = _overlap(self.bbs)
        if problem is not None:
            raise ValueError(problem)
        if self.views is not None:
            problem = _views_problem(self.views)
            if problem is not None:
                raise ValueError(problem)
        return self

    def __eq__(self, other: object) -> bool:
        # the cached arrays live in __dict__, where pydantic's own __eq__ would compare them
        if not isinstance(other, Phantom):
            return NotImplemented
        return (self.name, self.description, self.bbs, self.body, self.views) == (
            other.name, other.description, other.bbs, other.body, other.views
        )

    __hash__ = None  # type: ignore[assignment]  # bbs is a list: phantoms are not hashable

    @cached_property
    def xyz_mm(self) -> np.ndarray:
        """BB centres, (N, 3) ndarray, millimetres (read-only)."""
        a = np.array([bb.xyz_mm for bb in self.bbs], dtype=float)
        a.setflags(write=False)
        return a

    @cached_property
    def diameters_mm(self) -> np.ndarray:
        """BB diameters, (N,) ndarray, millimetres (read-only)."""
        a = np.array([bb.diameter_mm for bb in self.bbs], dtype=float)
        a.setflags(write=False)
        return a

    @property
    def ids(self) -> list[str]:
        """BB ids in file order."""
        return [bb.id for bb in self.bbs]

    def index(self, bb_id: str) -> int:
        """Row of ``bb_id`` in :attr:`xyz_mm`."""
        return self.ids.index(bb_id)

    def is_coplanar(self, *, tol_mm: float = 1e-6) -> bool:
        """True when every BB lies within ``tol_mm`` of one plane."""
        X = self.xyz_mm - self.xyz_mm.mean(axis=0)
        return bool(np.linalg.svd(X, compute_uv=False)[-1] / math.sqrt(len(X)) <= tol_mm)

    def beam(self, view: str) -> np.ndarray | None:
        """Unit nominal beam of ``view`` (phantom frame), or None when the file declares none."""
        if self.views is None or view not in self.views:
            return None
        b = np.asarray(self.views[view].beam, dtype=float)  # type: ignore[index]
        return b / np.linalg.norm(b)

    def sha256(self) -> str:
        """Hash of the canonical JSON of the model (identifies the geometry in the registry).

        ``views`` is left out: it labels views of the same BBs, it does not change the geometry,
        so declaring the beams in a file keeps the calibrations made with it valid.
        """
        data = self.model_dump(mode="json", exclude={"views"})
        canon = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()


def _overlap(bbs: list[BB]) -> str | None:
    """The first pair of BBs whose spheres overlap (centres closer than their radii), named."""
    X = np.array([bb.xyz_mm for bb in bbs], dtype=float)
    r = np.array([bb.diameter_mm for bb in bbs], dtype=float) / 2
    D = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(axis=2))
    lim = r[:, None] + r[None, :]
    bad = np.argwhere(np.triu(D < lim, k=1))
    if bad.size == 0:
        return None
    i, j = (int(v) for v in bad[np.lexsort((bad[:, 0], bad[:, 1]))[0]])
    return (
        f"BB #{j + 1} (id {bbs[j].id!r}), field 'xyz_mm': {D[i, j]:.2f} mm from BB #{i + 1} "
        f"(id {bbs[i].id!r}), closer than their radii ({lim[i, j]:.2f} mm together): the balls would overlap"
    )


def _views_problem(views: dict) -> str | None:
    if set(views) != {"AP", "LAT"}:
        return f"field 'views': declares {', '.join(sorted(views)) or 'nothing'}; declare the beams of both AP and LAT"
    a, b = (np.asarray(views[v].beam, float) for v in ("AP", "LAT"))
    cos = abs(float(a @ b)) / (np.linalg.norm(a) * np.linalg.norm(b))
    angle = math.degrees(math.acos(min(1.0, cos)))
    if angle < MIN_VIEW_SEPARATION_DEG:
        return (
            f"field 'views': the AP and LAT beams are {angle:.0f} degrees apart; at least "
            f"{MIN_VIEW_SEPARATION_DEG:.0f} are needed to tell the views apart"
        )
    return None


def _describe(err: ValidationError, data: object) -> str:
    """One line naming the BB and the field of the first validation error."""
    e = err.errors()[0]
    loc = list(e["loc"])
    msg = e["msg"].removeprefix("Value error, ")
    if len(loc) >= 2 and loc[0] == "bbs" and isinstance(loc[1], int):
        idx = loc[1]
        bb_id = None
        if isinstance(data, dict) and isinstance(data.get("bbs"), list) and idx < len(data["bbs"]):
            item = data["bbs"][idx]
            if isinstance(item, dict):
                bb_id = item.get("id")
        where = f"BB #{idx + 1}" + (f" (id {bb_id!r})" if bb_id is not None else "")
        field = ".".join(str(p) for p in loc[2:]) or "entry"
        return f"{where}, field {field!r}: {msg}"
    if loc:
        return f"field {'.'.join(str(p) for p in loc)!r}: {msg}"
    return msg


def _precheck(data: dict) -> str | None:
    """Duplicate ids and too few BBs, named by BB and field (the model's own check has no location)."""
    bbs = data.get("bbs")
    if not isinstance(bbs, list):
        return None  # the model reports a missing or mistyped 'bbs'
    first: dict[str, int] = {}
    for k, item in enumerate(bbs):
        if not isinstance(item, dict):
            continue
        bb_id = item.get("id")
        if not isinstance(bb_id, str):
            continue
        if bb_id in first:
            return (
                f"BB #{k + 1} (id {bb_id!r}), field 'id': duplicate of the id of BB #{first[bb_id] + 1}"
            )
        first[bb_id] = k
    if len(bbs) < MIN_BBS:
        return f"field 'bbs': has {len(bbs)} BBs; at least {MIN_BBS} are needed"
    return None


def parse_phantom(text: str, *, fmt: Literal["json", "yaml"], source: str = "<phantom>") -> Phantom:
    """Parse phantom text; errors are :class:`InputError` naming ``source``, the BB and the field.

    Warns :class:`CoplanarPhantomWarning` when all BBs are coplanar.
    """
    try:
        if fmt == "json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # json/yaml raise many types
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(
            f"phantom file {source} is not valid {fmt.upper()}: {first}",
            hint="fix the file or pass another with --phantom",
        ) from exc
    if not isinstance(data, dict):
        raise InputError(
            f"phantom file {source} must hold a mapping with 'name' and 'bbs'",
            hint="see docs/phantom.md for the format",
        )
    problem = _precheck(data)
    if problem is not None:
        raise InputError(f"phantom file {source}: {problem}", hint="fix the file (docs/phantom.md)")
    try:
        ph = Phantom.model_validate(data)
    except ValidationError as exc:
        raise InputError(
            f"phantom file {source}: {_describe(exc, data)}", hint="fix the file (docs/phantom.md)"
        ) from exc
    if ph.is_coplanar():
        warnings.warn(
            f"phantom {ph.name!r}: all BBs are coplanar; calibration needs depth, which one image "
            "of a plane cannot give: calibrate needs several images per view at different tilts",
            CoplanarPhantomWarning,
            stacklevel=2,
        )
    return ph


def load_phantom(path: str | Path) -> Phantom:
    """Load a phantom from a ``.json``, ``.yaml`` or ``.yml`` file.

    Raises
    ------
    InputError
        The file is missing, unreadable, not JSON/YAML, or not a valid phantom.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(
            f"cannot read phantom file {p}: {exc.strerror or exc}", hint="check the path"
        ) from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(
            f"phantom file {p} is not UTF-8 text", hint="pass a JSON or YAML phantom file"
        ) from exc
    fmt: Literal["json", "yaml"] = "yaml" if p.suffix.lower() in {".yaml", ".yml"} else "json"
    return parse_phantom(text, fmt=fmt, source=str(p))


def default_phantom_path() -> Path:
    """Path of the bundled default phantom (package data)."""
    return Path(str(resources.files("carmcheck") / "data" / "phantoms" / "default.json"))


@cache
def default_phantom() -> Phantom:
    """The bundled default phantom (see docs/phantom.md); read once per process (it is frozen)."""
    return load_phantom(default_phantom_path())
