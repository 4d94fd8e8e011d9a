"""carmcheck check (pair and DIR modes) on a tiny calibrated and studied registry."""

from __future__ import annotations

import datetime as dt
import json

import pytest
from typer.testing import CliRunner

import carmcheck.qa.ingest
import fleet_fixture as ff
from carmcheck.cli import app
from carmcheck.store.registry import Registry

runner = CliRunner()
WHEN = dt.datetime(2026, 2, 2, 9, 0)


@pytest.fixture(scope="session")
def studied(tmp_path_factory):
    return ff.cached_studied_registry(tmp_path_factory)


@pytest.fixture(scope="session")
def calibrated(tmp_path_factory):
    return ff.cached_registry(tmp_path_factory)


@pytest.fixture
def db(studied, tmp_path):
    return ff.copy_registry(studied, tmp_path / "reg")


@pytest.fixture(autouse=True)
def fake_images(monkeypatch):
    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)


def _check(db, *paths, extra=()):
    return runner.invoke(app, ["check", "--db", str(db), *extra, *map(str, paths)])


def test_healthy_unit_passes_and_is_stored(db, tmp_path):
    ap, lat = ff.write_pair(tmp_path, "E0284", when=WHEN, seed=11)
    res = _check(db, ap, lat, extra=["--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["kind"] == "check" and doc["serial"] == "E0284" and doc["verdict"] == "PASS"
    assert doc["rmse_mm"] < 0.05 and doc["points"] == 36
    for v in ("AP", "LAT"):
        assert abs(doc["drift"][v]["df_px"]) < 30 and doc["drift"][v]["within_bound"] is True
        assert doc["drift"][v]["df_mm"] == pytest.approx(doc["drift"][v]["df_px"] * 0.21)
    assert doc["bound"]["bound_focal_px"] == 500.0 and doc["bound"]["max_pp_px"] == 200.0
    with Registry.open(db, readonly=True) as reg:
        checks = reg.checks("E0284")
    assert len(checks) == 1 and checks[0].verdict == "PASS" and checks[0].result == doc
    assert len(checks[0].acquisition_ids) == 2
    assert "DOE^JANE" not in res.stdout


def test_focal_length_far_outside_the_bound_fails_and_names_the_drift(db, tmp_path):
    ap, lat = ff.write_pair(tmp_path, "E1272", when=WHEN, seed=12, focal_offset_px={"LAT": 1200.0})
    res = _check(db, ap, lat)
    assert res.exit_code == 1, res.output
    assert "verdict: FAIL" in res.stdout
    assert "LAT focal drift +1" in res.stdout
    assert "exceeds the tolerance bound ±500 px" in res.stdout
    with Registry.open(db, readonly=True) as reg:
        assert reg.checks("E1272")[-1].verdict == "FAIL"


def test_swapped_views_are_exit_3_with_a_clear_line(db, tmp_path):
    ap, lat = ff.write_pair(tmp_path, "E0284", when=WHEN, seed=13)
    res = _check(db, lat, ap)
    assert res.exit_code == 3
    assert res.stderr == (
        f"carmcheck: error: AP and LAT are swapped: {lat} is a LAT image and {ap} an AP image "
        "(PositionerPrimaryAngle); give the AP image first and the LAT image second\n")
    with Registry.open(db, readonly=True) as reg:
        assert reg.checks("E0284") == []


def test_the_same_view_twice_is_exit_3(db, tmp_path):
    ap, _ = ff.write_pair(tmp_path, "E0284", when=WHEN, seed=14)
    ap2, _ = ff.write_pair(tmp_path / "b", "E0284", when=WHEN, seed=15)
    res = _check(db, ap, ap2)
    assert res.exit_code == 3
    assert "both images are AP views" in res.stderr
    res = _check(db, ap, ap)
    assert res.exit_code == 3
    assert "are the same image (same sha256)" in res.stderr


def test_untagged_pair_of_one_view_twice_is_caught_by_the_geometry(db, tmp_path):
    ap, _ = ff.write_pair(tmp_path, "E0284", when=WHEN, seed=16, tags=False)
    ap2, _ = ff.write_pair(tmp_path / "b", "E0284", when=WHEN, seed=17, tags=False)
    res = _check(db, ap, ap2, extra=["--serial", "E0284"])
    assert res.exit_code == 3
    assert "the same view twice" in res.stderr


def test_no_tolerance_study_is_exit_3(calibrated, tmp_path):
    db = ff.copy_registry(calibrated, tmp_path / "reg")
    ap, lat = ff.write_pair(tmp_path, "E0284", when=WHEN, seed=18)
    res = _check(db, ap, lat)
    assert res.exit_code == 3
    assert res.stderr == (
        "carmcheck: error: serial E0284 has no tolerance study, so the drift of its intrinsics "
        "cannot be judged; run carmcheck perturb --serial E0284 --focal 500 first\n")


def test_dir_mode_lines_unpaired_files_and_exit_codes(db, tmp_path):
    folder = tmp_path / "export"
    a1, l1 = ff.write_pair(folder, "E0284", when=WHEN, seed=19)
    a2, l2 = ff.write_pair(folder, "E1272", when=WHEN + dt.timedelta(days=1), seed=20,
                           focal_offset_px={"AP": -1500.0})
    lone, _ = ff.write_pair(tmp_path / "x", "E0284", when=WHEN + dt.timedelta(days=3), seed=21)
    (folder / lone.name).write_bytes(lone.read_bytes())
    (folder / "README.txt").write_text("exported by PACS")
    res = _check(db, folder)
    assert res.exit_code == 1, res.output
    lines = res.stdout.splitlines()
    assert lines[0].startswith(f"PASS E0284 2026-02-02 {a1} {l1} RMSE ")
    assert lines[1].startswith(f"FAIL E1272 2026-02-03 {a2} {l2} RMSE ")
    assert "AP focal drift -1" in lines[1]
    assert lines[2] == (f"UNPAIRED {folder / lone.name}: no LAT image of serial E0284 on "
                        "2026-02-05 left to pair with")
    assert lines[3] == (f"SKIPPED {folder / 'README.txt'}: {folder / 'README.txt'} is not an "
                        "image carmcheck can read; pass a DICOM, PNG, TIFF or BMP file")
    assert lines[-1] == "1 PASS, 1 FAIL, 0 not checked, 1 files unpaired, 1 files skipped"
    assert "4 pairs" not in res.stderr and "2 pairs in " in res.stderr

    res = _check(db, folder, extra=["--json"])
    doc = json.loads(res.stdout)
    assert [e["verdict"] for e in doc] == ["PASS", "FAIL", "UNPAIRED", "SKIPPED"]
    assert doc[0]["result"]["kind"] == "check" and doc[2]["reason"] and doc[3]["reason"]
    assert res.stderr == ""

    # without the failing pair the unpaired image still makes the run incomplete: exit 3
    for p in (a2, l2):
        p.unlink()
    res = _check(db, folder)
    assert res.exit_code == 3
    # files that are no images do not change the exit code
    (folder / lone.name).unlink()
    res = _check(db, folder)
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[-1] == "1 PASS, 0 FAIL, 0 not checked, 0 files unpaired, 1 files skipped"


def test_dir_mode_pair_of_unknown_serial_is_an_error_line(db, tmp_path):
    folder = tmp_path / "export"
    ff.write_pair(folder, "E0284", when=WHEN, seed=22)
    a, l = ff.write_pair(tmp_path / "u", "E1938", when=WHEN, seed=23)
    for p in (a, l):
        (folder / p.name.replace("2026", "x2026")).write_bytes(p.read_bytes())
    res = _check(db, folder)
    assert res.exit_code == 3, res.output
    assert any(line.startswith("ERROR E1938 2026-02-02") and "serial E1938 is not in the registry"
               in line for line in res.stdout.splitlines())


def test_a_single_path_that_is_not_a_folder_is_a_usage_error(db, tmp_path):
    ap, _ = ff.write_pair(tmp_path, "E0284", when=WHEN, seed=24)
    res = _check(db, ap)
    assert res.exit_code == 2
    assert "is not a folder; give AP LAT (two images) or one folder DIR" in res.stderr
