"""Monte Carlo benchmark: the whole ``simulate`` process beside the per-trial OpenCV loop, in one run.

Run from the repository root (carmcheck installed in the active environment)::

    python benchmarks/montecarlo.py            # about a minute on a quiet machine
    python benchmarks/montecarlo.py --quick    # fewer repetitions and reference trials

Printed, with the load average before and after:

1. ``carmcheck simulate --json --trials 4000`` (the 28 default levels: 112 000 trials on the
   82-point scene) as a whole process with the default options, ``--runs`` times: least and
   median wall time, and CPU time;
2. the per-trial OpenCV reference loop (``run_level(engine="opencv")``, one thread) on the same
   scene and draws, in this process, and the ratio of its 112 000-trial time to (1);
3. the engine alone in this process (112 000 trials, 1 and 2 threads), and where its time goes;
4. the agreement of the two engines (largest RMSE and reprojection differences) on the
   simulation scene and on four real-like pairs (32 noisy BBs per view);
5. ``carmcheck perturb --serial E0284 --focal 500 --trials 1000 --json`` on the sample fleet (4
   pairs x 20 levels x 1000 = 80 000 trials) as a whole process.

Timing is noisy on a shared machine: compare the least times, and read them with the load.
"""

from __future__ import annotations

import os

#: the environment of the whole-process runs: the user's, untouched
USER_ENV = dict(os.environ)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # the in-process reference loop runs on one thread

import argparse  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import fleet_registry  # noqa: E402
from carmcheck.geometry.projection import intrinsics, project, rotation_x, rotation_y, rotation_z  # noqa: E402
from carmcheck.study import batched  # noqa: E402
from carmcheck.study.montecarlo import PairData, ViewData, draw_perturbations, run_level, study_rngs  # noqa: E402
from carmcheck.study.simulation import SimulationParams, build_scene, levels_of  # noqa: E402

TRIALS = 4000
N_LEVELS = 28
STUDY_TRIALS = TRIALS * N_LEVELS


def load() -> str:
    return f"load average {os.getloadavg()[0]:.2f} (1 min)"


def whole_process(argv: list[str], runs: int) -> tuple[list[float], list[float]]:
    """Wall and CPU (user + sys) seconds of ``runs`` runs of ``carmcheck argv``."""
    walls, cpus = [], []
    for _ in range(runs):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([*fleet_registry.entry(), *argv], env=USER_ENV, check=True,
                       stdout=subprocess.DEVNULL)
        walls.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
    return walls, cpus


def summary(walls: list[float], cpus: list[float]) -> str:
    return (f"wall least {min(walls):.3f} s, median {statistics.median(walls):.3f} s; "
            f"CPU least {min(cpus):.3f} s ({len(walls)} runs)")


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


