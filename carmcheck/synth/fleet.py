"""The sample fleet: five GE OEC 9900 Elite 9" C-arms, four AP/LAT pairs each, all from seeds.

Everything here is pure: :func:`fleet_spec` builds the specification (serials, each unit's true
intrinsics, placements, dates, seeds) and :func:`render_fleet` yields the rendered images with the
acquisition tags a real unit would write. ``carmcheck.synth.export.write_fleet`` puts them on disk, and
``carmcheck render --fleet DIR`` regenerates the committed ``sample_data/fleet`` bit for bit.

The geometry (see docs/phantom.md): SID ~= 1008 mm (f ~= 4800 px at 0.21 mm/px), source to
isocentre 650 mm (magnification ~1.55 at the isocentre), 1024 x 1024 images, circular II field of
radius 490 px. Also here: :func:`design_default_phantom`, the procedure that produced the bundled
default phantom, and :func:`projected_gaps_px`, the check that its BBs project apart.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from carmcheck.geometry.projection import intrinsics, project, rotation_x, rotation_y, rotation_z
from carmcheck.match.phantom import BB, Body, Phantom

__all__ = [
    "SERIALS",
    "MANUFACTURER",
    "MODEL",
    "SOURCE_ISO_MM",
    "PIXEL_SPACING_MM",
    "IMAGE_SHAPE",
    "FIELD_RADIUS_PX",
    "NOMINAL_F_PX",
    "NOMINAL_SID_MM",
    "View",
    "ViewIntrinsics",
    "Placement",
    "PairSpec",
    "UnitSpec",
    "FleetSpec",
    "FleetImage",
    "view_rotation",
    "view_pose",
    "fleet_spec",
    "render_fleet",
    "render_pair",
    "projected_gaps_px",
    "design_default_phantom",
]

View = Literal["AP", "LAT"]

SERIALS = ("E0284", "E1272", "E1938", "E1090", "E2706")
MANUFACTURER = "GE OEC Medical Systems"
MODEL = "OEC 9900 Elite"
SOURCE_ISO_MM = 650.0
PIXEL_SPACING_MM = 0.21
IMAGE_SHAPE = (1024, 1024)
FIELD_RADIUS_PX = 490.0
NOMINAL_F_PX = {"AP": 4800.0, "LAT": 4850.0}
NOMINAL_SID_MM = 1000.0  # what the unit writes in DistanceSourceToDetector (not its truth)
FLEET_SEED = 9900  # base of every unit's seed
PAIRS_PER_UNIT = 4


class ViewIntrinsics(BaseModel):
    """True intrinsics of one view of one unit."""

    model_config = ConfigDict(frozen=True)

    f_px: float
    cx_px: float
    cy_px: float

    def K(self) -> np.ndarray:
        """(3, 3) ndarray."""
        return intrinsics(self.f_px, self.cx_px, self.cy_px)


class Placement(BaseModel):
    """Where the phantom sits relative to the isocentre frame: ``X_iso = R @ X_phantom + shift``."""

    model_config = ConfigDict(frozen=True)

    shift_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: rotations about the isocentre x, y, z axes, applied in that order (x first)
    tilt_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def rotation(self) -> np.ndarray:
        """(3, 3) ndarray ``R_z @ R_y @ R_x``."""
        ax, ay, az = np.deg2rad(self.tilt_deg)
        return rotation_z(az) @ rotation_y(ay) @ rotation_x(ax)


class PairSpec(BaseModel):
    """One AP/LAT acquisition pair."""

    model_config = ConfigDict(frozen=True)

    index: int  # 1..4
    acquired_at: datetime  # AP; the LAT follows 40-90 s later
    lat_delay_s: int
    placement: Placement
    dose: float
    distractors: int
    seed_ap: int
    seed_lat: int


class UnitSpec(BaseModel):
    """One C-arm of the fleet with its truth."""

    model_config = ConfigDict(frozen=True)

    serial: str
    manufacturer: str = MANUFACTURER
    model: str = MODEL
    seed: int
    source_iso_mm: float
    photometric: Literal["MONOCHROME2", "MONOCHROME1"]
    AP: ViewIntrinsics
    LAT: ViewIntrinsics
    field_centre_px: tuple[float, float]
    field_radius_px: float
    pairs: list[PairSpec]

    def intrinsics(self, view: View) -> ViewIntrinsics:
        return self.AP if view == "AP" else self.LAT


class FleetSpec(BaseModel):
    """The whole sample fleet (this is what ``fleet.json`` holds)."""

    model_config = ConfigDict(frozen=True)

    description: str
    phantom_name: str
    phantom_sha256: str
    pixel_spacing_mm: float
    shape: tuple[int, int]
    units: list[UnitSpec]

    def unit(self, serial: str) -> UnitSpec:
        for u in self.units:
            if u.serial == serial:
                return u
        raise KeyError(serial)


def view_rotation(view: View) -> np.ndarray:
    """``R_AP = I``, ``R_LAT = R_y(-90 deg)`` (docs/conventions.md)."""
    if view == "AP":
        return np.eye(3)
    if view == "LAT":
        return np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    raise ValueError(f"view must be 'AP' or 'LAT', not {view!r}")


def view_pose(
    view: View, *, source_iso_mm: float = SOURCE_ISO_MM, placement: Placement | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``T_cam_phantom`` of a view of a phantom placed at ``placement``.

    Returns
    -------
    R : (3, 3) ndarray
    t : (3,) ndarray, millimetres
    """
    Rv = view_rotation(view)
    pl = placement or Placement()
    R = Rv @ pl.rotation()
    t = Rv @ np.asarray(pl.shift_mm, float) + np.array([0.0, 0.0, float(source_iso_mm)])
    return R, t


