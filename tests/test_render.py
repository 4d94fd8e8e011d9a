"""The renderer: geometry against the pinhole truth, physics against slow references, invariants."""

from __future__ import annotations

import numpy as np
import pytest

from carmcheck.synth.fleet import NOMINAL_F_PX, Placement, view_pose
from carmcheck.geometry.projection import intrinsics, project
from carmcheck.match.phantom import Phantom, default_phantom
from carmcheck.synth.render import (
    MAX_LEVEL,
    RenderSettings,
    RenderTruth,
    _box_chord,
    _cylinder_chord,
    _ellipsoid_chord,
    _Rays,
    _sphere_chord,
    distort_points,
    render,
    undistort_normalised,
)

C0 = 511.5


@pytest.fixture(scope="module")
def ph() -> Phantom:
    return default_phantom()


def _K(view: str) -> np.ndarray:
    return intrinsics(NOMINAL_F_PX[view], C0, C0)


def _render(ph, view="AP", seed=0, placement=None, **kw):
    R, t = view_pose(view, placement=placement)
    return render(ph, _K(view), R, t, settings=RenderSettings(**kw), rng=np.random.default_rng(seed))


def _centroid(img: np.ndarray, x: float, y: float, diameter_px: float, pad: int = 4):
    """Background-corrected intensity centroid of a dark BB shadow.

    The background is a plane fitted to log(intensity) on a ring around the shadow (shading by
    the field and the body is multiplicative); the weight is the attenuation deficit 1 - I / bg.
    """
    r = diameter_px / 2
    x0, x1 = int(np.floor(x - r - pad)), int(np.ceil(x + r + pad))
    y0, y1 = int(np.floor(y - r - pad)), int(np.ceil(y + r + pad))
    sub = img[y0 : y1 + 1, x0 : x1 + 1].astype(float)
    gy, gx = np.mgrid[y0 : y1 + 1, x0 : x1 + 1].astype(float)
    ring = np.hypot(gx - x, gy - y) > r + pad - 1.5
    A = np.column_stack([np.ones(ring.sum()), gx[ring], gy[ring]])
    c, *_ = np.linalg.lstsq(A, np.log(sub[ring]), rcond=None)
    bg = np.exp(c[0] + c[1] * gx + c[2] * gy)
    w = np.clip(1.0 - sub / bg, 0.0, None)
    w[ring] = 0.0
    return (w * gx).sum() / w.sum(), (w * gy).sum() / w.sum()


def _centroid_errors(r) -> np.ndarray:
    return np.array(
        [np.hypot(*(np.array(_centroid(r.image, b.x, b.y, b.diameter_px)) - (b.x, b.y)))
         for b in r.truth.bbs]
    )


# --- geometry -----------------------------------------------------------------------------------


@pytest.mark.parametrize("view", ["AP", "LAT"])
def test_noise_free_centroids_hit_the_projected_centres(ph, view):
    """Full imaging chain (scatter, vignetting, focal-spot and II blur, ABC, 12-bit) without noise
    and without the anatomy background: every BB's centroid within 0.02 px of the truth."""
    r = _render(ph, view, noise=False, background_amplitude=0.0)
    err = _centroid_errors(r)
    assert err.max() < 0.02, err.max()
    # truth = the pinhole projection of the BB centres
    R, t = view_pose(view)
    np.testing.assert_allclose(r.truth.points_px(), project(_K(view), R, t, ph.xyz_mm), atol=1e-9)


def test_without_edge_supersampling_the_centroids_are_worse(ph):
    """The 0.02 px test can fail: one sample per pixel leaves partial-volume errors above it."""
    r = _render(ph, "AP", noise=False, background_amplitude=0.0, supersample=1)
    assert _centroid_errors(r).max() > 0.02


