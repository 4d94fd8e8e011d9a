"""Synthetic matching cases with ground truth: detections of a phantom from a random C-arm pose.

Shared by the matching tests and ``benchmarks/match.py``. Phantoms are built in the conventions'
frame (AP beam +z, LAT beam +x); the matcher may be handed the same phantom in another file frame
(``phantom_designs.in_frame``): the detections and the truth ids do not change.
"""

from __future__ import annotations

import math

import numpy as np

from carmcheck.geometry.projection import intrinsics, project, rotation_x, rotation_y, rotation_z
from carmcheck.match.matcher import MatchResult, match_bbs
from carmcheck.match.phantom import BB, Phantom, ViewBeam

R_NOMINAL = {"AP": np.eye(3), "LAT": rotation_y(-math.pi / 2)}
IMAGE = (1024, 1024)
#: a detector does not separate a blob this close to a BB's shadow, and a BB-sized blob where a
#: hidden BB should be is that BB as far as any matcher can tell (docs/matching.md)
DISTRACTOR_CLEARANCE_PX = 12.0


def random_phantom(rng, *, n=32, n_large=8, size_mm=120.0, name="test-random", views=False) -> Phantom:
    """A size-coded random phantom: BBs apart in 3D and in the AP (x, y) and LAT (y, z) planes;
    ``views`` declares the conventions' AP (+z) and LAT (+x) beams."""
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(-size_mm / 2, size_mm / 2, 3)
        if all(
            np.linalg.norm(p - q) >= 14 and np.linalg.norm((p - q)[:2]) >= 9 and np.linalg.norm((p - q)[1:]) >= 9
            for q in pts
        ):
            pts.append(p)
    large = set(rng.choice(n, n_large, replace=False).tolist())
    bbs = [
        BB(id=f"B{k + 1:02d}", xyz_mm=tuple(float(v) for v in p), diameter_mm=4.0 if k in large else 2.0)
        for k, p in enumerate(pts)
    ]
    vw = {"AP": ViewBeam(beam=(0.0, 0.0, 1.0)), "LAT": ViewBeam(beam=(1.0, 0.0, 0.0))} if views else None
    return Phantom(name=name, bbs=bbs, views=vw)


def random_pose(rng, view, *, max_tilt_deg=20.0, d_range=(450.0, 750.0), shift_mm=15.0):
    tilt = np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, 2))
    R = rotation_z(rng.uniform(0, 2 * math.pi)) @ rotation_x(tilt[0]) @ rotation_y(tilt[1]) @ R_NOMINAL[view]
    t = np.array([*rng.uniform(-shift_mm, shift_mm, 2), rng.uniform(*d_range)])
    return R, t


