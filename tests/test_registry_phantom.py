"""The phantom goes with the baseline (issue 16 item 5), end to end from the CLI on both backends.

``calibrate --phantom FILE`` stores the file's text with the calibrations; ``perturb``, ``check``
(pair and folder), ``report`` and ``history`` then work without ``--phantom`` and use that phantom;
a different ``--phantom`` is exit 3 with a hint; a calibration stored before the registry kept
phantom files works with ``--phantom FILE`` and says what is missing without it.

The images are the fake ones of tests/fleet_fixture.py, projected from the in-house phantom's own
geometry: the check's 3D RMSE is small only when that geometry is the one used.
"""

from __future__ import annotations

import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
import fleet_fixture as ff  # noqa: E402
from registry_fixtures import (  # noqa: E402,F401
    _pg_module_url, _sqlite_template, any_db, pg_schemas, pg_url,
)
from registry_helpers import copy_records  # noqa: E402

from carmcheck.cli import app  # noqa: E402
from carmcheck.geometry import projection  # noqa: E402
from carmcheck.match.phantom import default_phantom, default_phantom_path, load_phantom  # noqa: E402
from carmcheck.store.registry import Registry  # noqa: E402

SERIAL = "E0284"
runner = CliRunner()


def _in_house(folder: Path) -> Path:
    """A phantom of its own: the default one's BBs rotated 10 deg about z, scaled by 0.9, with
    other ids and name, written as YAML with a comment (kept byte for byte)."""
    base = default_phantom()
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    bbs = [{"id": f"H{k:02d}", "xyz_mm": [round(float(v), 3) for v in 0.9 * R @ bb.xyz_mm],
            "diameter_mm": bb.diameter_mm} for k, bb in enumerate(base.bbs, start=1)]
    path = folder / "in-house.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# in-house phantom, QA group\n"
                    + yaml.safe_dump({"name": "in-house helix", "bbs": bbs}, sort_keys=False),
                    encoding="utf-8")
    return path


def _pair(folder: Path, phantom, *, when: dt.datetime, seed: int, placement=None):
    """A fake AP/LAT pair of E0284 whose BBs are the projections of ``phantom``."""
    from carmcheck.synth.fleet import view_pose

    unit = ff.unit_spec(SERIAL)
    out = []
    for k, view in enumerate(("AP", "LAT")):
        vi = unit.intrinsics(view)
        R, t = view_pose(view, source_iso_mm=unit.source_iso_mm, placement=placement)
        out.append(ff.write_fake_image(
            folder / f"{when:%Y%m%d_%H%M}_{view}.dcm", serial=SERIAL, view_tag=view,
            K=projection.intrinsics(vi.f_px, vi.cx_px, vi.cy_px), R=R, t=t,
            acquired_at=when + dt.timedelta(seconds=60 * k), seed=seed + k, phantom=phantom))
    return out


@pytest.fixture
def ingested(monkeypatch) -> list[str]:
    """The fake loader; records the name of the phantom each image was matched with."""
    import carmcheck.qa.ingest

    names: list[str] = []

    def fake(path, *, phantom, **kw):
        names.append(phantom.name)
        return ff.fake_ingest(path, phantom=phantom, **kw)

    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", fake)
    monkeypatch.delenv("CARMCHECK_DB", raising=False)
    return names


def _run(*args) -> object:
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> dict:
    """E0284 calibrated with the in-house phantom (4 pairs) and studied, without --phantom:
    made once (SQLite), copied for each test."""
    import carmcheck.qa.ingest

    root = tmp_path_factory.mktemp("in-house")
    ph_file = _in_house(root / "phantoms")
    ph = load_phantom(ph_file)
    files = []
    for pair in ff.unit_spec(SERIAL).pairs:
        files += _pair(root / "calib", ph, when=pair.acquired_at, seed=pair.seed_ap % 100000,
                       placement=pair.placement)
    db = root / "registry.sqlite"
    mp = pytest.MonkeyPatch()
    mp.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)
    try:
        res = _run("calibrate", "--db", db, "--phantom", ph_file, "--json", *files)
        assert res.exit_code == 0, res.output
        assert json.loads(res.stdout)["phantom"] == "in-house helix"
        res = _run("perturb", "--db", db, "--serial", SERIAL, "--focal", "300", "--trials", "5")
        assert res.exit_code == 0, res.output  # no --phantom: the baseline's
    finally:
        mp.undo()
    return {"db": db, "ph_file": ph_file, "ph": ph}


