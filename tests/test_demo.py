"""carmcheck demo: the orchestration on fake images (fast), and once on the rendered fleet."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

import carmcheck.qa.ingest
import fleet_fixture as ff
from carmcheck.cli import app
from carmcheck.store.registry import Registry

runner = CliRunner()
REPO = Path(__file__).resolve().parent.parent


def _fake_fleet(root: Path, serial: str) -> Path:
    unit = ff.unit_spec(serial)
    for pair in unit.pairs:
        ff.write_pair(root / serial, serial, when=pair.acquired_at, seed=pair.index,
                      placement=pair.placement)
    from carmcheck.synth.fleet import fleet_spec
    from carmcheck.match.phantom import default_phantom

    spec = fleet_spec(default_phantom())
    (root / "fleet.json").write_text(spec.model_dump_json())
    return root


def test_demo_orchestrates_every_step(tmp_path, monkeypatch):
    import carmcheck.cli.demo as demo

    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)

    def fake_check_pair(unit, phantom, folder):
        return ff.write_pair(folder / unit.serial, unit.serial,
                             when=unit.pairs[-1].acquired_at.replace(year=2026), seed=99)

    monkeypatch.setattr(demo, "_check_pair", fake_check_pair)
    data = _fake_fleet(tmp_path / "fleet", "E0284")
    out = tmp_path / "out"
    db = tmp_path / "demo.sqlite"
    res = runner.invoke(app, ["demo", "--data", str(data), "--serial", "E0284", "--trials", "10",
                              "--jobs", "1", "--out-dir", str(out), "--db", str(db)])
    assert res.exit_code == 0, res.output
    text = res.stdout
    assert re.search(r"^E0284: calibrated in [\d.]+ s: AP f 47\d\d\.\d ± ", text, re.M)
    assert re.search(r"^E0284: tolerance study PASS in [\d.]+ s, bound ±500 px", text, re.M)
    assert re.search(r"^E0284: check of a new pair PASS", text, re.M)
    assert "10 trials per level and pair" in text and "fewer here to keep the demo" in text
    html = out / "reports" / "E0284.html"
    assert f"  {html}" in text.splitlines()
    assert '<section id="study">' in html.read_text()
    assert re.search(r"^  E0284 .* PASS$", text, re.M)  # the fleet report row
    with Registry.open(db, readonly=True) as reg:
        assert reg.latest_study("E0284").verdict == "PASS"
        assert [c.verdict for c in reg.checks("E0284")] == ["PASS"]
        assert len(reg.acquisitions("E0284")) == 10


def test_demo_refuses_an_unknown_serial(tmp_path):
    data = tmp_path / "fleet"
    data.mkdir()
    from carmcheck.synth.fleet import fleet_spec
    from carmcheck.match.phantom import default_phantom

    (data / "fleet.json").write_text(fleet_spec(default_phantom()).model_dump_json())
    res = runner.invoke(app, ["demo", "--data", str(data), "--serial", "E0000",
                              "--out-dir", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "E0000 is not in the sample fleet; valid: E0284, E1272, E1938, E1090, E2706" in res.stderr


@pytest.mark.slow
@pytest.mark.skipif(not (REPO / "sample_data" / "fleet" / "fleet.json").is_file(),
                    reason="the sample fleet is not in this checkout")
def test_demo_on_the_rendered_fleet_one_serial(tmp_path):
    """Real images: load, detect, match, calibrate, perturb, check (a freshly rendered pair)."""
    db = tmp_path / "demo.sqlite"
    res = runner.invoke(app, ["demo", "--data", str(REPO / "sample_data" / "fleet"), "--serial",
                              "E0284", "--trials", "10", "--out-dir", str(tmp_path), "--db",
                              str(db)])
    assert res.exit_code == 0, res.output
    truth = json.loads((REPO / "sample_data" / "fleet" / "fleet.json").read_text())
    unit = next(u for u in truth["units"] if u["serial"] == "E0284")
    with Registry.open(db, readonly=True) as reg:
        base = reg.baselines("E0284")
        assert abs(base["AP"].f_px - unit["AP"]["f_px"]) < 0.003 * unit["AP"]["f_px"]
        assert reg.latest_study("E0284").verdict == "PASS"
        assert reg.checks("E0284")[-1].verdict == "PASS"


def test_a_demo_worker_process_runs_commands():
    """A --jobs worker imports carmcheck.cli.demo alone (spawn): its in-process commands exist."""
    import subprocess
    import sys

    code = "from carmcheck.cli.demo import _run; print(_run(['phantom', 'show'])[0])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "0", out.stderr
