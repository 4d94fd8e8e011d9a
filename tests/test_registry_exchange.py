"""Export and import: lossless JSON lines, SQLite -> PostgreSQL -> SQLite gives the same record;
an import that does not fit is refused whole."""

from __future__ import annotations

import hashlib
import io
import json
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from registry_fixtures import (  # noqa: E402,F401
    _pg_module_url, _sqlite_template, any_db, pg_schemas, pg_url,
)

from carmcheck.store.privacy import PatientDataError  # noqa: E402
from carmcheck.store.registry import Registry, RegistryError  # noqa: E402

T0 = datetime(2025, 3, 4, 5, 6, 7, 891011, tzinfo=timezone.utc)
PHANTOM_YAML = "name: in-house\n# a comment, é, and trailing spaces   \nbbs: []\n"


def sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def fill(reg: Registry) -> None:
    """A record with every table, odd values and explicit times (an older site's history)."""
    with reg.transaction():
        reg.upsert_device("E0284", manufacturer="GE", model="OEC 9900 Elite")
        reg.upsert_device("Ü-12 ")  # a serial with a non-ASCII letter, padded as DICOM does
        ids = {}
        for k, view in enumerate(("AP", "LAT", "AP", "LAT")):
            ids[k], _ = reg.add_acquisition(
                "E0284", f"/exports/Année 2025/{k}_{view}.dcm", sha(f"acq{k}"), view=view,
                tags={"Manufacturer": "GE", "shape": [1024, 1024], "note": "ünïcode ✓"},
                detections={"matched": [{"id": "B01", "x_px": 0.1 + 0.2, "y_px": 1e-17}]},
                acquired_at="20250304T050607" if k else None, pixel_spacing_mm=0.21,
                created_at=T0 + timedelta(seconds=k))
        cals = []
        for k, view in ((0, "AP"), (1, "LAT"), (2, "AP"), (3, "LAT")):
            res = {"f_px": 4800.123456789012 + k, "cx_px": 512.0, "cy_px": 510.5,
                   "std": {"f_px": 2.0, "cx_px": 1.0, "cy_px": 1.0}, "rms_px": 1 / 3,
                   "images": 1, "residuals_px": [float("nan"), 0.25]}
            cals.append(reg.add_calibration(
                "E0284", view, res, acquisition_ids=[ids[k]], phantom_name="in-house",
                phantom_sha256="ab" * 32, phantom_text=PHANTOM_YAML if k < 2 else None,
                phantom_format="yaml" if k < 2 else None, no_baseline=k >= 2,
                created_at=T0 + timedelta(days=k)))
        study = reg.add_study("E0284", {"levels": [[100, 0.01]]}, verdict="PASS",
                              bound_focal_px=500.0, criteria={"max_rmse_mm": 0.5},
                              bound_pp_px=None, calibration_ids=cals[:2],
                              created_at=T0 + timedelta(days=5))
        reg.add_check("E0284", {"verdict": "PASS"}, verdict="PASS", rmse_mm=0.0712,
                      acquisition_ids=[ids[0], ids[1]], calibration_ids=cals[:2], study_id=study,
                      drift_f_px=-3.5, created_at=T0 + timedelta(days=6))
    reg.promote(cals[2], note="after the service visit")


def export_lines(reg: Registry) -> list[str]:
    buf = io.StringIO()
    reg.export_records(buf)
    lines = buf.getvalue().splitlines()
    header = json.loads(lines[0])
    header.pop("exported_at")
    return [json.dumps(header), *lines[1:]]


def records(reg: Registry, serial: str = "E0284") -> dict:
    """Everything the API gives back about a serial (the registry path aside)."""
    hist = reg.history(serial).model_dump()
    hist.pop("registry")
    return {"history": hist, "baselines": {v: r.model_dump() for v, r in
                                           reg.baselines(serial).items()},
            "acquisitions": [a.model_dump() for a in reg.acquisitions(serial)],
            "studies": [s.model_dump() for s in reg.studies(serial)],
            "checks": [c.model_dump() for c in reg.checks(serial)],
            "devices": [d.model_dump() for d in reg.devices()]}


