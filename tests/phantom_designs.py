"""Phantom designs for the matching tests and benchmark: helix, two planes, two rings, n-fold.

Every design is built in the conventions' frame (docs/conventions.md: AP beam along +z, LAT along
+x, the phantom centred on the isocentre) so that ``test_match.make_case`` can image it; a
vendor's file of the same phantom is ``in_frame(design, Q)``, its coordinates rotated by Q.
"""

from __future__ import annotations

import math

import numpy as np

from carmcheck.geometry.projection import rodrigues
from carmcheck.match.phantom import BB, Phantom, ViewBeam

BEAMS = {"AP": (0.0, 0.0, 1.0), "LAT": (1.0, 0.0, 0.0)}


def _phantom(name: str, X: np.ndarray, diam: np.ndarray, *, prefix: str = "B", views: bool = False) -> Phantom:
    bbs = [
        BB(id=f"{prefix}{k + 1:02d}", xyz_mm=tuple(float(round(v, 6)) + 0.0 for v in p), diameter_mm=float(d))
        for k, (p, d) in enumerate(zip(X, diam))
    ]
    vw = {v: ViewBeam(beam=b) for v, b in BEAMS.items()} if views else None
    return Phantom(name=name, bbs=bbs, views=vw)


def size_code(n: int, n_large: int, window: int, rng) -> np.ndarray:
    """A 0/1 code of length n with n_large ones whose windows of ``window`` are all different,
    read forwards and backwards (PDS-2's idea: a run of beads tells where it sits on the helix)."""
    for _ in range(20000):
        c = np.zeros(n, int)
        c[rng.choice(n, n_large, replace=False)] = 1
        words = {tuple(c[k : k + window]) for k in range(n - window + 1)}
        back = {tuple(c[::-1][k : k + window]) for k in range(n - window + 1)}
        if len(words) == n - window + 1 and not words & back:
            return c
    raise RuntimeError("no code found")  # pragma: no cover - the search always succeeds


def helix(*, n: int = 32, turns: float = 2.0, radius_mm: float = 35.0, pitch_mm: float = 3.0,
          code: np.ndarray | None = None, name: str = "helix") -> Phantom:
    """BBs on an exact helix about z (centred), 2 mm small / 4 mm large as ``code`` says."""
    k = np.arange(n) - (n - 1) / 2
    th = k * 2 * math.pi * turns / n
    X = np.stack([radius_mm * np.cos(th), radius_mm * np.sin(th), k * pitch_mm], axis=1)
    code = np.zeros(n, int) if code is None else np.asarray(code)
    return _phantom(name, X, np.where(code == 1, 4.0, 2.0), prefix="H")


def coded_helix(rng=None) -> Phantom:
    """The benchmark's helix: 32 BBs, 12 large, every run of 8 beads unique both ways."""
    rng = np.random.default_rng(16) if rng is None else rng
    return helix(code=size_code(32, 12, 8, rng), name="helix-coded")


def helix_4_large() -> Phantom:
    """32 BBs, 4 large (the issue's helix): geometrically 2-fold symmetric, the sizes break it."""
    code = np.zeros(32, int)
    code[[2, 9, 19, 27]] = 1
    return helix(code=code, name="helix-4-large")


def two_plane(rng=None, *, n_per_plane: int = 22, gap_mm: float = 70.0, side_mm: float = 90.0) -> Phantom:
    """Two parallel plates (normal z, ``gap_mm`` apart) of ``n_per_plane`` BBs each at irregular
    positions, 5 large per plate; no two BBs closer than 12 mm in a plate or 8 mm across the
    plates seen along z (their AP shadows stay apart)."""
    rng = np.random.default_rng(44) if rng is None else rng
    pts: list[np.ndarray] = []
    diam: list[float] = []
    for z in (-gap_mm / 2, gap_mm / 2):
        plate: list[np.ndarray] = []
        while len(plate) < n_per_plane:
            p = np.array([*rng.uniform(-side_mm / 2, side_mm / 2, 2), z])
            if all(np.linalg.norm(p - q) >= 12 for q in plate) and all(np.linalg.norm((p - q)[:2]) >= 8 for q in pts):
                plate.append(p)
        large = set(rng.choice(n_per_plane, 5, replace=False).tolist())
        pts += plate
        diam += [4.0 if k in large else 2.0 for k in range(n_per_plane)]
    return _phantom("two-plane", np.array(pts), np.array(diam), prefix="P")


