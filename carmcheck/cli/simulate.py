"""carmcheck simulate: the seed paper's simulation study (synthetic AP/LAT, perturbed intrinsics)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from carmcheck.cli.app import app

if TYPE_CHECKING:  # pragma: no cover
    from carmcheck.study.simulation import SimulationResult

_MAX_COUNT = 1_000_000
#: the PnP residual checks reject RMS > 10 px; noise of sigma s alone gives an RMS of s * sqrt(2)
MAX_NOISE_PX = 5.0


def _bad(option: str, message: str) -> typer.BadParameter:
    return typer.BadParameter(message, param_hint=f"'{option}'")


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def parse_number(
    option: str,
    text: str,
    *,
    integer: bool = False,
    minimum: float | None = None,
    exclusive: bool = False,
    maximum: float | None = None,
    unit: str = "",
) -> Any:
    """A finite number from an option's text, or a usage error naming the option and its range."""
    unit_s = f" {unit}" if unit else ""
    parts = []
    if minimum is not None:
        parts.append(f"{'>' if exclusive else '>='} {_num(minimum)}{unit_s}")
    if maximum is not None:
        parts.append(f"<= {_num(maximum)}{unit_s}")
    valid = ("an integer " if integer else "a number ") + " and ".join(parts)
    try:
        value: Any = int(text) if integer else float(text)
    except ValueError:
        raise _bad(option, f"{text!r} is not {'an integer' if integer else 'a number'}; valid: {valid}")
    if not math.isfinite(value):
        raise _bad(option, f"{text!r} is not finite; valid: {valid}")
    if minimum is not None and (value <= minimum if exclusive else value < minimum):
        raise _bad(option, f"{text} is out of range; valid: {valid}")
    if maximum is not None and value > maximum:
        raise _bad(option, f"{text} is out of range; valid: {valid}")
    return value


def parse_levels(option: str, text: str, *, below: float | None = None) -> tuple[float, ...]:
    """A comma-separated list of distinct pixel levels >= 0 (and < ``below`` when given)."""
    valid = "comma-separated numbers >= 0" + (f" and below {_num(below)} px" if below is not None else "")
    items = [s.strip() for s in text.split(",")]
    if not text.strip() or any(not s for s in items):
        raise _bad(option, f"{text!r} has an empty item; valid: {valid}, e.g. 100,200,300")
    out: list[float] = []
    for s in items:
        try:
            v = float(s)
        except ValueError:
            raise _bad(option, f"{s!r} is not a number; valid: {valid}, e.g. 100,200,300")
        if not math.isfinite(v) or v < 0 or (below is not None and v >= below):
            raise _bad(option, f"{s} is out of range; valid: {valid}")
        if v in out:
            raise _bad(option, f"{s} is listed twice; valid: {valid}, each once")
        out.append(v)
    return tuple(out)


def _fmt(v: float | None, digits: int) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _pm(mean: float | None, std: float | None, digits: int) -> str:
    return "n/a" if mean is None else f"{_fmt(mean, digits)}±{_fmt(std, digits)}"


def print_simulation(result: SimulationResult, *, note: str | None = None) -> None:
    """The rich table of a simulation result on stdout."""
    from rich import box
    from rich.table import Table

    from carmcheck.cli.output import console

    p = result.params
    table = Table(
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        collapse_padding=True,
        title=(
            f"Simulation study: {result.points} of {p.n_points} points kept, {p.trials} trials "
            f"per level, seed {p.seed}"
        ),
    )
    footer = (
        f"source-isocentre {p.source_iso_mm:g} mm (assumed; not stated in the paper), "
        f"AP f {p.f_ap_px:g} px, LAT f {p.f_lat_px:g} px, noise {p.noise_px:g} px. "
        "RMSE after rigid Procrustes; AP/LAT = mean reprojection error; mean±std over the "
        "trials that did not fail" + (f". {note}" if note else "")
    )
    headers = ("±f px", "±pp px", "RMSE mm", "p95 mm", "max mm", "AP px", "LAT px", "failed")
    for name in headers:
        table.add_column(name, justify="right", no_wrap=True)
    for lv in result.levels:
        table.add_row(
            f"{lv.focal_px:g}",
            f"{lv.pp_px:g}",
            _pm(lv.rmse_mm.mean, lv.rmse_mm.std, 3),
            _fmt(lv.rmse_mm.p95, 3),
            _fmt(lv.rmse_mm.max, 3),
            _pm(lv.reproj_px.AP.mean, lv.reproj_px.AP.std, 2),
            _pm(lv.reproj_px.LAT.mean, lv.reproj_px.LAT.std, 2),
            f"{lv.failed}/{lv.trials}" if lv.failed else "0",
        )
    out = console()
    out.print(table)
    out.print(footer, soft_wrap=True)


def check_plot_path(plot: Path | None) -> None:
    """Usage error for a plot path that cannot be written, before any work is done."""
    if plot is None:
        return
    if plot.suffix.lower() != ".png":
        raise _bad("--plot", f"{str(plot)!r} does not end in .png; valid: a FILE.png path")
    parent = plot.parent if str(plot.parent) else Path(".")
    if not parent.is_dir():
        raise _bad("--plot", f"the directory {str(parent)!r} does not exist; valid: a FILE.png path")


