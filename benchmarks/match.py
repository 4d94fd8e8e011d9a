"""Matching benchmark: success, false matches and time per match over many seeded synthetic cases.

Run from the repository root::

    python benchmarks/match.py            # 500 cases per main scenario (several minutes loaded)
    python benchmarks/match.py --quick    # 100 cases per main scenario

Detections are synthetic projections with ground truth (``tests/test_match.py:make_case``): random
pose with in-plane rotation 0-360 deg, tilts up to +-20 deg about two axes (beam up to 28 deg off
nominal), shifts +-15 mm, source-to-phantom 450-750 mm, 0-25 % of the BBs missing (outside the
image or dropped), 0-10 BB-sized distractors (never within 12 px of a BB's projection), point noise
0.05-0.3 px, diameter noise 5 %, f_guess off by up to +-5 % and the principal point by up to +-30 px.

Printed per scenario: cases, accepted (ok), refused, wrong ids (a returned id that is not the
truth; must be 0), BBs matched / BBs present, CPU and wall time per match (p50 / p90 / max, ms),
hypotheses (p50 / max). Single-threaded BLAS (set below before numpy is imported). CPU time is the
figure to compare with the budget on a machine shared with other jobs; wall time is shown too.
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

from test_match import IMAGE, make_case, random_phantom, wrong_ids  # noqa: E402

from carmcheck.match.matcher import match_bbs  # noqa: E402
from carmcheck.match.phantom import default_phantom  # noqa: E402


def scenario(name, phantom, n, seed, *, reference=None, **case_kw):
    """Run ``n`` cases; ``reference`` is the phantom handed to the matcher (default: the same)."""
    ref = reference or phantom
    rng = np.random.default_rng(seed)
    cpu, wall, hyp = [], [], []
    ok = refused = wrong = matched = present = 0
    reasons: dict[str, int] = {}
    for _ in range(n):
        case = make_case(rng, phantom, **case_kw)
        t0, c0 = time.perf_counter(), time.process_time()
        res = match_bbs(
            case["points"], ref, case["K_guess"], diameters_px=case["diameters"], image_shape=IMAGE
        )
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
        hyp.append(res.hypotheses)
        if reference is None:
            wrong += wrong_ids(res, case["truth"])
        elif res.ok:
            wrong += res.matched  # every id against the wrong phantom is a false match
        if res.ok:
            ok += 1
            matched += res.matched
            present += sum(t is not None for t in case["truth"])
        else:
            refused += 1
            key = res.reason.split(":")[0] if res.reason.startswith("ambiguous") else " ".join(res.reason.split()[:1])
            reasons[key] = reasons.get(key, 0) + 1
    ms = lambda v: "%.0f / %.0f / %.0f" % tuple(1000 * np.percentile(v, [50, 90, 100]))  # noqa: E731
    row = (
        f"| {name} | {n} | {ok} | {refused} | {wrong} | "
        f"{(f'{matched}/{present} ({100 * matched / present:.1f} %)') if present else '-'} | "
        f"{ms(cpu)} | {ms(wall)} | {int(np.median(hyp))} / {max(hyp)} |"
    )
    print(row, flush=True)
    if reasons:
        print(f"|   refusals: {reasons} | | | | | | | | |", flush=True)
    return row


def fleet(n_images: int) -> None:
    """Rendered sample-fleet images -> carmcheck.image.detect -> match, ids checked against the truth."""
    import itertools

    from carmcheck.image.detect import detect_bbs, expected_diameter_range_px
    from carmcheck.synth.fleet import render_fleet
    from carmcheck.geometry.projection import intrinsics

    ph = default_phantom()
    K_guess = intrinsics(4800.0, 511.5, 511.5)  # nominal, not the unit's true K
    rng_px = expected_diameter_range_px(ph.diameters_mm, 4800.0, source_object_mm_range=(500, 800))
    cpu, ok, wrong, matched, present, rms = [], 0, 0, 0, 0, []
    for im in itertools.islice(render_fleet(ph), n_images):
        r = im.rendered
        det = detect_bbs(r.image, diameter_px_range=rng_px)
        c0 = time.process_time()
        m = match_bbs(det.points_px(), ph, K_guess, diameters_px=det.diameters_px(), view_hint=im.view,
                      image_shape=r.image.shape)
        cpu.append(time.process_time() - c0)
        truth = r.truth.points_px()
        for p, bb_id in zip(det.points_px(), m.ids):
            if bb_id is None:
                continue
            dd = np.linalg.norm(truth - p, axis=1)
            j = int(np.nanargmin(dd))
            wrong += not (dd[j] < 2.0 and ph.bbs[j].id == bb_id)
        ok += m.ok
        if m.ok:
            matched += m.matched
            rms.append(m.rms_px)
        present += sum(b.inside_field and not b.overlapped and not b.occluded for b in r.truth.bbs)
    print(f"| sample fleet renders -> detect -> match (view from tags) | {len(cpu)} | {ok} | {len(cpu) - ok} | {wrong} | "
          f"{matched}/{present} | {1000 * np.median(cpu):.0f} / {1000 * np.percentile(cpu, 90):.0f} / {1000 * max(cpu):.0f} | "
          f"- | RMS p50 {np.median(rms):.3f} px, max {max(rms):.3f} px |")


def rendered(n_images: int, seed: int = 8) -> None:
    """Renders at full difficulty (in-plane 0-360 deg, tilts +-20 deg, shift, 600-700 mm, pincushion
    up to ~5 px at the corner, 0-5 screws/clips) -> carmcheck.image.detect -> match, no view hint."""
    import math

    from carmcheck.image.detect import detect_bbs, expected_diameter_range_px
    from carmcheck.geometry.projection import intrinsics, rotation_x, rotation_y, rotation_z
    from carmcheck.synth.render import RenderSettings, render

    ph = default_phantom()
    rng = np.random.default_rng(seed)
    nominal = {"AP": np.eye(3), "LAT": rotation_y(-math.pi / 2)}
    K_guess = intrinsics(4800.0, 511.5, 511.5)
    rng_px = expected_diameter_range_px(ph.diameters_mm, 4800.0, source_object_mm_range=(500, 800))
    cpu_det, cpu, ok, wrong, matched, present, rms = [], [], 0, 0, 0, 0, []
    for k in range(n_images):
        view = ("AP", "LAT")[k % 2]
        tilt = np.radians(rng.uniform(-20, 20, 2))
        R = rotation_z(rng.uniform(0, 2 * math.pi)) @ rotation_x(tilt[0]) @ rotation_y(tilt[1]) @ nominal[view]
        t = np.array([*rng.uniform(-15, 15, 2), rng.uniform(600, 700)])
        K = intrinsics(rng.uniform(4750, 4900), 511.5 + rng.uniform(-20, 20), 511.5 + rng.uniform(-20, 20))
        settings = RenderSettings(distractors=int(rng.integers(0, 6)), distortion_k1=float(rng.uniform(0, 0.3)))
        r = render(ph, K, R, t, settings=settings, rng=np.random.default_rng(1000 + k))
        c0 = time.process_time()
        det = detect_bbs(r.image, diameter_px_range=rng_px)
        c1 = time.process_time()
        m = match_bbs(det.points_px(), ph, K_guess, diameters_px=det.diameters_px(), image_shape=r.image.shape)
        cpu_det.append(c1 - c0)
        cpu.append(time.process_time() - c1)
        truth = r.truth.points_px()
        for p, bb_id in zip(det.points_px(), m.ids):
            if bb_id is None:
                continue
            dd = np.linalg.norm(truth - p, axis=1)
            j = int(np.nanargmin(dd))
            wrong += not (dd[j] < 2.0 and ph.bbs[j].id == bb_id)
        ok += m.ok
        if m.ok:
            matched += m.matched
            rms.append(m.rms_px)
        present += sum(b.inside_field and not b.overlapped and not b.occluded for b in r.truth.bbs)
    tot = np.array(cpu_det) + np.array(cpu)
    print(f"| renders at full difficulty -> detect -> match (no view hint) | {n_images} | {ok} | {n_images - ok} | {wrong} | "
          f"{matched}/{present} | {1000 * np.median(cpu):.0f} / {1000 * np.percentile(cpu, 90):.0f} / {1000 * max(cpu):.0f} | "
          f"- | RMS p50 {np.median(rms):.3f} px, max {max(rms):.3f} px; detect + match CPU p50 {1000 * np.median(tot):.0f} ms, max {1000 * max(tot):.0f} ms |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 cases per main scenario")
    ap.add_argument("--fleet", type=int, default=0, metavar="N",
                    help="also render N sample-fleet images and run the real detector before matching")
    ap.add_argument("--rendered", type=int, default=0, metavar="N",
                    help="also render N tilted, distorted images with distractors and detect before matching")
    args = ap.parse_args()
    n = 100 if args.quick else 500
    default = default_phantom()
    rand = random_phantom(np.random.default_rng(123))
    other = random_phantom(np.random.default_rng(7), n=36, n_large=12, name="other")
    # one untimed call first: the imports it triggers (scipy.optimize, cv2) are not matching time
    warm = make_case(np.random.default_rng(0), default)
    match_bbs(warm["points"], default, warm["K_guess"], diameters_px=warm["diameters"], image_shape=IMAGE)
    print(f"numpy {np.__version__}, python {sys.version.split()[0]}, load {os.getloadavg()[0]:.1f}")
    print()
    print("| scenario | cases | ok | refused | wrong ids | BBs matched | CPU ms p50/p90/max | wall ms p50/p90/max | hypotheses p50/max |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    scenario("default phantom, full difficulty", default, n, 1)
    scenario("random 32-BB phantom (8 large), full difficulty", rand, n, 2)
    scenario("default phantom, clean (no drops, no distractors, 0.05 px)", default, n // 5, 3,
             drop_frac=(0, 0), n_distractors=(0, 0), noise_px=(0.05, 0.05), d_range=(600, 750))
    scenario("default phantom, 10 distractors, 25 % missing (worst)", default, n // 2, 4,
             drop_frac=(0.25, 0.25), n_distractors=(10, 10))
    scenario("default phantom, pincushion ~3 px at the corner (k1 = 0.18)", default, n // 5, 5, k1=0.18)
    scenario("default phantom, pincushion ~8 px at the corner (k1 = 0.5)", default, n // 5, 6, k1=0.5)
    scenario("wrong phantom (other random 36-BB phantom)", other, n // 10, 7, reference=default)
    if args.fleet:
        fleet(args.fleet)
    if args.rendered:
        rendered(args.rendered)


if __name__ == "__main__":
    main()
