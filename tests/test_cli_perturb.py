"""carmcheck perturb end to end on a tiny calibrated registry (tests/fleet_fixture.py)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

import fleet_fixture as ff
from carmcheck.cli import app
from carmcheck.store.registry import Registry

runner = CliRunner()


@pytest.fixture(scope="session")
def calibrated(tmp_path_factory):
    return ff.cached_registry(tmp_path_factory)


@pytest.fixture
def db(calibrated, tmp_path):
    return ff.copy_registry(calibrated, tmp_path)


def _perturb(db, *args):
    return runner.invoke(app, ["perturb", "--db", str(db), "--serial", "E0284", *args])


def test_json_contract_and_registry_row(db):
    res = _perturb(db, "--focal", "500", "--trials", "20", "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    for key in ("kind", "serial", "pairs", "levels", "verdict", "bound_focal_px", "criteria"):
        assert key in doc
    assert doc["kind"] == "perturb" and doc["serial"] == "E0284" and doc["pairs"] == 4
    assert doc["criteria"] == {"max_rmse_mm": 0.5, "max_reproj_px": 5.0}
    assert doc["verdict"] == "PASS" and doc["bound_focal_px"] == 500.0
    assert [(lv["focal_px"], lv["pp_px"]) for lv in doc["levels"]][:5] == [
        (100.0, 20.0), (200.0, 20.0), (300.0, 20.0), (400.0, 20.0), (500.0, 20.0)]
    assert len(doc["levels"]) == 20
    lv = doc["levels"][-1]
    assert set(lv["rmse_mm"]) == {"mean", "std", "p95", "max"}
    assert set(lv["reproj_px"]) == {"AP", "LAT"} and set(lv["reproj_px"]["AP"]) == {"mean", "std"}
    assert lv["trials"] == 80 and lv["failed"] == 0 and lv["passed"] is True
    assert lv["rmse_mm"]["mean"] < 0.2  # the paper: under 0.2 mm at +-500 px
    assert len(doc["per_pair"]) == 4 and doc["per_pair"][0]["levels"][0]["trials"] == 20
    with Registry.open(db, readonly=True) as reg:
        st = reg.latest_study("E0284")
    assert st.verdict == "PASS" and st.bound_focal_px == 500.0 and st.bound_pp_px == 200.0
    assert st.result == doc


def test_same_seed_gives_identical_json(db):
    a = _perturb(db, "--focal", "300", "--trials", "10", "--seed", "4", "--json")
    b = _perturb(db, "--focal", "300", "--trials", "10", "--seed", "4", "--json")
    c = _perturb(db, "--focal", "300", "--trials", "10", "--seed", "5", "--json")
    assert a.exit_code == b.exit_code == c.exit_code == 0
    assert a.stdout == b.stdout and a.stdout != c.stdout


def _same(a, b, path="$"):
    """Equal structure and values; floats equal to 1e-12 relative (BLAS may sum in another
    order in a worker process with another thread count)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15), path
    else:
        assert a == b, path


def test_jobs_give_the_same_result(db):
    one = _perturb(db, "--focal", "200", "--pp", "50", "--trials", "10", "--json")
    two = _perturb(db, "--focal", "200", "--pp", "50", "--trials", "10", "--json", "--jobs", "2")
    assert one.exit_code == two.exit_code == 0
    _same(json.loads(one.stdout), json.loads(two.stdout))


def test_strict_criterion_fails_with_exit_1_and_is_stored(db, tmp_path):
    plot = tmp_path / "study.png"
    res = _perturb(db, "--focal", "500", "--pp", "20", "--trials", "20", "--max-rmse-mm", "0.04",
                   "--plot", str(plot))
    assert res.exit_code == 1, res.output
    assert "verdict: FAIL" in res.stdout
    assert "p95 RMSE" in res.stdout and "> 0.04 mm" in res.stdout
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Registry.open(db, readonly=True) as reg:
        st = reg.latest_study("E0284")
    assert st.verdict == "FAIL"
    assert st.bound_focal_px is None or st.bound_focal_px < 500


def test_holdout_scores_held_out_bbs(db):
    res = _perturb(db, "--focal-levels", "500", "--pp-levels", "200", "--trials", "12",
                   "--holdout", "6", "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["params"]["holdout"] == 6
    assert doc["per_pair"][0]["scored_bbs"] == 6 and doc["per_pair"][0]["folds"] == 6
    assert doc["per_pair"][0]["fit_bbs"] == {"AP": 30, "LAT": 30}
    assert doc["per_pair"][0]["registered_bbs"] == 30


def test_leave_one_out_is_accepted_and_too_large_a_holdout_is_exit_3(db):
    # the registration comes from the fit BBs, so a single held-out target is meaningful
    res = _perturb(db, "--focal-levels", "500", "--pp-levels", "200", "--trials", "4",
                   "--holdout", "1", "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["per_pair"][0]["scored_bbs"] == 1 and doc["per_pair"][0]["folds"] == 36
    assert doc["per_pair"][0]["registered_bbs"] == 35
    res = _perturb(db, "--focal", "500", "--trials", "2", "--holdout", "31")
    assert res.exit_code == 3, res.output
    assert "--holdout 31 leaves 5 BBs for the AP PnP" in res.stderr
    assert res.stderr.count("\n") == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--focal", "-5"], "'--focal': -5 is out of range"),
        (["--focal", "500", "--trials", "0"], "'--trials': 0 is out of range"),
        (["--focal", "500", "--holdout", "-1"], "'--holdout': -1 is out of range"),
        (["--focal", "500", "--engine", "fast"], "'--engine': 'fast' is not an engine"),
        (["--focal", "500", "--pp-levels", "20,x"], "'--pp-levels': 'x' is not a number"),
        (["--focal", "500", "--plot", "out.jpg"], "does not end in .png"),
    ],
)
def test_bad_options_are_usage_errors(db, args, message):
    res = _perturb(db, *args)
    assert res.exit_code == 2, res.output
    assert message in res.stderr


def test_unknown_serial_is_exit_3(db):
    res = runner.invoke(app, ["perturb", "--db", str(db), "--serial", "E9999", "--focal", "500"])
    assert res.exit_code == 3
    assert res.stderr.startswith("carmcheck: error: serial E9999 is not in the registry; serials in")