def _unit_seed(serial: str) -> int:
    return FLEET_SEED * 100000 + int(serial[1:])


def _sub_seed(*parts: object) -> int:
    """A stable 63-bit seed from labels (independent of Python's hash randomisation)."""
    h = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


def fleet_spec(phantom: Phantom) -> FleetSpec:
    """The sample fleet's specification, entirely determined by the per-unit seeds.

    Per unit (seed ``9900 * 100000 + serial number``): a true AP focal length around 4800 px
    (sd 25 px) and a LAT one 50 px longer (sd 12 px), principal points around the image centre (sd 12 px, the LAT one
    further offset by the C's sag), a field centre a few px off; four pairs over five to eight
    weeks, each placement shifted up to ~8 mm and tilted up to ~4 deg; one pair per unit is placed
    off-centre enough that a few BBs fall outside the II field.
    """
    H, W = IMAGE_SHAPE
    c0 = ((W - 1) / 2, (H - 1) / 2)
    units = []
    start = datetime(2025, 3, 3, 8, 0, 0)
    for k, serial in enumerate(SERIALS):
        seed = _unit_seed(serial)
        rng = np.random.default_rng(seed)
        f_ap = NOMINAL_F_PX["AP"] + rng.normal(0.0, 25.0)
        # the LAT source sits a little further out (non-isocentric C): f_LAT - f_AP ~ 50 px
        f_lat = f_ap + (NOMINAL_F_PX["LAT"] - NOMINAL_F_PX["AP"]) + rng.normal(0.0, 12.0)
        pp_ap = np.asarray(c0) + rng.normal(0.0, 12.0, 2)
        sag = rng.normal([0.0, 8.0], [4.0, 4.0])  # the LAT principal point sags along the rows
        pp_lat = np.asarray(c0) + rng.normal(0.0, 12.0, 2) + sag
        field_c = np.asarray(c0) + rng.normal(0.0, 2.0, 2)
        day = start + timedelta(days=int(k * 3 + rng.integers(0, 3)))
        pairs = []
        off_pair = int(rng.integers(2, PAIRS_PER_UNIT + 1))
        for j in range(1, PAIRS_PER_UNIT + 1):
            if j > 1:
                day = day + timedelta(days=int(rng.integers(8, 17)))
            at = day.replace(hour=int(rng.integers(7, 17)), minute=int(rng.integers(0, 60)),
                             second=int(rng.integers(0, 60)))
            shift = rng.uniform(-8.0, 8.0, 3)
            if j == off_pair:  # pushed toward one side of the field: a few BBs leave it
                side = rng.choice([-1.0, 1.0])
                shift[int(rng.integers(0, 2))] = side * rng.uniform(17.0, 19.0)
            tilt = rng.uniform(-4.0, 4.0, 3) if j > 1 else rng.uniform(-1.0, 1.0, 3)
            pairs.append(
                PairSpec(
                    index=j,
                    acquired_at=at,
                    lat_delay_s=int(rng.integers(40, 91)),
                    placement=Placement(
                        shift_mm=tuple(round(float(v), 2) for v in shift),
                        tilt_deg=tuple(round(float(v), 2) for v in tilt),
                    ),
                    dose=float(round(rng.uniform(2000.0, 5000.0))),
                    distractors=int(rng.choice([0, 0, 1, 2])),
                    seed_ap=_sub_seed(serial, j, "AP", seed),
                    seed_lat=_sub_seed(serial, j, "LAT", seed),
                )
            )
        units.append(
            UnitSpec(
                serial=serial,
                seed=seed,
                source_iso_mm=SOURCE_ISO_MM,
                photometric="MONOCHROME1" if serial == "E1090" else "MONOCHROME2",
                AP=ViewIntrinsics(f_px=round(float(f_ap), 2), cx_px=round(float(pp_ap[0]), 2),
                                  cy_px=round(float(pp_ap[1]), 2)),
                LAT=ViewIntrinsics(f_px=round(float(f_lat), 2), cx_px=round(float(pp_lat[0]), 2),
                                   cy_px=round(float(pp_lat[1]), 2)),
                field_centre_px=(round(float(field_c[0]), 2), round(float(field_c[1]), 2)),
                field_radius_px=FIELD_RADIUS_PX,
                pairs=pairs,
            )
        )
    return FleetSpec(
        description=(
            "Synthetic sample fleet: five GE OEC 9900 Elite 9-inch C-arms, four AP/LAT pairs "
            "each, rendered by carmcheck.synth.render from per-unit seeds (the intrinsics here are "
            "the truth)"
        ),
        phantom_name=phantom.name,
        phantom_sha256=phantom.sha256(),
        pixel_spacing_mm=PIXEL_SPACING_MM,
        shape=IMAGE_SHAPE,
        units=units,
    )