def test_distorted_truth_and_centroids(ph):
    k1 = 2.0
    r = _render(ph, "AP", noise=False, background_amplitude=0.0, distortion_k1=k1)
    pin = np.array([(b.x_pinhole, b.y_pinhole) for b in r.truth.bbs])
    R, t = view_pose("AP")
    np.testing.assert_allclose(pin, project(_K("AP"), R, t, ph.xyz_mm), atol=1e-9)
    np.testing.assert_allclose(r.truth.points_px(), distort_points(pin, _K("AP"), k1), atol=1e-9)
    # pincushion: points move away from the principal point
    assert np.all(np.hypot(*(r.truth.points_px() - C0).T) >= np.hypot(*(pin - C0).T) - 1e-9)
    # the shadows are really rendered where the distorted truth says (shape change is tiny)
    assert _centroid_errors(r).max() < 0.03


def test_undistort_inverts_distort():
    rng = np.random.default_rng(4)
    xn, yn = rng.uniform(-0.11, 0.11, (2, 500))
    for k1 in (-3.0, 0.5, 5.0):
        s = 1 + k1 * (xn**2 + yn**2)
        xu, yu = undistort_normalised(xn * s, yn * s, k1)
        np.testing.assert_allclose(xu, xn, atol=1e-12)
        np.testing.assert_allclose(yu, yn, atol=1e-12)


def test_every_bb_shadow_is_separate_in_ap_and_lat(ph):
    """The rendered shadows do not touch: thresholding gives one connected blob per BB."""
    from scipy import ndimage

    for view in ("AP", "LAT"):
        r = _render(ph, view, noise=False, background_amplitude=0.0, scatter_to_primary=0.0,
                    vignetting=0.0)
        assert not any(b.overlapped for b in r.truth.bbs)
        assert all(b.inside_field for b in r.truth.bbs)
        img = r.image.astype(float)
        yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
        body = np.hypot(xx - C0, yy - C0) < 372  # inside the body's uniform part
        level = np.median(img[body])
        labels, n = ndimage.label((img < 0.9 * level) & body)
        assert n == len(ph.bbs)
        # and each blob holds exactly one truth centre
        hits = {int(labels[int(round(b.y)), int(round(b.x))]) for b in r.truth.bbs}
        assert len(hits - {0}) == len(ph.bbs)


# --- physics against slow references ------------------------------------------------------------


def _march(C, d, inside, s0=550.0, s1=760.0, n=210001):
    """Chord length of one ray through a region, by brute-force sampling along the ray."""
    d = np.asarray(d, float) / np.linalg.norm(d)
    s = np.linspace(s0, s1, n)
    pts = C[None] + s[:, None] * d[None]
    return inside(pts).sum() * (s[1] - s[0])


def test_chords_match_ray_marching():
    rng = np.random.default_rng(7)
    C = np.array([0.0, 0.0, -650.0])
    centre, half = np.array([3.0, -2.0, 1.0]), np.array([55.0, 50.0, 45.0])
    P, r = np.array([10.0, -5.0, 20.0]), 2.0
    axes, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    semi = np.array([15.0, 2.0, 1.0])
    for _ in range(4):
        target = P + rng.normal(0, 1.5, 3)
        d = target - C
        dd = [np.array([v]) for v in d]
        L_box = _box_chord(C, dd, centre, half)[0]
        ref = _march(C, d, lambda X: np.all(np.abs(X - centre) <= half, axis=1))
        assert abs(L_box - ref) < 0.02
        L_cyl = _cylinder_chord(C, dd, centre, 50.0, 45.0)[0]
        ref = _march(C, d, lambda X: (np.hypot(X[:, 0] - centre[0], X[:, 1] - centre[1]) <= 50.0)
                     & (np.abs(X[:, 2] - centre[2]) <= 45.0))
        assert abs(L_cyl - ref) < 0.02
        L_sph = _sphere_chord(C, dd, P, r)[0][0]
        ref = _march(C, d, lambda X: np.linalg.norm(X - P, axis=1) <= r)
        assert abs(L_sph - ref) < 0.02
        L_ell = _ellipsoid_chord(C, dd, P, axes, semi)[0]
        ref = _march(C, d, lambda X: np.sum((((X - P) @ axes) / semi) ** 2, axis=1) <= 1.0)
        assert abs(L_ell - ref) < 0.02


