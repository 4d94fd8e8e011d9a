"""carmcheck history: exit codes, exact messages, JSON, --db / CARMCHECK_DB precedence."""

from __future__ import annotations

import hashlib
import json
import sqlite3
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
from typer.testing import CliRunner

from carmcheck.cli import app
from carmcheck.store.registry import SCHEMA_VERSION, Registry

runner = CliRunner()
T0 = datetime(2026, 3, 1, 8, 30, tzinfo=timezone.utc)
PH = {"phantom_name": "carmcheck-default", "phantom_sha256": "ab" * 32}


def _cal(reg: Registry, serial: str, view: str, key: str, f: float, cx: float, cy: float,
         when: datetime, **kw) -> int:
    aid, _ = reg.add_acquisition(serial, f"/x/{key}.dcm",
                                 hashlib.sha256(key.encode()).hexdigest(), view=view)
    res = {"f_px": f, "cx_px": cx, "cy_px": cy, "std": {"f_px": 2.5, "cx_px": 1.0, "cy_px": 1.0},
           "rms_px": 0.21, "images": 1, "f_mm": f * 0.21}
    return reg.add_calibration(serial, view, res, acquisition_ids=[aid], created_at=when, **PH,
                               **kw)


@pytest.fixture
def db(tmp_path: Path, monkeypatch) -> Path:
    monkeypatch.delenv("CARMCHECK_DB", raising=False)
    path = tmp_path / "registry.sqlite"
    with Registry.open(path) as reg, reg.transaction():
        reg.upsert_device("E0284", manufacturer="GE", model="OEC 9900 Elite")
        _cal(reg, "E0284", "AP", "a1", 4800.0, 512.0, 510.0, T0)
        _cal(reg, "E0284", "LAT", "l1", 4850.0, 515.0, 511.0, T0 + timedelta(minutes=5))
        _cal(reg, "E0284", "AP", "a2", 4803.5, 509.0, 514.0, T0 + timedelta(days=90))
        _cal(reg, "E0284", "AP", "a3", 4790.0, 512.0, 510.0, T0 + timedelta(days=91),
             no_baseline=True)
        reg.add_study("E0284", {"levels": []}, verdict="PASS", bound_focal_px=500.0,
                      criteria={"rmse_mm": 0.5}, created_at=T0 + timedelta(days=1))
        reg.add_check("E0284", {"x": 1}, verdict="PASS", rmse_mm=0.071, drift_f_px=3.5,
                      drift_pp_px=5.0, created_at=T0 + timedelta(days=60))
        reg.add_check("E0284", {"x": 2}, verdict="FAIL", rmse_mm=0.9,
                      created_at=T0 + timedelta(days=120))
        reg.upsert_device("E1272")
        _cal(reg, "E1272", "AP", "b1", 4801.0, 512.0, 512.0, T0)
    return path


def test_json_history(db: Path) -> None:
    result = runner.invoke(app, ["history", "E0284", "--db", str(db), "--json"])
    assert result.exit_code == 0, result.stderr  # a past FAIL is history, not a verdict
    assert result.stderr == ""
    doc = json.loads(result.stdout)  # stdout is the JSON document alone
    assert doc["serial"] == "E0284" and doc["registry"] == str(db)
    assert doc["device"]["model"] == "OEC 9900 Elite"
    cals = doc["calibrations"]
    assert [(c["view"], c["f_px"]) for c in cals] == [
        ("AP", 4800.0), ("LAT", 4850.0), ("AP", 4803.5), ("AP", 4790.0)]
    assert cals[0]["change"] is None and cals[1]["change"] is None  # first of each view
    ch = cals[2]["change"]
    assert ch == {"previous_id": cals[0]["id"], "days": 90.0, "delta_f_px": 3.5,
                  "delta_cx_px": -3.0, "delta_cy_px": 4.0, "delta_pp_px": 5.0}
    assert cals[3]["change"]["delta_f_px"] == -13.5  # consecutive, --no-baseline included
    assert [c["is_baseline"] for c in cals] == [False, True, True, False]
    assert [c["no_baseline"] for c in cals] == [False, False, False, True]
    assert cals[0]["created_at"] == "2026-03-01T08:30:00Z"
    assert [(k["verdict"], k["rmse_mm"]) for k in doc["checks"]] == [("PASS", 0.071),
                                                                     ("FAIL", 0.9)]
    assert doc["studies"][0]["bound_focal_px"] == 500.0