def run_and_show(
    params: Any, *, json_out: bool, plot: Path | None, note: str | None = None, jobs: int = 1
) -> None:
    """Run the study with a progress bar (stderr, TTY only, never with JSON) and show the result.

    ``jobs > 1`` runs the levels in that many processes; the result is the same.
    """
    from carmcheck.cli.output import emit_json, notice, progress
    from carmcheck.errors import InputError
    from carmcheck.study.simulation import TooFewPointsError, levels_of, run_simulation

    n_levels = len(levels_of(params))
    try:
        with progress(n_levels, "simulating", enabled=not json_out) as advance:
            map_fn = None
            if jobs > 1:
                from carmcheck.parallel import parallel_map

                def map_fn(fn, items):
                    return parallel_map(fn, items, jobs=jobs, on_result=lambda _: advance())

            result = run_simulation(params, on_level=advance, map_fn=map_fn)
    except TooFewPointsError as exc:
        raise InputError(
            str(exc),
            hint=(
                "increase --n-points or --source-iso-mm, or lower --edge-margin-px or "
                "--min-disparity-px"
            ),
        ) from exc
    if json_out:
        emit_json(result)
    else:
        print_simulation(result, note=note)
    failed = sum(lv.failed for lv in result.levels)
    if failed:
        total = sum(lv.trials for lv in result.levels)
        notice(
            f"carmcheck: {failed} of {total} trials failed (PnP or triangulation rejected) and are "
            "excluded from the statistics; see the 'failed' count of each level"
        )
    if plot is not None:
        from carmcheck.reports.study_plot import plot_tolerance_levels

        try:
            plot_tolerance_levels(
                result.levels,
                plot,
                title=f"Simulation: {result.points} points, {params.trials} trials per level",
            )
        except OSError as exc:
            raise InputError(f"cannot write the plot {str(plot)!r}: {exc.strerror or exc}") from exc
        notice(f"carmcheck: wrote {plot}")
    empty = [lv for lv in result.levels if lv.trials and lv.failed == lv.trials]
    if empty:
        from carmcheck.errors import AnalysisError

        names = ", ".join(f"±{lv.focal_px:g}/±{lv.pp_px:g} px" for lv in empty[:4])
        more = f" and {len(empty) - 4} more" if len(empty) > 4 else ""
        raise AnalysisError(
            f"every trial of {len(empty)} level(s) failed ({names}{more}), so they have no statistics",
            hint=(
                "the PnP residual checks reject fits worse than 10 px RMS or 30 px at any point; "
                "use smaller --focal-levels/--pp-levels"
            ),
        )