def test_fast_render_equals_a_brute_force_reference(ph):
    """With the imaging chain switched off the image is gain * exp(-attenuation): compare with a
    slow reference that supersamples every pixel of a window for every BB and the body."""
    s = dict(noise=False, background_amplitude=0.0, scatter_to_primary=0.0, vignetting=0.0,
             focal_spot_mm=0.0, detector_blur_px=0.0, knee_level=MAX_LEVEL, black_level=0.0,
             brightness_level=3000.0, supersample=4)
    r = _render(ph, "AP", **s)
    K, (R, t) = _K("AP"), view_pose("AP")
    rays = _Rays(K, R, t, 0.0)
    b = next(bb for bb in r.truth.bbs if bb.id == "L01")
    x0, y0 = int(b.x) - 20, int(b.y) - 20
    n, ss = 41, 4
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    gy, gx = np.mgrid[y0 : y0 + n, x0 : x0 + n].astype(float)
    px = gx[..., None, None] + sub[None, None, None, :]
    py = gy[..., None, None] + sub[None, None, :, None]
    px, py = np.broadcast_arrays(px, py)
    d = rays.directions(px, py)
    body = ph.body
    A = 0.02 * _box_chord(rays.C, d, body.center_mm, [v / 2 for v in body.size_mm])
    for i, bb in enumerate(ph.bbs):
        A = A + 0.8 * _sphere_chord(rays.C, d, ph.xyz_mm[i], bb.diameter_mm / 2)[0]
    T_ref = np.exp(-A).mean(axis=(2, 3))
    win = r.image[y0 : y0 + n, x0 : x0 + n].astype(float)
    gain = np.median(win / T_ref)
    # rounding to integer levels is the only difference (the body's own chord is evaluated at
    # the pixel centre in the fast path: it is smooth, so that costs < 1e-4 relative)
    assert np.abs(win - gain * T_ref).max() <= 1.0


# --- imaging chain and invariants ---------------------------------------------------------------


def test_same_seed_same_image_and_polarity(ph):
    a = _render(ph, "LAT", seed=5, distractors=2, dead_pixels=10)
    b = _render(ph, "LAT", seed=5, distractors=2, dead_pixels=10)
    c = _render(ph, "LAT", seed=6, distractors=2, dead_pixels=10)
    assert np.array_equal(a.image, b.image) and a.truth == b.truth
    assert not np.array_equal(a.image, c.image)
    bright = _render(ph, "LAT", seed=5, distractors=2, dead_pixels=10, polarity="bright")
    assert np.array_equal(bright.image.astype(int), MAX_LEVEL - a.image.astype(int))
    assert a.image.dtype == np.uint16 and a.image.shape == (1024, 1024)
    assert int(a.image.max()) <= MAX_LEVEL


def test_field_noise_dose_and_black_level(ph):
    lo = _render(ph, "AP", seed=1, dose=1000.0, background_amplitude=0.0)
    hi = _render(ph, "AP", seed=1, dose=16000.0, background_amplitude=0.0)
    # outside the circular field: the camera's black level, no signal
    assert lo.image[0, 0] == 24 and lo.image[1023, 0] == 24
    # in the field, pixel noise falls as 1/sqrt(dose): 16x dose -> 4x less (blur keeps the ratio)
    def noise(img):
        patch = img[460:480, 560:620].astype(float)  # a BB-free patch of the body
        return np.std(np.diff(patch, axis=1)) / np.sqrt(2)

    ratio = noise(lo.image) / noise(hi.image)
    assert 3.0 < ratio < 5.0
    # the ABC keeps the central brightness whatever the dose
    assert abs(np.median(lo.image[400:624, 400:624]) - np.median(hi.image[400:624, 400:624])) < 80