def reference_loop(pair: PairData, draws: np.ndarray, levels) -> tuple[float, float, list]:
    """Wall and CPU seconds per trial of the OpenCV loop over ``levels``, and its results."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = [run_level(pair, f, c, draws, engine="opencv") for f, c in levels]
    n = draws.shape[0] * len(levels)
    return (time.perf_counter() - w0) / n, (time.process_time() - c0) / n, out


def agreement(pair: PairData, draws: np.ndarray, levels, ref: list) -> tuple[float, float]:
    """Largest |RMSE| (mm) and |reprojection| (px) difference between the engines."""
    d_rmse = d_rep = 0.0
    for (f, c), r in zip(levels, ref):
        b = run_level(pair, f, c, draws, engine="batched")
        assert np.array_equal(r.failed, b.failed), "the engines disagree on which trials failed"
        ok = ~r.failed
        d_rmse = max(d_rmse, float(np.max(np.abs(r.rmse_mm[ok] - b.rmse_mm[ok]), initial=0)))
        d_rep = max(d_rep, float(np.max(np.abs(r.reproj_ap_px[ok] - b.reproj_ap_px[ok]), initial=0)),
                    float(np.max(np.abs(r.reproj_lat_px[ok] - b.reproj_lat_px[ok]), initial=0)))
    return d_rmse, d_rep


def engine_alone(pair: PairData, draws: np.ndarray, levels, threads: int, repeat: int):
    """Least wall and CPU seconds of the engine on every level (``threads`` threads)."""
    best_w = best_c = np.inf
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        batched.run_levels_batched(pair, levels, draws, threads=threads)
        best_w = min(best_w, time.perf_counter() - w0)
        best_c = min(best_c, time.process_time() - c0)
    return best_w, best_c


def kernel_profile(pair: PairData, draws: np.ndarray, levels) -> dict[str, float]:
    """CPU seconds in the kernel's PnP and scoring and in the Python around them (1 thread)."""
    import cProfile
    import pstats

    prof = cProfile.Profile(time.process_time)
    c0 = time.process_time()
    prof.runcall(batched.run_levels_batched, pair, levels, draws, threads=1)
    total = time.process_time() - c0
    stats = pstats.Stats(prof).stats
    kern = {name: 0.0 for name in ("pnp", "score")}
    for (_, _, func), row in stats.items():
        for name in kern:
            if func == f"<built-in method carmcheck.study._kernel.{name}>":
                kern[name] += row[2]
    return {"total": total, **kern, "python": total - sum(kern.values())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and reference trials")
    ap.add_argument("--runs", type=int, default=None, help="whole-process runs (default 7, quick 3)")
    args = ap.parse_args()
    runs = args.runs or (3 if args.quick else 7)
    ref_trials = 50 if args.quick else 150

    import cv2

    cv2.setNumThreads(1)
    print(f"python {platform.python_version()}, numpy {np.__version__}, opencv {cv2.__version__}, "
          f"{platform.machine()}, {os.cpu_count()} cpus, engine threads {batched.engine_threads()}")
    print(f"start: {load()}")

    print(f"\n1. carmcheck simulate --json --trials {TRIALS} ({STUDY_TRIALS:,} trials, 82 points), "
          "whole process, default options")
    walls, cpus = whole_process(["simulate", "--json", "--trials", str(TRIALS)], runs)
    print(f"   {summary(walls, cpus)}   [{load()}]", flush=True)
    w1, c1 = whole_process(["simulate", "--json", "--trials", "1", "--focal-levels", "100",
                            "--pp-levels", "20"], runs)
    print(f"   start-up alone (1 trial of 1 level): wall least {min(w1):.3f} s, CPU least "
          f"{min(c1):.3f} s", flush=True)

    params = SimulationParams(trials=TRIALS)
    pair = build_scene(params).pair()
    levels = levels_of(params)
    draws = draw_perturbations(study_rngs(params.seed).perturbations, TRIALS)
    side = [(100.0, 20.0), (700.0, 200.0), (100.0, 200.0), (700.0, 20.0)]
    print(f"\n2. per-trial OpenCV loop, this process, one thread ({ref_trials} trials x {len(side)} "
          "levels of the same scene and draws)")
    ref_w, ref_c, ref = reference_loop(pair, draws[:ref_trials], side)
    est = ref_w * STUDY_TRIALS
    print(f"   {ref_w * 1e3:.3f} ms wall / {ref_c * 1e3:.3f} ms CPU per trial: {est:.0f} s for "
          f"{STUDY_TRIALS:,} trials")
    print(f"   ratio to (1): {est / min(walls):.0f}x (least wall), {est / statistics.median(walls):.0f}x "
          f"(median wall); CPU time to CPU time {ref_c * STUDY_TRIALS / min(cpus):.0f}x   [{load()}]",
          flush=True)

    print(f"\n3. the engine alone, this process ({STUDY_TRIALS:,} trials)")
    for threads in (1, 2):
        w, c = engine_alone(pair, draws, levels, threads, 2 if args.quick else 3)
        print(f"   {threads} thread(s): wall {w:.3f} s, CPU {c:.3f} s "
              f"({1e6 * c / STUDY_TRIALS:.2f} us CPU per trial)", flush=True)
    prof = kernel_profile(pair, draws, levels)
    print(f"   1 thread, cProfile: PnP kernel {prof['pnp']:.3f} s, scoring kernel {prof['score']:.3f} s,"
          f" Python around them {prof['python']:.3f} s (of {prof['total']:.3f} s CPU)")

    print("\n4. agreement of the engines (same draws)")
    d = agreement(pair, draws[:ref_trials], side, ref)
    print(f"   simulation scene: max |dRMSE| {d[0]:.1e} mm, max |dreproj| {d[1]:.1e} px")
    for seed in range(4):
        real = real_like_pair(seed)
        small = draws[:ref_trials // 2]
        _, _, r = reference_loop(real, small, side)
        d = agreement(real, small, side, r)
        print(f"   real-like #{seed} (32 BBs, noisy): max |dRMSE| {d[0]:.1e} mm, "
              f"max |dreproj| {d[1]:.1e} px", flush=True)

    print("\n5. carmcheck perturb --serial E0284 --focal 500 --trials 1000 --json (sample fleet: "
          "4 pairs x 20 levels x 1000 = 80,000 trials), whole process")
    with tempfile.TemporaryDirectory() as tmp:
        db = fleet_registry.registry(Path(tmp), study_trials=20)
        walls, cpus = whole_process(["perturb", "--db", str(db), "--serial", fleet_registry.SERIAL,
                                     "--focal", "500", "--trials", "1000", "--json"], runs)
    print(f"   {summary(walls, cpus)}   [{load()}]")
    print(f"\nend: {load()}")


if __name__ == "__main__":
    main()
