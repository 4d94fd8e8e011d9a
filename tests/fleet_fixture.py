"""A tiny sample-fleet registry for the issue-6 CLI tests, built from ground truth in seconds.

The images are not rendered: each "image" file holds the exact pinhole projections of the
default phantom's BBs for a fleet unit's true intrinsics and a placement, plus seeded Gaussian
detection noise, and :func:`fake_ingest` (monkeypatched over ``carmcheck.qa.ingest.ingest_image``)
turns it into the :class:`~carmcheck.qa.ingest.Acquisition` the real loader/detector/matcher would
give. Everything after ingestion -- calibrate, perturb, check, report and the registry -- is the
real code. The rendered end-to-end path is exercised by ``carmcheck demo`` (tests/test_demo.py).

The registry is built once per test session (module-level cache) and copied for each test that
writes to it.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

from carmcheck.geometry import projection as geometry

NOISE_PX = 0.05
_CACHE: dict[str, Path] = {}


def write_fake_image(path: Path, *, serial: str | None, view_tag: str | None, K: np.ndarray,
                     R: np.ndarray, t: np.ndarray, acquired_at: dt.datetime, seed: int,
                     phantom=None, drop: tuple[str, ...] = ()) -> Path:
    """Write one fake image: the projections of every BB (minus ``drop``) with noise."""
    from carmcheck.match.phantom import default_phantom

    ph = phantom or default_phantom()
    rng = np.random.default_rng(seed)
    ids = [i for i in ph.ids if i not in set(drop)]
    x = geometry.project(K, R, t, ph.xyz_mm[[ph.index(i) for i in ids]])
    x = x + rng.normal(0.0, NOISE_PX, size=x.shape)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({
        "fake_image": True, "serial": serial, "view": view_tag,
        "acquired_at": acquired_at.isoformat(), "ids": ids, "points": x.tolist(),
        "PatientName": "DOE^JANE",  # must never reach any output
    }))
    return path


def fake_ingest(path, *, phantom, view=None, pixel_spacing_mm=None, **_kw):
    """:func:`carmcheck.qa.ingest.ingest_image` for the files of :func:`write_fake_image`."""
    from carmcheck.errors import InputError
    from carmcheck.image.load import ImageMeta
    from carmcheck.qa.ingest import Acquisition, MatchedBB

    p = Path(path)
    raw = p.read_bytes()
    try:
        d = json.loads(raw)
        assert d.get("fake_image")
    except Exception as exc:
        raise InputError(f"{p} is not a readable image (unknown format)",
                         hint="give DICOM, PNG, TIFF or BMP files") from exc
    sha = hashlib.sha256(raw).hexdigest()
    meta = ImageMeta(
        path=str(p), sha256=sha, format="dicom", shape=(1024, 1024), bits=12,
        photometric="MONOCHROME2", modality="RF", serial=d["serial"],
        manufacturer="GE OEC Medical Systems", model="OEC 9900 Elite", pixel_spacing_mm=0.21,
        sid_mm=1000.0, view=d["view"], primary_angle_deg={"AP": 0.0, "LAT": 90.0}.get(d["view"]),
        acquired_at=dt.datetime.fromisoformat(d["acquired_at"]),
    )
    matched = [MatchedBB(id=i, x_px=float(x), y_px=float(y), diameter_px=20.0, residual_px=0.05)
               for i, (x, y) in zip(d["ids"], d["points"])]
    the_view = view or d["view"]
    return Acquisition(
        path=str(p), sha256=sha, meta=meta, view=the_view,
        view_source="option" if view else ("tags" if d["view"] else None),
        pixel_spacing_mm=pixel_spacing_mm or 0.21,
        spacing_source="option" if pixel_spacing_mm else "tags", f_guess_px=4762.0,
        diameter_px_range=(10.0, 40.0), polarity="dark", n_detected=len(matched), n_rejected=0,
        rejected_reasons={}, ok=True, matched=matched,
        missing=[i for i in phantom.ids if i not in set(d["ids"])], match_rms_px=0.05,
        unmatched_detections=[],
    )


def unit_spec(serial: str):
    from carmcheck.synth.fleet import fleet_spec
    from carmcheck.match.phantom import default_phantom

    return fleet_spec(default_phantom()).unit(serial)


def write_pair(folder: Path, serial: str, *, when: dt.datetime, seed: int,
               focal_offset_px: dict[str, float] | None = None, placement=None,
               tags: bool = True) -> tuple[Path, Path]:
    """A fake AP/LAT pair of a fleet unit; ``focal_offset_px`` moves the true focal length."""
    from carmcheck.synth.fleet import view_pose

    unit = unit_spec(serial)
    out = []
    for k, view in enumerate(("AP", "LAT")):
        vi = unit.intrinsics(view)
        f = vi.f_px + (focal_offset_px or {}).get(view, 0.0)
        R, t = view_pose(view, source_iso_mm=unit.source_iso_mm, placement=placement)
        out.append(write_fake_image(
            folder / f"{when:%Y%m%d_%H%M}_{view}.dcm", serial=serial if tags else None,
            view_tag=view if tags else None, K=geometry.intrinsics(f, vi.cx_px, vi.cy_px), R=R,
            t=t, acquired_at=when + dt.timedelta(seconds=60 * k), seed=seed + k,
        ))
    return out[0], out[1]


def build_registry(root: Path, serials=("E0284", "E1272"), *, monkeypatch=None) -> Path:
    """Calibrate (real ``carmcheck calibrate``) each serial from its four fleet pairs."""
    from typer.testing import CliRunner

    import carmcheck.qa.ingest
    from carmcheck.cli import app

    db = root / "registry.sqlite"
    old = carmcheck.qa.ingest.ingest_image
    carmcheck.qa.ingest.ingest_image = fake_ingest
    try:
        for serial in serials:
            unit = unit_spec(serial)
            files = []
            for pair in unit.pairs:
                files += write_pair(root / "calib" / serial, serial, when=pair.acquired_at,
                                    seed=pair.seed_ap % 100000, placement=pair.placement)
            res = CliRunner().invoke(app, ["calibrate", "--db", str(db), *map(str, files)])
            assert res.exit_code == 0, res.output
    finally:
        carmcheck.qa.ingest.ingest_image = old
    return db


def cached_registry(tmp_path_factory, key: str = "base", serials=("E0284", "E1272")) -> Path:
    """A calibrated registry built once per session; returns the folder holding it."""
    if key not in _CACHE:
        root = tmp_path_factory.mktemp(f"fleet-{key}")
        build_registry(root, serials)
        _CACHE[key] = root
    return _CACHE[key]


def copy_registry(src_root: Path, dst: Path) -> Path:
    """Copy the registry file (and nothing it points to) for a test that writes to it."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("registry.sqlite", "registry.sqlite-wal", "registry.sqlite-shm"):
        if (src_root / name).exists():
            shutil.copy2(src_root / name, dst / name)
    return dst / "registry.sqlite"


def cached_studied_registry(tmp_path_factory, *, trials: int = 30) -> Path:
    """The calibrated registry plus a ``perturb --focal 500`` study of every serial."""
    from typer.testing import CliRunner

    from carmcheck.cli import app

    key = f"studied-{trials}"
    if key not in _CACHE:
        base = cached_registry(tmp_path_factory)
        root = tmp_path_factory.mktemp("fleet-studied")
        db = copy_registry(base, root)
        for serial in ("E0284", "E1272"):
            res = CliRunner().invoke(app, ["perturb", "--db", str(db), "--serial", serial,
                                           "--focal", "500", "--trials", str(trials)])
            assert res.exit_code == 0, res.output
        _CACHE[key] = root
    return _CACHE[key]
