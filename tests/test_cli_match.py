"""Rendered images of phantoms in their vendors' frames, through the command line (detect, calibrate).

carmcheck.synth.render images a helix phantom file whose axis is its z and whose AP beam is its y,
a two-plane phantom and the default phantom turned into a random frame; ``carmcheck detect
--json`` must give every id right (checked against the render's truth) and ``carmcheck
calibrate`` must calibrate from them.
"""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path

import numpy as np
import phantom_designs as pd
import pytest
from typer.testing import CliRunner

from carmcheck.cli import app
from carmcheck.geometry.projection import intrinsics
from carmcheck.match.phantom import Body, default_phantom
from carmcheck.synth.export import AcquisitionTags, truth_path, write_image, write_truth
from carmcheck.synth.fleet import NOMINAL_F_PX, Placement, view_pose
from carmcheck.synth.render import RenderSettings, render
from test_match_adversarial import Q_VENDOR, R_HELIX

runner = CliRunner()


def _render(tmp: Path, name: str, design, Q, view: str, seed: int, *, body=None) -> tuple[Path, Path, dict]:
    """Phantom file (design in frame Q, views declared) and one DICOM image of it with truth."""
    ph = pd.in_frame(design, Q, name=design.name)
    if body is not None:
        ph = ph.model_copy(update={"body": body})
    phantom_file = tmp / f"{name}.json"
    phantom_file.write_text(ph.model_dump_json(indent=1))
    rng = np.random.default_rng(seed)
    K = intrinsics(NOMINAL_F_PX[view] + rng.uniform(-30, 30), 511.5 + rng.uniform(-10, 10), 511.5 + rng.uniform(-10, 10))
    pl = Placement(shift_mm=tuple(rng.uniform(-8, 8, 3)), tilt_deg=tuple(rng.uniform(-8, 8, 3)))
    R, t = view_pose(view, source_iso_mm=650.0, placement=pl)
    r = render(ph, K, R @ Q.T, t, settings=RenderSettings(distractors=2), rng=rng)
    meta = AcquisitionTags(serial="VND0001", view=view, sid_mm=round(float(K[0, 0]) * 0.21, 2),
                           source_patient_mm=650.0, acquired_at=datetime(2025, 6, 2, 9, 0, seed % 60),
                           shutter_centre_px=r.truth.field_centre_px, shutter_radius_px=490.0, instance_number=seed)
    image = write_image(tmp / f"{name}_{view}.dcm", r.image, fmt="dicom", meta=meta)
    write_truth(truth_path(image), r.truth)
    return phantom_file, image, {"K": K, "truth": r.truth}


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("frames")
    helix = pd.in_frame(pd.helix_4_large(), R_HELIX, views=False, name="helix-4-large")
    cyl = Body(shape="cylinder", size_mm=(90, 90, 120))
    out = {}
    for view, seed in (("AP", 11), ("LAT", 12)):
        out["helix", view] = _render(tmp, "helix", helix, Q_VENDOR, view, seed, body=cyl)
    out["two-plane", "AP"] = _render(tmp, "two-plane", pd.two_plane(), np.eye(3), "AP", 13,
                                     body=Body(shape="box", size_mm=(110, 110, 90)))
    out["default", "LAT"] = _render(tmp, "default", default_phantom(), pd.random_rotation(np.random.default_rng(7)),
                                    "LAT", 14)
    return out


def _check_ids(stdout: str, truth) -> tuple[int, int]:
    """(right, wrong) ids of ``detect --json`` against the render's truth (nearest BB, 2 px)."""
    out = json.loads(stdout)
    T = np.array([[b.x, b.y] for b in truth.bbs])
    right = wrong = 0
    for b in out["bbs"]:
        if b["id"] is None:
            continue
        k = int(np.argmin(np.hypot(T[:, 0] - b["x"], T[:, 1] - b["y"])))
        ok = truth.bbs[k].id == b["id"] and np.hypot(*(T[k] - [b["x"], b["y"]])) < 2.0
        right += ok
        wrong += not ok
    return right, wrong


@pytest.mark.parametrize("key", [("helix", "AP"), ("helix", "LAT"), ("two-plane", "AP"), ("default", "LAT")])
def test_detect_gives_every_id_right_in_any_frame(renders, key):
    phantom_file, image, info = renders[key]
    res = runner.invoke(app, ["detect", str(image), "--phantom", str(phantom_file), "--json"])
    assert res.exit_code == 0, res.stderr
    right, wrong = _check_ids(res.stdout, info["truth"])
    assert wrong == 0
    visible = sum(b.inside_field and not b.overlapped and not b.occluded for b in info["truth"].bbs)
    assert right >= 0.7 * visible
    out = json.loads(res.stdout)
    assert out["view"] == key[1] and out["view_source"] == "tags"


def test_a_mislabelled_view_is_refused_against_the_files_declared_beams(renders):
    phantom_file, image, _ = renders["helix", "AP"]
    res = runner.invoke(app, ["detect", str(image), "--phantom", str(phantom_file), "--view", "LAT", "--json"])
    assert res.exit_code == 3 and res.stdout == ""
    assert res.stderr.startswith(
        f"carmcheck: error: {image}: the detections match phantom 'helix-4-large' in an AP view, not the "
        "LAT view given; check the view (--view) or the image's positioner angle; "
    )
    # without the declaration nothing is checked: the view is the label's
    bare = phantom_file.with_name("helix-bare.json")
    data = json.loads(phantom_file.read_text())
    data["views"] = None
    bare.write_text(json.dumps(data))
    res = runner.invoke(app, ["detect", str(image), "--phantom", str(bare), "--view", "LAT", "--json"])
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout)["view"] == "LAT"


def test_calibrate_from_the_vendor_frame_helix(renders, tmp_path):
    phantom_file, ap, info_ap = renders["helix", "AP"]
    _, lat, info_lat = renders["helix", "LAT"]
    db = tmp_path / "reg.sqlite"
    res = runner.invoke(app, ["calibrate", "--db", str(db), "--phantom", str(phantom_file), "--json",
                              "--ap", str(ap), "--lat", str(lat)])
    assert res.exit_code == 0, res.stderr
    views = json.loads(res.stdout)["views"]
    for v, info in (("AP", info_ap), ("LAT", info_lat)):
        assert abs(views[v]["f_px"] - info["K"][0, 0]) / info["K"][0, 0] < 0.005
        assert views[v]["rms_px"] < 0.2
