"""Detection benchmark: localisation error, recall, false detections / matches and time, on renders.

Run from the repository root::

    python benchmarks/detect.py            # 6 images per condition (a few minutes on a loaded machine)
    python benchmarks/detect.py --quick    # 2 images per condition
    python benchmarks/detect.py --crlb     # also the Cramer-Rao bound of the BB centres

The seeds here are the held-out set: the detector was tuned on other seeds (7000-series renders).

Images are rendered with truth (``carmcheck.synth.render``) in the fleet geometry (1024 x 1024, f = 4800 /
4850 px, source-to-isocentre 650 mm, the bundled 36-BB phantom with 2 and 4 mm BBs, II field radius
490 px, anatomy-like background, scatter, vignetting, focal-spot + II blur, Poisson noise), AP and
LAT alternating, each phantom placement shifted up to +-10 mm and rotated in-plane at random. The
conditions: dose 3000 (default) and 750 (a quarter) photons/pixel, 0 or 6 distractors (screws,
clips), tilt 0 or 15 deg about the two axes across the beam.

Per condition it prints, for carmcheck's detector and, on the same images, plain ``blob_log``
centres and OpenCV ``SimpleBlobDetector`` centres:

- RMS / p95 localisation error (px) over the BBs each method found, against the projected centre;
- recall over the *usable* BBs (shadow wholly inside the field, not overlapping another BB, not
  covered by a distractor); found = a detection within 2 px;
- false detections: accepted detections not within 2 px of any BB (a distractor or noise passed on);
- for carmcheck only: BBs whose shadow overlaps another BB's or a distractor's (inside the
  field) passed on anyway: accepted by the detector / given an id by the matcher, of all such BBs,
  and the largest error of those with an id; false matches (an id that is not the BB there), matched BBs, refused
  matches, detection and matching time per image (CPU ms, single-threaded BLAS set below; the least of
  ``--passes`` runs of the same image, and over all images also the first run's).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from carmcheck.image.detect import detect_bbs, expected_diameter_range_px  # noqa: E402
from carmcheck.synth.fleet import NOMINAL_F_PX, SOURCE_ISO_MM, Placement, view_pose  # noqa: E402
from carmcheck.geometry.projection import intrinsics  # noqa: E402
from carmcheck.match.matcher import match_bbs  # noqa: E402
from carmcheck.match.phantom import default_phantom  # noqa: E402
from carmcheck.synth.render import RenderSettings, render  # noqa: E402
from carmcheck.image.detection import fit as fitmod

FOUND_PX = 2.0


def blob_log_centres(img: np.ndarray, drange: tuple[float, float]) -> np.ndarray:
    """Plain scikit-image blob_log on the full-resolution, inverted, normalised image."""
    from skimage.feature import blob_log

    a = img.astype(np.float64)
    a = (a.max() - a) / max(np.ptp(a), 1e-12)
    blobs = blob_log(a, min_sigma=drange[0] / 2 / math.sqrt(2), max_sigma=drange[1] / 2 / math.sqrt(2),
                     num_sigma=8, threshold=0.05)
    return blobs[:, [1, 0]].astype(float) if len(blobs) else np.empty((0, 2))


def simple_blob_centres(img: np.ndarray, drange: tuple[float, float]) -> np.ndarray:
    """OpenCV SimpleBlobDetector on the 8-bit image, dark blobs in the BB area range."""
    import cv2

    a = img.astype(np.float64)
    lo, hi = np.percentile(a, [0.5, 99.5])
    u8 = np.clip((a - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor, p.blobColor = True, 0
    p.filterByArea = True
    p.minArea = math.pi * (drange[0] / 2) ** 2 * 0.5
    p.maxArea = math.pi * (drange[1] / 2) ** 2 * 1.5
    p.filterByCircularity, p.minCircularity = True, 0.7
    p.filterByInertia, p.minInertiaRatio = True, 0.5
    p.filterByConvexity = False
    kps = cv2.SimpleBlobDetector_create(p).detect(u8)
    return np.array([k.pt for k in kps], dtype=float).reshape(-1, 2)


def score(points: np.ndarray, truth: np.ndarray, usable: np.ndarray) -> dict:
    if len(points) == 0:
        return {"err": np.empty(0), "found": 0, "false": 0, "usable": int(usable.sum()), "j": np.empty(0, int), "d": np.empty(0)}
    d, j = cKDTree(truth).query(points)
    hit = d < FOUND_PX
    found = set(j[hit]) & set(np.nonzero(usable)[0])
    return {"err": d[hit & usable[j]], "found": len(found), "false": int((~hit).sum()),
            "usable": int(usable.sum()), "j": j, "d": d}


def scene(k: int, dose: float, distractors: int, tilt_deg: float, rng: np.random.Generator):
    view = "AP" if k % 2 == 0 else "LAT"
    tilt = (tilt_deg * rng.choice([-1, 1]), tilt_deg * rng.choice([-1, 1]), rng.uniform(0, 360))
    if view == "LAT":  # tilt about the axes across the LAT beam (phantom y, z), in-plane about x
        tilt = (rng.uniform(0, 360), tilt[0], tilt[1])
    pl = Placement(shift_mm=tuple(rng.uniform(-10, 10, 3)), tilt_deg=tilt)
    R, t = view_pose(view, placement=pl)
    K = intrinsics(NOMINAL_F_PX[view], 511.5, 511.5)
    s = RenderSettings(dose=dose, distractors=distractors)
    return view, K, render(default_phantom(), K, R, t, settings=s, rng=rng)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--images", type=int, default=None)
    ap.add_argument("--crlb", action="store_true", help="also print the Cramer-Rao bound of the centres")
    ap.add_argument("--seed-base", type=int, default=None,
                    help="render another seed set (the tuning sets: 7000 with 3 images, 8000 with 6, 9700 and 9800 "
                         "with 12) instead of the held-out one")
    ap.add_argument("--passes", type=int, default=3,
                    help="time detect + match this many times per image, in passes over all the images, and keep "
                         "the least (the shared machine's speed drifts by ~10 %% within minutes and stalls for "
                         "seconds); the first pass is reported too")
    args = ap.parse_args()
    n = args.images or (2 if args.quick else 6)
    ph = default_phantom()
    drange = expected_diameter_range_px(ph.diameters_mm, 4800.0, source_object_mm_range=(0.85 * SOURCE_ISO_MM, 1.2 * SOURCE_ISO_MM), tolerance=0.15)
    print(f"# {n} images per condition, diameter range {drange[0]:.1f}-{drange[1]:.1f} px, "
          f"single-threaded BLAS; CPU ms per image; load average {os.getloadavg()[0]:.1f}")
    if args.crlb:
        for tilt in (0.0, 15.0):
            crlb(drange, tilt_deg=tilt)
    header = ("condition", "method", "RMS px", "p95 px", "recall", "false det", "touching passed on (det/id)", "false match",
              "matched", "refused", "detect ms", "match ms", "detect+match ms")
    print(" | ".join(header))
    rows = []
    pooled: dict[float, list[float]] = {}  # carmcheck's errors per dose, all conditions
    touch_all = [0, 0, []]  # touching BBs, accepted by the detector, errors of those given an id
    all_both: list[float] = []
    first_both: list[float] = []  # each image's first pass (the first image pays the imports)
    conds = [(dose, distractors, tilt) for dose in (3000.0, 750.0) for distractors in (0, 6) for tilt in (0.0, 15.0)]
    scenes_of, images_of = {}, {}
    for c in conds:
        dose, distractors, tilt = c
        seed = int(dose) * 100 if args.seed_base is None else args.seed_base + int(dose) // 10
        rng = np.random.default_rng(seed + distractors * 10 + int(tilt))
        scenes_of[c] = [scene(k, dose, distractors, tilt, rng) for k in range(n)]
        images_of[c] = [r.image.astype(np.float32) for _, _, r in scenes_of[c]]
    # each pass goes over all the images in turn (~10 s between an image's passes): the shared VM
    # slows down for seconds at a time (once for ~15 s, by 1.7x), and passes close together can
    # all fall in one such spell
    runs_of = {c: [[] for _ in range(n)] for c in conds}
    outs_of: dict = {c: [None] * n for c in conds}
    for _ in range(args.passes):
        for c in conds:
            for k, (view, K, _) in enumerate(scenes_of[c]):
                img = images_of[c][k]
                c0 = time.process_time()
                det = detect_bbs(img, diameter_px_range=drange)
                c1 = time.process_time()
                m = match_bbs(det.points_px(), ph, K, diameters_px=det.diameters_px(), view_hint=view,
                              image_shape=img.shape) if len(det.bbs) >= 6 else None
                c2 = time.process_time()
                runs_of[c][k].append(((c1 - c0) * 1e3, (c2 - c1) * 1e3))
                outs_of[c][k] = (det, m)
    for c in conds:
        dose, distractors, tilt = c
        acc = {m: {"err": [], "found": 0, "usable": 0, "false": 0} for m in ("carmcheck", "blob_log", "SimpleBlobDetector")}
        fm = matched = refused = 0
        n_touch, n_touch_det, passed_err = 0, 0, []
        t_det: list[float] = []
        t_match: list[float] = []
        for k, (view, K, r) in enumerate(scenes_of[c]):
            img = images_of[c][k]
            det, m = outs_of[c][k]
            truth = np.array([[np.nan, np.nan] if b.x is None else [b.x, b.y] for b in r.truth.bbs])
            usable = np.array([b.inside_field and not b.overlapped and not b.occluded and b.x is not None
                               for b in r.truth.bbs])
            touch = np.array([b.inside_field and (b.overlapped or b.occluded) and b.x is not None
                              for b in r.truth.bbs])
            truth = np.where(np.isfinite(truth), truth, -1e6)
            runs = runs_of[c][k]  # (detect ms, match ms) of each pass over this image
            first_both.append(sum(runs[0]))
            best = min(runs, key=sum)
            t_det.append(best[0])
            t_match.append(best[1])
            sc = score(det.points_px(), truth, usable)
            n_touch += int(touch.sum())
            if len(sc["j"]):
                hit = (sc["d"] < FOUND_PX) & touch[sc["j"]]
                n_touch_det += int(hit.sum())
                if m is not None and m.ok:
                    with_id = hit & np.array([bid is not None for bid in m.ids])
                    passed_err.extend(sc["d"][with_id].tolist())
            if m is None or not m.ok:
                refused += 1
            else:
                for bid, jj, dd in zip(m.ids, sc["j"], sc["d"]):
                    if bid is None:
                        continue
                    matched += 1
                    if dd >= FOUND_PX or r.truth.bbs[jj].id != bid:
                        fm += 1
            for name, pts in (("carmcheck", det.points_px()), ("blob_log", blob_log_centres(img, drange)),
                              ("SimpleBlobDetector", simple_blob_centres(img, drange))):
                s = sc if name == "carmcheck" else score(pts, truth, usable)
                a = acc[name]
                a["err"].extend(s["err"].tolist())
                a["found"] += s["found"]
                a["usable"] += s["usable"]
                a["false"] += s["false"]
        cond = f"dose {int(dose)}, {distractors} distr, tilt {int(tilt)}"
        for name, a in acc.items():
            e = np.asarray(a["err"])
            rms = float(np.sqrt(np.mean(e**2))) if e.size else float("nan")
            p95 = float(np.percentile(e, 95)) if e.size else float("nan")
            row = [cond, name, f"{rms:.4f}", f"{p95:.3f}", f"{100 * a['found'] / max(a['usable'], 1):.1f}%",
                   str(a["false"])]
            if name == "carmcheck":
                pooled.setdefault(dose, []).extend(a["err"])
                touch_all[0] += n_touch
                touch_all[1] += n_touch_det
                touch_all[2] += passed_err
                row += [f"{n_touch_det}/{len(passed_err)} of {n_touch}" + (f" (max {max(passed_err):.2f} px)" if passed_err else "")]
                t_both = np.add(t_det, t_match)
                row += [str(fm), str(matched), f"{refused}/{n}",
                        f"{np.median(t_det):.0f} (max {max(t_det):.0f})",
                        f"{np.median(t_match):.0f} (max {max(t_match):.0f})",
                        f"{np.median(t_both):.0f} (max {t_both.max():.0f})"]
                all_both.extend(t_both.tolist())
            else:
                row += ["", "", "", "", "", "", ""]
            rows.append(row)
            print(" | ".join(row), flush=True)

    for dose, e in pooled.items():
        print(f"# carmcheck, dose {int(dose)}, all conditions: RMS {np.sqrt(np.mean(np.square(e))):.4f} px over {len(e)} BBs")
    te = np.asarray(touch_all[2])
    print(f"# BBs overlapping another BB or a distractor: {touch_all[0]}; accepted by the detector {touch_all[1]}, "
          f"given an id {te.size}" + (f" (errors median {np.median(te):.3f} px, max {te.max():.3f} px, "
                                      f"{int(np.sum(te > 0.1))} over 0.1 px)" if te.size else ""))
    for name, vals in ((f"least of {args.passes} passes", all_both), ("first pass", first_both)):
        b = np.asarray(vals)
        print(f"# detect + match over all {b.size} images, {name}: median {np.median(b):.0f} ms, p90 "
              f"{np.percentile(b, 90):.0f} ms, max {b.max():.0f} ms, {int(np.sum(b > 150))} above 150 ms")
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")


def crlb(drange: tuple[float, float], images: int = 4, tilt_deg: float = 0.0) -> None:
    """Cramer-Rao bound of the BB centres at the default and a quarter dose.

    Fisher information of the detector's own forward model (centre, R, blur, attenuation, cubic
    background, scatter level: the nuisance parameters it must estimate) at its fit to a
    noise-free render, with the Poisson variance of the counts before the detector blur (the blur
    after the noise is invertible and adds no information; its part is taken out of the fitted
    blur). The gain (image units per photon) comes from a noisy and a noise-free render of the
    same scene. Also the bound with every nuisance parameter known (centre only).
    """
    g1 = np.exp(-np.arange(-3, 4) ** 2 / (2 * 0.6**2))
    g1 /= g1.sum()
    blur_var = float((g1**2).sum()) ** 2  # variance kept by the 0.6 px detector blur
    full, centre_only, shared = [], [], []
    for k in range(images):
        rng = np.random.default_rng(900 + k)
        view = "AP" if k % 2 == 0 else "LAT"
        tilt = (tilt_deg * rng.choice([-1, 1]), tilt_deg * rng.choice([-1, 1]), rng.uniform(0, 360))
        if view == "LAT":  # as in scene(): tilt about the axes across the LAT beam
            tilt = (tilt[2], tilt[0], tilt[1])
        pl = Placement(shift_mm=tuple(rng.uniform(-10, 10, 3)), tilt_deg=tilt)
        R, t = view_pose(view, placement=pl)
        K = intrinsics(NOMINAL_F_PX[view], 511.5, 511.5)
        clean, noisy = (render(default_phantom(), K, R, t, settings=RenderSettings(noise=nz),
                               rng=np.random.default_rng(5)).image.astype(np.float64) for nz in (False, True))
        yy, xx = np.mgrid[:1024, :1024]
        cen = np.hypot(xx - 511.5, yy - 511.5) < 300
        black = RenderSettings().black_level
        gain = float(np.var((noisy - clean)[cen]) / np.mean(clean[cen] - black)) / blur_var
        det = detect_bbs(clean.astype(np.float32), diameter_px_range=drange)
        fitmod._FIT_TRACE = {"deblur": RenderSettings().detector_blur_px}
        try:
            fitmod._fit_profile(-clean, det.points_px(), det.diameters_px() / 2, zero_level=0.0, inside=None,
                           others_xy=det.points_px(), others_r=det.diameters_px() / 2)
            fits = fitmod._FIT_TRACE["fits"]
        finally:
            fitmod._FIT_TRACE = None
        for f in fits:
            var = gain * np.maximum(f["model"] - black, 1.0)
            H = np.einsum("nmi,nm,nmj->nij", f["J"], f["m"] / var, f["J"])
            C = np.linalg.inv(H)
            full += list(C[:, 0, 0] + C[:, 1, 1])
            keep = [i for i in range(H.shape[1]) if i not in (3, 4)]  # blur and attenuation known
            C3 = np.linalg.inv(H[:, keep][:, :, keep])
            shared += list(C3[:, 0, 0] + C3[:, 1, 1])
            C2 = np.linalg.inv(H[:, :2, :2])
            centre_only += list(C2[:, 0, 0] + C2[:, 1, 1])
    for scale, name in ((1.0, "default dose"), (4.0, "quarter dose")):
        a = math.sqrt(scale * float(np.mean(full)))
        b = math.sqrt(scale * float(np.mean(centre_only)))
        c = math.sqrt(scale * float(np.mean(shared)))
        print(f"# CRLB ({name}, tilt {tilt_deg:g} deg, {len(full)} BBs in {images} renders): radial RMS {a:.4f} px with the "
              f"model's nuisance parameters, {c:.4f} px with blur and attenuation known, "
              f"{b:.4f} px with all of them known")


if __name__ == "__main__":
    main()
