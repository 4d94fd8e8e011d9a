"""Accuracy of the per-view calibration on rendered images with known intrinsics.

Two parts, both through the real detector, matcher and calibration (images rendered in memory by
carmcheck.synth.render, handed to carmcheck.qa.ingest.ingest_loaded, then carmcheck.geometry.calibrate):

A. **Fleet**: every unit of the sample fleet (carmcheck.synth.fleet: five units, four AP/LAT pairs
   each, its own true f, cx, cy per view), four images per view, one calibration per unit and
   view. Targets: |f - f_true| <= 0.3 % and |pp - pp_true| <= 5 px.
B. **Repeated renders**: one unit's four placements per view rendered again and again with new
   seeds (new quantum noise, anatomy background, distractors), calibrated each time. Target: the
   truth inside +-3 reported sigma in at least 95 % of runs, for f, cx and cy; also the RMS of the
   z-scores (error / sigma), which is 1 when the sigmas are right (a sigma inflated to pass the
   coverage target would show here as RMS z well below 1).

The detector is given the renderer's polarity ("dark"); the auto polarity vote is detect's
business and not what this measures.

Usage::

    python benchmarks/calibrate.py [--runs 25] [--unit E0284] [--out results.json] [--skip-fleet]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time

import numpy as np


def _meta(pixels: np.ndarray, name: str, serial: str, view: str):
    from carmcheck.synth.fleet import NOMINAL_SID_MM, PIXEL_SPACING_MM, SOURCE_ISO_MM
    from carmcheck.image.load import ImageMeta

    return ImageMeta(
        path=name, sha256=hashlib.sha256(pixels.tobytes()).hexdigest(), format="dicom",
        shape=pixels.shape, bits=12, photometric="MONOCHROME2", serial=serial,
        pixel_spacing_mm=PIXEL_SPACING_MM, sid_mm=NOMINAL_SID_MM, source_patient_mm=SOURCE_ISO_MM,
        view=view,
    )


def _calibrate(images: list[tuple[np.ndarray, str]], view: str, serial: str, phantom):
    from carmcheck.geometry.calibrate import calibrate_view
    from carmcheck.synth.fleet import PIXEL_SPACING_MM
    from carmcheck.image.load import LoadedImage
    from carmcheck.qa.ingest import ingest_loaded

    obs = []
    for pixels, name in images:
        px = pixels.astype(np.float32)
        acq = ingest_loaded(LoadedImage(pixels=px, meta=_meta(px, name, serial, view)),
                            phantom=phantom, polarity="dark")
        obs.append(acq.observation(phantom))
    return calibrate_view(obs, view=view, pixel_spacing_mm=PIXEL_SPACING_MM,
                          image_shape=images[0][0].shape)


def _row(cal, truth) -> dict:
    e = {"f": cal.f_px - truth.f_px, "cx": cal.cx_px - truth.cx_px, "cy": cal.cy_px - truth.cy_px}
    s = {"f": cal.std.f_px, "cx": cal.std.cx_px, "cy": cal.std.cy_px}
    return {
        "f_true": truth.f_px, "f_px": cal.f_px, "cx_px": cal.cx_px, "cy_px": cal.cy_px,
        "err": e, "std": s, "z": {k: e[k] / s[k] for k in e},
        "f_rel_err": e["f"] / truth.f_px, "pp_err_px": math.hypot(e["cx"], e["cy"]),
        "rms_px": cal.rms_px, "sigma_px": cal.sigma_px, "n_points": cal.n_points,
        "dropped": len(cal.dropped),
    }


def _settings(unit, pair):
    from carmcheck.synth.fleet import PIXEL_SPACING_MM
    from carmcheck.synth.render import RenderSettings

    return RenderSettings(
        dose=pair.dose, pixel_spacing_mm=PIXEL_SPACING_MM, field_radius_px=unit.field_radius_px,
        field_centre_px=unit.field_centre_px, distractors=pair.distractors, polarity="dark",
    )


def fleet_part(phantom, spec, out: dict, save) -> None:
    from carmcheck.synth.fleet import render_pair

    out["fleet"] = []
    for unit in spec.units:
        imgs = {"AP": [], "LAT": []}
        for pair in unit.pairs:
            r = render_pair(phantom, unit, pair)
            for v in imgs:
                imgs[v].append((r[v].image, f"{unit.serial}/{pair.index}_{v}"))
        for v in ("AP", "LAT"):
            t0 = time.perf_counter()
            row = _row(_calibrate(imgs[v], v, unit.serial, phantom), unit.intrinsics(v))
            row.update(serial=unit.serial, view=v, seconds=time.perf_counter() - t0)
            out["fleet"].append(row)
            print(f"fleet {unit.serial} {v}: f err {row['err']['f']:+.2f} px "
                  f"({100 * row['f_rel_err']:+.3f} %), pp err {row['pp_err_px']:.2f} px, "
                  f"sigma f {row['std']['f']:.2f} px, rms {row['rms_px']:.3f} px", flush=True)
            save()


def repeat_part(phantom, unit, runs: int, out: dict, save) -> None:
    from carmcheck.synth.fleet import IMAGE_SHAPE, view_pose
    from carmcheck.synth.render import render

    out["repeat"] = []
    for run in range(runs):
        for v in ("AP", "LAT"):
            vi = unit.intrinsics(v)
            imgs = []
            for pair in unit.pairs:
                R, t = view_pose(v, source_iso_mm=unit.source_iso_mm, placement=pair.placement)
                seed = int.from_bytes(hashlib.sha256(f"calib-bench/{unit.serial}/{run}/{pair.index}/{v}".encode()).digest()[:8], "little") >> 1
                r = render(phantom, vi.K(), R, t, shape=IMAGE_SHAPE, settings=_settings(unit, pair),
                           rng=np.random.default_rng(seed))
                imgs.append((r.image, f"run{run}/{pair.index}_{v}"))
            row = _row(_calibrate(imgs, v, unit.serial, phantom), vi)
            row.update(run=run, view=v)
            out["repeat"].append(row)
            print(f"repeat {run} {v}: z f {row['z']['f']:+.2f} cx {row['z']['cx']:+.2f} "
                  f"cy {row['z']['cy']:+.2f}", flush=True)
        save()


def summarise(out: dict) -> dict:
    s: dict = {}
    if out.get("fleet"):
        fl = out["fleet"]
        s["fleet"] = {
            "calibrations": len(fl),
            "max_abs_f_rel_err_pct": 100 * max(abs(r["f_rel_err"]) for r in fl),
            "max_pp_err_px": max(r["pp_err_px"] for r in fl),
            "max_abs_cx_cy_err_px": max(max(abs(r["err"]["cx"]), abs(r["err"]["cy"])) for r in fl),
            "max_abs_z": max(max(abs(v) for v in r["z"].values()) for r in fl),
            "within_targets": sum(abs(r["f_rel_err"]) <= 0.003 and r["pp_err_px"] <= 5 for r in fl),
            "median_std_f_px": float(np.median([r["std"]["f"] for r in fl])),
            "median_rms_px": float(np.median([r["rms_px"] for r in fl])),
        }
    if out.get("repeat"):
        rp = out["repeat"]
        z = {k: np.array([r["z"][k] for r in rp]) for k in ("f", "cx", "cy")}
        s["repeat"] = {
            "calibrations": len(rp),
            "inside_3sigma_pct": {k: 100 * float(np.mean(np.abs(v) <= 3)) for k, v in z.items()},
            "inside_3sigma_all_three_pct": 100 * float(np.mean(np.all([np.abs(v) <= 3 for v in z.values()], axis=0))),
            "rms_z": {k: float(np.sqrt(np.mean(v**2))) for k, v in z.items()},
            "mean_z": {k: float(np.mean(v)) for k, v in z.items()},
            "by_view_mean_err_px": {
                view: {k: float(np.mean([r["err"][k] for r in rp if r["view"] == view])) for k in ("f", "cx", "cy")}
                for view in ("AP", "LAT")
            },
            "by_view_sd_err_px": {
                view: {k: float(np.std([r["err"][k] for r in rp if r["view"] == view], ddof=1)) for k in ("f", "cx", "cy")}
                for view in ("AP", "LAT") if sum(r["view"] == view for r in rp) > 1
            },
            "by_view_median_std_px": {
                view: {k: float(np.median([r["std"][k] for r in rp if r["view"] == view])) for k in ("f", "cx", "cy")}
                for view in ("AP", "LAT")
            },
        }
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=25)
    ap.add_argument("--unit", default="E0284")
    ap.add_argument("--out", default=None, help="also write every row and the summary as JSON here")
    ap.add_argument("--skip-fleet", action="store_true")
    ap.add_argument("--skip-repeat", action="store_true")
    a = ap.parse_args(argv)

    from carmcheck.synth.fleet import fleet_spec
    from carmcheck.match.phantom import default_phantom

    phantom = default_phantom()
    spec = fleet_spec(phantom)
    out: dict = {"runs": a.runs, "unit": a.unit}
    t0 = time.perf_counter()

    def save() -> None:
        out["summary"] = summarise(out)
        out["seconds"] = time.perf_counter() - t0
        if a.out:  # saved after every row: a long run interrupted keeps what it measured
            with open(a.out, "w") as fh:
                json.dump(out, fh, indent=1)

    if not a.skip_fleet:
        fleet_part(phantom, spec, out, save)
    if not a.skip_repeat:
        repeat_part(phantom, spec.unit(a.unit), a.runs, out, save)
    save()
    print(json.dumps(out["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
