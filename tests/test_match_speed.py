"""The faster internals of carmcheck.match.matcher give what the straightforward versions gave."""

from __future__ import annotations

import math

import numpy as np

from carmcheck.match import matcher as m
from carmcheck.match.phantom import default_phantom


def _scene(rng, n_det=30):
    ph = default_phantom()
    x = rng.uniform(100, 900, (n_det, 2))
    d = rng.uniform(12, 30, n_det)
    K = np.array([[4800.0, 0, 511.5], [0, 4800.0, 511.5], [0, 0, 1]])
    scene = m._Scene(x, ph.xyz_mm, ph.diameters_mm, d, K, (1024, 1024))
    return scene, d


def _phantom_triples_ref(scene, compat, tri):
    """The list-of-pairings version the broadcast one replaced."""
    a, b, c = tri
    ia, ib, ic = (np.nonzero(compat[k])[0] for k in (a, b, c))
    g = np.stack(np.meshgrid(ia, ib, ic, indexing="ij"), axis=-1).reshape(-1, 3)
    return g[(g[:, 0] != g[:, 1]) & (g[:, 0] != g[:, 2]) & (g[:, 1] != g[:, 2])]


def _size_votes_ref(d, D):
    classes = np.unique(np.round(D, 6))
    v = np.log(d)[:, None] - np.log(classes)[None, :]
    cands = np.unique(v.ravel())
    inside = np.abs(v[None, :, :] - cands[:, None, None]) <= m._SIZE_LOG_TOL
    support = inside.any(axis=2).sum(axis=1)
    out = []
    for k in np.argsort(-support, kind="stable"):
        mu = float(np.median(v[inside[k]]))
        if all(abs(mu - o) > m._SIZE_LOG_TOL for o in out):
            out.append(mu)
        if len(out) == 3:
            break
    return out


def test_phantom_triples_as_the_reference():
    rng = np.random.default_rng(0)
    for _ in range(2):
        scene, d = _scene(rng)
        for mu in [*m._size_votes(d, scene.D), None]:
            compat = m._compat(scene, mu)
            for _ in range(40):
                tri = tuple(int(v) for v in rng.choice(scene.N, 3, replace=False))
                got = m._phantom_triples(scene, compat, tri)
                want = _phantom_triples_ref(scene, compat, tri)
                assert got.shape == want.shape and np.array_equal(got, want)


def test_size_votes_as_the_reference():
    rng = np.random.default_rng(1)
    D = default_phantom().diameters_mm
    for n in (3, 8, 30, 45):
        for _ in range(10):
            d = rng.uniform(8, 40, n)
            assert m._size_votes(d, D) == _size_votes_ref(d, D)


def test_p3p_frames_as_np_cross():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(200, 3, 3))
    e1 = P[:, 1] - P[:, 0]
    e1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    e3 = np.cross(e1, P[:, 2] - P[:, 0])
    e3 = e3 / np.linalg.norm(e3, axis=1, keepdims=True)
    want = np.stack([e1, np.cross(e3, e1), e3], axis=2)
    assert np.array_equal(m._frames(P), want)


def test_spread_subset_cached_and_read_only():
    X = default_phantom().xyz_mm
    a, b = m._spread_subset(X, 12), m._spread_subset(X.copy(), 12)
    assert a is b and not a.flags.writeable
    assert np.array_equal(a, m._spread_subset_uncached(X, 12))


def test_median_as_numpy():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 7, 10, 31):
        for _ in range(20):
            a = rng.normal(size=n) * rng.uniform(0.1, 100)
            assert m._median(a) == float(np.median(a))
    assert math.isnan(m._median(np.array([1.0, math.nan, 2.0])))