@dataclass(frozen=True)
class FleetImage:
    """One rendered image of the fleet with what a C-arm would write about it."""

    serial: str
    pair: int
    view: View
    acquired_at: datetime
    filename_stem: str  # "<date>_<pair>_<view>", e.g. "20250303_1_AP"
    rendered: object  # carmcheck.synth.render.Rendered
    unit: UnitSpec


def render_pair(phantom: Phantom, unit: UnitSpec, pair: PairSpec) -> dict[str, object]:
    """Render the AP and LAT images of one pair; returns ``{"AP": Rendered, "LAT": Rendered}``."""
    from carmcheck.synth.render import RenderSettings, render

    out = {}
    for view in ("AP", "LAT"):
        R, t = view_pose(view, source_iso_mm=unit.source_iso_mm, placement=pair.placement)
        seed = pair.seed_ap if view == "AP" else pair.seed_lat
        settings = RenderSettings(
            dose=pair.dose,
            pixel_spacing_mm=PIXEL_SPACING_MM,
            field_radius_px=unit.field_radius_px,
            field_centre_px=unit.field_centre_px,
            distractors=pair.distractors,
            polarity="dark",
        )
        r = render(phantom, unit.intrinsics(view).K(), R, t, shape=IMAGE_SHAPE,
                   settings=settings, rng=np.random.default_rng(seed))
        truth = r.truth.model_copy(update={"view": view, "serial": unit.serial, "seed": seed})
        out[view] = type(r)(image=r.image, truth=truth)
    return out


def render_fleet(phantom: Phantom, spec: FleetSpec | None = None) -> Iterator[FleetImage]:
    """Yield every image of the fleet, unit by unit, pair by pair, AP before LAT."""
    spec = spec or fleet_spec(phantom)
    for unit in spec.units:
        for pair in unit.pairs:
            imgs = render_pair(phantom, unit, pair)
            for view in ("AP", "LAT"):
                at = pair.acquired_at + (timedelta(seconds=pair.lat_delay_s) if view == "LAT" else timedelta())
                yield FleetImage(
                    serial=unit.serial,
                    pair=pair.index,
                    view=view,
                    acquired_at=at,
                    filename_stem=f"{pair.acquired_at:%Y%m%d}_{pair.index}_{view}",
                    rendered=imgs[view],
                    unit=unit,
                )


# --- the phantom's design -----------------------------------------------------------------------


