"""Monte Carlo benchmark: the batched numpy engine beside the per-trial OpenCV reference.

Run from the repository root::

    python benchmarks/montecarlo.py            # full run (a few minutes on a loaded machine)
    python benchmarks/montecarlo.py --quick    # smaller reference sample, shorter scaling sweeps

Both engines run in this one process, single-threaded (OMP/OPENBLAS/MKL threads = 1, set below
before numpy is imported), on the same inputs and the same random draws. Printed:

1. side by side on the paper's simulation scene and on four "real-like" AP/LAT pairs (32 BBs per
   view, noisy observations, so the PnP minimum is not exact): time per trial of each engine, the
   ratio, and the largest difference in RMSE (mm) and reprojection (px) between them;
2. the paper-scale study of one unit, batched: 7 focal levels x 4 principal-point levels x 1000
   trials x 4 pairs = 112 000 trials, and the reference's time for it extrapolated from (1);
3. how the batched time grows with trials, BB count and pairs.

``OPENBLAS_CORETYPE`` / ``OPENBLAS_L2_SIZE`` (set on some machines for old OpenBLAS builds) slow a
current numpy; unset both for the benchmark command alone (see the environment notes).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from carmcheck.geometry.projection import intrinsics, project, rotation_x, rotation_y, rotation_z  # noqa: E402
from carmcheck.study.montecarlo import (  # noqa: E402
    PairData,
    ViewData,
    draw_perturbations,
    run_level,
    run_levels,
    study_rngs,
)
from carmcheck.study.simulation import SimulationParams, build_scene  # noqa: E402

FOCAL_LEVELS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0)
PP_LEVELS = (20.0, 50.0, 100.0, 200.0)


def real_like_pair(seed: int, n_bbs: int = 32, noise_px: float = 0.15) -> PairData:
    """An AP/LAT pair like the paper's real data: f 4800 / 4850 px, 1024^2, n_bbs BBs.

    BBs in an 80 mm box, each view posed a few degrees off the ideal AP/LAT geometry with the
    source ~600 mm from the isocentre, observations = exact projections + Gaussian noise; the
    baseline pose is the PnP solution with the baseline intrinsics (what ``perturb`` starts from).
    """
    from carmcheck.geometry.pnp import solve_pnp

    rng = np.random.default_rng(seed)
    X = rng.uniform(-40.0, 40.0, size=(n_bbs, 3))
    views = []
    for f, base in ((4800.0, np.eye(3)), (4850.0, rotation_y(-np.pi / 2))):
        K = intrinsics(f, 511.5 + rng.normal(0, 5), 511.5 + rng.normal(0, 5))
        tilt = np.deg2rad(rng.uniform(-4, 4, size=3))
        R = rotation_z(tilt[2]) @ rotation_y(tilt[1]) @ rotation_x(tilt[0]) @ base
        t = np.array([rng.normal(0, 5), rng.normal(0, 5), 600.0 + rng.normal(0, 20)])
        x = project(K, R, t, X) + rng.normal(0, noise_px, size=(n_bbs, 2))
        res = solve_pnp(K, X, x, R0=R, t0=t)
        assert res.ok, res.reason
        views.append(ViewData(K, X, x, res.R, res.t))
    return PairData.same_points(*views)


def sim_pair() -> PairData:
    return build_scene(SimulationParams()).pair()


def _time(fn, repeat: int = 1) -> tuple[float, object]:
    """Best CPU time (process_time: the machine may be shared) of ``repeat`` runs, and the result."""
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def side_by_side(name: str, pair: PairData, trials: int, levels, seed: int = 0) -> dict:
    draws = draw_perturbations(study_rngs(seed).perturbations, trials)
    t_ref = t_bat = 0.0
    d_rmse = d_rep = 0.0
    n = 0
    for focal_px, pp_px in levels:
        tr, ref = _time(lambda: run_level(pair, focal_px, pp_px, draws, engine="opencv"))
        tb, bat = _time(lambda: run_level(pair, focal_px, pp_px, draws, engine="batched"), repeat=3)
        assert np.array_equal(ref.failed, bat.failed), "engines disagree on which trials failed"
        ok = ~ref.failed
        d_rmse = max(d_rmse, float(np.max(np.abs(ref.rmse_mm[ok] - bat.rmse_mm[ok]), initial=0)))
        d_rep = max(
            d_rep,
            float(np.max(np.abs(ref.reproj_ap_px[ok] - bat.reproj_ap_px[ok]), initial=0)),
            float(np.max(np.abs(ref.reproj_lat_px[ok] - bat.reproj_lat_px[ok]), initial=0)),
        )
        t_ref += tr
        t_bat += tb
        n += trials
    row = {
        "scene": name,
        "points": pair.eval_X_mm.shape[0],
        "trials": n,
        "ref_us": 1e6 * t_ref / n,
        "batched_us": 1e6 * t_bat / n,
        "ratio": t_ref / t_bat,
        "max_d_rmse_mm": d_rmse,
        "max_d_reproj_px": d_rep,
    }
    print(
        f"  {name:<14} {row['points']:>4} pts {n:>6} trials   reference {row['ref_us']:8.1f} us/trial"
        f"   batched {row['batched_us']:6.2f} us/trial   ratio {row['ratio']:6.1f}x (CPU time)"
        f"   max|dRMSE| {d_rmse:.1e} mm   max|dreproj| {d_rep:.1e} px",
        flush=True,
    )
    return row


def study_time(pairs, trials: int = 1000, focal=FOCAL_LEVELS, pp=PP_LEVELS, seed: int = 0) -> tuple[float, float]:
    """(wall, CPU) seconds for every level of every pair, batched, as simulate/perturb run them."""
    draws = draw_perturbations(study_rngs(seed).perturbations, trials)
    levels = [(f, c) for c in pp for f in focal]
    w0, c0 = time.perf_counter(), time.process_time()
    for pair in pairs:
        for lv in run_levels(pair, levels, draws, engine="batched"):
            assert lv.failed == 0
    return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller reference sample and sweeps")
    args = ap.parse_args()
    ref_trials = 50 if args.quick else 200

    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
          f"{os.cpu_count()} cpus, load average {os.getloadavg()[0]:.2f} (1 min) at start")
    for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        if var in os.environ:
            print(f"  note: {var}={os.environ[var]} is set; it slows numpy (unset it for this command)")
    import cv2

    print(f"opencv {cv2.__version__}, threads: BLAS/OMP 1, cv2.setNumThreads(1)")
    cv2.setNumThreads(1)

    print("\n1. side by side, same draws (levels: focal 100 and 700 px x pp 20 and 200 px)")
    levels = [(100.0, 20.0), (700.0, 200.0), (100.0, 200.0), (700.0, 20.0)]
    pairs = [real_like_pair(s) for s in range(4)]
    rows = [side_by_side("simulation", sim_pair(), ref_trials, levels)]
    for i, p in enumerate(pairs):
        rows.append(side_by_side(f"real-like #{i}", p, ref_trials, levels))
    real = [r for r in rows if r["scene"].startswith("real")]
    ref_us = float(np.mean([r["ref_us"] for r in real]))
    bat_us = float(np.mean([r["batched_us"] for r in real]))
    print(f"  real-like mean: reference {ref_us:.0f} us/trial, batched {bat_us:.2f} us/trial, "
          f"ratio {ref_us / bat_us:.1f}x")

    print("\n2. paper-scale study of one unit: 7 focal x 4 pp levels x 1000 trials x 4 pairs (32 BBs)")
    runs = [study_time(pairs) for _ in range(1 if args.quick else 3)]
    wall, cpu = min(r[0] for r in runs), min(r[1] for r in runs)
    print(f"  batched: {wall:.2f} s wall, {cpu:.2f} s CPU for 112 000 trials "
          f"({1e6 * cpu / 112000:.1f} us CPU/trial); reference extrapolated: "
          f"{ref_us * 112000 / 1e6:.0f} s", flush=True)

    print("\n3. scaling of the batched engine (real-like pairs, focal 400 px, pp 100 px; CPU time)")
    one = [pairs[0]]
    for T in (100, 1000, 10000) if args.quick else (100, 1000, 10000, 50000):
        _, s = study_time(one, T, (400.0,), (100.0,))
        print(f"  trials {T:>6}: {s * 1e3:8.1f} ms  ({1e6 * s / T:6.2f} us/trial)", flush=True)
    for n_bbs in (8, 16, 32, 64, 128):
        p = [real_like_pair(7, n_bbs=n_bbs)]
        _, s = study_time(p, 4000, (400.0,), (100.0,))
        print(f"  BBs {n_bbs:>4}: {s * 1e3:8.1f} ms per 4000 trials ({1e6 * s / 4000:6.2f} us/trial)",
              flush=True)
    many = pairs + [real_like_pair(10 + s) for s in range(4)]
    for k in (1, 2, 4, 8):
        _, s = study_time(many[:k], 4000, (400.0,), (100.0,))
        print(f"  pairs {k}: {s * 1e3:8.1f} ms per 4000 trials each ({s / k * 1e3:6.1f} ms/pair)",
              flush=True)
    print(f"\nload average at end: {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()
