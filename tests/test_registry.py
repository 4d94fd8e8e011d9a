"""The registry API on both backends (SQLite file, PostgreSQL schema): idempotent ingest,
baseline semantics and promotions, atomic transactions and savepoints, the patient-key guard,
record round trips, history and verify.

Every test runs twice through ``any_db`` (tests/registry_fixtures.py); the PostgreSQL runs are
skipped, with one reason, when CARMCHECK_TEST_POSTGRES names no server.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from pydantic import BaseModel

sys.path.insert(0, str(Path(__file__).parent))
from registry_fixtures import (  # noqa: E402,F401
    _pg_module_url, _sqlite_template, any_db, pg_schemas, pg_url,
)
from registry_helpers import PH, add_cal, sha, view_result  # noqa: E402

from carmcheck.store.registry import (  # noqa: E402
    PatientDataError,
    Registry,
    RegistryError,
    assert_no_patient_keys,
)

@pytest.fixture
def db(any_db):
    return any_db


@pytest.fixture
def reg(db):
    with Registry.open(db) as r:
        yield r


def raw(reg: Registry, sql: str) -> None:
    """One statement past the API, committed (to break an invariant on purpose)."""
    reg._conn.exec_driver_sql(sql)
    reg._conn.commit()


# ---- acquisitions --------------------------------------------------------------------------


def test_same_file_twice_changes_nothing(reg: Registry, tmp_path: Path) -> None:
    img = tmp_path / "ap.dcm"
    img.write_bytes(b"DICM" + bytes(range(256)) * 10)
    aid, created = reg.add_acquisition("E0284", img, view="AP", tags={"Manufacturer": "GE"},
                                       detections=[{"id": "B01", "xy_px": [1.0, 2.0]}])
    assert created
    counts = reg.counts()
    first = reg.acquisition(aid)
    copy = tmp_path / "copy.dcm"
    copy.write_bytes(img.read_bytes())
    again, created = reg.add_acquisition("E0284", copy, view="LAT", tags={"Other": 1})
    assert (again, created) == (aid, False)
    assert reg.counts() == counts
    assert reg.acquisition(aid) == first  # not even the view or the path changed
    assert first.sha256 == hashlib.sha256(img.read_bytes()).hexdigest()
    assert first.detections == [{"id": "B01", "xy_px": [1.0, 2.0]}]
    assert reg.acquisition_by_sha256(first.sha256.upper()) == first


def test_same_file_for_another_serial_is_an_error(reg: Registry) -> None:
    reg.add_acquisition("E0284", "/x/a.dcm", sha("a"))
    counts = reg.counts()
    with pytest.raises(RegistryError) as info:
        reg.add_acquisition("E1272", "/y/a.dcm", sha("a"))
    assert "is already registered for serial E0284, not E1272" in str(info.value)
    assert reg.counts() == counts


def test_acquisitions_by_view_and_serial_trimmed(reg: Registry) -> None:
    reg.add_acquisition("E0284 ", "/x/a.dcm", sha("a"), view="AP")  # DICOM space padding
    reg.add_acquisition("E0284", "/x/b.dcm", sha("b"), view="LAT")
    assert [a.path for a in reg.acquisitions("E0284")] == ["/x/a.dcm", "/x/b.dcm"]
    assert [a.path for a in reg.acquisitions("E0284", view="LAT")] == ["/x/b.dcm"]
    assert [d.serial for d in reg.devices()] == ["E0284"]
    with pytest.raises(RegistryError):
        reg.add_acquisition("  ", "/x/c.dcm", sha("c"))
    with pytest.raises(ValueError):
        reg.add_acquisition("E0284", "/x/c.dcm", sha("c"), view="PA")


def test_upsert_device_keeps_known_fields(reg: Registry) -> None:
    reg.upsert_device("E0284", manufacturer="GE")
    d = reg.upsert_device("E0284", model="OEC 9900 Elite")
    assert (d.manufacturer, d.model) == ("GE", "OEC 9900 Elite")
    first_seen = d.first_seen
    assert reg.upsert_device("E0284", manufacturer="GE Healthcare").first_seen == first_seen


# ---- calibrations and baselines ------------------------------------------------------------


def test_baseline_is_latest_unless_no_baseline(reg: Registry) -> None:
    assert reg.baseline("E0284", "AP") is None
    c1 = add_cal(reg, key="1", f=4800.0)
    assert reg.baseline("E0284", "AP").id == c1
    c2 = add_cal(reg, key="2", f=4810.0, no_baseline=True)
    assert reg.baseline("E0284", "AP").id == c1  # a --no-baseline calibration is kept aside
    assert reg.calibration(c2).no_baseline is True
    lat = add_cal(reg, view="LAT", key="3", f=4850.0)
    assert reg.baseline("E0284", "AP").id == c1  # views are independent
    c4 = add_cal(reg, key="4", f=4805.0)
    assert reg.baseline("E0284", "AP").id == c4
    assert {v: r.id for v, r in reg.baselines("E0284").items()} == {"AP": c4, "LAT": lat}
    assert [c.id for c in reg.calibrations("E0284", view="AP")] == [c1, c2, c4]
    assert reg.baseline("E1272", "AP") is None


def test_baseline_follows_created_at_for_imported_records(reg: Registry) -> None:
    now = datetime.now(timezone.utc)
    recent = add_cal(reg, key="1", created_at=now)
    add_cal(reg, key="2", created_at=now - timedelta(days=400))  # an older record imported later
    assert reg.baseline("E0284", "AP").id == recent
    naive = add_cal(reg, key="3", created_at=datetime(2030, 1, 1, 12, 0))  # naive = UTC
    rec = reg.baseline("E0284", "AP")
    assert rec.id == naive and rec.created_at == datetime(2030, 1, 1, 12, tzinfo=timezone.utc)


def test_calibration_columns_from_result(reg: Registry) -> None:
    cid = add_cal(reg, f=4812.5, cx=500.25, cy=520.75)
    c = reg.calibration(cid)
    assert (c.f_px, c.cx_px, c.cy_px, c.std_f_px, c.std_cx_px, c.std_cy_px, c.rms_px,
            c.n_images) == (4812.5, 500.25, 520.75, 2.0, 1.5, 1.4, 0.25, 2)
    assert math.isclose(c.f_mm, 4812.5 * 0.21)
    assert c.k1 is None and c.phantom_name == "carmcheck-default"
    assert c.carmcheck_version == __import__("carmcheck").__version__
    assert c.result == view_result(4812.5, 500.25, 520.75)
    assert len(c.acquisition_ids) == 2


def test_calibration_needs_acquisitions_of_its_serial(reg: Registry) -> None:
    other, _ = reg.add_acquisition("E1272", "/y/a.dcm", sha("y"))
    counts = reg.counts()
    with pytest.raises(RegistryError) as info:
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[other], **PH)
    assert str(info.value) == ("acquisitions of serial E1272 cannot be used for serial E0284; "
                               "give images of one C-arm per command")
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[], **PH)
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[999], **PH)
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", {"f_px": float("nan"), "cx_px": 1, "cy_px": 1},
                            acquisition_ids=[other], **PH)
    assert reg.counts() == counts


# ---- transactions --------------------------------------------------------------------------


def test_exception_in_transaction_leaves_nothing(reg: Registry) -> None:
    add_cal(reg, key="keep")
    counts = reg.counts()
    with pytest.raises(RuntimeError):
        with reg.transaction():
            add_cal(reg, key="gone1")
            add_cal(reg, view="LAT", key="gone2")
            reg.add_study("E0284", {}, verdict="PASS", bound_focal_px=500.0, criteria={})
            reg.upsert_device("E9999")
            raise RuntimeError("the analysis failed half-way")
    assert reg.counts() == counts
    assert reg.device("E9999") is None
    # and the connection is usable afterwards
    add_cal(reg, key="after")
    assert reg.counts()["calibrations"] == counts["calibrations"] + 1


def test_nested_transaction_is_a_savepoint(reg: Registry) -> None:
    with reg.transaction():
        keep = add_cal(reg, key="k")
        try:
            with reg.transaction():
                add_cal(reg, key="inner")
                raise KeyError("inner fails, caller carries on")
        except KeyError:
            pass
    assert [c.id for c in reg.calibrations("E0284")] == [keep]
    assert reg.verify() == []


def test_other_connections_see_nothing_before_commit(reg: Registry, db) -> None:
    with reg.transaction():
        add_cal(reg)
        with Registry.open(db, readonly=True) as other:
            assert other.calibrations("E0284") == []
    with Registry.open(db, readonly=True) as other:
        assert len(other.calibrations("E0284")) == 1


def test_one_time_stamp_per_transaction(reg: Registry) -> None:
    with reg.transaction():
        a = add_cal(reg, key="a")
        b = add_cal(reg, view="LAT", key="b")
        k = reg.add_check("E0284", {}, verdict="PASS", rmse_mm=0.1, calibration_ids=[a, b])
    later = add_cal(reg, key="c")
    stamps = {reg.calibration(a).created_at, reg.calibration(b).created_at,
              reg.check(k).created_at, *(x.created_at for x in reg.acquisitions("E0284")[:4])}
    assert len(stamps) == 1
    assert reg.calibration(later).created_at > stamps.pop()


def test_connection_refused_after_fork(reg: Registry) -> None:
    add_cal(reg)
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            reg.calibrations("E0284")
        except RegistryError as exc:
            code = 0 if "was opened in another process" in str(exc) else 2
        finally:
            reg.close()  # drops the child's copy without closing the parent's connection
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert len(reg.calibrations("E0284")) == 1  # the parent's connection is fine


def test_database_error_becomes_registry_error(reg: Registry) -> None:
    import sqlalchemy as sa

    with pytest.raises(RegistryError) as info:
        with reg.transaction():
            reg._conn.execute(sa.text("INSERT INTO devices (serial, first_seen) VALUES ('', :t)"),
                              {"t": "2026-01-01T00:00:00+00:00"})
    text = str(info.value)
    assert text.startswith(f"cannot write registry {reg.location.display}: ")
    assert ("CHECK constraint failed" in text if reg.backend == "sqlite"
            else 'violates check constraint "devices_serial_check"' in text)
    assert reg.devices() == []


# ---- privacy -------------------------------------------------------------------------------


@pytest.mark.parametrize("key", [
    "PatientName", "patientid", "PATIENT_BIRTH_DATE", "Patient-Sex", "OtherPatientIDs",
    "AccessionNumber", "ReferringPhysicianName", "(0010,0010)", "00100020", "patients_age",
])
def test_patient_keys_refused_anywhere(reg: Registry, key: str) -> None:
    counts = reg.counts()
    nested = {"views": {"AP": {"images": [{"tags": {key: "DOE^JOHN"}}]}}}
    with pytest.raises(PatientDataError) as info:
        reg.add_check("E0284", nested, verdict="PASS", rmse_mm=0.1)
    assert str(info.value) == (
        f"refusing to store patient identifier {key!r} (at result.views.AP.images[0].tags."
        f"{key}) in the registry; this is a carmcheck bug, please report it; nothing was stored")
    with pytest.raises(PatientDataError):
        reg.add_acquisition("E0284", "/x/a.dcm", sha("a"), tags={key: "x"})
    with pytest.raises(PatientDataError):
        reg.add_acquisition("E0284", "/x/a.dcm", sha("a"), detections=[{"meta": {key: 1}}])
    with pytest.raises(PatientDataError):
        reg.add_study("E0284", {}, verdict="PASS", bound_focal_px=1.0, criteria={key: 1})
    with pytest.raises(PatientDataError):
        with reg.transaction():  # in a command's transaction: everything before is undone too
            add_cal(reg)
            reg.add_check("E0284", nested, verdict="PASS", rmse_mm=0.1)
    assert reg.counts() == counts


def test_patient_key_in_a_pydantic_model(reg: Registry) -> None:
    class Header(BaseModel):
        Manufacturer: str
        PatientID: str

    class Result(BaseModel):
        verdict: str
        header: Header

    with pytest.raises(PatientDataError):
        reg.add_check("E0284", Result(verdict="PASS", header=Header(Manufacturer="GE",
                                                                    PatientID="123")),
                      verdict="PASS", rmse_mm=0.1)
    assert reg.checks("E0284") == []


def test_geometry_keys_and_values_allowed() -> None:
    assert_no_patient_keys({"PatientPosition": "HFS", "PatientOrientation": ["L", "P"],
                            "note": "PatientName", "tags": ["PatientID"]})


# ---- records and payloads ------------------------------------------------------------------


def test_pydantic_result_round_trip_and_nan(reg: Registry) -> None:
    class ViewResult(BaseModel):
        f_px: float
        cx_px: float
        cy_px: float
        residuals_px: list[float]
        note: str | None = None

    model = ViewResult(f_px=4800.0, cx_px=512.0, cy_px=511.0, residuals_px=[0.1, float("nan")])
    aid, _ = reg.add_acquisition("E0284", "/x/a.dcm", sha("a"))
    cid = reg.add_calibration("E0284", "AP", model, acquisition_ids=[aid], **PH)
    rec = reg.calibration(cid)
    assert rec.result == json.loads(model.model_dump_json())
    assert rec.result["residuals_px"] == [0.1, None]
    assert rec.n_images == 1  # defaults to the acquisitions used


def test_numpy_values_in_dict_results(reg: Registry) -> None:
    res = {"rmse_mm": np.float64(0.08), "levels": np.arange(3), "pose": np.eye(2),
           "bad": np.float32("inf"), "path": Path("/x/y"), "n": np.int64(4)}
    kid = reg.add_check("E0284", res, verdict="PASS", rmse_mm=np.float64(0.08),
                        drift_f_px=np.float64("nan"))
    rec = reg.check(kid)
    assert rec.result == {"rmse_mm": 0.08, "levels": [0, 1, 2], "pose": [[1.0, 0.0], [0.0, 1.0]],
                          "bad": None, "path": "/x/y", "n": 4}
    assert rec.rmse_mm == 0.08 and rec.drift_f_px is None


def test_studies_and_checks(reg: Registry) -> None:
    ap = add_cal(reg, key="a")
    lat = add_cal(reg, view="LAT", key="b")
    s1 = reg.add_study("E0284", {"n": 1}, verdict="PASS", bound_focal_px=500.0,
                       criteria={"rmse_mm": 0.5}, calibration_ids=[lat, ap])
    s2 = reg.add_study("E0284", {"n": 2}, verdict="FAIL", bound_focal_px=None,
                       criteria={"rmse_mm": 0.1}, bound_pp_px=200.0)
    assert reg.latest_study("E0284").id == s2
    assert reg.study(s1).calibration_ids == sorted([ap, lat])
    assert reg.study(s1).criteria == {"rmse_mm": 0.5}
    assert [s.verdict for s in reg.studies("E0284")] == ["PASS", "FAIL"]
    acq = [a.id for a in reg.acquisitions("E0284")]
    k = reg.add_check("E0284", {"v": "ok"}, verdict="PASS", rmse_mm=0.07, acquisition_ids=acq,
                      calibration_ids=[ap, lat], study_id=s1, reprojection_px=1.5,
                      drift_f_px=-3.0, drift_pp_px=2.5)
    rec = reg.checks("E0284")[0]
    assert (rec.id, rec.study_id, rec.acquisition_ids, rec.calibration_ids) == (
        k, s1, sorted(acq), sorted([ap, lat]))
    assert (rec.rmse_mm, rec.reprojection_px, rec.drift_f_px, rec.drift_pp_px) == (
        0.07, 1.5, -3.0, 2.5)
    assert reg.latest_study("E1272") is None and reg.checks("E1272") == []
    counts = reg.counts()
    with pytest.raises(ValueError, match=r"unknown study ids \[999\]"):
        reg.add_check("E0284", {}, verdict="PASS", rmse_mm=None, study_id=999)
    with pytest.raises(ValueError, match=r"unknown calibration ids \[998\]"):
        with reg.transaction():  # inside a command's transaction: nothing of the call is left
            reg.add_study("E1272", {}, verdict="PASS", bound_focal_px=1.0, criteria={},
                          calibration_ids=[998])
    assert reg.counts() == counts and reg.device("E1272") is None


def test_history_changes_between_consecutive_calibrations(reg: Registry) -> None:
    t0 = datetime(2026, 1, 1, tzinfo=timezone.utc)
    a1 = add_cal(reg, key="1", f=4800.0, cx=512.0, cy=510.0, created_at=t0)
    l1 = add_cal(reg, view="LAT", key="2", f=4850.0, created_at=t0 + timedelta(hours=1))
    a2 = add_cal(reg, key="3", f=4803.0, cx=515.0, cy=506.0, no_baseline=True,
                 created_at=t0 + timedelta(days=30))
    h = reg.history("E0284")
    assert [c.id for c in h.calibrations] == [a1, l1, a2]
    assert h.calibrations[0].change is None and h.calibrations[1].change is None
    ch = h.calibrations[2].change
    assert (ch.previous_id, ch.days, ch.delta_f_px, ch.delta_cx_px, ch.delta_cy_px,
            ch.delta_pp_px) == (a1, 30.0, 3.0, 3.0, -4.0, 5.0)
    assert [c.is_baseline for c in h.calibrations] == [True, True, False]
    assert not h.empty and reg.history("E1272").empty


def test_verify_finds_a_calibration_without_images(reg: Registry) -> None:
    cid = add_cal(reg)
    assert reg.verify() == []
    raw(reg, f"DELETE FROM calibration_acquisitions WHERE calibration_id = {cid}")
    assert reg.verify() == [f"calibration {cid} has no acquisitions"]


def test_verify_finds_a_patient_key_stored_past_the_guard(reg: Registry) -> None:
    kid = reg.add_check("E0284", {"ok": 1}, verdict="PASS", rmse_mm=0.1)
    raw(reg, f"UPDATE checks SET result = '{{\"PatientName\": \"X\"}}' WHERE id = {kid}")
    assert reg.verify() == [f"checks {kid}: refusing to store patient identifier 'PatientName' "
                            "(at checks.result.PatientName) in the registry"]


# ---- baseline promotions -------------------------------------------------------------------


def test_promotion_makes_a_no_baseline_calibration_the_baseline(reg: Registry) -> None:
    c1 = add_cal(reg, key="1", f=4800.0)
    c2 = add_cal(reg, key="2", f=4810.0, no_baseline=True)
    lat = add_cal(reg, view="LAT", key="3")
    before = reg.calibration(c2)
    p = reg.promote(c2, note="  service visit 2026-03  ")
    assert (p.serial, p.view, p.calibration_id, p.previous_calibration_id, p.note) == (
        "E0284", "AP", c2, c1, "service visit 2026-03")
    assert reg.baseline("E0284", "AP").id == c2
    assert reg.baseline("E0284", "LAT").id == lat  # the other view is untouched
    assert reg.calibration(c2) == before  # nothing rewritten: the promotion is its own row
    assert reg.promote(c2) is None  # already the baseline: nothing recorded
    assert [x.id for x in reg.promotions("E0284")] == [p.id]
    c3 = add_cal(reg, key="4", f=4805.0)  # a later calibration supersedes the promotion
    assert reg.baseline("E0284", "AP").id == c3
    p2 = reg.promote(c1)  # and an older one can be made the baseline again
    assert reg.baseline("E0284", "AP").id == c1 and p2.previous_calibration_id == c3
    hist = reg.history("E0284")
    assert [(h.calibration_id, h.previous_calibration_id) for h in hist.promotions] == [
        (c2, c1), (c1, c3)]
    assert [c.id for c in hist.calibrations if c.is_baseline] == [c1, lat]
    assert reg.verify() == []


def test_promotion_of_an_unknown_calibration(reg: Registry) -> None:
    add_cal(reg)
    counts = reg.counts()
    with pytest.raises(RegistryError) as info:
        reg.promote(999)
    assert str(info.value) == (
        f"calibration 999 is not in registry {reg.location.display}; 'carmcheck history SERIAL' "
        "lists the calibration ids")
    assert reg.counts() == counts


def test_promotion_in_a_transaction_that_fails_is_undone(reg: Registry) -> None:
    add_cal(reg, key="1")
    c2 = add_cal(reg, key="2", no_baseline=True)
    with pytest.raises(RuntimeError):
        with reg.transaction():
            reg.promote(c2)
            raise RuntimeError("stop")
    assert reg.promotions("E0284") == [] and reg.baseline("E0284", "AP").id != c2


def test_verify_finds_a_promotion_of_another_view(reg: Registry) -> None:
    add_cal(reg, key="1")
    c2 = add_cal(reg, key="2", no_baseline=True)
    p = reg.promote(c2)
    raw(reg, f"UPDATE baseline_promotions SET view = 'LAT' WHERE id = {p.id}")
    assert reg.verify() == [f"promotion {p.id} names calibration {c2} of another serial or view"]


def test_phantom_text_is_stored_with_the_calibration(reg: Registry) -> None:
    aid, _ = reg.add_acquisition("E0284", "/x/a.dcm", sha("a"), view="AP")
    text = "name: custom\nbbs: []  # é, kept byte for byte\n"
    cid = reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[aid], **PH,
                              phantom_text=text, phantom_format="yaml")
    rec = reg.calibration(cid)
    assert (rec.phantom_text, rec.phantom_format) == (text, "yaml")
    assert reg.history("E0284").calibrations[0].phantom_stored is True
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[aid], **PH,
                            phantom_text=text)
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[aid], **PH,
                            phantom_text=text, phantom_format="toml")


def test_latest_calibration_of_any_serial(reg: Registry) -> None:
    assert reg.latest_calibration() is None
    add_cal(reg, "E0284", key="1")
    last = add_cal(reg, "E1272", key="2")
    assert reg.latest_calibration().id == last


# ---- reading -------------------------------------------------------------------------------


def test_readonly_open_reads_and_refuses_writes(db) -> None:
    with Registry.open(db) as reg:
        add_cal(reg)
        counts = reg.counts()
    with Registry.open(db, readonly=True) as ro:
        assert ro.baseline("E0284", "AP") is not None
        with pytest.raises(RegistryError) as info:
            ro.add_study("E0284", {}, verdict="PASS", bound_focal_px=1.0, criteria={})
        assert str(info.value).startswith(f"registry {ro.location.display} was opened read-only")
        assert ro.counts() == counts
        assert not ro.outdated


def test_info_and_counts(reg: Registry) -> None:
    add_cal(reg)
    info = reg.info()
    assert info["backend"] == reg.backend and info["registry"] == reg.location.display
    assert info["schema_version"] == info["carmcheck_schema_version"] == reg.schema_version()
    assert [m["version"] for m in info["migrations"]] == [1, 2, 3]
    assert info["counts"]["calibrations"] == 1 and info["counts"]["acquisitions"] == 2