@pytest.fixture
def site(calibrated, any_db, tmp_path: Path, ingested):
    """The calibrated registry on the backend of the test."""
    if isinstance(any_db, Path):
        db = ff.copy_registry(calibrated["db"].parent, any_db.parent)
    else:
        db = copy_records(calibrated["db"], any_db)
    return {**calibrated, "db": db, "tmp": tmp_path}


def test_the_baseline_phantom_is_used_without_phantom(site, ingested) -> None:
    db, ph, tmp = site["db"], site["ph"], site["tmp"]
    ap, lat = _pair(tmp / "check", ph, when=dt.datetime(2026, 4, 1, 9), seed=901)
    res = _run("check", "--db", db, "--json", ap, lat)
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["verdict"] == "PASS" and doc["rmse_mm"] < 0.05 and doc["points"] == 36
    assert ingested == ["in-house helix"] * 2
    # a folder of exports too
    ingested.clear()
    _pair(tmp / "dir", ph, when=dt.datetime(2026, 4, 2, 9), seed=911)
    res = _run("check", "--db", db, "--json", tmp / "dir")
    assert res.exit_code == 0, res.output
    assert [e["verdict"] for e in json.loads(res.stdout)] == ["PASS"]
    assert set(ingested) == {"in-house helix"}
    # report and history name it and say it is stored
    res = _run("report", SERIAL, "--db", db, "--format", "json")
    assert res.exit_code == 0, res.output
    assert {b["phantom"] for b in json.loads(res.stdout)["baseline"].values()} == {
        "in-house helix"}
    res = _run("history", SERIAL, "--db", db, "--json")
    assert res.exit_code == 0, res.output
    cals = json.loads(res.stdout)["calibrations"]
    assert {(c["phantom_name"], c["phantom_stored"]) for c in cals} == {("in-house helix", True)}
    # the very file comes back
    res = _run("registry", "phantom", cals[0]["id"], "--db", db)
    assert res.exit_code == 0 and res.stdout == site["ph_file"].read_text(encoding="utf-8")


def test_the_same_phantom_given_is_accepted_another_is_exit_3(site) -> None:
    db, ph, tmp = site["db"], site["ph"], site["tmp"]
    ap, lat = _pair(tmp / "check", ph, when=dt.datetime(2026, 4, 3, 9), seed=921)
    res = _run("check", "--db", db, "--phantom", site["ph_file"], ap, lat)
    assert res.exit_code == 0, res.output
    with Registry.open(db, readonly=True) as reg:
        cal_id = reg.baseline(SERIAL, "AP").id
    default = default_phantom_path()
    for args in (["check", ap, lat], ["perturb", "--serial", SERIAL, "--focal", "300",
                                      "--trials", "5"]):
        res = _run(args[0], "--db", db, "--phantom", default, *args[1:])
        assert res.exit_code == 3
        assert res.stderr == (
            f"carmcheck: error: the AP baseline (calibration {cal_id}) was calibrated with "
            f"phantom 'in-house helix' (sha256 {site['ph'].sha256()[:12]}...), not with "
            f"'carmcheck-default' from {default} (sha256 {default_phantom().sha256()[:12]}...); "
            f"drop --phantom to use the baseline's phantom, or calibrate {SERIAL} again with "
            f"--phantom {default}\n")


