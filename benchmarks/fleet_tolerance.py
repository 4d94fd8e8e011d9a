"""The paper's real-data protocol on the sample fleet: calibrate each unit, then its tolerance study.

Source of the real-data table in docs/results.md. For each serial of sample_data/fleet: the four
AP/LAT pairs are loaded, detected and matched (``--detections images``, the real pipeline) or
their BB centres are taken from the truth sidecars plus Gaussian noise of ``--noise-px``
(``--detections truth``: what a detector of that accuracy would give); each view is calibrated
from its four images (carmcheck.geometry.calibrate); then the tolerance study (carmcheck.qa.tolerance) with
``perturb --focal 500`` levels. Prints one row per serial and the paper's figures beside them.

    python benchmarks/fleet_tolerance.py [--detections images|truth] [--trials 1000]
                                         [--holdout 0] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from carmcheck.geometry.calibrate import ViewObservation as CalObs  # noqa: E402
from carmcheck.geometry.calibrate import calibrate_view  # noqa: E402
from carmcheck.qa.check import BaselineView, ViewObservation  # noqa: E402
from carmcheck.synth.fleet import FleetSpec  # noqa: E402
from carmcheck.match.phantom import default_phantom  # noqa: E402
from carmcheck.qa.tolerance import (  # noqa: E402
    PerturbCriteria,
    StudyPair,
    default_focal_levels,
    default_pp_levels,
    run_study,
)

PAPER = {"E0284": "< 0.08", "E1272": "≈ 0.13", "E1938": "< 0.2", "E1090": "< 0.2", "E2706": "< 0.2"}


def observations(folder: Path, phantom, mode: str, noise_px: float, rng) -> dict:
    """``{(pair, view): ViewObservation}`` for a unit's images."""
    out = {}
    for img in sorted(folder.glob("*.dcm")):
        stem = img.name[: -len(".dcm")]
        date, pair, view = stem.split("_")
        if mode == "truth":
            truth = json.loads(img.with_name(img.name + ".truth.json").read_text())
            bbs = [b for b in truth["bbs"]
                   if b["inside_field"] and not b["occluded"] and not b["overlapped"]]
            ids = [b["id"] for b in bbs]
            pts = np.array([[b["x"], b["y"]] for b in bbs]) + rng.normal(0, noise_px, (len(bbs), 2))
        else:
            from carmcheck.qa.ingest import ingest_image

            acq = ingest_image(img, phantom=phantom).require_matched()
            ids, pts = acq.ids, acq.points_px()
        import datetime as dt

        out[(int(pair), view)] = ViewObservation(
            view=view, ids=list(ids), points_px=[tuple(p) for p in pts],
            acquired_at=dt.datetime.strptime(date, "%Y%m%d"), pixel_spacing_mm=0.21,
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detections", choices=("images", "truth"), default="images")
    ap.add_argument("--noise-px", type=float, default=0.05)
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--holdout", type=int, default=0)
    ap.add_argument("--engine", default="batched")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    fleet = REPO / "sample_data" / "fleet"
    spec = FleetSpec.model_validate_json((fleet / "fleet.json").read_text())
    phantom = default_phantom()
    rng = np.random.default_rng(args.seed)
    crit = PerturbCriteria(max_rmse_mm=0.5, max_reproj_px=5.0)
    rows = []
    for unit in spec.units:
        t0 = time.perf_counter()
        obs = observations(fleet / unit.serial, phantom, args.detections, args.noise_px, rng)
        base = {}
        cal_err = {}
        for v in ("AP", "LAT"):
            views = [o for (p, vv), o in sorted(obs.items()) if vv == v]
            cal = calibrate_view(
                [CalObs.from_phantom(phantom, o.ids, np.array(o.points_px)) for o in views],
                view=v, pixel_spacing_mm=0.21, image_shape=(1024, 1024),
            )
            base[v] = BaselineView(f_px=cal.f_px, cx_px=cal.cx_px, cy_px=cal.cy_px)
            true = unit.intrinsics(v)
            cal_err[v] = (cal.f_px - true.f_px, cal.cx_px - true.cx_px, cal.cy_px - true.cy_px,
                          cal.std.f_px)
        pairs = [StudyPair(obs[(p, "AP")], obs[(p, "LAT")], obs[(p, "AP")].acquired_at.date())
                 for p in sorted({p for p, _ in obs})]
        t1 = time.perf_counter()
        study = run_study(unit.serial, pairs, phantom, base,
                          focal_levels=default_focal_levels(500), pp_levels=default_pp_levels(200),
                          trials=args.trials, seed=args.seed, criteria=crit,
                          holdout=args.holdout, engine=args.engine)
        t2 = time.perf_counter()
        lv = {(x.focal_px, x.pp_px): x for x in study.levels}
        pp_effect = max(abs(lv[(f, 200.0)].rmse_mm.mean - lv[(f, 20.0)].rmse_mm.mean)
                        for f in default_focal_levels(500))
        row = {
            "serial": unit.serial,
            "calibration_error": {v: {"df_px": e[0], "dcx_px": e[1], "dcy_px": e[2], "std_f_px": e[3]}
                                  for v, e in cal_err.items()},
            "rmse_500_20": lv[(500.0, 20.0)].rmse_mm.model_dump(),
            "rmse_500_200": lv[(500.0, 200.0)].rmse_mm.model_dump(),
            "rmse_100_20_mean": lv[(100.0, 20.0)].rmse_mm.mean,
            "reproj_500_200": lv[(500.0, 200.0)].reproj_px.model_dump(),
            "pp_effect_mm": pp_effect,
            "verdict": study.verdict, "bound_focal_px": study.bound_focal_px,
            "failed": study.failed_trials,
            "seconds_calibrate": t1 - t0, "seconds_study": t2 - t1,
        }
        rows.append(row)
        print(
            f"{unit.serial}: calib df AP {cal_err['AP'][0]:+.1f} LAT {cal_err['LAT'][0]:+.1f} px; "
            f"RMSE ±500/±20 mean {row['rmse_500_20']['mean']:.4f} p95 {row['rmse_500_20']['p95']:.4f}; "
            f"±500/±200 mean {row['rmse_500_200']['mean']:.4f} p95 {row['rmse_500_200']['p95']:.4f} "
            f"max {row['rmse_500_200']['max']:.4f}; pp effect {pp_effect:.4f} mm; reproj "
            f"AP {row['reproj_500_200']['AP']['mean']:.3f} LAT {row['reproj_500_200']['LAT']['mean']:.3f} px; "
            f"{study.verdict} bound {study.bound_focal_px}; failed {study.failed_trials}; "
            f"{t1 - t0:.1f} s + {t2 - t1:.1f} s (paper: {PAPER[unit.serial]} mm)",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "rows": rows},
                                        indent=1))


if __name__ == "__main__":
    main()
