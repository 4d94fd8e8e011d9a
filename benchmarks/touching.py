"""Touching-pair benchmark: which BBs of a close pair are kept, and how accurate they are, by gap.

Run from the repository root::

    python benchmarks/touching.py            # 16 renders per dose (about a minute)
    python benchmarks/touching.py --images 4

Each render is a phantom of 24 BB pairs (2 + 2 mm and 2 + 4 mm steel, in the bundled phantom's
acrylic body, AP view of the fleet geometry, 1024 x 1024, default and quarter dose, no
distractors), the two shadows of a pair placed at a chosen edge-to-edge gap (-0.3 to 8 px, the
gap measured between the projected geometric shadows). Per gap band it prints how many BBs were
kept (accepted within 2 px of the truth), their RMS and largest error, the rejection reasons of
the others, and how many kept BBs the matcher gave an id (it leaves out BBs whose shadows touch
under the matched pose). The renderer calls two shadows with a gap of 1 px or less "overlapped"; the
detector rejects a pair whose fitted shadows leave less than ``TOUCH_GAP_PX`` between them.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402

from carmcheck.image.detect import detect_bbs  # noqa: E402
from carmcheck.synth.fleet import NOMINAL_F_PX, Placement, view_pose  # noqa: E402
from carmcheck.geometry.projection import intrinsics  # noqa: E402
from carmcheck.match.matcher import match_bbs  # noqa: E402
from carmcheck.match.phantom import BB, Phantom, default_phantom  # noqa: E402
from carmcheck.synth.render import RenderSettings, render  # noqa: E402

GAPS_PX = (-0.3, 0.3, 0.8, 1.2, 1.6, 2.0, 2.5, 3.0, 4.0, 5.0, 6.5, 8.0)
BANDS = ((-1, 0), (0, 0.5), (0.5, 1.0), (1.0, 1.4), (1.4, 1.8), (1.8, 2.2), (2.2, 2.7), (2.7, 3.5),
         (3.5, 4.5), (4.5, 5.5), (5.5, 7.0), (7.0, 9.0))


def pair_phantom(rng: np.random.Generator, R: np.ndarray, t: np.ndarray) -> Phantom:
    """24 pairs on a grid, each pair's second BB at the gap of its row, in a random direction."""
    bbs = []
    for i, gap in enumerate(GAPS_PX):
        for kind, (d1, d2) in enumerate(((2.0, 2.0), (2.0, 4.0))):
            x = np.array([-45 + (i % 4) * 30 + rng.uniform(-2, 2), -45 + (i // 4) * 30 + kind * 14 + rng.uniform(-2, 2),
                          rng.uniform(-20, 20)])
            px_per_mm = NOMINAL_F_PX["AP"] / (R @ x + t)[2]
            ang = rng.uniform(0, np.pi)
            x2 = x + ((d1 + d2) / 2 + gap / px_per_mm) * np.array([np.cos(ang), np.sin(ang), 0.0])
            bbs.append(BB(id=f"P{i:02d}{kind}a", xyz_mm=tuple(x), diameter_mm=d1))
            bbs.append(BB(id=f"P{i:02d}{kind}b", xyz_mm=tuple(x2), diameter_mm=d2))
    return Phantom(name="pairs", bbs=bbs, body=default_phantom().body)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=16)
    args = ap.parse_args()
    R, t = view_pose("AP", placement=Placement())
    K = intrinsics(NOMINAL_F_PX["AP"], 511.5, 511.5)
    print(f"# {args.images} renders per dose, 24 pairs each")
    for dose in (3000.0, 750.0):
        rows = []  # (gap px, error px or nan, reason, given an id)
        for k in range(args.images):
            rng = np.random.default_rng(600 + k)
            ph = pair_phantom(rng, R, t)
            r = render(ph, K, R, t, settings=RenderSettings(dose=dose), rng=rng)
            det = detect_bbs(r.image.astype(np.float32), diameter_px_range=(10.46, 39.96))
            P = det.points_px()
            m = match_bbs(P, ph, K, diameters_px=det.diameters_px(), view_hint="AP", image_shape=r.image.shape)
            ids = m.ids if m.ok else [None] * len(P)
            T = r.truth.points_px()
            D = np.array([b.diameter_px for b in r.truth.bbs])
            for q in range(0, len(T), 2):
                gap = float(np.hypot(*(T[q] - T[q + 1])) - (D[q] + D[q + 1]) / 2)
                for j in (q, q + 1):
                    if not r.truth.bbs[j].inside_field:
                        continue
                    d = np.hypot(*(P - T[j]).T) if len(P) else np.array([np.inf])
                    why = [x.reason for x in det.rejected if np.hypot(x.x - T[j][0], x.y - T[j][1]) < 2]
                    kept = d.min() < 2
                    rows.append((gap, float(d.min()) if kept else np.nan, why[0] if why else "not reported",
                                 kept and ids[int(np.argmin(d))] == r.truth.bbs[j].id))
        print(f"\n## dose {int(dose)}\n")
        print("| gap px | BBs | kept | RMS px | max px | rejected as | kept and given an id |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for lo, hi in BANDS:
            sel = [x for x in rows if lo <= x[0] < hi]
            if not sel:
                continue
            e = np.array([x[1] for x in sel if np.isfinite(x[1])])
            why = Counter(x[2] for x in sel if not np.isfinite(x[1]))
            print(f"| {lo:g} to {hi:g} | {len(sel)} | {len(e)} | " + (f"{np.sqrt(np.mean(e**2)):.3f} | {e.max():.3f}" if len(e) else "- | -")
                  + " | " + ", ".join(f"{n} {w}" for w, n in why.most_common())
                  + f" | {sum(x[3] for x in sel)} |", flush=True)


if __name__ == "__main__":
    main()