def test_bbs_leave_the_field_when_the_phantom_is_shifted(ph):
    r = _render(ph, "AP", noise=False, placement=Placement(shift_mm=(30.0, 0.0, 0.0)))
    out = [b for b in r.truth.bbs if not b.inside_field]
    assert 0 < len(out) < len(ph.bbs)
    fc, rad = np.array(r.truth.field_centre_px), r.truth.field_radius_px
    for b in out:
        assert np.hypot(b.x - fc[0], b.y - fc[1]) + b.diameter_px / 2 > rad


def test_distractors_are_dense_and_in_their_boxes(ph):
    base = _render(ph, "AP", seed=3, noise=False)
    r = _render(ph, "AP", seed=3, noise=False, distractors=4)
    assert len(r.truth.distractors) == 4
    diff = base.image.astype(int) - r.image.astype(int)  # darker where a distractor is
    changed = np.argwhere(np.abs(diff) > 2)
    assert len(changed) > 100
    boxes = [d.box_px for d in r.truth.distractors]
    for y, x in changed[:: max(1, len(changed) // 2000)]:
        # every changed pixel is in a box (blur spreads a few px; the ABC may shift levels a bit)
        assert any(b[0] - 6 <= x <= b[2] + 6 and b[1] - 6 <= y <= b[3] + 6 for b in boxes) or abs(
            diff[y, x]) < 40
    for d in r.truth.distractors:
        assert d.length_mm > 3 * d.diameter_mm or d.kind == "clip"


def test_truth_round_trips_through_json(ph):
    r = _render(ph, "LAT", seed=2, distractors=1)
    again = RenderTruth.model_validate_json(r.truth.model_dump_json())
    assert again == r.truth
    np.testing.assert_array_equal(again.K_array(), _K("LAT"))
    assert again.phantom_sha256 == ph.sha256()


def test_cylinder_body_renders(ph):
    cyl = ph.model_copy(update={"body": ph.body.model_copy(update={"shape": "cylinder",
                                                                     "size_mm": (120.0, 120.0, 110.0)})})
    r = _render(cyl, "AP", noise=False, background_amplitude=0.0)
    assert _centroid_errors(r).max() < 0.02


def test_source_inside_the_body_counts_only_what_lies_ahead():
    C = np.array([0.0, 0.0, 0.0])  # at the centre of the box
    d = [np.array([0.0]), np.array([0.0]), np.array([1.0])]
    assert _box_chord(C, d, np.zeros(3), np.array([10.0, 10.0, 20.0]))[0] == pytest.approx(20.0)
    assert _cylinder_chord(C, d, np.zeros(3), 10.0, 20.0)[0] == pytest.approx(20.0)


def test_bad_camera_is_a_value_error(ph):
    R, t = view_pose("AP")
    with pytest.raises(ValueError, match="K must be"):
        render(ph, np.zeros((3, 3)), R, t, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="R must be"):
        render(ph, _K("AP"), 2 * R, t, rng=np.random.default_rng(0))


def test_cylinder_axis_ray_is_not_a_hole(ph):
    """With an integer principal point one pixel's ray runs exactly along the cylinder's axis."""
    cyl = ph.model_copy(update={"body": ph.body.model_copy(update={"shape": "cylinder"})})
    R, t = view_pose("AP")
    r = render(cyl, intrinsics(4800, 512.0, 500.0), R, t, settings=RenderSettings(
        noise=False, background_amplitude=0.0, detector_blur_px=0.0, focal_spot_mm=0.0),
        rng=np.random.default_rng(0))
    centre = float(r.image[500, 512])
    around = r.image[497:504, 509:516].astype(float)
    assert abs(centre - np.median(around)) <= 2
