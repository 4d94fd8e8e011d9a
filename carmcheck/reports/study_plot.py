"""matplotlib figures from result models (Agg backend, imported lazily; computes nothing new).

:func:`plot_tolerance_levels` draws the seed paper's Figures 2 and 3 in one image: one column per
principal-point level; top row the 3D RMSE (mm), bottom row the AP and LAT reprojection error
(px), each mean +- std against the focal-length perturbation.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from carmcheck.study.montecarlo import LevelResult

__all__ = ["plot_tolerance_levels"]


def _none_to_nan(v: float | None) -> float:
    return float("nan") if v is None else float(v)


def plot_tolerance_levels(
    levels: Sequence[LevelResult],
    path: str | Path,
    *,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Write the RMSE and reprojection panels of a tolerance study to an image file.

    Parameters
    ----------
    levels : sequence of LevelResult
        Any order; grouped by ``pp_px`` (one column each) and sorted by ``focal_px``.
    path : str or Path
        Output file; the format follows the suffix (``.png``).
    title : str, optional
        Figure title.
    dpi : int

    Returns
    -------
    Path
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not levels:
        raise ValueError("no levels to plot")
    pps = sorted({lv.pp_px for lv in levels})
    fig = Figure(figsize=(3.2 * len(pps) + 0.6, 6.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(pps), squeeze=False, sharex=True, sharey="row")
    for j, pp in enumerate(pps):
        rows = sorted((lv for lv in levels if lv.pp_px == pp), key=lambda lv: lv.focal_px)
        f = [lv.focal_px for lv in rows]
        ax = axes[0, j]
        ax.errorbar(
            f,
            [_none_to_nan(lv.rmse_mm.mean) for lv in rows],
            yerr=[_none_to_nan(lv.rmse_mm.std) for lv in rows],
            marker="o",
            capsize=3,
            color="tab:blue",
            label="RMSE",
        )
        ax.set_title(f"principal point ±{pp:g} px")
        ax.grid(alpha=0.3)
        if j == 0:
            ax.set_ylabel("3D RMSE after Procrustes (mm)")
        ax = axes[1, j]
        for view, color, dx in (("AP", "tab:green", -4.0), ("LAT", "tab:red", 4.0)):
            stats = [getattr(lv.reproj_px, view) for lv in rows]
            ax.errorbar(
                [x + dx for x in f],  # side by side so the two error bars stay readable
                [_none_to_nan(s.mean) for s in stats],
                yerr=[_none_to_nan(s.std) for s in stats],
                marker="o",
                capsize=3,
                color=color,
                label=view,
            )
        ax.grid(alpha=0.3)
        ax.set_xlabel("focal-length perturbation ± (px)")
        if j == 0:
            ax.set_ylabel("mean reprojection error (px)")
            ax.legend(loc="upper left")
        failed = sum(lv.failed for lv in rows)
        if failed:
            axes[0, j].text(
                0.02, 0.95, f"{failed} failed trials excluded", transform=axes[0, j].transAxes,
                va="top", fontsize=8, color="tab:red",
            )
    for ax in axes[0]:
        ax.set_ylim(bottom=0)
    for ax in axes[1]:
        ax.set_ylim(bottom=0)
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path