def test_a_calibration_stored_before_phantom_files(site) -> None:
    """As a registry migrated from schema 2 has it: the hash, not the text."""
    db = site["db"]
    with Registry.open(db) as reg:
        reg._conn.exec_driver_sql(
            "UPDATE calibrations SET phantom_text = NULL, phantom_format = NULL")
        reg._conn.commit()
        cal = reg.baseline(SERIAL, "AP")
    perturb = ["perturb", "--db", db, "--serial", SERIAL, "--focal", "300", "--trials", "5"]
    res = _run(*perturb)
    assert res.exit_code == 3
    assert res.stderr == (
        f"carmcheck: error: the AP baseline of {SERIAL} (calibration {cal.id}) was stored before "
        "the registry kept phantom files; it records phantom 'in-house helix' (sha256 "
        f"{site['ph'].sha256()[:12]}...); pass that phantom's file with --phantom FILE\n")
    res = _run(*perturb, "--phantom", site["ph_file"])
    assert res.exit_code == 0, res.output
    res = _run("registry", "phantom", cal.id, "--db", db)
    assert res.exit_code == 3 and "was stored before the registry kept phantom files" in res.stderr
    res = _run("history", SERIAL, "--db", db, "--json")  # history and report need no phantom
    assert res.exit_code == 0 and not json.loads(res.stdout)["calibrations"][0]["phantom_stored"]
    assert _run("report", SERIAL, "--db", db).exit_code in (0, 1)


def test_an_old_calibration_with_the_bundled_phantom_needs_no_file(any_db, tmp_path,
                                                                   ingested) -> None:
    files = []
    for pair in ff.unit_spec(SERIAL).pairs[:2]:
        files += ff.write_pair(tmp_path, SERIAL, when=pair.acquired_at,
                               seed=pair.seed_ap % 100000, placement=pair.placement)
    assert _run("calibrate", "--db", any_db, *files).exit_code == 0
    with Registry.open(any_db) as reg:
        reg._conn.exec_driver_sql(
            "UPDATE calibrations SET phantom_text = NULL, phantom_format = NULL")
        reg._conn.commit()
    res = _run("perturb", "--db", any_db, "--serial", SERIAL, "--focal", "300", "--trials", "5")
    assert res.exit_code == 0, res.output  # its hash is the bundled phantom's


def test_a_unit_with_another_phantom_is_matched_again_with_its_own(site, ingested) -> None:
    """The guess for images of an unknown serial is the latest calibration's phantom; a unit
    calibrated with the bundled phantom gets its pair matched again with that."""
    db, tmp = site["db"], site["tmp"]
    other = "E1272"
    files = []
    for pair in ff.unit_spec(other).pairs[:2]:
        files += ff.write_pair(tmp / "other", other, when=pair.acquired_at,
                               seed=pair.seed_ap % 100000, placement=pair.placement)
    assert _run("calibrate", "--db", db, *files).exit_code == 0
    assert _run("perturb", "--db", db, "--serial", other, "--focal", "300",
                "--trials", "5").exit_code == 0
    # E0284 (in-house) checked last: the registry's latest phantom is the bundled one now
    ingested.clear()
    ap, lat = _pair(tmp / "check", site["ph"], when=dt.datetime(2026, 4, 5, 9), seed=931)
    res = _run("check", "--db", db, "--json", ap, lat)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["rmse_mm"] < 0.05
    assert ingested == ["carmcheck-default"] * 2 + ["in-house helix"] * 2


def test_the_node_path_matches_again_with_the_baseline_phantom(site, ingested) -> None:
    """The DICOM node reads each image with the bundled phantom before it knows the serial:
    check_ingested matches the pair again with the serial's baseline phantom."""
    from carmcheck.qa.routine import CheckDone, check_ingested, ingest_file

    ap, lat = _pair(site["tmp"] / "node", site["ph"], when=dt.datetime(2026, 4, 7, 9), seed=941)
    files = {v: ingest_file(p) for v, p in (("AP", ap), ("LAT", lat))}  # as the node's readers
    assert ingested == ["carmcheck-default"] * 2
    with Registry.open(site["db"]) as reg:
        outcome = check_ingested(reg, {v: f.acquisition for v, f in files.items()}, serial=None,
                                 phantom_file=None, max_rmse_mm=0.5)
    assert isinstance(outcome, CheckDone), outcome
    assert outcome.result.verdict == "PASS" and outcome.result.rmse_mm < 0.05
    assert ingested == ["carmcheck-default"] * 2 + ["in-house helix"] * 2