def make_case(
    rng,
    phantom,
    *,
    view=None,
    drop_frac=(0.0, 0.25),
    n_distractors=(0, 10),
    noise_px=(0.05, 0.3),
    f_err=0.05,
    pp_err_px=30.0,
    max_tilt_deg=20.0,
    d_range=(450.0, 750.0),
    diameter_noise=0.05,
    k1=0.0,
    twins=(),
):
    """Detections of ``phantom`` from a random pose; returns a dict with inputs and truth.

    ``twins``: motions of the phantom (carmcheck.match.symmetry.Motion); when given, each
    distractor goes, if it can, where a twin of the true pose (the pose composed with one of
    them, chosen at random) projects a BB, with that BB's shadow size: the adversarial case.
    Distractors stay DISTRACTOR_CLEARANCE_PX from every BB's projection, hidden BBs included.
    """
    view = view or ("AP", "LAT")[int(rng.integers(2))]
    f_true = rng.uniform(4700, 4900)
    K_true = intrinsics(f_true, 511.5 + rng.uniform(-20, 20), 511.5 + rng.uniform(-20, 20))
    X = phantom.xyz_mm
    for _ in range(200):
        R, t = random_pose(rng, view, max_tilt_deg=max_tilt_deg, d_range=d_range)
        uv = project(K_true, R, t, X)
        inside = np.all((uv > 20) & (uv < np.array(IMAGE[::-1]) - 20), axis=1)
        if inside.mean() >= 1 - drop_frac[1] - 1e-9:
            break
    else:  # pragma: no cover - the pose ranges above always leave room
        raise RuntimeError("no pose keeps the phantom in the image")
    if k1:
        uv = _distort(uv, K_true, k1)
    n_bb = len(X)
    target_drop = int(math.floor(rng.uniform(*drop_frac) * n_bb))
    keep = inside.copy()
    extra = max(0, target_drop - int((~inside).sum()))
    if extra:
        keep[rng.choice(np.nonzero(inside)[0], extra, replace=False)] = False
    depth = (X @ R.T + t)[:, 2]
    diam = phantom.diameters_mm * f_true / depth
    pts = uv[keep] + rng.normal(0, rng.uniform(*noise_px), (int(keep.sum()), 2))
    dia = diam[keep] * np.exp(rng.normal(0, diameter_noise, int(keep.sum())))
    truth = [phantom.bbs[i].id for i in np.nonzero(keep)[0]]
    n_dis = int(rng.integers(n_distractors[0], n_distractors[1] + 1))
    spots = _twin_spots(rng, phantom, K_true, R, t, twins, k1) if twins else []
    dpts, ddia = [], []
    tries = 0
    while len(dpts) < n_dis and tries < 10_000:
        tries += 1
        twin = bool(spots)
        p, size = spots.pop() if twin else (rng.uniform(20, 1004, 2), None)
        if not np.all((p > 20) & (p < 1004)):
            continue
        if np.all(np.linalg.norm(uv - p, axis=1) > DISTRACTOR_CLEARANCE_PX) and all(
            np.linalg.norm(p - q) > DISTRACTOR_CLEARANCE_PX for q in dpts
        ):
            dpts.append(p)
            if twin:
                ddia.append(size * math.exp(rng.normal(0, diameter_noise)))
            else:
                ddia.append(float(rng.choice(diam)) * rng.uniform(0.8, 1.2))
    points = np.vstack([pts, np.reshape(dpts, (-1, 2))])
    diameters = np.concatenate([dia, ddia])
    truth = truth + [None] * len(dpts)
    order = rng.permutation(len(points))
    f_guess = f_true * (1 + rng.uniform(-f_err, f_err))
    K_guess = intrinsics(f_guess, 511.5 + rng.uniform(-pp_err_px, pp_err_px), 511.5 + rng.uniform(-pp_err_px, pp_err_px))
    return dict(
        points=points[order],
        diameters=diameters[order],
        truth=[truth[k] for k in order],
        K_guess=K_guess,
        K_true=K_true,
        view=view,
        R=R,
        t=t,
        kept=keep,
    )


def _distort(uv, K_true, k1):
    """Radial distortion about the principal point, normalised coordinates (conventions.md)."""
    c, f = K_true[:2, 2], K_true[0, 0]
    n = (uv - c) / f
    return c + n * (1 + k1 * np.sum(n * n, axis=1, keepdims=True)) * f


def _twin_spots(rng, phantom, K, R, t, twins, k1):
    """(position, shadow diameter) of the BBs a twin of the true pose shows where no BB is."""
    g = twins[int(rng.integers(len(twins)))]
    Rt, tt = R @ g.R, R @ g.t + t
    X = phantom.xyz_mm
    uv = project(K, Rt, tt, X)
    if k1:
        uv = _distort(uv, K, k1)
    z = (X @ Rt.T + tt)[:, 2]
    size = phantom.diameters_mm * K[0, 0] / z
    spots = [(uv[i], float(size[i])) for i in rng.permutation(len(X))]
    return spots


def run(case, phantom, **kw) -> MatchResult:
    return match_bbs(
        case["points"], phantom, case["K_guess"], diameters_px=case["diameters"], image_shape=IMAGE, **kw
    )


def wrong_ids(res: MatchResult, truth) -> int:
    return sum(1 for got, want in zip(res.ids, truth) if got is not None and got != want)


def symmetric_phantom(rng, *, axis="z") -> Phantom:
    """A phantom with a two-fold rotation symmetry (180 deg about ``axis``), sizes included."""
    half = random_phantom(rng, n=16, n_large=4, name="half")
    flip = {"z": np.array([-1.0, -1.0, 1.0]), "y": np.array([-1.0, 1.0, -1.0])}[axis]
    bbs = []
    for b in half.bbs:
        bbs.append(BB(id=b.id + "a", xyz_mm=b.xyz_mm, diameter_mm=b.diameter_mm))
        bbs.append(BB(id=b.id + "b", xyz_mm=tuple(np.array(b.xyz_mm) * flip), diameter_mm=b.diameter_mm))
    return Phantom(name=f"symmetric-{axis}", bbs=bbs)
