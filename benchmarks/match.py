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

from carmcheck.match import match_bbs  # noqa: E402
from carmcheck.phantom import default_phantom  # noqa: E402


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 cases per main scenario")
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


if __name__ == "__main__":
    main()
