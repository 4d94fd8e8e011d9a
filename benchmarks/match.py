"""Matching benchmark: success, false matches and time per match over many seeded synthetic cases.

Run from the repository root::

    python benchmarks/match.py                 # 500 cases per main scenario (several minutes loaded)
    python benchmarks/match.py --quick         # 100 cases per main scenario
    python benchmarks/match.py --designs 120   # phantom designs, 120 cases per design and frame
    python benchmarks/match.py --residuals     # residuals of correct matches (the 1.5 px limit)

The design benchmark (``--designs N``) images the default phantom, an exact helix with size coding,
a two-plane phantom, a CBCT-style two-ring phantom and random clouds, each handed to the matcher in
3 random frames (the file's coordinates rotated at random), no view hint, with up to 10
distractors of which as many as fit go where a twin of the true pose (under a symmetry or
near-symmetry of the phantom) projects a BB, with that BB's shadow size. A case is *decidable*
when, given the true pose, the matcher's own verification would accept it: at least
``min_matched`` BBs explained and no twin of the truth left unrefuted.

Detections are synthetic projections with ground truth (``tests/match_cases.py:make_case``): random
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

from match_cases import IMAGE, make_case, random_phantom, wrong_ids  # noqa: E402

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


def _decidable(case, phantom_file, Q) -> tuple[bool, str]:
    """Whether the truth passes the matcher's own verification (given the true pose)."""
    import math

    from carmcheck.match import matcher as mm

    M = len(phantom_file.bbs)
    n_min = max(mm.MIN_BBS, math.ceil(mm.DEFAULT_MIN_FRACTION * M))
    x, d = case["points"], case["diameters"]
    order = np.lexsort((x[:, 1], x[:, 0]))
    scene = mm._Scene(x[order], phantom_file.xyz_mm, phantom_file.diameters_mm, d[order], case["K_guess"], IMAGE)
    votes = mm._size_votes(d[order], scene.D)
    compat = mm._compat(scene, votes[0])
    # the true pose in the file's frame (X_design = Q^T X_file), fitted to the true pairs in the
    # matching model (K_guess's principal point), then assigned and gated as the matcher does
    ids = [case["truth"][k] for k in order]
    pairs = np.array([(phantom_file.index(b), j) for j, b in enumerate(ids) if b is not None])
    R, t, f, _ = mm._refine(case["R"] @ Q.T, case["t"], float(case["K_true"][0, 0]), scene.c,
                            scene.X[pairs[:, 0]], scene.x[pairs[:, 1]], free_f=True)
    truth = mm._refine_hypothesis(scene, compat, R, t, mm.DEFAULT_GATE_PX, mm.DEFAULT_MIN_GATE_PX, f=f)
    if truth is None or truth.n < n_min:
        return False, "too few BBs"

    def acceptable(f):
        return f is not None and f.n >= n_min and f.rms <= mm.DEFAULT_MAX_RMS_PX

    best, others, _, _ = mm._verify(scene, compat, truth, [], phantom_file, mm.DEFAULT_GATE_PX,
                                    mm.DEFAULT_MIN_GATE_PX, mm.DEFAULT_AMBIGUITY_RATIO, mm.DEFAULT_MAX_RMS_PX,
                                    acceptable)
    if others or best is not truth:
        return False, "a twin as good"
    return True, ""


