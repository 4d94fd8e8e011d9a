"""The sample fleet: its specification, the committed sample_data, bit-for-bit regeneration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from carmcheck.cli import app
from carmcheck.synth.export import write_fleet
from carmcheck.synth.fleet import NOMINAL_F_PX, SERIALS, FleetSpec, fleet_spec, view_pose
from carmcheck.geometry.projection import project
from carmcheck.match.phantom import default_phantom
from carmcheck.synth.render import RenderTruth

REPO = Path(__file__).resolve().parents[1]
FLEET = REPO / "sample_data" / "fleet"
runner = CliRunner()


@pytest.fixture(scope="module")
def spec() -> FleetSpec:
    return fleet_spec(default_phantom())


def test_spec_is_the_paper_fleet(spec):
    assert [u.serial for u in spec.units] == ["E0284", "E1272", "E1938", "E1090", "E2706"]
    assert all(u.model == "OEC 9900 Elite" and len(u.pairs) == 4 for u in spec.units)
    assert spec == fleet_spec(default_phantom())  # deterministic


def test_each_unit_has_its_own_true_intrinsics(spec):
    f_ap = np.array([u.AP.f_px for u in spec.units])
    f_lat = np.array([u.LAT.f_px for u in spec.units])
    assert np.all(np.abs(f_ap - NOMINAL_F_PX["AP"]) < 100)
    assert np.all(np.abs(f_lat - NOMINAL_F_PX["LAT"]) < 100)
    assert 10 < f_ap.std() < 60  # unit-to-unit spread of tens of px
    assert np.all(f_lat > f_ap)
    pp = np.array([[u.AP.cx_px, u.AP.cy_px, u.LAT.cx_px, u.LAT.cy_px] for u in spec.units])
    assert np.all(np.abs(pp - 511.5) < 40) and pp.std(axis=0).min() > 3
    assert len({(u.AP.f_px, u.LAT.f_px) for u in spec.units}) == 5


def test_pairs_at_different_places_and_dates(spec):
    for u in spec.units:
        days = [p.acquired_at for p in u.pairs]
        assert days == sorted(days)
        assert len({d.date() for d in days}) == 4
        assert (days[-1] - days[0]).days >= 21  # spread over weeks
        shifts = np.array([p.placement.shift_mm for p in u.pairs])
        tilts = np.array([p.placement.tilt_deg for p in u.pairs])
        assert np.all(np.abs(tilts) <= 4.0) and np.abs(tilts).max() > 1.0
        assert np.all(np.abs(shifts) <= 19.0)
        assert len({tuple(s) for s in shifts}) == 4
        assert len({p.seed_ap for p in u.pairs} | {p.seed_lat for p in u.pairs}) == 8


def test_committed_manifest_is_the_spec(spec):
    on_disk = FleetSpec.model_validate_json((FLEET / "fleet.json").read_text())
    assert on_disk == spec


def test_committed_images_and_truth(spec):
    import pydicom

    files = sorted(FLEET.glob("*/*.dcm"))
    assert len(files) == 40
    total = sum(p.stat().st_size for p in (REPO / "sample_data").rglob("*") if p.is_file())
    assert total <= 40e6
    some_outside = False
    ph = default_phantom()
    for f in files:
        serial, (date, pair, view) = f.parent.name, f.stem.split("_")
        truth = RenderTruth.model_validate_json((f.parent / (f.name + ".truth.json")).read_text())
        unit = spec.unit(serial)
        p = unit.pairs[int(pair) - 1]
        assert date == f"{p.acquired_at:%Y%m%d}" and truth.view == view and truth.serial == serial
        np.testing.assert_allclose(truth.K_array(), unit.intrinsics(view).K())
        R, t = view_pose(view, source_iso_mm=unit.source_iso_mm, placement=p.placement)
        np.testing.assert_allclose(truth.R, R, atol=1e-12)
        np.testing.assert_allclose(truth.points_px(), project(truth.K_array(), R, t, ph.xyz_mm),
                                   atol=1e-9)
        visible = sum(b.inside_field and not b.occluded and not b.overlapped for b in truth.bbs)
        assert visible >= 0.75 * len(truth.bbs)
        some_outside |= not all(b.inside_field for b in truth.bbs)
        if f == files[0] or serial == "E1090":
            ds = pydicom.dcmread(f, stop_before_pixels=True)
            assert ds.DeviceSerialNumber == serial
            assert float(ds.PositionerPrimaryAngle) == (0.0 if view == "AP" else 90.0)
            assert ds.PhotometricInterpretation == unit.photometric
            assert ds.file_meta.TransferSyntaxUID == "1.2.840.10008.1.2.5"  # RLE Lossless
    assert some_outside  # realism: a BB or two leaves the field in some images
    assert {f.parent.name for f in files} == set(SERIALS)


def test_regeneration_is_bit_for_bit(tmp_path):
    """Two images of the committed fleet (E1090 is stored MONOCHROME1) re-rendered from seeds."""
    written = write_fleet(tmp_path, serials=["E1090"], pairs=[3])
    assert [p.name for p in written] == ["20250410_3_AP.dcm", "20250410_3_LAT.dcm"]
    for p in written:
        ref = FLEET / "E1090" / p.name
        assert p.read_bytes() == ref.read_bytes()
        sidecar = p.name + ".truth.json"
        assert (tmp_path / "E1090" / sidecar).read_bytes() == (ref.parent / sidecar).read_bytes()
    assert (tmp_path / "fleet.json").read_bytes() == (FLEET / "fleet.json").read_bytes()


def test_render_fleet_cli(tmp_path):
    res = runner.invoke(app, ["render", "--fleet", str(tmp_path), "--serial", "E0284",
                              "--pair", "1", "--json"])
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout)
    assert [Path(p).name for p in out["images"]] == ["20250305_1_AP.dcm", "20250305_1_LAT.dcm"]
    for p in out["images"]:
        assert Path(p).read_bytes() == (FLEET / "E0284" / Path(p).name).read_bytes()
    res = runner.invoke(app, ["render", "--fleet", str(tmp_path), "--out", str(tmp_path / "x.dcm")])
    assert res.exit_code == 2
    assert "give either --out FILE or --fleet DIR, not both" in res.stderr
    res = runner.invoke(app, ["render", "--fleet", str(tmp_path), "--serial", "E9999"])
    assert res.exit_code == 2
    assert res.stderr == ("carmcheck render: usage error: Invalid value for '--serial': the fleet's "
                          "serials are E0284, E1272, E1938, E1090, E2706 (see 'carmcheck render "
                          "--help')\n")
