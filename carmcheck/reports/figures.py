"""matplotlib figures of the serial report, returned as PNG bytes (embedded in the HTML report).

They draw report models and nothing else: the tolerance study's levels, the check history's
drift and RMSE, and the detections over an image. Agg backend, imported lazily.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from carmcheck.reports.model import CheckSummary, OverlaySource, StudySummary

__all__ = ["study_png", "trend_png", "overlay_png"]


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig, dpi: int = 110) -> bytes:
    buf = io.BytesIO()
    # no timestamp in the PNG so that the same report gives the same bytes
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def _nan(v: float | None) -> float:
    return float("nan") if v is None else float(v)


def study_png(study: StudySummary) -> bytes:
    """RMSE (mean ± std and p95) and mean reprojection against the focal level, one line per
    principal-point level, with the criteria and the bound."""
    res = study.result
    fig = _figure(9.0, 3.6)
    ax_r, ax_p = fig.subplots(1, 2)
    pps = sorted({lv.pp_px for lv in res.levels})
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    for k, pp in enumerate(pps):
        rows = sorted((lv for lv in res.levels if lv.pp_px == pp), key=lambda lv: lv.focal_px)
        f = np.array([lv.focal_px for lv in rows])
        c = colours[k % len(colours)]
        ax_r.errorbar(f, [_nan(lv.rmse_mm.mean) for lv in rows],
                      yerr=[_nan(lv.rmse_mm.std) for lv in rows], marker="o", capsize=3,
                      color=c, label=f"±{pp:g} px mean±std")
        ax_r.plot(f, [_nan(lv.rmse_mm.p95) for lv in rows], ls="--", color=c, lw=1)
        ax_p.plot(f, [_nan(lv.reproj_px.AP.mean) for lv in rows], marker="o", color=c,
                  label=f"AP ±{pp:g} px")
        ax_p.plot(f, [_nan(lv.reproj_px.LAT.mean) for lv in rows], marker="s", ls=":", color=c,
                  label=f"LAT ±{pp:g} px")
    crit = res.criteria
    ax_r.axhline(crit.max_rmse_mm, color="k", lw=1, ls="-.", label=f"criterion {crit.max_rmse_mm:g} mm (p95)")
    ax_p.axhline(crit.max_reproj_px, color="k", lw=1, ls="-.", label=f"criterion {crit.max_reproj_px:g} px")
    if res.bound_focal_px is not None:
        for ax in (ax_r, ax_p):
            ax.axvline(res.bound_focal_px, color="grey", lw=1, ls=":")
    ax_r.set_xlabel("focal perturbation ± px")
    ax_r.set_ylabel("3D RMSE (mm); dashed: p95")
    ax_p.set_xlabel("focal perturbation ± px")
    ax_p.set_ylabel("mean reprojection (px)")
    ax_r.set_ylim(bottom=0)
    ax_p.set_ylim(bottom=0)
    for ax in (ax_r, ax_p):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left")
    fig.suptitle(f"{res.serial}: tolerance study of {study.created_at.date().isoformat()} "
                 f"({res.pairs} pairs, {res.params.trials} trials per level and pair)", fontsize=9)
    return _png(fig)


def trend_png(checks: Sequence[CheckSummary]) -> bytes:
    """Focal drift per view with the ± bound each check was judged against, and the RMSE."""
    import matplotlib.dates as mdates

    fig = _figure(9.0, 3.4)
    ax_d, ax_r = fig.subplots(1, 2)
    # the pair's acquisition time when the images carry one, else when the check ran
    t = [(c.result.acquired_at or c.created_at).replace(tzinfo=None) for c in checks]
    for view, marker in (("AP", "o"), ("LAT", "s")):
        ax_d.plot(t, [_nan(c.result.drift[view].df_px) for c in checks], marker=marker,
                  label=f"{view} Δf")
    bounds = [c.result.bound.bound_focal_px for c in checks]
    if any(b is not None for b in bounds):
        b = np.array([_nan(x) for x in bounds])
        ax_d.plot(t, b, color="k", ls="-.", lw=1, label="± bound")
        ax_d.plot(t, -b, color="k", ls="-.", lw=1)
    ax_d.axhline(0, color="grey", lw=0.5)
    ax_d.set_ylabel("focal drift from baseline (px)")
    ax_r.plot(t, [_nan(c.result.rmse_mm) for c in checks], marker="o", color="tab:purple",
              label="3D RMSE")
    ax_r.plot(t, [c.result.criteria.max_rmse_mm for c in checks], color="k", ls="-.", lw=1,
              label="criterion")
    ax_r.set_ylabel("3D RMSE (mm)")
    ax_r.set_ylim(bottom=0)
    for ax in (ax_d, ax_r):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        loc = mdates.AutoDateLocator()
        ax.xaxis.set_major_locator(loc)
        ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
        ax.tick_params(axis="x", labelsize=7)
        ax.set_xlabel("acquired")
    return _png(fig)


def overlay_png(src: OverlaySource, pixels: np.ndarray | None) -> bytes:
    """The image (grey, when readable) with each matched detection circled and labelled."""
    fig = _figure(4.4, 4.4)
    ax = fig.subplots()
    if pixels is not None:
        lo, hi = np.percentile(pixels, [1, 99])
        ax.imshow(pixels, cmap="gray", vmin=lo, vmax=hi if hi > lo else lo + 1,
                  interpolation="nearest")
    else:
        rows, cols = src.image_shape or (1024, 1024)
        ax.set_xlim(-0.5, cols - 0.5)
        ax.set_ylim(rows - 0.5, -0.5)
        ax.set_facecolor("#f4f4f4")
    xs = [d.x for d in src.detections]
    ys = [d.y for d in src.detections]
    ax.scatter(xs, ys, s=60, facecolors="none", edgecolors="tab:red", linewidths=0.8)
    for d in src.detections:
        if d.id:
            ax.annotate(d.id, (d.x, d.y), xytext=(4, -4), textcoords="offset points",
                        fontsize=5, color="yellow" if pixels is not None else "black")
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    when = src.acquired_at.date().isoformat() if src.acquired_at else "date unknown"
    ax.set_title(f"{src.view} ({src.origin}, {when}, {len(src.detections)} BBs)", fontsize=8)
    return _png(fig, dpi=100)