def designs(n: int, seed: int = 16) -> None:
    """The phantom-design benchmark: per design and frame, n seeded cases (module docstring)."""
    import math

    import phantom_designs as pd

    from carmcheck.match import symmetry
    from carmcheck.match.matcher import _twin_motions
    from carmcheck.match.symmetry import SYMMETRY_TOL_MM, near_symmetries

    rng0 = np.random.default_rng(seed)
    cases_of = [
        ("default phantom (36 BBs, 12 large)", default_phantom()),
        ("exact helix, size-coded (32 BBs, 12 large, PDS-2 code)", pd.coded_helix()),
        ("two-plane (2 x 22 BBs, 10 large)", pd.two_plane()),
        ("CBCT two rings (2 x 12 BBs, 8 large)", pd.two_rings()),
    ] + [(f"random cloud {k + 1} (32 BBs, 8 large)", random_phantom(np.random.default_rng(300 + k), name=f"cloud-{k + 1}"))
         for k in range(3)]
    print("| design | frame | cases | decidable | matched (of decidable) | refused: reasons | wrong ids | "
          "CPU ms p50 / p90 / max | one-off symmetry search ms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    total = dict(cases=0, dec=0, dec_ok=0, wrong=0, cpu=[])
    for name, design in cases_of:
        # the twins used to place distractors: every near-symmetry with at least a fifth of the BBs
        M = len(design.bbs)
        twins = near_symmetries(design.xyz_mm, tol_mm=SYMMETRY_TOL_MM, min_support=max(4, math.ceil(M / 5)))
        for frame in range(3):
            Q = pd.random_rotation(rng0)
            ph = pd.in_frame(design, Q, name=design.name)
            symmetry._CACHE.clear()  # time the one-off search afresh (a new frame reuses it)
            c0 = time.process_time()
            _twin_motions(ph)  # the phantom's motions, once per phantom (cached)
            one_off = 1000 * (time.process_time() - c0)
            rng = np.random.default_rng([seed, len(name), frame])
            cpu, reasons = [], {}
            ok = wrong = dec = dec_ok = 0
            for _ in range(n):
                case = make_case(rng, design, twins=twins)
                c0 = time.process_time()
                res = match_bbs(case["points"], ph, case["K_guess"], diameters_px=case["diameters"], image_shape=IMAGE)
                cpu.append(time.process_time() - c0)
                wrong += wrong_ids(res, case["truth"])
                ok += res.ok
                is_dec, _ = _decidable(case, ph, Q)
                dec += is_dec
                dec_ok += is_dec and res.ok
                if not res.ok:
                    r = res.reason
                    key = ("ambiguous (twin)" if "twin it gives" in r else "ambiguous (rival)") if r.startswith("ambiguous") \
                        else "too few matched" if r.startswith(("only", "no pose")) else r.split(":")[0][:30]
                    key += "" if not is_dec else " [decidable]"
                    reasons[key] = reasons.get(key, 0) + 1
            total["cases"] += n
            total["dec"] += dec
            total["dec_ok"] += dec_ok
            total["wrong"] += wrong
            total["cpu"] += cpu
            ms = "%.0f / %.0f / %.0f" % tuple(1000 * np.percentile(cpu, [50, 90, 100]))
            why = ", ".join(f"{v} {k}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])) or "-"
            print(f"| {name} | {frame + 1} | {n} | {dec} | {dec_ok} ({100 * dec_ok / max(dec, 1):.1f} %) | "
                  f"{n - ok}: {why} | {wrong} | {ms} | {one_off:.0f} |", flush=True)
    ms = "%.0f / %.0f / %.0f" % tuple(1000 * np.percentile(total["cpu"], [50, 90, 100]))
    print(f"| all | | {total['cases']} | {total['dec']} | {total['dec_ok']} "
          f"({100 * total['dec_ok'] / max(total['dec'], 1):.2f} %) | | {total['wrong']} | {ms} | |")


def residuals(n: int = 30, seed: int = 21) -> None:
    """RMS residual (pose and f fitted, and with K_guess held) of correct matches, n seeded cases
    per condition: the figures behind the 1.5 px limit (docs/matching.md)."""
    ph = default_phantom()
    print("| condition | cases | accepted | wrong ids | rms_px p50 / max | rms_px_fixed_k p50 / max |")
    print("| --- | --- | --- | --- | --- | --- |")
    conditions = [
        ("full difficulty", {}),
        ("pincushion ~8 px at the corner (k1 = 0.5)", dict(k1=0.5)),
        ("pincushion ~16 px (k1 = 1.0)", dict(k1=1.0)),
        ("pincushion ~30 px (k1 = 1.9)", dict(k1=1.9)),
        ("f_guess 10 % off", dict(f_err=0.10)),
        ("beyond the envelope: f_guess 20 % off", dict(f_err=0.20)),
        ("beyond: principal point 100 px off", dict(pp_err_px=100.0)),
        ("beyond: source 380-450 mm", dict(d_range=(380.0, 450.0))),
        ("beyond: source 900-1100 mm", dict(d_range=(900.0, 1100.0))),
        ("beyond: tilts +-30 deg", dict(max_tilt_deg=30.0)),
        ("beyond: point noise 0.5-1 px", dict(noise_px=(0.5, 1.0))),
    ]
    for name, kw in conditions:
        rng = np.random.default_rng(seed)
        rms, fixed, ok, wrong = [], [], 0, 0
        for _ in range(n):
            case = make_case(rng, ph, **kw)
            res = match_bbs(case["points"], ph, case["K_guess"], diameters_px=case["diameters"], image_shape=IMAGE)
            wrong += wrong_ids(res, case["truth"])
            if res.ok:
                ok += 1
                rms.append(res.rms_px)
                fixed.append(res.rms_px_fixed_k)
        pm = lambda v: f"{np.median(v):.2f} / {max(v):.2f}" if v else "-"  # noqa: E731
        print(f"| {name} | {n} | {ok} | {wrong} | {pm(rms)} | {pm(fixed)} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 cases per main scenario")
    ap.add_argument("--fleet", type=int, default=0, metavar="N",
                    help="also render N sample-fleet images and run the real detector before matching")
    ap.add_argument("--residuals", action="store_true", help="only the residuals of correct matches")
    ap.add_argument("--designs", type=int, default=0, metavar="N",
                    help="only the phantom-design benchmark, N cases per design and frame")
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
    if args.residuals:
        residuals()
        return
    if args.designs:
        designs(args.designs)
        print(f"\nload {os.getloadavg()[0]:.1f} at the end")
        return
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
