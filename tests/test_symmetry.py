"""carmcheck.match.symmetry: a phantom's symmetries and near-symmetries, against a slow reference."""

from __future__ import annotations

import math
from itertools import permutations

import numpy as np
import phantom_designs as pd
import pytest
from match_cases import random_phantom, symmetric_phantom

from carmcheck.geometry.projection import kabsch, rodrigues
from carmcheck.match.phantom import default_phantom
from carmcheck.match.symmetry import describe_motion, near_symmetries, symmetry_report


def _reference(X: np.ndarray, tol: float, k: int) -> set[tuple]:
    """Every triangle of BBs against every congruent one, each motion refitted on what it maps."""
    M = len(X)
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    found, seen = set(), set()
    tris = np.array(list(permutations(range(M), 3)))
    sides = np.stack([D[tris[:, 0], tris[:, 1]], D[tris[:, 0], tris[:, 2]], D[tris[:, 1], tris[:, 2]]], axis=1)
    for a, b, c in [t for t in tris if t[0] < t[1] < t[2]]:
        congruent = np.abs(sides - [D[a, b], D[a, c], D[b, c]]).max(axis=1) <= 2 * tol
        for i, j, l in tris[congruent]:
            R, t = kabsch(X[[a, b, c]], X[[i, j, l]])
            d = np.linalg.norm((X @ R.T + t)[:, None] - X[None], axis=2)
            rough = tuple(np.where(d.min(axis=1) <= 2 * tol, d.argmin(axis=1), -1))
            if rough in seen:
                continue  # the same motion from another of its triangles
            seen.add(rough)
            for _ in range(4):
                Y = X @ R.T + t
                d = np.linalg.norm(Y[:, None] - X[None], axis=2)
                near = d.min(axis=1) <= 2 * tol
                if near.sum() < 3:
                    break
                R, t = kabsch(X[near], X[d.argmin(axis=1)[near]])
            d = np.linalg.norm((X @ R.T + t)[:, None] - X[None], axis=2)
            perm = np.where(d.min(axis=1) <= tol, d.argmin(axis=1), -1)
            if (perm >= 0).sum() >= k and not np.array_equal(perm, np.arange(M)):
                found.add(tuple(perm))
    return found


def _small(rng, fold: int, n_orbits: int) -> np.ndarray:
    return pd.n_fold(rng, fold, n_orbits=n_orbits).xyz_mm


