"""ingest_image on one real rendered DICOM: load -> detect -> match against the render's truth."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest

from carmcheck.errors import AnalysisError
from carmcheck.synth.fleet import view_pose
from carmcheck.geometry.projection import intrinsics
from carmcheck.qa.ingest import Acquisition, diameter_range_px, ingest_image, ingest_loaded
from carmcheck.match.phantom import default_phantom

PH = default_phantom()
# a half-size detector (512 x 512 at 0.42 mm) keeps the render and the detection quick
F, CX, CY, SPACING = 2400.0, 258.0, 252.5, 0.42


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from carmcheck.synth.export import AcquisitionTags, write_dicom
    from carmcheck.synth.render import RenderSettings, render

    R, t = view_pose("AP", source_iso_mm=650.0)
    r = render(PH, intrinsics(F, CX, CY), R, t, shape=(512, 512),
               settings=RenderSettings(pixel_spacing_mm=SPACING, field_radius_px=245.0,
                                       background_amplitude=0.1),
               rng=np.random.default_rng(5))
    path = tmp_path_factory.mktemp("ingest") / "ap.dcm"
    tags = AcquisitionTags(serial="E0284", view="AP", pixel_spacing_mm=SPACING, sid_mm=1008.0,
                           source_patient_mm=650.0, acquired_at=dt.datetime(2025, 3, 3, 9, 0))
    write_dicom(path, r.image, meta=tags, patient={"PatientName": "DOE^JANE", "PatientID": "P-4711"})
    return path, r.truth


@pytest.fixture(scope="module")
def acq(rendered) -> Acquisition:
    # the renderer's polarity; "auto" is covered by test_auto_polarity_retries_the_other_one
    return ingest_image(rendered[0], phantom=PH, polarity="dark")


def test_matched_bbs_are_the_truth(rendered, acq):
    _, truth = rendered
    assert acq.ok, acq.reason
    assert acq.polarity == "dark" and acq.match_view == "AP"
    assert acq.view == "AP" and acq.view_source == "tags"
    assert acq.pixel_spacing_mm == SPACING and acq.spacing_source == "tags"
    assert acq.meta.serial == "E0284" and acq.shape == (512, 512)
    visible = {b.id for b in truth.bbs if b.inside_field and not b.overlapped}
    assert len(acq.matched) >= 30 and set(acq.ids) <= {b.id for b in truth.bbs}
    assert visible - set(acq.ids) == set() or len(visible - set(acq.ids)) <= 2
    true_xy = {b.id: (b.x, b.y) for b in truth.bbs}
    err = np.array([np.hypot(m.x_px - true_xy[m.id][0], m.y_px - true_xy[m.id][1]) for m in acq.matched])
    assert np.sqrt(np.mean(err**2)) < 0.25 and err.max() < 0.8
    assert acq.ids == [i for i in PH.ids if i in set(acq.ids)]  # phantom order
    assert acq.points_px().shape == (len(acq.matched), 2)
    assert set(acq.missing) == set(PH.ids) - set(acq.ids)


def test_observation_feeds_the_calibration(acq):
    obs = acq.observation(PH)
    assert obs.source == acq.path and list(obs.ids) == acq.ids
    np.testing.assert_array_equal(obs.X_mm, PH.xyz_mm[[PH.index(i) for i in acq.ids]])


def test_no_patient_identifier_anywhere(acq):
    from carmcheck.store.registry import assert_no_patient_keys

    text = acq.model_dump_json() + json.dumps(acq.registry_tags()) + json.dumps(acq.registry_detections())
    assert "DOE" not in text and "P-4711" not in text
    assert_no_patient_keys(acq.registry_tags())
    assert_no_patient_keys(acq.registry_detections())


def test_sizes_come_from_the_header(acq):
    lo, hi = acq.diameter_px_range
    # 2 and 4 mm BBs at 650 mm from the source with f = 1008 / 0.42 = 2400 px: 7.4 and 14.8 px
    assert lo < 7.4 * 0.9 and hi > 14.8 * 1.1 and hi < 3 * 14.8
    assert diameter_range_px(PH, 2400.0, 1008.0) != diameter_range_px(
        PH, 2400.0, 1008.0, source_object_mm=650.0)


def test_a_failed_match_is_a_value(rendered):
    from carmcheck.image.load import load_image

    loaded = load_image(rendered[0])
    flat = np.full((512, 512), 1500.0, np.float32) + np.random.default_rng(0).normal(0, 20, (512, 512)).astype(np.float32)
    other = loaded.model_copy(update={"pixels": flat})
    a = ingest_loaded(other, phantom=PH, polarity="dark")
    assert not a.ok and a.reason and a.matched == []
    with pytest.raises(AnalysisError, match=r"ap.dcm: .*"):
        a.require_matched()


def _detections(truth, polarity):
    from carmcheck.image.detect import Detection, DetectionResult, FieldMask

    bbs = [
        Detection(x=b.x, y=b.y, diameter_px=b.diameter_px, contrast=100.0, snr=50.0, roundness=1.0,
                  fit_residual=0.01, shape_excess=0.0, field_distance_px=50.0)
        for b in truth.bbs if b.inside_field
    ] if polarity == "dark" else []
    return DetectionResult(shape=(512, 512), polarity=polarity, polarity_source="auto",
                           field=FieldMask.full((512, 512)), diameter_px_range=(5.0, 20.0),
                           downsample=1, noise=1.0, bbs=bbs, rejected=[])


def test_auto_polarity_retries_the_other_one(rendered, monkeypatch):
    import carmcheck.image.detect
    from carmcheck.image.load import load_image

    calls = []

    def fake(pixels, *, diameter_px_range, polarity="auto", **kw):
        calls.append(polarity)
        return _detections(rendered[1], "bright" if polarity in ("auto", "bright") else "dark")

    monkeypatch.setattr(carmcheck.image.detect, "detect_bbs", fake)
    loaded = load_image(rendered[0])
    a = ingest_loaded(loaded, phantom=PH)
    assert calls == ["auto", "dark"] and a.ok and a.polarity == "dark" and len(a.matched) >= 30
    calls.clear()
    a = ingest_loaded(loaded, phantom=PH, polarity="bright")  # an explicit polarity is not second-guessed
    assert calls == ["bright"] and not a.ok and a.polarity == "bright"
    assert a.reason == "0 BBs detected; at least 6 are needed"
