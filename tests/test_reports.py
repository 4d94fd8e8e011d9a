"""Report models and their status rules (pure: no registry, no files)."""

from __future__ import annotations

import datetime as dt
from types import SimpleNamespace

from carmcheck.reports.build import fleet_report, fleet_row, serial_report
from carmcheck.reports.html import serial_html
from carmcheck.reports.text import fleet_text, serial_text

NOW = dt.datetime(2026, 6, 1, 12, 0, tzinfo=dt.timezone.utc)


def _cal(view, when):
    return SimpleNamespace(
        id=1 if view == "AP" else 2, view=view, created_at=when, f_px=4800.0, std_f_px=2.0,
        f_mm=1008.0, cx_px=512.0, std_cx_px=1.5, cy_px=510.0, std_cy_px=1.4, k1=None, k2=None,
        rms_px=0.07, n_images=4, phantom_name="carmcheck-default", carmcheck_version="0.1.0",
    )


def _study(when, verdict="PASS", bound=500.0):
    lv = {"focal_px": 500.0, "pp_px": 200.0, "trials": 10, "failed": 0,
          "rmse_mm": {"mean": 0.1, "std": 0.02, "p95": 0.13, "max": 0.15},
          "reproj_px": {"AP": {"mean": 0.2, "std": 0.01}, "LAT": {"mean": 0.2, "std": 0.01}},
          "passed": verdict == "PASS", "failure_example": None}
    result = {"kind": "perturb", "serial": "E0284", "pairs": 4, "levels": [lv],
              "verdict": verdict, "bound_focal_px": bound, "bound_pp_px": 200.0 if bound else None,
              "criteria": {"max_rmse_mm": 0.5, "max_reproj_px": 5.0}, "reasons": [],
              "failed_trials": 0,
              "params": {"trials": 10, "seed": 0, "focal_levels": [500.0], "pp_levels": [200.0],
                         "holdout": 0, "engine": "batched"},
              "phantom": "carmcheck-default", "baseline": {}, "per_pair": []}
    return SimpleNamespace(id=7, created_at=when, result=result)


def _check_rec(when, verdict="PASS"):
    drift = {"ok": True, "f_px": 4801.0, "cx_px": 512.0, "cy_px": 510.0, "df_px": 1.0,
             "df_mm": 0.21, "dcx_px": 0.0, "dcy_px": 0.0, "within_bound": verdict == "PASS"}
    fit = {"ok": True, "n_points": 36, "rms_px": 0.06}
    result = {"kind": "check", "serial": "E0284", "acquired_at": when.isoformat(),
              "images": {}, "criteria": {"max_rmse_mm": 0.5},
              "bound": {"bound_focal_px": 500.0, "max_pp_px": 200.0, "verdict": "PASS"},
              "points": 36, "rmse_mm": 0.01, "max_error_mm": 0.02,
              "fits": {"AP": fit, "LAT": fit}, "drift": {"AP": drift, "LAT": drift},
              "verdict": verdict, "reasons": [] if verdict == "PASS" else ["LAT focal drift +900"]}
    return SimpleNamespace(id=3, created_at=when, result=result)


def _report(*, cal_at, study=None, checks=(), age=30.0):
    return serial_report(
        "E0284", device=SimpleNamespace(manufacturer="GE", model="OEC 9900"),
        baselines={v: _cal(v, cal_at) for v in ("AP", "LAT")}, study=study, checks=list(checks),
        overlays=[], now=NOW, max_age_days=age, version="0.1.0",
    )


def test_pass_needs_a_recent_check_after_the_baseline():
    t0 = NOW - dt.timedelta(days=20)
    r = _report(cal_at=t0, study=_study(t0 + dt.timedelta(hours=1)),
                checks=[_check_rec(NOW - dt.timedelta(days=2))])
    assert r.status.overall == "PASS" and r.status.why == []


def test_stale_rules():
    t0 = NOW - dt.timedelta(days=100)
    old = _report(cal_at=t0, study=_study(t0), checks=[_check_rec(NOW - dt.timedelta(days=45))])
    assert old.status.overall == "STALE"
    assert old.status.why == ["latest check is 45 days old (limit 30)"]
    assert _report(cal_at=t0, study=_study(t0), checks=[_check_rec(NOW - dt.timedelta(days=45))],
                   age=60).status.overall == "PASS"
    recal = _report(cal_at=NOW - dt.timedelta(days=1), study=_study(t0),
                    checks=[_check_rec(NOW - dt.timedelta(days=5))])
    assert recal.status.overall == "STALE"
    assert recal.status.why == ["the latest tolerance study predates the current baseline",
                                "the latest check predates the current baseline"]
    assert _report(cal_at=t0).status.why == ["no tolerance study", "no check"]


def test_fail_wins_over_stale_and_only_current_verdicts_count():
    t0 = NOW - dt.timedelta(days=10)
    bad_study = _report(cal_at=t0, study=_study(t0, "FAIL", 300.0))
    assert bad_study.status.overall == "FAIL"
    assert bad_study.status.why[0].endswith("FAILed (bound ±300 px)")
    superseded = _report(cal_at=t0, study=_study(t0), checks=[
        _check_rec(NOW - dt.timedelta(days=3), "FAIL"), _check_rec(NOW - dt.timedelta(days=1))])
    assert superseded.status.overall == "PASS"
    latest_fail = _report(cal_at=t0, study=_study(t0), checks=[
        _check_rec(NOW - dt.timedelta(days=3)), _check_rec(NOW - dt.timedelta(days=1), "FAIL")])
    assert latest_fail.status.overall == "FAIL"


def test_renderers_show_every_section_even_when_empty():
    empty = serial_report("E2706", device=None, baselines={}, study=None, checks=[], overlays=[],
                          now=NOW, max_age_days=30, version="0.1.0")
    text = serial_text(empty)
    assert "STATUS: STALE" in text and "none: run carmcheck calibrate" in text
    assert "none: run carmcheck perturb --serial E2706 --focal 500" in text
    html = serial_html(empty, {})
    for sid in ("status", "baseline", "study", "checks", "overlays"):
        assert f'<section id="{sid}">' in html


def test_fleet_rows_sorted_and_text():
    t0 = NOW - dt.timedelta(days=10)
    rows = [
        fleet_row(s, device=None, baselines={v: _cal(v, t0) for v in ("AP", "LAT")},
                  study=_study(t0), checks=[_check_rec(NOW - dt.timedelta(days=1), verdict)],
                  now=NOW, max_age_days=30)
        for s, verdict in (("E1272", "FAIL"), ("E0284", "PASS"))
    ]
    rep = fleet_report(rows, now=NOW, max_age_days=30, version="0.1.0")
    assert [r.serial for r in rep.rows] == ["E0284", "E1272"] and rep.any_fail
    text = fleet_text(rep)
    assert text.splitlines()[3].split()[-1] == "PASS" and text.splitlines()[4].split()[-1] == "FAIL"


def test_an_unreadable_stored_result_is_a_registry_error():
    import pytest

    from carmcheck.errors import RegistryError

    t0 = NOW - dt.timedelta(days=1)
    bad = SimpleNamespace(id=9, serial="E0284", created_at=t0, carmcheck_version="9.9",
                          result={"kind": "perturb"})
    with pytest.raises(RegistryError, match="tolerance study 9 of E0284 .* cannot read"):
        _report(cal_at=t0, study=bad)