def test_sqlite_to_postgresql_to_sqlite_is_lossless(tmp_path: Path, any_db) -> None:
    """Through PostgreSQL (and, for the SQLite case, through another file)."""
    first = tmp_path / "site.sqlite"
    with Registry.open(first) as reg:
        fill(reg)
        lines_a, recs_a = export_lines(reg), records(reg)
    with Registry.open(any_db) as reg:
        counts = reg.import_records(lines_a, source="a.jsonl")
        assert counts["calibrations"] == 4 and counts["baseline_promotions"] == 1
        lines_b, recs_b = export_lines(reg), records(reg)
        assert reg.verify() == []
        # ids go on from the imported ones
        new = reg.add_check("E0284", {}, verdict="PASS", rmse_mm=0.1)
        assert new == max(k.id for k in reg.checks("E0284")[:-1]) + 1
    back = tmp_path / "back.sqlite"
    with Registry.open(back) as reg:
        reg.import_records(lines_b, source="b.jsonl")
        lines_c, recs_c = export_lines(reg), records(reg)
        assert reg.verify() == []
    assert lines_a == lines_b == lines_c
    assert recs_a == recs_b == recs_c
    assert recs_a["baselines"]["AP"]["id"] == 3  # the promotion made the trip
    assert recs_a["baselines"]["LAT"]["phantom_text"] == PHANTOM_YAML


@pytest.fixture
def exported(tmp_path: Path) -> list[str]:
    with Registry.open(tmp_path / "src.sqlite") as reg:
        fill(reg)
        buf = io.StringIO()
        reg.export_records(buf)
    return buf.getvalue().splitlines()


def _refused(db, lines: list[str], exc=RegistryError) -> str:
    with Registry.open(db) as reg:
        before = reg.counts()
        with pytest.raises(exc) as info:
            reg.import_records(lines, source="x.jsonl")
        assert reg.counts() == before  # nothing of it was imported
    return str(info.value)


def test_import_refuses_a_registry_that_holds_records(any_db, exported) -> None:
    with Registry.open(any_db) as reg:
        reg.upsert_device("E1")
        where = reg.location.display
    assert _refused(any_db, exported) == (
        f"registry {where} already holds records (1 devices); import into a new, empty registry")


def test_import_refuses_a_truncated_or_edited_file(any_db, exported) -> None:
    assert _refused(any_db, exported[:-1]) == (
        "x.jsonl has no end line: it is truncated; export the registry again")
    assert _refused(any_db, exported[:-3] + exported[-1:]).startswith("x.jsonl announces ")
    assert _refused(any_db, exported + [exported[1]]) == (
        f"x.jsonl line {len(exported) + 1} follows the end line; the file has been edited")
    row = json.loads(exported[1])
    row["row"]["colour"] = "red"
    assert _refused(any_db, [exported[0], json.dumps(row), *exported[2:]]) == (
        "x.jsonl line 2: table devices has no column 'colour'; give a file written by "
        "'carmcheck registry export'")
    assert _refused(any_db, ['{"format": "csv"}']) == (
        "x.jsonl line 1 is not the header of a carmcheck registry export; give a file written by "
        "'carmcheck registry export'")
    assert _refused(any_db, []) == (
        "x.jsonl is empty; give a file written by 'carmcheck registry export'")
    header = json.loads(exported[0])
    header["schema_version"] = 99
    assert _refused(any_db, [json.dumps(header), *exported[1:]]).startswith(
        "the export has schema version 99, newer than this carmcheck")


def test_import_refuses_a_patient_identifier(any_db, exported) -> None:
    k = next(i for i, ln in enumerate(exported) if '"table": "checks"' in ln)
    row = json.loads(exported[k])
    row["row"]["result"] = json.dumps({"header": {"PatientID": "12345"}})
    text = _refused(any_db, exported[:k] + [json.dumps(row)] + exported[k + 1:],
                    exc=PatientDataError)
    assert "refusing to store patient identifier 'PatientID'" in text
