"""The detector's white knee, measured from the image's noise (carmcheck.image.detection.response)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carmcheck.image import detect as D
from carmcheck.image.detection import response as respmod

KNEE, TOP = 3200.0, 4095.0


def _knee(v, knee=KNEE, top=TOP):
    room = top - knee
    return np.where(v > knee, knee + room * np.tanh((v - knee) / room), v)


def _ramp(seed, *, knee=KNEE, top=TOP, shape=(512, 512), peak=6000.0, gain=0.6):
    """A smooth ramp of linear levels 300..peak with Poisson noise (``gain`` levels per count),
    through a soft knee, 12-bit: the photon-transfer test image. Returns (observed, linear) levels."""
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    lin = 300.0 + (peak - 300.0) * (0.6 * xx / (w - 1) + 0.4 * yy / (h - 1))
    noisy = rng.poisson(lin / gain) * gain
    obs = np.clip(np.rint(_knee(noisy, knee, top)), 0, top) if knee < top else np.clip(np.rint(noisy), 0, top)
    return obs.astype(np.float32), lin


@pytest.mark.parametrize("knee,seed", [(3200.0, 1), (2800.0, 2), (3500.0, 3)])
def test_the_knee_is_recovered_from_the_noise(knee, seed):
    obs, _ = _ramp(seed, knee=knee)
    c = respmod.estimate_response(obs, None)
    assert c is not None
    assert c.knee_level == pytest.approx(knee, rel=0.05)
    # the linearised level against the truth: within 2 % where the response keeps a third of its
    # slope, within 4 % up to where it is clipped (its slope down to CLIP_SLOPE)
    room = TOP - knee
    v = np.linspace(knee, c.clipped_above, 60)[None]
    truth = knee + room * np.arctanh(np.minimum((v - knee) / room, 1 - 1e-9))
    got, clipped = respmod.linearise(v.astype(np.float32), c)
    assert not clipped[0, :-1].any() and clipped[0, -1]
    steep = v < knee + room * math.sqrt(1 - 1 / 3)
    assert np.all(np.abs(got - truth)[steep] <= 0.02 * truth[steep])
    assert np.all(np.abs(got - truth) <= 0.04 * truth)
    # and the clip level sits where the true slope is CLIP_SLOPE, within a few levels
    assert c.clipped_above == pytest.approx(knee + room * math.sqrt(1 - respmod.CLIP_SLOPE), abs=40.0)


def test_a_linear_response_is_left_alone():
    obs, _ = _ramp(4, knee=TOP, peak=4000.0)
    assert respmod.estimate_response(obs, None) is None


def test_too_few_pixels_or_a_flat_image_give_none():
    assert respmod.estimate_response(np.full((64, 64), 1000.0, np.float32), None) is None
    obs, _ = _ramp(5)
    assert respmod.estimate_response(obs, np.zeros(obs.shape, bool)) is None


def test_bin_noise_equals_sorted_medians_per_bin():
    # slow reference: the bins rebuilt by hand and np.median over each
    rng = np.random.default_rng(6)
    level = rng.uniform(100.0, 4000.0, 60_000)
    r = np.abs(rng.normal(0.0, np.sqrt(level) * 0.5))
    lo, hi = float(level.min()), float(level.max())
    centre, n, var = respmod._bin_noise(level, r, lo, hi)
    width = (hi - lo) / respmod._FINE_BINS
    fb = np.minimum(((level - lo) * np.float32(1.0 / width)).astype(np.int64), respmod._FINE_BINS - 1)
    cuts = respmod._merge_bins(np.bincount(fb, minlength=respmod._FINE_BINS))
    group = np.searchsorted(cuts, fb, side="right") - 1
    q = float(np.median(r[::16])) / 16.0
    assert len(centre) == len(cuts)
    for g in range(len(cuts)):
        sel = group == g
        assert n[g] == np.count_nonzero(sel)
        if n[g]:
            assert abs(centre[g] - level[sel].mean()) <= width / 2
            assert math.sqrt(var[g]) == pytest.approx(np.median(r[sel]), abs=q)


def _scene(seed, *, brightness, tilt=(15.0, -15.0, 30.0), dose=3000.0, knee=KNEE):
    from carmcheck.synth.fleet import NOMINAL_F_PX, Placement, view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom
    from carmcheck.synth.render import RenderSettings, render

    R, t = view_pose("AP", placement=Placement(tilt_deg=tilt))
    K = intrinsics(NOMINAL_F_PX["AP"], 511.5, 511.5)
    return render(default_phantom(), K, R, t, rng=np.random.default_rng(seed),
                  settings=RenderSettings(dose=dose, brightness_level=brightness, knee_level=knee))


def _errors(det, r):
    from scipy.spatial import cKDTree

    usable = np.array([b.inside_field and not b.overlapped and not b.occluded for b in r.truth.bbs])
    d, j = cKDTree(r.truth.points_px()).query(det.points_px())
    return d[usable[j]], j[usable[j]]


def test_bbs_on_a_compressed_background_are_measured_once_the_knee_is_undone():
    # a bright exposure: most of the phantom's background is above the knee
    r = _scene(12, brightness=3100.0)
    img = r.image.astype(np.float32)
    auto = D.detect_bbs(img, diameter_px_range=(10.46, 39.96))
    linear = D.detect_bbs(img, diameter_px_range=(10.46, 39.96), response="linear")
    assert linear.response is None
    c = auto.response
    assert c is not None
    # (the grey level is the image's: the fluence-like level is offset by the unexposed level)
    assert c.knee_grey_level == pytest.approx(KNEE, rel=0.05)
    assert c.knee_grey_level - c.knee_level == pytest.approx(auto.field.unexposed_level)
    ea, ja = _errors(auto, r)
    el, jl = _errors(linear, r)
    both = np.intersect1d(ja, jl)
    rms_a = float(np.sqrt(np.mean(ea[np.isin(ja, both)] ** 2)))
    rms_l = float(np.sqrt(np.mean(el[np.isin(jl, both)] ** 2)))
    assert rms_a < 0.06
    assert rms_a < 0.75 * rms_l


def test_the_knee_is_undone_for_bright_bbs_too():
    # the inverted display (metal bright): the video chain's whites are the image's darks
    from carmcheck.synth.fleet import NOMINAL_F_PX, Placement, view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom
    from carmcheck.synth.render import RenderSettings, render

    R, t = view_pose("AP", placement=Placement(tilt_deg=(15.0, -15.0, 30.0)))
    K = intrinsics(NOMINAL_F_PX["AP"], 511.5, 511.5)
    found = {}
    for pol in ("dark", "bright"):
        r = render(default_phantom(), K, R, t, rng=np.random.default_rng(12),
                   settings=RenderSettings(dose=3000.0, brightness_level=3100.0, polarity=pol))
        det = D.detect_bbs(r.image.astype(np.float32), diameter_px_range=(10.46, 39.96))
        assert det.polarity == pol and det.response is not None
        e, j = _errors(det, r)
        found[pol] = (det.response, sorted(j.tolist()), e)
    (cd, jd, ed), (cb, jb, eb) = found["dark"], found["bright"]
    # the same knee in the same fluence-like units, mirrored grey levels, the same BBs measured
    assert cb.knee_level == pytest.approx(cd.knee_level, abs=1.0)
    assert cb.knee_grey_level == pytest.approx(4095.0 - cd.knee_grey_level, abs=1.0)
    assert jb == jd
    assert np.allclose(eb, ed, atol=1e-3)


def test_a_bb_on_a_clipped_background_is_reported_saturated_never_measured():
    # a very bright exposure: a good part of the field is clipped white
    r = _scene(12, brightness=3500.0)
    img = r.image.astype(np.float32)
    det = D.detect_bbs(img, diameter_px_range=(10.46, 39.96))
    linear = D.detect_bbs(img, diameter_px_range=(10.46, 39.96), response="linear")
    assert det.response is not None
    sat = [x for x in det.rejected if x.reason == "saturated"]
    assert len(sat) >= 2
    e, j = _errors(det, r)
    el, _ = _errors(linear, r)
    assert float(np.sqrt(np.mean(e**2))) < 0.5 * float(np.sqrt(np.mean(el**2)))
    assert e.max() < 0.15 < el.max()
    # every usable BB is either measured or reported
    usable = {k for k, b in enumerate(r.truth.bbs) if b.inside_field and not b.overlapped and not b.occluded}
    from scipy.spatial import cKDTree

    _, js = cKDTree(r.truth.points_px()).query(np.array([[x.x, x.y] for x in det.rejected]).reshape(-1, 2))
    assert usable <= set(j.tolist()) | set(js.tolist())


def test_a_linear_image_is_untouched_by_auto():
    # no knee: linear up to the converter's hard clip
    r = _scene(13, brightness=2500.0, knee=TOP)
    img = r.image.astype(np.float32)
    auto = D.detect_bbs(img, diameter_px_range=(10.46, 39.96))
    linear = D.detect_bbs(img, diameter_px_range=(10.46, 39.96), response="linear")
    assert auto.response is None
    assert auto.points_px().tolist() == linear.points_px().tolist()
