"""carmcheck calibrate: exit codes, messages, the JSON contract and the registry rows.

Images are not rendered here (tests/test_ingest.py does one real image): each "image" file holds
exact pinhole projections of the default phantom plus seeded noise, and a fake
``carmcheck.qa.ingest.ingest_image`` turns it into the Acquisition the loader/detector/matcher would
give. Everything after ingestion (calibration, serial/view rules, registry) is the real code.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from carmcheck.geometry import projection as geometry
from carmcheck.cli import app
from carmcheck.match.phantom import default_phantom

runner = CliRunner()
PH = default_phantom()
TRUE = {"AP": (4800.0, 515.0, 508.0), "LAT": (4850.0, 505.0, 520.0)}
WHEN = dt.datetime(2025, 3, 3, 9, 0, 0)


def _pose(view: str, k: int):
    rng = np.random.default_rng(100 + k)
    Rv = np.eye(3) if view == "AP" else geometry.rotation_y(-np.pi / 2)
    tilt = geometry.rodrigues(rng.normal(0.0, 0.04, 3))
    t = Rv @ rng.uniform(-6.0, 6.0, 3) + np.array([0.0, 0.0, 650.0])
    return Rv @ tilt, t


def write_image(folder: Path, name: str, *, view: str | None, k: int, serial: str | None = "E0284",
                view_tag: str | None = "same", spacing: float | None = 0.21, noise_px: float = 0.05,
                drop: int = 0, outlier: str | None = None, true_view: str | None = None) -> Path:
    """One fake image of ``true_view`` (default ``view``); ``view_tag`` = what the header says."""
    tv = true_view or view
    f, cx, cy = TRUE[tv]
    R, t = _pose(tv, k)
    ids = PH.ids[drop:]
    x = geometry.project(geometry.intrinsics(f, cx, cy), R, t, PH.xyz_mm[[PH.index(i) for i in ids]])
    x = x + np.random.default_rng(k + (0 if tv == "AP" else 50)).normal(0.0, noise_px, x.shape)
    if outlier is not None:
        x[ids.index(outlier)] += [5.0, 3.0]
    p = folder / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps({
        "fake": True, "serial": serial, "view": tv if view_tag == "same" else view_tag,
        "spacing": spacing, "ids": ids, "points": x.tolist(),
        "acquired_at": (WHEN + dt.timedelta(minutes=k)).isoformat(),
        "PatientName": "DOE^JANE", "PatientID": "12345",  # must never reach any output
    }))
    return p


def fake_ingest(path, *, phantom, view=None, pixel_spacing_mm=None, **_kw):
    from carmcheck.errors import InputError
    from carmcheck.image.load import ImageMeta
    from carmcheck.qa.ingest import Acquisition, MatchedBB

    raw = Path(path).read_bytes()
    try:
        d = json.loads(raw)
        assert d["fake"]
    except Exception as exc:
        raise InputError(f"{path} is not a readable image (unknown format)") from exc
    meta = ImageMeta(
        path=str(path), sha256=hashlib.sha256(raw).hexdigest(), format="dicom",
        shape=(1024, 1024), bits=12, photometric="MONOCHROME2", serial=d["serial"],
        pixel_spacing_mm=d["spacing"], sid_mm=1000.0, source_patient_mm=650.0, view=d["view"],
        acquired_at=dt.datetime.fromisoformat(d["acquired_at"]),
    )
    spacing = pixel_spacing_mm if pixel_spacing_mm is not None else d["spacing"]
    the_view = view or d["view"]
    matched = [MatchedBB(id=i, x_px=x, y_px=y, diameter_px=15.0) for i, (x, y) in zip(d["ids"], d["points"])]
    return Acquisition(
        path=str(path), sha256=meta.sha256, meta=meta, view=the_view,
        view_source="option" if view else ("tags" if d["view"] else None),
        pixel_spacing_mm=spacing,
        spacing_source="option" if pixel_spacing_mm is not None else ("tags" if d["spacing"] else None),
        f_guess_px=4762.0, diameter_px_range=(10.0, 40.0), polarity="dark",
        n_detected=len(matched), n_rejected=0, rejected_reasons={}, ok=True, matched=matched,
        missing=[i for i in phantom.ids if i not in d["ids"]], match_rms_px=0.05,
        unmatched_detections=[],
    )


@pytest.fixture(autouse=True)
def _fake_ingest(monkeypatch):
    import carmcheck.qa.ingest

    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", fake_ingest)


def fleet(folder: Path, n: int = 4, **kw) -> list[Path]:
    files = []
    for k in range(n):
        files.append(write_image(folder, f"{k}_AP.dcm", view="AP", k=k, **kw))
        files.append(write_image(folder, f"{k}_LAT.dcm", view="LAT", k=k, **kw))
    return files


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def rows(db: Path, table: str) -> list[dict]:
    con = sqlite3.connect(db)
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute(f"SELECT * FROM {table}")]
    finally:
        con.close()


# ---------------------------------------------------------------------------------------------


def test_json_contract_and_registry(tmp_path):
    db = tmp_path / "reg.sqlite"
    fleet(tmp_path / "img")
    res = invoke("calibrate", "--db", db, "--json", tmp_path / "img")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert set(doc) == {"serial", "phantom", "views"}
    assert doc["serial"] == "E0284" and doc["phantom"] == PH.name
    assert list(doc["views"]) == ["AP", "LAT"]
    for v, (f, cx, cy) in TRUE.items():
        d = doc["views"][v]
        assert set(d) == {"f_px", "cx_px", "cy_px", "f_mm", "std", "rms_px", "images", "dropped", "poses"}
        assert set(d["std"]) == {"f_px", "cx_px", "cy_px"}
        assert d["images"] == 4 and d["dropped"] == []
        assert abs(d["f_px"] - f) < 4 * d["std"]["f_px"] and d["std"]["f_px"] < 10
        assert abs(d["cx_px"] - cx) < 4 * d["std"]["cx_px"] and abs(d["cy_px"] - cy) < 4 * d["std"]["cy_px"]
        assert d["f_mm"] == pytest.approx(d["f_px"] * 0.21)
        assert 0.03 < d["rms_px"] < 0.08
        assert [p["source_to_phantom_mm"] for p in d["poses"]] == pytest.approx([650.0] * 4, abs=12)
    acq = rows(db, "acquisitions")
    cal = rows(db, "calibrations")
    assert len(acq) == 8 and {a["view"] for a in acq} == {"AP", "LAT"}
    assert len(cal) == 2 and {c["view"] for c in cal} == {"AP", "LAT"}
    assert all(c["no_baseline"] == 0 and c["phantom_name"] == PH.name for c in cal)
    assert {c["view"]: c["f_px"] for c in cal} == {v: doc["views"][v]["f_px"] for v in TRUE}
    links = rows(db, "calibration_acquisitions")
    assert len(links) == 8
    dump = json.dumps(acq) + json.dumps(cal) + res.stdout
    assert "DOE" not in dump and "12345" not in dump and "Patient" not in dump


def test_table_for_people_and_baseline(tmp_path):
    from carmcheck.store.registry import Registry

    db = tmp_path / "reg.sqlite"
    files = fleet(tmp_path / "img")
    res = invoke("calibrate", "--db", db, *files)
    assert res.exit_code == 0, res.output
    out = res.stdout
    assert "Calibration of E0284 with phantom carmcheck-default" in out
    assert "source-phantom (mm)" in out and "they are the new baseline of E0284" in out
    with Registry.open(db) as reg:
        first = reg.baseline("E0284", "AP").id
    # the same files again: no new acquisitions; --no-baseline keeps the old baseline
    res = invoke("calibrate", "--db", db, "--no-baseline", *files)
    assert res.exit_code == 0, res.output
    assert "--no-baseline: the baseline is unchanged" in res.stdout
    assert len(rows(db, "acquisitions")) == 8 and len(rows(db, "calibrations")) == 4
    with Registry.open(db) as reg:
        assert reg.baseline("E0284", "AP").id == first


def test_outlier_is_dropped_and_said(tmp_path):
    files = fleet(tmp_path / "img")
    bad = write_image(tmp_path / "img", "1_AP.dcm", view="AP", k=1, outlier=PH.ids[7])
    assert bad in files
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", "--json", *files)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["views"]["AP"]["dropped"] == [
        {"image": str(bad), "id": PH.ids[7], "residual_px": pytest.approx(5.2, abs=0.6)}
    ]
    res = invoke("calibrate", "--db", tmp_path / "r2.sqlite", *files)
    assert f"AP: dropped BB {PH.ids[7]} in {bad}: residual" in res.stdout


def test_views_from_options_and_serial_option(tmp_path):
    ap = [write_image(tmp_path, f"a{k}.png", view="AP", k=k, view_tag=None, serial=None) for k in range(2)]
    lat = [write_image(tmp_path, f"l{k}.png", view="LAT", k=k, view_tag=None, serial=None) for k in range(2)]
    args = ["calibrate", "--db", tmp_path / "r.sqlite", "--json"]
    res = invoke(*args, "--ap", ap[0], "--ap", ap[1], "--lat", lat[0], "--lat", lat[1])
    assert res.exit_code == 3
    assert res.stderr.strip() == "carmcheck: error: the files have no DeviceSerialNumber; pass --serial"
    res = invoke(*args, "--serial", "X1", "--ap", ap[0], "--ap", ap[1], "--lat", lat[0], "--lat", lat[1])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["serial"] == "X1" and doc["views"]["LAT"]["images"] == 2


def test_untagged_view_is_an_error(tmp_path):
    files = fleet(tmp_path / "img", n=2)
    odd = write_image(tmp_path, "odd.dcm", view="AP", k=7, view_tag=None)
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", *files, odd)
    assert res.exit_code == 3
    assert res.stderr.strip() == (
        f"carmcheck: error: cannot tell the view of {odd} (no usable PositionerPrimaryAngle); "
        "pass the file with --ap FILE or --lat FILE"
    )


def test_two_serials_are_refused_and_nothing_is_stored(tmp_path):
    db = tmp_path / "r.sqlite"
    files = fleet(tmp_path / "img")
    other = write_image(tmp_path, "other.dcm", view="AP", k=9, serial="E1272")
    res = invoke("calibrate", "--db", db, *files, other)
    assert res.exit_code == 3
    assert res.stderr.strip() == (
        "carmcheck: error: the files come from 2 serials (E0284, E1272); calibrate one C-arm per command"
    )
    assert not db.exists()
    res = invoke("calibrate", "--db", db, "--serial", "E1272", *files)
    assert res.exit_code == 3
    assert "has DeviceSerialNumber E0284, not E1272" in res.stderr


def test_only_one_view_is_refused(tmp_path):
    db = tmp_path / "r.sqlite"
    ap = [write_image(tmp_path, f"a{k}.dcm", view="AP", k=k) for k in range(3)]
    res = invoke("calibrate", "--db", db, *ap)
    assert res.exit_code == 3
    assert res.stderr.strip() == (
        "carmcheck: error: only AP images were given; a baseline needs AP and LAT images; "
        "add the LAT images (or mark them with --lat)"
    )
    assert not db.exists()


def test_too_few_bbs_is_refused_and_registry_unchanged(tmp_path):
    db = tmp_path / "r.sqlite"
    files = fleet(tmp_path / "img")
    assert invoke("calibrate", "--db", db, *files).exit_code == 0
    before = (rows(db, "acquisitions"), rows(db, "calibrations"))
    few = write_image(tmp_path, "few_LAT.dcm", view="LAT", k=5, drop=len(PH.ids) - 5)
    res = invoke("calibrate", "--db", db, *files[:4], few)
    assert res.exit_code == 3
    assert res.stderr.strip() == (
        f"carmcheck: error: {few}: 5 BBs matched; at least 6 are needed; "
        "retake the image with the whole phantom in the field"
    )
    assert (rows(db, "acquisitions"), rows(db, "calibrations")) == before


def test_missing_pixel_spacing_gives_px_only(tmp_path):
    files = fleet(tmp_path / "img", n=2, spacing=None)
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", "--json", *files)
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["views"]["AP"]["f_mm"] is None and doc["views"]["AP"]["f_px"] > 0
    assert "carmcheck: AP: no ImagerPixelSpacing and no --pixel-spacing; f is reported in px only" in res.stderr
    res = invoke("calibrate", "--db", tmp_path / "r2.sqlite", "--json", "--pixel-spacing", "0.2", *files)
    doc = json.loads(res.stdout)
    assert doc["views"]["LAT"]["f_mm"] == pytest.approx(doc["views"]["LAT"]["f_px"] * 0.2)


def test_distortion_adds_k1_k2(tmp_path):
    files = fleet(tmp_path / "img")
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", "--json", "--distortion", *files)
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)["views"]["AP"]
    assert {"k1", "k2"} <= set(d) and {"k1", "k2"} <= set(d["std"])
    assert abs(d["k1"]) < 4 * d["std"]["k1"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--pixel-spacing", "0"], "carmcheck calibrate: usage error: Invalid value for --pixel-spacing: 0 is outside the valid range 0.01 to 5 mm"),
        ([], "carmcheck calibrate: usage error: Invalid value for FILES_OR_DIRS: give at least one image file or directory"),
    ],
)
def test_usage_errors(tmp_path, args, message):
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", *args)
    assert res.exit_code == 2
    assert message in res.stderr


def test_same_file_as_ap_and_lat_is_a_usage_error(tmp_path):
    f = write_image(tmp_path, "x.dcm", view="AP", k=0)
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", "--ap", f, "--lat", f)
    assert res.exit_code == 2 and "is given as both AP and LAT" in res.stderr


def test_unusable_path_and_empty_directory(tmp_path):
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", tmp_path / "nope.dcm")
    assert res.exit_code == 3
    assert res.stderr.strip() == f"carmcheck: error: file {tmp_path / 'nope.dcm'} does not exist; check the path"
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("x")
    res = invoke("calibrate", "--db", tmp_path / "r.sqlite", tmp_path / "empty")
    assert res.exit_code == 3 and "holds no image files" in res.stderr


def test_unwritable_registry_is_exit_3_and_nothing_written(tmp_path):
    files = fleet(tmp_path / "img", n=2)
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    res = invoke("calibrate", "--db", blocker / "r.sqlite", *files)
    assert res.exit_code == 3
    assert res.stderr.startswith(f"carmcheck: error: cannot open registry {blocker / 'r.sqlite'}")
    assert blocker.read_text() == "not a directory"