def test_text_history(db: Path) -> None:
    result = runner.invoke(app, ["history", "E0284", "--db", str(db)])
    assert result.exit_code == 0, result.stderr
    out = result.stdout
    assert out.startswith(f"E0284 (GE OEC 9900 Elite): registry {db}\n")
    assert "AP calibrations" in out and "LAT calibrations" in out
    row = next(line for line in out.splitlines() if line.startswith(" 2026-05-30 08:30"))
    assert row.split() == ["2026-05-30", "08:30", "3", "4803.50", "2.50", "+3.50", "509.00",
                           "514.00", "-3.00", "+4.00", "0.210", "1", "current"]
    assert "Tolerance studies" in out and "Checks" in out and "FAIL" in out


def test_unknown_serial(db: Path) -> None:
    result = runner.invoke(app, ["history", "X999", "--db", str(db)])
    assert result.exit_code == 3
    assert result.stdout == ""
    assert result.stderr == (
        f"carmcheck: error: no records for serial X999 in registry {db}; run 'carmcheck "
        "calibrate' first (serials in this registry: E0284, E1272)\n")


def test_unknown_serial_in_empty_registry(tmp_path: Path) -> None:
    db = tmp_path / "empty.sqlite"
    Registry.open(db).close()
    result = runner.invoke(app, ["history", "E0284", "--db", str(db), "--json"])
    assert result.exit_code == 3 and result.stdout == ""
    assert result.stderr == (
        f"carmcheck: error: no records for serial E0284 in registry {db}; run 'carmcheck "
        "calibrate' first\n")


def test_missing_registry_is_not_created(tmp_path: Path) -> None:
    db = tmp_path / "none" / "registry.sqlite"
    result = runner.invoke(app, ["history", "E0284", "--db", str(db)])
    assert result.exit_code == 3
    assert result.stderr == (
        f"carmcheck: error: registry {db} does not exist; check --db / CARMCHECK_DB, or run "
        "'carmcheck calibrate' to create it\n")
    assert not db.parent.exists()


def test_newer_schema(db: Path) -> None:
    conn = sqlite3.connect(db)
    conn.execute("INSERT INTO schema_migrations VALUES (9, '2031-01-01T00:00:00+00:00', 'x')")
    conn.commit()
    conn.close()
    before = db.read_bytes()
    result = runner.invoke(app, ["history", "E0284", "--db", str(db)])
    assert result.exit_code == 3
    assert result.stderr == (
        f"carmcheck: error: registry {db} has schema version 9, newer than this carmcheck "
        f"({SCHEMA_VERSION}); upgrade carmcheck\n")
    assert db.read_bytes() == before


def test_not_a_registry(tmp_path: Path) -> None:
    db = tmp_path / "junk.sqlite"
    db.write_bytes(b"\x00junk" * 200)
    result = runner.invoke(app, ["history", "E0284", "--db", str(db)])
    assert result.exit_code == 3
    assert result.stderr.startswith(f"carmcheck: error: registry {db} is not an SQLite database")
    assert "Traceback" not in result.stderr and result.stderr.count("\n") == 1


def test_env_and_option_precedence(db: Path, tmp_path: Path, monkeypatch) -> None:
    other = tmp_path / "other.sqlite"
    with Registry.open(other) as reg:
        _cal(reg, "E2706", "AP", "z", 4799.0, 512.0, 512.0, T0)
    monkeypatch.setenv("CARMCHECK_DB", str(other))
    r = runner.invoke(app, ["history", "E2706", "--json"])  # from the environment
    assert r.exit_code == 0 and json.loads(r.stdout)["registry"] == str(other)
    r = runner.invoke(app, ["history", "E2706", "--db", str(db)])  # --db wins
    assert r.exit_code == 3 and f"in registry {db};" in r.stderr


def test_history_upgrades_an_older_writable_registry(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from registry_helpers import make_legacy_registry

    db = tmp_path / "v1.sqlite"
    make_legacy_registry(db, 1)
    conn = sqlite3.connect(db)
    conn.execute("INSERT INTO devices VALUES ('E1090', NULL, NULL, '2025-01-01T00:00:00+00:00')")
    conn.commit()
    conn.close()
    r = runner.invoke(app, ["history", "E1090", "--db", str(db)])
    assert r.exit_code == 3 and "no records for serial E1090" in r.stderr
    with Registry.open(db, readonly=True) as reg:
        assert reg.schema_version() == SCHEMA_VERSION


def test_missing_serial_is_a_usage_error(db: Path) -> None:
    r = runner.invoke(app, ["history", "--db", str(db)])
    assert r.exit_code == 2
    assert r.stderr.startswith("carmcheck history: usage error: Missing argument 'SERIAL'")
