"""Synthetic AP/LAT observations of a random 3D BB phantom (shared by issue-6 tests).

Projections are exact pinhole projections (plus optional Gaussian noise) with the AP/LAT poses
of docs/conventions.md, so every number a test checks has a known ground truth.
"""

from __future__ import annotations

import numpy as np

from carmcheck.geometry import projection as geometry
from carmcheck.match.phantom import BB, Phantom

R_LAT = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def random_phantom(n: int = 32, *, seed: int = 1, size_mm: float = 100.0) -> Phantom:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-size_mm / 2, size_mm / 2, size=(n, 3))
    return Phantom(
        name=f"synthetic-{n}",
        bbs=[
            BB(id=f"B{i:02d}", xyz_mm=tuple(map(float, x)), diameter_mm=2.0 + 2.0 * (i % 2))
            for i, x in enumerate(X)
        ],
    )


def pose(view: str, *, d_mm: float = 600.0, tilt_deg: float = 0.0, shift_mm=(0.0, 0.0, 0.0)):
    """Pose (R, t) of a view; ``tilt_deg`` tilts the phantom about y, ``shift_mm`` moves it."""
    R_tilt = geometry.rotation_y(np.deg2rad(tilt_deg))
    R_view = np.eye(3) if view == "AP" else R_LAT
    R = R_view @ R_tilt
    t = np.array([0.0, 0.0, d_mm]) + R_view @ np.asarray(shift_mm, float)
    return R, t


def observe(phantom: Phantom, K, R, t, *, noise_px: float = 0.0, seed: int = 0, drop=()):
    rng = np.random.default_rng(seed)
    ids = [i for i in phantom.ids if i not in set(drop)]
    X = phantom.xyz_mm[[phantom.index(i) for i in ids]]
    x = geometry.project(K, R, t, X)
    if noise_px:
        x = x + rng.normal(0.0, noise_px, size=x.shape)
    return ids, x
