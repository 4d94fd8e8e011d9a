"""carmcheck report SERIAL / --all in text, json and html, with exit codes."""

from __future__ import annotations

import datetime as dt
import json
from html.parser import HTMLParser

import pytest
from typer.testing import CliRunner

import carmcheck.qa.ingest
import fleet_fixture as ff
from carmcheck.cli import app

runner = CliRunner()
WHEN = dt.datetime(2026, 3, 3, 10, 0)


@pytest.fixture(scope="session")
def studied(tmp_path_factory):
    return ff.cached_studied_registry(tmp_path_factory)


@pytest.fixture
def db(studied, tmp_path):
    return ff.copy_registry(studied, tmp_path / "reg")


@pytest.fixture(autouse=True)
def fake_images(monkeypatch):
    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)


def _check(db, tmp_path, serial, **kw):
    ap, lat = ff.write_pair(tmp_path / f"c{serial}{kw.get('seed', 0)}", serial, when=WHEN, **kw)
    return runner.invoke(app, ["check", "--db", str(db), str(ap), str(lat)])


def _report(db, *args):
    return runner.invoke(app, ["report", "--db", str(db), *args])


class _Sections(HTMLParser):
    def __init__(self):
        super().__init__()
        self.sections, self.images, self.external = [], 0, []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections.append(a.get("id"))
        if tag == "img":
            assert a["src"].startswith("data:image/png;base64,")
            self.images += 1
        if tag in ("link", "script") or (tag == "img" and not a["src"].startswith("data:")):
            self.external.append(tag)


def test_unknown_serial_is_exit_3(db):
    res = _report(db, "E9999")
    assert res.exit_code == 3
    assert res.stderr.startswith("carmcheck: error: serial E9999 is not in the registry")


def test_text_report_of_a_passing_unit(db, tmp_path):
    assert _check(db, tmp_path, "E0284", seed=31).exit_code == 0
    res = _report(db, "E0284")
    assert res.exit_code == 0, res.output
    out = res.stdout
    for heading in ("STATUS: PASS", "Baseline calibration (1-sigma standard errors)",
                    "Latest tolerance study", "Check history", "Detection overlays"):
        assert heading in out
    assert "tolerance bound ±500 px (at principal point ±200 px)" in out


def test_latest_check_fail_makes_the_report_exit_1(db, tmp_path):
    assert _check(db, tmp_path, "E1272", seed=32, focal_offset_px={"AP": 1300.0}).exit_code == 1
    res = _report(db, "E1272", "--format", "json")
    assert res.exit_code == 1
    doc = json.loads(res.stdout)
    assert doc["kind"] == "report" and doc["status"]["overall"] == "FAIL"
    assert doc["status"]["last_check"] == "FAIL"
    assert "AP focal drift" in doc["status"]["why"][0]
    # a later passing check supersedes it: history, not a current verdict
    assert _check(db, tmp_path, "E1272", seed=33).exit_code == 0
    res = _report(db, "E1272", "--format", "json")
    assert res.exit_code == 0
    doc = json.loads(res.stdout)
    assert [c["result"]["verdict"] for c in doc["checks"]] == ["FAIL", "PASS"]


def test_html_report_is_self_contained_and_has_every_section(db, tmp_path):
    assert _check(db, tmp_path, "E0284", seed=34).exit_code == 0
    out = tmp_path / "E0284.html"
    res = _report(db, "E0284", "--format", "html", "--out", str(out))
    assert res.exit_code == 0, res.output
    assert res.stderr == f"carmcheck report: wrote {out}\n"
    html = out.read_text()
    p = _Sections()
    p.feed(html)
    assert p.sections == ["status", "baseline", "study", "checks", "overlays"]
    assert p.images == 4  # study, trend, AP and LAT overlays
    assert p.external == []
    assert "@media print" in html
    # no path of any acquisition, no patient data
    assert str(tmp_path) not in html and "/calib/" not in html and "DOE^JANE" not in html


def test_fleet_report_rows_stale_and_fail(db, tmp_path):
    res = _report(db, "--all")
    assert res.exit_code == 0, res.output  # STALE is not FAIL
    lines = res.stdout.splitlines()
    assert any(line.split()[0] == "E0284" and line.split()[-1] == "STALE" for line in lines[1:])
    assert "E0284: no check" in res.stdout
    assert _check(db, tmp_path, "E0284", seed=35).exit_code == 0
    assert _check(db, tmp_path, "E1272", seed=36, focal_offset_px={"LAT": 1400.0}).exit_code == 1
    res = _report(db, "--all", "--format", "json")
    assert res.exit_code == 1
    doc = json.loads(res.stdout)
    rows = {r["serial"]: r for r in doc["rows"]}
    assert rows["E0284"]["overall"] == "PASS" and rows["E0284"]["bound_focal_px"] == 500.0
    assert rows["E1272"]["overall"] == "FAIL" and rows["E1272"]["last_check_verdict"] == "FAIL"
    html = tmp_path / "fleet.html"
    assert _report(db, "--all", "--format", "html", "--out", str(html)).exit_code == 1
    assert '<section id="fleet">' in html.read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "give a SERIAL, or --all for every serial"),
        (["E0284", "--all"], "give a SERIAL or --all, not both"),
        (["E0284", "--format", "pdf"], "'pdf' is not a format"),
        (["--all", "--max-age-days", "0"], "'--max-age-days': 0 is out of range"),
    ],
)
def test_usage_errors(db, args, message):
    res = _report(db, *args)
    assert res.exit_code == 2
    assert message in res.stderr
