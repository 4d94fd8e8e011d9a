"""Rendering benchmark: time of one 1024 x 1024 radiograph, its stages, and the geometric accuracy.

Run from the repository root::

    python benchmarks/render.py            # 20 renders per configuration
    python benchmarks/render.py --quick    # 5

Single-threaded BLAS/OpenCV (set below) so the figure is one core's. CPU time (process time) is
the figure to compare with the 1 s budget on a machine shared with other jobs; wall time is shown
too. Also printed: the sphere-shadow centroid bias (Clackdoyle & Mennessier 2011) of the default
phantom at the sample geometry, computed from the exact chord field on a 40x-per-pixel grid, and
the noise-free background-corrected centroid error of the rendered images (tests/test_render.py's
estimator) with and without edge supersampling and the anatomy background.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from carmcheck.synth.fleet import NOMINAL_F_PX, view_pose  # noqa: E402
from carmcheck.geometry.projection import intrinsics, project  # noqa: E402
from carmcheck.match.phantom import default_phantom  # noqa: E402
from carmcheck.synth.render import RenderSettings, _Rays, _sphere_chord, render  # noqa: E402


def _timings(ph, n: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    configs = {
        "default (AP)": ("AP", RenderSettings()),
        "default (LAT)": ("LAT", RenderSettings()),
        "4 distractors, k1 = 2, 50 dead px": ("AP", RenderSettings(distractors=4, distortion_k1=2.0,
                                                                   dead_pixels=50)),
        "noise-free, no background": ("AP", RenderSettings(noise=False, background_amplitude=0.0)),
        "supersample 8": ("AP", RenderSettings(supersample=8)),
    }
    print(f"{'configuration':38s} {'cpu p50':>8s} {'cpu max':>8s} {'wall p50':>9s} {'wall max':>9s}  (s)")
    for name, (view, s) in configs.items():
        K = intrinsics(NOMINAL_F_PX[view], 511.5, 511.5)
        R, t = view_pose(view)
        render(ph, K, R, t, settings=s, rng=np.random.default_rng(0))  # warm-up (imports)
        cpu, wall = [], []
        for i in range(n):
            c0, w0 = time.process_time(), time.perf_counter()
            render(ph, K, R, t, settings=s, rng=np.random.default_rng(i))
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - w0)
        print(f"{name:38s} {np.median(cpu):8.3f} {max(cpu):8.3f} {np.median(wall):9.3f} {max(wall):9.3f}")


def _sphere_bias(ph) -> None:
    print("\nsphere-shadow centroid bias (exact chord field, 40 samples per pixel), px")
    for view in ("AP", "LAT"):
        K = intrinsics(NOMINAL_F_PX[view], 511.5, 511.5)
        R, t = view_pose(view)
        rays = _Rays(K, R, t, 0.0)
        p = project(K, R, t, ph.xyz_mm)
        for d_mm in (2.0, 4.0):
            out_L, out_T = [], []
            for i, bb in enumerate(ph.bbs):
                if bb.diameter_mm != d_mm:
                    continue
                r = d_mm / 2
                z = (R @ ph.xyz_mm[i] + t)[2]
                rp = K[0, 0] * r / z
                g = np.linspace(-rp - 2, rp + 2, int(2 * rp + 4) * 40)
                gx, gy = np.meshgrid(p[i, 0] + g, p[i, 1] + g)
                L, _ = _sphere_chord(rays.C, rays.directions(gx, gy), ph.xyz_mm[i], r)
                for w, out in ((L, out_L), (1 - np.exp(-0.8 * L), out_T)):
                    out.append(np.hypot((w * gx).sum() / w.sum() - p[i, 0], (w * gy).sum() / w.sum() - p[i, 1]))
            print(f"  {view:3s} {d_mm:g} mm: chord-weighted max {max(out_L):.4f} mean {np.mean(out_L):.4f}; "
                  f"(1 - T)-weighted max {max(out_T):.4f} mean {np.mean(out_T):.4f}")


def _centroids(ph) -> None:
    from test_render import _centroid_errors

    print("\nnoise-free rendered centroid error vs projected centre (ring-plane background), px")
    cases = {
        "default chain, no anatomy": dict(noise=False, background_amplitude=0.0),
        "  ... supersample 1": dict(noise=False, background_amplitude=0.0, supersample=1),
        "  ... distortion k1 = 2 (vs distorted centre)": dict(noise=False, background_amplitude=0.0,
                                                               distortion_k1=2.0),
        "default chain with anatomy (0.25)": dict(noise=False),
    }
    for name, kw in cases.items():
        row = []
        for view in ("AP", "LAT"):
            K = intrinsics(NOMINAL_F_PX[view], 511.5, 511.5)
            R, t = view_pose(view)
            r = render(ph, K, R, t, settings=RenderSettings(**kw), rng=np.random.default_rng(0))
            e = _centroid_errors(r)
            row.append(f"{view} max {e.max():.4f} mean {e.mean():.4f}")
        print(f"  {name:46s} " + "; ".join(row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    ph = default_phantom()
    _timings(ph, 5 if args.quick else 20)
    _sphere_bias(ph)
    _centroids(ph)


if __name__ == "__main__":
    main()