@pytest.mark.parametrize("fold, orbits", [(2, 5), (3, 4), (4, 3)])
def test_exact_n_fold_designs_as_the_reference(fold, orbits):
    X = _small(np.random.default_rng(fold), fold, orbits)
    M = len(X)
    fast = {tuple(g.perm) for g in near_symmetries(X, tol_mm=0.5, min_support=M // 2)}
    assert fast == _reference(X, 0.5, M // 2)
    full = [g for g in near_symmetries(X, tol_mm=0.5, min_support=M)]
    assert len(full) == fold - 1  # the rotations of the cyclic group but the identity


def test_a_short_helix_and_a_random_cloud_as_the_reference():
    h = pd.helix(n=10, turns=1.0, radius_mm=30.0, pitch_mm=6.0).xyz_mm
    fast = {tuple(g.perm) for g in near_symmetries(h, tol_mm=0.5, min_support=6)}
    ref = _reference(h, 0.5, 6)
    assert fast == ref and len(ref) >= 8  # screws by 1-4 steps both ways, and the 2-fold flips
    X = random_phantom(np.random.default_rng(2), n=10, n_large=3).xyz_mm
    assert near_symmetries(X, tol_mm=0.5, min_support=5) == [] and _reference(X, 0.5, 5) == set()


def test_descriptions_name_the_axis_the_order_and_the_screw():
    rng = np.random.default_rng(4)
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    ph = pd.n_fold(rng, 3, n_orbits=6, axis=tuple(axis))
    (g, _) = near_symmetries(ph.xyz_mm, tol_mm=0.5, min_support=len(ph.bbs))
    s = describe_motion(g, ph.xyz_mm, ph.diameters_mm, ph.ids)
    assert s.kind == "rotation" and s.order == 3 and s.angle_deg == pytest.approx(120.0, abs=1e-6)
    assert abs(np.dot(s.axis, axis)) == pytest.approx(1.0, abs=1e-6)
    assert np.linalg.norm(np.cross(np.array(s.point_mm), axis)) < 1e-6  # the axis passes the origin
    assert s.mapped == s.of == len(ph.bbs) and s.size_breaks == 0 and len(s.moves) == len(ph.bbs)
    helix = pd.helix(n=16, turns=2.0, radius_mm=30.0, pitch_mm=4.0)
    screws = [describe_motion(m, helix.xyz_mm, helix.diameters_mm, helix.ids)
              for m in near_symmetries(helix.xyz_mm, tol_mm=0.5, min_support=15)]
    one_step = [s for s in screws if s.kind == "screw" and s.mapped == 15]
    assert len(one_step) == 2  # one step up, one down
    assert all(s.angle_deg == pytest.approx(45.0) and abs(s.shift_mm) == pytest.approx(4.0) for s in one_step)
    # two copies of a cluster 40 mm apart: a translation mapping half the BBs
    c = random_phantom(np.random.default_rng(5), n=8, n_large=2, size_mm=30.0).xyz_mm
    X = np.vstack([c, c + [40.0, 0.0, 0.0]])
    shifts = [describe_motion(m, X, np.full(16, 2.0), [f"T{k}" for k in range(16)])
              for m in near_symmetries(X, tol_mm=0.5, min_support=8)]
    assert sorted((s.kind, round(s.shift_mm, 6), round(s.axis[0], 6)) for s in shifts) == [
        ("translation", 40.0, -1.0), ("translation", 40.0, 1.0)]  # there and back


def test_the_motions_do_not_depend_on_the_frame():
    ph = pd.coded_helix()
    rng = np.random.default_rng(6)
    Q, shift = pd.random_rotation(rng), rng.uniform(-50, 50, 3)
    a = {tuple(g.perm) for g in near_symmetries(ph.xyz_mm, tol_mm=0.5, min_support=24)}
    Y = ph.xyz_mm @ Q.T + shift
    moved = near_symmetries(Y, tol_mm=0.5, min_support=24)  # from the cache, conjugated
    assert {tuple(g.perm) for g in moved} == a and len(a) == 33
    for g in moved:
        m = g.perm >= 0
        assert np.abs(Y[m] @ g.R.T + g.t - Y[g.perm[m]]).max() <= 0.5
    from carmcheck.match import symmetry

    symmetry._CACHE.clear()
    assert {tuple(g.perm) for g in near_symmetries(Y, tol_mm=0.5, min_support=24)} == a  # computed afresh


def test_tolerance_and_cache():
    ph = symmetric_phantom(np.random.default_rng(5))
    X = ph.xyz_mm
    assert len(near_symmetries(X, tol_mm=0.5, min_support=len(X))) == 1
    assert near_symmetries(X, tol_mm=0.5, min_support=len(X)) is near_symmetries(X.copy(), tol_mm=0.5, min_support=len(X))
    # one BB moved 0.8 mm: no longer a symmetry at 0.5 mm, still one of 31 of the 32 BBs
    Y = X.copy()
    Y[0] += [0.8, 0.0, 0.0]
    assert near_symmetries(Y, tol_mm=0.5, min_support=len(Y)) == []
    (g,) = near_symmetries(Y, tol_mm=0.5, min_support=len(Y) - 2)
    assert g.support == len(Y) - 2  # the moved BB and its partner land nowhere


def test_reports_of_the_benchmark_designs():
    d = default_phantom()
    r = symmetry_report(d.xyz_mm, d.diameters_mm, d.ids)
    assert r.with_sizes == r.geometry_only == r.near == []
    h = pd.coded_helix()
    r = symmetry_report(h.xyz_mm, h.diameters_mm, h.ids)
    # the helix's 2-fold flip is a symmetry of the positions that the size code breaks
    assert r.with_sizes == [] and [(s.order, s.size_breaks > 0) for s in r.geometry_only] == [(2, True)]
    assert len(r.near) == 32 and all(s.size_breaks > 0 for s in r.near)
    rings = pd.two_rings()
    r = symmetry_report(rings.xyz_mm, rings.diameters_mm, rings.ids)
    assert r.with_sizes == [] and len(r.geometry_only) == 23  # the dihedral group of 24, less the identity
    sym = symmetric_phantom(np.random.default_rng(5))
    r = symmetry_report(sym.xyz_mm, sym.diameters_mm, sym.ids)
    assert [s.order for s in r.with_sizes] == [2] and r.geometry_only == []


def test_a_rotation_about_an_axis_through_two_bbs_is_found():
    # two BBs on the axis stay put: the triangle (a, b, c) maps onto (a, b, l)
    rng = np.random.default_rng(8)
    on_axis = np.array([[0.0, 0.0, -30.0], [0.0, 0.0, 25.0]])
    ring = [rodrigues(np.array([0.0, 0.0, 2 * math.pi * k / 3])) @ p for p in rng.uniform(-30, 30, (4, 3))
            for k in range(3)]
    X = np.vstack([on_axis, ring])
    (g, h) = near_symmetries(X, tol_mm=0.5, min_support=len(X))
    assert g.perm[0] == 0 and g.perm[1] == 1 and h.perm[0] == 0