def grid_plates(rng=None, *, gap_mm: float = 70.0, pitch_mm: float = 15.0) -> Phantom:
    """Two plates with a 5 x 5 grid each (3 holes, 4 large BBs per plate), the second grid offset
    by half a pitch: a grid maps onto itself shifted by a pitch, so only the holes and the large
    BBs tell where it sits (many near-symmetries)."""
    rng = np.random.default_rng(44) if rng is None else rng
    g = (np.arange(5) - 2) * pitch_mm
    pts, diam = [], []
    for z, off in ((-gap_mm / 2, 0.0), (gap_mm / 2, pitch_mm / 2)):
        grid = np.array([(x + off, y + off, z) for y in g for x in g])
        keep = np.sort(rng.choice(25, 22, replace=False))
        large = set(rng.choice(22, 4, replace=False).tolist())
        pts.append(grid[keep])
        diam += [4.0 if k in large else 2.0 for k in range(22)]
    return _phantom("grid-plates", np.concatenate(pts), np.array(diam), prefix="G")


def two_rings(rng=None, *, n_per_ring: int = 12, radius_mm: float = 45.0, gap_mm: float = 60.0) -> Phantom:
    """A CBCT-style phantom: two rings of BBs about z (the second turned by half a step), size
    coded (4 large per ring) so that no rotation of the rings keeps every size."""
    rng = np.random.default_rng(12) if rng is None else rng
    pts, diam = [], []
    for z, off in ((-gap_mm / 2, 0.0), (gap_mm / 2, 0.5)):
        th = (np.arange(n_per_ring) + off) * 2 * math.pi / n_per_ring
        pts.append(np.stack([radius_mm * np.cos(th), radius_mm * np.sin(th), np.full(n_per_ring, z)], axis=1))
        large = set(rng.choice(n_per_ring, 4, replace=False).tolist())
        diam += [4.0 if k in large else 2.0 for k in range(n_per_ring)]
    return _phantom("two-rings", np.concatenate(pts), np.array(diam), prefix="R")


def n_fold(rng, fold: int, *, n_orbits: int = 10, sizes_break: bool = False, axis=(0.0, 0.0, 1.0)) -> Phantom:
    """An exact ``fold``-fold design: ``n_orbits`` random BBs turned about ``axis`` through the
    origin; ``sizes_break`` makes one orbit's first BB large and the rest of it small, so only
    the sizes tell the copies apart."""
    ax = np.asarray(axis, float) / np.linalg.norm(axis)
    seed = []
    while len(seed) < n_orbits:
        p = rng.uniform(-40, 40, 3)
        if np.linalg.norm(np.cross(p, ax)) < 15:  # near the axis the copies crowd together
            continue
        copies = [rodrigues(ax * 2 * math.pi * k / fold) @ p for k in range(fold)]
        if all(np.linalg.norm(c - q) >= 12 for q in [c2 for s in seed for c2 in s] for c in copies):
            seed.append(copies)
    X = np.array([c for orbit in seed for c in orbit])
    large = np.array([(o % 3 == 0) for o in range(n_orbits) for _ in range(fold)])
    diam = np.where(large, 4.0, 2.0)
    if sizes_break:
        # orbit 1 (small) gets one large copy: the rotation now moves a large BB onto a small one
        diam[fold * 1] = 4.0
    return _phantom(f"{fold}-fold{'-coded' if sizes_break else ''}", X, diam)


def random_rotation(rng) -> np.ndarray:
    """A uniformly distributed rotation (3, 3)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def in_frame(ph: Phantom, Q: np.ndarray, *, shift_mm=(0.0, 0.0, 0.0), views: bool = True,
             name: str | None = None) -> Phantom:
    """The same phantom in another file frame: coordinates ``Q X + shift_mm`` (and the declared
    beams ``Q b``); ``views`` declares the conventions' AP/LAT beams as seen in the new frame."""
    bbs = [
        BB(id=b.id, xyz_mm=tuple(float(v) for v in Q @ np.array(b.xyz_mm) + np.asarray(shift_mm, float)),
           diameter_mm=b.diameter_mm, material=b.material)
        for b in ph.bbs
    ]
    vw = {v: ViewBeam(beam=tuple(float(c) for c in Q @ np.array(b))) for v, b in BEAMS.items()} if views else None
    return Phantom(name=name or ph.name, description=ph.description, bbs=bbs, views=vw)