@app.command("simulate")
def simulate(
    f_ap_px: str = typer.Option("4500", "--f-ap-px", metavar="PX", help="AP focal length (px, > 0)."),
    f_lat_px: str = typer.Option("4550", "--f-lat-px", metavar="PX", help="LAT focal length (px, > 0)."),
    width_px: str = typer.Option("1024", "--width-px", metavar="PX", help="Image width (px, integer >= 2)."),
    height_px: str = typer.Option(
        "1024", "--height-px", metavar="PX", help="Image height (px, integer >= 2)."
    ),
    pixel_spacing_mm: str = typer.Option(
        "0.21", "--pixel-spacing-mm", metavar="MM", help="Detector pixel pitch (mm, > 0)."
    ),
    cube_mm: str = typer.Option(
        "150", "--cube-mm", metavar="MM", help="Side of the test cube centred at the isocentre (mm, > 0)."
    ),
    n_points: str = typer.Option(
        "500", "--n-points", metavar="N", help="Points sampled uniformly in the cube (integer >= 6)."
    ),
    edge_margin_px: str = typer.Option(
        "40", "--edge-margin-px", metavar="PX",
        help="Keep a point only if it projects at least this far inside both images (px, >= 0).",
    ),
    min_disparity_px: str = typer.Option(
        "40", "--min-disparity-px", metavar="PX",
        help="Keep a point only if its AP and LAT pixel positions differ by at least this (px, >= 0).",
    ),
    source_iso_mm: str = typer.Option(
        "400", "--source-iso-mm", metavar="MM",
        help=(
            "Source-to-isocentre distance (mm, > half the cube side). The paper does not state it; "
            "at 400 mm its point filter keeps about 74 of 500 points, as the paper reports, so "
            "400 is the default."
        ),
    ),
    trials: str = typer.Option("200", "--trials", metavar="N", help="Monte Carlo trials per level (integer >= 1)."),
    seed: str = typer.Option(
        "0", "--seed", metavar="N",
        help="Seed of the points, perturbations and noise (integer >= 0); same seed, same JSON.",
    ),
    focal_levels: str = typer.Option(
        "100,200,300,400,500,600,700", "--focal-levels", metavar="PX,PX,...",
        help="Focal-length perturbation levels: f' = f + U(-1,1)*level (px, >= 0, below the smaller f).",
    ),
    pp_levels: str = typer.Option(
        "20,50,100,200", "--pp-levels", metavar="PX,PX,...",
        help="Principal-point levels: cx' = cx + U(-1,1)*level, same for cy (px, >= 0).",
    ),
    noise_px: str = typer.Option(
        "0", "--noise-px", metavar="SIGMA",
        help=(
            "Gaussian noise (sigma per axis) added to the 2D observations (px, 0-5; 0 = exact "
            "projections). Above 5 px the PnP residual checks (10 px RMS) would reject fits "
            "for the noise alone."
        ),
    ),
    engine: str | None = typer.Option(
        None, "--engine", metavar="batched|opencv",
        help=(
            "Monte Carlo engine: batched (compiled, all trials of a level at once; the default "
            "when this build has it) or opencv (the per-trial cv2 reference); they agree within "
            "1e-4 mm / 1e-4 px."
        ),
    ),
    jobs: str = typer.Option(
        "1", "--jobs", metavar="N",
        help=(
            "Processes to run the levels in (integer 1-256); the batched engine already uses "
            "every core from one process (CARMCHECK_THREADS threads). The result does not depend "
            "on either."
        ),
    ),
    json_out: bool = typer.Option(False, "--json", help="Write the result as JSON to stdout (contract: docs/cli.md)."),
    plot: Path | None = typer.Option(
        None, "--plot", metavar="FILE.png",
        help="Draw the paper's Figures 2 and 3 (RMSE and reprojection vs focal level, one panel per principal-point level).",
    ),
) -> None:
    """Run the seed paper's simulation study: perturb AP/LAT intrinsics, re-estimate both poses by
    PnP, triangulate, align by rigid Procrustes, and report the 3D RMSE and reprojection error per
    perturbation level."""
    f_ap = parse_number("--f-ap-px", f_ap_px, minimum=0, exclusive=True, unit="px")
    f_lat = parse_number("--f-lat-px", f_lat_px, minimum=0, exclusive=True, unit="px")
    cube = parse_number("--cube-mm", cube_mm, minimum=0, exclusive=True, unit="mm")
    values = dict(
        f_ap_px=f_ap,
        f_lat_px=f_lat,
        width_px=parse_number("--width-px", width_px, integer=True, minimum=2, maximum=_MAX_COUNT),
        height_px=parse_number("--height-px", height_px, integer=True, minimum=2, maximum=_MAX_COUNT),
        pixel_spacing_mm=parse_number(
            "--pixel-spacing-mm", pixel_spacing_mm, minimum=0, exclusive=True, unit="mm"
        ),
        cube_mm=cube,
        n_points=parse_number("--n-points", n_points, integer=True, minimum=6, maximum=_MAX_COUNT),
        edge_margin_px=parse_number("--edge-margin-px", edge_margin_px, minimum=0, unit="px"),
        min_disparity_px=parse_number("--min-disparity-px", min_disparity_px, minimum=0, unit="px"),
        source_iso_mm=parse_number(
            "--source-iso-mm", source_iso_mm, minimum=cube / 2, exclusive=True, unit="mm"
        ),
        trials=parse_number("--trials", trials, integer=True, minimum=1, maximum=_MAX_COUNT),
        seed=parse_number("--seed", seed, integer=True, minimum=0, maximum=2**63 - 1),
        focal_levels_px=parse_levels("--focal-levels", focal_levels, below=min(f_ap, f_lat)),
        pp_levels_px=parse_levels("--pp-levels", pp_levels),
        noise_px=parse_number("--noise-px", noise_px, minimum=0, maximum=MAX_NOISE_PX, unit="px"),
        engine=parse_engine(engine),
    )
    n_jobs = parse_number("--jobs", jobs, integer=True, minimum=1, maximum=256)
    check_plot_path(plot)

    from carmcheck.study.simulation import SimulationParams

    run_and_show(SimulationParams(**values), json_out=json_out, plot=plot, jobs=n_jobs)


def kernel_built() -> bool:
    """Whether this installation has the batched engine's compiled kernel (needs a C compiler)."""
    import importlib.util

    return importlib.util.find_spec("carmcheck.study._kernel") is not None


def default_engine() -> str:
    """The batched engine when this build has it, else the OpenCV reference loop (with a notice)."""
    if kernel_built():
        return "batched"
    from carmcheck.cli.output import notice

    notice(
        "carmcheck: the batched engine was not built (no C compiler when carmcheck was installed); "
        "the study runs on the per-trial OpenCV engine, about 100x slower: reinstall with a C "
        "compiler for the fast engine"
    )
    return "opencv"


def parse_engine(text: str | None) -> str:
    """``batched`` or ``opencv`` (None: :func:`default_engine`), or a usage error naming ``--engine``."""
    if text is None:
        return default_engine()
    if text not in ("batched", "opencv"):
        raise _bad("--engine", f"{text!r} is not an engine; valid: batched or opencv")
    if text == "batched" and not kernel_built():
        raise _bad("--engine", "the batched engine is not available in this build (no C compiler "
                   "when carmcheck was installed); valid: opencv")
    return text
