"""carmcheck detect: the JSON contract on rendered images, the overlay, and every bad input."""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import pytest

from carmcheck.cli import app

CONTRACT_BB = {"x", "y", "diameter_px", "contrast", "snr", "id"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A 512 x 512 AP render (f = 2400 px: what a half-size 9-inch image has) as PNG and DICOM."""
    from carmcheck.synth.export import AcquisitionTags, write_image
    from carmcheck.synth.fleet import view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom
    from carmcheck.synth.render import RenderSettings, render

    d = tmp_path_factory.mktemp("detect")
    ph = default_phantom()
    R, t = view_pose("AP")
    r = render(ph, intrinsics(2400.0, 255.5, 255.5), R, t, shape=(512, 512), rng=np.random.default_rng(11),
               settings=RenderSettings(field_radius_px=245.0, pixel_spacing_mm=0.42, distractors=2))
    png = write_image(d / "ap.png", r.image, fmt="png")
    tags = AcquisitionTags(serial="E0284", view="AP", pixel_spacing_mm=0.42, sid_mm=1008.0,
                           source_patient_mm=650.0, acquired_at=datetime(2026, 1, 2, 3, 4, 5))
    dcm = write_image(d / "ap.dcm", r.image, fmt="dicom", meta=tags)
    return {"dir": d, "png": png, "dcm": dcm, "truth": r.truth, "phantom": ph}


def _run(runner, args):
    res = runner.invoke(app, [str(a) for a in args])
    return res.exit_code, res.stdout, res.stderr


def test_json_contract_and_ids_are_right(runner, scene):
    code, out, err = _run(runner, ["detect", scene["dcm"], "--json"])
    assert code == 0, err
    doc = json.loads(out)
    assert {"image", "shape", "polarity", "view", "bbs", "rejected", "match"} <= set(doc)
    assert doc["image"] == str(scene["dcm"]) and doc["shape"] == [512, 512]
    assert doc["polarity"] == "dark" and doc["view"] == "AP" and doc["view_source"] == "tags"
    assert all(CONTRACT_BB <= set(b) for b in doc["bbs"])
    assert all({"x", "y", "reason"} <= set(r) for r in doc["rejected"])
    m = doc["match"]
    assert set(m) == {"matched", "missing", "rms_px"} and m["matched"] >= 12 and m["rms_px"] < 0.5
    truth = {b.id: (b.x, b.y) for b in scene["truth"].bbs}
    named = [b for b in doc["bbs"] if b["id"] is not None]
    assert len(named) == m["matched"]
    for b in named:  # no false match: every id is the BB that is really there
        tx, ty = truth[b["id"]]
        assert np.hypot(b["x"] - tx, b["y"] - ty) < 0.5
    assert set(m["missing"]) == set(truth) - {b["id"] for b in named}


def test_png_without_tags_overlay_and_no_match(runner, scene, tmp_path):
    ov = tmp_path / "ov.png"
    code, out, err = _run(runner, ["detect", scene["png"], "--overlay", ov])
    assert code == 0, err
    assert f"carmcheck: wrote {ov}" in err and "matched" in out
    img = cv2.imread(str(ov), cv2.IMREAD_UNCHANGED)
    assert img.shape == (512, 512, 3)
    code, out, err = _run(runner, ["detect", scene["png"], "--json", "--no-match"])
    doc = json.loads(out)
    assert code == 0 and doc["match"] is None and all(b["id"] is None for b in doc["bbs"])
    assert doc["view"] is None


def _png(path: Path, a: np.ndarray) -> Path:
    cv2.imwrite(str(path), a.astype(np.uint16))
    return path


def _one_error_line(code, out, err) -> str:
    assert code == 3
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_image_without_phantom(runner, tmp_path):
    rng = np.random.default_rng(1)
    p = _png(tmp_path / "flat.png", rng.poisson(1500.0, (256, 256)))
    line = _one_error_line(*_run(runner, ["detect", p]))
    assert line == (f"carmcheck: error: no BBs found in {p}; check that the image shows the phantom; "
                    "try --polarity or --bb-diameter-px MIN,MAX")


def test_blank_and_saturated(runner, tmp_path):
    p = _png(tmp_path / "blank.png", np.zeros((256, 256)))
    assert _one_error_line(*_run(runner, ["detect", p])) == (
        "carmcheck: error: the image is blank (every pixel is 0); check that the exposure reached the "
        "detector and that the right file was exported")
    a = np.full((256, 256), 4095)
    a[:40, :40] = 0
    p = _png(tmp_path / "sat.png", a)
    assert _one_error_line(*_run(runner, ["detect", p])) == (
        "carmcheck: error: the image is saturated (100% of pixels at its minimum or maximum value); "
        "acquire again with lower dose, or export the unprocessed image")


def test_wrong_phantom_file(runner, scene, tmp_path):
    """A phantom with another geometry: refused with the matcher's reason, never a wrong answer."""
    ph = scene["phantom"]
    rng = np.random.default_rng(5)
    bbs = [{"id": f"W{k:02d}", "xyz_mm": list(rng.uniform(-40, 40, 3)), "diameter_mm": 3.0} for k in range(12)]
    p = tmp_path / "other.json"
    p.write_text(json.dumps({"name": "other", "bbs": bbs}))
    line = _one_error_line(*_run(runner, ["detect", scene["dcm"], "--phantom", p]))
    assert line.startswith(f"carmcheck: error: {scene['dcm']}: ")
    assert ph.name not in line or "other" in line


def test_non_image_and_broken_dicoms(runner, tmp_path):
    from test_imaging import make_dicom  # the DICOM writer of the loader tests
    from pydicom.encaps import encapsulate
    from pydicom.uid import HTJ2KLossless

    txt = tmp_path / "notes.txt"
    txt.write_text("not an image")
    assert _one_error_line(*_run(runner, ["detect", txt])) == (
        f"carmcheck: error: {txt} is not an image carmcheck can read; pass a DICOM, PNG, TIFF or BMP file")
    a = (np.arange(128 * 128).reshape(128, 128) % 4000).astype(np.uint16)
    good = make_dicom(tmp_path / "good.dcm", a).read_bytes()
    trunc = tmp_path / "trunc.dcm"
    trunc.write_bytes(good[:-10000])
    assert _one_error_line(*_run(runner, ["detect", trunc])) == (
        f"carmcheck: error: DICOM file {trunc} is corrupt or truncated (pixel data has 22768 of the "
        "32768 bytes the header announces); export or copy the file again")
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"
    ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.Modality = "SR"
    nopix = tmp_path / "sr.dcm"
    ds.save_as(nopix, enforce_file_format=True)
    assert _one_error_line(*_run(runner, ["detect", nopix])) == (
        f"carmcheck: error: DICOM file {nopix} has no pixel data (it may be a report, a structured "
        "document or a header-only export); export the image itself")
    from pydicom.pixels import get_decoder

    # JPEG and JPEG-LS decode with pylibjpeg-libjpeg (a dependency); HTJ2K needs an optional plugin
    if not get_decoder(HTJ2KLossless).is_available:
        comp = make_dicom(tmp_path / "htj2k.dcm", a, ts=HTJ2KLossless, pixel_data=encapsulate([b"\xff\x4f" + b"\0" * 64]))
        assert _one_error_line(*_run(runner, ["detect", comp])) == (
            f"carmcheck: error: DICOM file {comp} is compressed as {HTJ2KLossless.name} and no decoder "
            "for it is installed; install one: pip install pylibjpeg pylibjpeg-openjpeg")


@pytest.mark.parametrize(
    "args, fragment",
    [(["--bb-diameter-px", "5"], "Invalid value for '--bb-diameter-px': '5' is not two numbers; valid: MIN,MAX"),
     (["--bb-diameter-px", "30,10"], "'--bb-diameter-px': 30,10 is out of range"),
     (["--view", "PA"], "Invalid value for '--view': 'PA' is not allowed; valid: AP, LAT"),
     (["--polarity", "grey"], "'--polarity': 'grey' is not allowed; valid: auto, dark, bright"),
     (["--pixel-spacing", "0"], "'--pixel-spacing'"),
     (["--frame", "-1"], "'--frame'")],
)
def test_usage_errors_exit_2(runner, scene, args, fragment):
    code, out, err = _run(runner, ["detect", scene["png"], *args])
    assert code == 2 and out == ""
    assert err.startswith("carmcheck detect: usage error: ") and fragment in err
    assert err.rstrip().endswith("(see 'carmcheck detect --help')")