def projected_gaps_px(
    phantom: Phantom, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """Edge-to-edge gap between every pair of projected BB shadows, over the larger diameter.

    Returns
    -------
    gaps : (N, N) ndarray
        ``(centre distance - r_i - r_j) / max(d_i, d_j)`` in the image (inf on the diagonal);
        < 0 means the shadows overlap.
    """
    X = phantom.xyz_mm
    p = project(K, R, t, X)
    z = (X @ np.asarray(R, float).T + np.reshape(t, (1, 3)))[:, 2]
    d = float(K[0, 0]) * phantom.diameters_mm / z
    dist = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    gaps = (dist - (d[:, None] + d[None, :]) / 2) / np.maximum(d[:, None], d[None, :])
    np.fill_diagonal(gaps, np.inf)
    return gaps


def design_default_phantom(
    *,
    seed: int = 0,
    n_large: int = 12,
    n_small: int = 24,
    large_mm: float = 4.0,
    small_mm: float = 2.0,
    half_extent_mm: float = 42.0,
    gap_diameters: float = 2.5,
    max_radius_px: float = 360.0,
    grid_mm: float = 0.5,
) -> Phantom:
    """The procedure that made ``carmcheck/data/phantoms/default.json`` (docs/phantom.md).

    Random sequential placement: BB centres are drawn uniformly in a cube of half-size
    ``half_extent_mm`` on a ``grid_mm`` grid (drillable positions), large BBs first, and a
    candidate is kept only if, in both the nominal AP and LAT views (f 4800 / 4850 px, source to
    isocentre 650 mm), its shadow lies within ``max_radius_px`` of the image centre and its
    edge-to-edge gap to every earlier shadow is at least ``gap_diameters`` times the larger
    projected diameter.
    """
    rng = np.random.default_rng(seed)
    H, W = IMAGE_SHAPE
    c0 = np.array([(W - 1) / 2, (H - 1) / 2])
    views = []
    for view in ("AP", "LAT"):
        R, t = view_pose(view)
        views.append((intrinsics(NOMINAL_F_PX[view], *c0), R, t))
    sizes = [large_mm] * n_large + [small_mm] * n_small
    X = np.zeros((0, 3))
    D = np.zeros(0)
    for size in sizes:
        for _ in range(200000):
            c = np.round(rng.uniform(-half_extent_mm, half_extent_mm, 3) / grid_mm) * grid_mm
            Xa = np.vstack([X, c])
            ok = True
            for K, R, t in views:
                p = project(K, R, t, Xa)
                z = (Xa @ R.T + t)[:, 2]
                dp = K[0, 0] * np.append(D, size) / z
                if np.hypot(*(p[-1] - c0)) + dp[-1] / 2 > max_radius_px:
                    ok = False
                    break
                if len(X):
                    dist = np.hypot(*(p[:-1] - p[-1]).T)
                    need = (dp[:-1] + dp[-1]) / 2 + gap_diameters * np.maximum(dp[:-1], dp[-1])
                    if np.any(dist < need):
                        ok = False
                        break
            if ok:
                break
        else:
            raise RuntimeError("could not place every BB; relax the gap or enlarge the volume")
        X = np.vstack([X, c])
        D = np.append(D, size)
    # ids: L01.. for the large, S01.. for the small, numbered by position (top to bottom in AP)
    order_l = sorted(range(n_large), key=lambda i: (X[i, 1], X[i, 0]))
    order_s = sorted(range(n_large, n_large + n_small), key=lambda i: (X[i, 1], X[i, 0]))
    bbs = [
        BB(id=f"L{k + 1:02d}", xyz_mm=tuple(float(v) for v in X[i]), diameter_mm=float(D[i]))
        for k, i in enumerate(order_l)
    ] + [
        BB(id=f"S{k + 1:02d}", xyz_mm=tuple(float(v) for v in X[i]), diameter_mm=float(D[i]))
        for k, i in enumerate(order_s)
    ]
    return Phantom(
        name="carmcheck-default",
        description=(
            f"{n_large} x {large_mm:g} mm and {n_small} x {small_mm:g} mm steel BBs at irregular "
            f"3D positions in a 110 mm acrylic cube; shadows at least {gap_diameters:g} larger "
            "diameters apart in AP and LAT at 650 mm source to isocentre (docs/phantom.md)"
        ),
        bbs=bbs,
        body=Body(shape="box", size_mm=(110.0, 110.0, 110.0), center_mm=(0.0, 0.0, 0.0),
                  material="acrylic"),
    )
