"""carmcheck demo: the whole QA workflow on the bundled sample fleet, in a throw-away registry.

For every serial of the sample fleet: ``calibrate`` from its four AP/LAT pairs, ``perturb
--focal 500`` (the paper's real-data protocol), then a routine ``check`` of a fresh pair rendered
for the unit "two weeks later" with its true intrinsics; finally ``report --all`` and one HTML
report per serial. The steps run the real commands in-process, so the demo exercises exactly
what a user runs.
"""

from __future__ import annotations

import contextlib
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import typer

from carmcheck.cli.app import app

#: trials per level and pair in the demo (perturb's own default is 1000)
DEMO_TRIALS = 200


def locate_fleet(data: Path | None) -> Path | None:
    """``--data DIR``, else ``./sample_data/fleet``, else the checkout next to the package."""
    if data is not None:
        return data
    import carmcheck

    for cand in (Path.cwd() / "sample_data" / "fleet",
                 Path(carmcheck.__file__).resolve().parent.parent / "sample_data" / "fleet"):
        if (cand / "fleet.json").is_file():
            return cand
    return None


def _run(args: list[str]) -> tuple[int, str, str]:
    """Run one carmcheck command in-process; returns (exit code, stdout, stderr)."""
    import typer.main

    from carmcheck.cli import load_commands

    load_commands()  # a worker process of --jobs imported this module alone: no command yet
    cmd = typer.main.get_command(app)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cmd.main(args=args, prog_name="carmcheck", standalone_mode=False)
    return int(code or 0), out.getvalue(), err.getvalue()


def _check_pair(unit, phantom, folder: Path) -> tuple[Path, Path]:
    """Render a new AP/LAT pair of ``unit`` 14 days after its last pair (its true intrinsics)."""
    from datetime import timedelta

    from carmcheck.synth.export import AcquisitionTags, write_dicom
    from carmcheck.synth.fleet import NOMINAL_SID_MM, PIXEL_SPACING_MM, SOURCE_ISO_MM, render_pair

    last = unit.pairs[-1]
    first = unit.pairs[0]
    pair = last.model_copy(update={
        "index": last.index + 1, "acquired_at": last.acquired_at + timedelta(days=14),
        "placement": first.placement, "distractors": 0,
        "seed_ap": (last.seed_ap + 1) % 2**63, "seed_lat": (last.seed_lat + 1) % 2**63,
    })
    imgs = render_pair(phantom, unit, pair)
    paths = []
    for view in ("AP", "LAT"):
        at = pair.acquired_at + (timedelta(seconds=pair.lat_delay_s) if view == "LAT" else timedelta())
        meta = AcquisitionTags(
            serial=unit.serial, manufacturer=unit.manufacturer, model=unit.model, view=view,
            pixel_spacing_mm=PIXEL_SPACING_MM, sid_mm=NOMINAL_SID_MM,
            source_patient_mm=SOURCE_ISO_MM, acquired_at=at,
            shutter_centre_px=unit.field_centre_px, shutter_radius_px=unit.field_radius_px,
            series_number=pair.index, instance_number=1 if view == "AP" else 2,
        )
        p = folder / unit.serial / f"{pair.acquired_at:%Y%m%d}_check_{view}.dcm"
        write_dicom(p, imgs[view].image, meta=meta, photometric=unit.photometric)
        paths.append(p)
    return paths[0], paths[1]


@dataclass
class _SerialResult:
    lines: list
    failures: int = 0
    errors: int = 0
    html: list = field(default_factory=list)


@dataclass(frozen=True)
class _SerialTask:
    unit: object
    fleet_dir: Path
    db_path: Path
    work: Path
    trials: int
    engine: str


def _serial_pipeline(task: _SerialTask) -> _SerialResult:
    """calibrate, perturb, check and the HTML report of one serial (top level: picklable)."""
    from carmcheck.match.phantom import default_phantom

    unit, fleet_dir, db_path, work = task.unit, task.fleet_dir, task.db_path, task.work
    trials, engine = task.trials, task.engine
    phantom = default_phantom()
    lines: list[str] = []
    res = _SerialResult(lines)
    s = unit.serial
    folder = fleet_dir / s
    t0 = time.perf_counter()
    code, so, se = _run(["calibrate", "--db", str(db_path), "--json", str(folder)])
    if code != 0:
        res.errors += 1
        lines.append(f"{s}: calibrate failed (exit {code}): {se.strip().splitlines()[-1] if se.strip() else ''}")
        return res
    cal = json.loads(so)["views"]
    lines.append(f"{s}: calibrated in {time.perf_counter() - t0:.1f} s: " + "; ".join(
        f"{v} f {cal[v]['f_px']:.1f} ± {cal[v]['std']['f_px']:.1f} px (true "
        f"{unit.intrinsics(v).f_px:.1f}), cx {cal[v]['cx_px']:.1f} (true "
        f"{unit.intrinsics(v).cx_px:.1f}), cy {cal[v]['cy_px']:.1f} (true "
        f"{unit.intrinsics(v).cy_px:.1f})" for v in ("AP", "LAT")))

    t0 = time.perf_counter()
    code, so, se = _run(["perturb", "--db", str(db_path), "--serial", s, "--focal", "500",
                         "--trials", str(trials), "--engine", engine, "--json"])
    if code not in (0, 1):
        res.errors += 1
        lines.append(f"{s}: perturb failed (exit {code}): {se.strip()}")
        return res
    st = json.loads(so)
    res.failures += int(code == 1)
    worst = max(st["levels"], key=lambda lv: (lv["focal_px"], lv["pp_px"]))
    same_f = [lv for lv in st["levels"] if lv["focal_px"] == worst["focal_px"]]
    spread = max(lv["rmse_mm"]["mean"] for lv in same_f) - min(lv["rmse_mm"]["mean"] for lv in same_f)
    bound = "none" if st["bound_focal_px"] is None else f"±{st['bound_focal_px']:g} px"
    lines.append(f"{s}: tolerance study {st['verdict']} in {time.perf_counter() - t0:.1f} s, bound "
        f"{bound}; at ±{worst['focal_px']:g} px / ±{worst['pp_px']:g} px RMSE mean "
        f"{worst['rmse_mm']['mean']:.3f} mm, p95 {worst['rmse_mm']['p95']:.3f} mm; at "
        f"±{worst['focal_px']:g} px focal the principal-point level changes the mean by "
        f"{spread:.3f} mm")

    t0 = time.perf_counter()
    ap, lat = _check_pair(unit, phantom, work / "check")
    code, so, se = _run(["check", "--db", str(db_path), "--json", str(ap), str(lat)])
    if code not in (0, 1):
        res.errors += 1
        lines.append(f"{s}: check failed (exit {code}): {se.strip()}")
        return res
    ck = json.loads(so)
    res.failures += int(code == 1)
    lines.append(f"{s}: check of a new pair {ck['verdict']} in {time.perf_counter() - t0:.1f} s: RMSE "
        f"{ck['rmse_mm']:.3f} mm, drift AP {ck['drift']['AP']['df_px']:+.1f} px, LAT "
        f"{ck['drift']['LAT']['df_px']:+.1f} px")

    html = work / "reports" / f"{s}.html"
    html.parent.mkdir(parents=True, exist_ok=True)
    code, so, se = _run(["report", "--db", str(db_path), s, "--format", "html", "--out",
                         str(html)])
    if code in (0, 1):
        res.html.append(html)
    else:
        res.errors += 1
        lines.append(f"{s}: report failed (exit {code}): {se.strip()}")

    return res


def _map_serials(tasks: list, jobs: int):
    """Yield each serial's result in order; ``jobs`` > 1 runs serials in spawned processes
    (each single-threaded), which roughly halves the demo on two cores."""
    if jobs <= 1:
        for t in tasks:
            yield _serial_pipeline(t)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from carmcheck.parallel import single_threaded_children

    with single_threaded_children():
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
        futures = [pool.submit(_serial_pipeline, t) for t in tasks]
    try:
        for fut in futures:
            yield fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


@app.command("demo")
def demo(
    db: Optional[Path] = typer.Option(
        None, "--db", metavar="PATH", dir_okay=False, show_default=False,
        help="Registry database to use (default: a fresh one in a temporary folder; "
        "$CARMCHECK_DB is not used).",
    ),
    data: Optional[Path] = typer.Option(
        None, "--data", metavar="DIR", file_okay=False,
        help="The sample fleet folder (default: ./sample_data/fleet, else the checkout's).",
    ),
    trials: int = typer.Option(
        DEMO_TRIALS, "--trials", metavar="N", min=1, max=100000,
        help="Trials per level and pair of the tolerance studies (perturb's default is 1000).",
    ),
    serials: list[str] = typer.Option(
        [], "--serial", metavar="S", show_default=False,
        help="Run the demo on this serial of the fleet only (repeatable; default: all five).",
    ),
    jobs: int = typer.Option(
        2, "--jobs", metavar="N", min=1, max=64,
        help="Serials processed in parallel (processes).",
    ),
    out_dir: Optional[Path] = typer.Option(
        None, "--out-dir", metavar="DIR", file_okay=False,
        help="Where the check images and HTML reports go (default: a new temporary folder).",
    ),
) -> None:
    """Run the whole QA workflow on the sample fleet: calibrate every serial, run the tolerance
    study (perturb --focal 500), check a new pair per serial, print the fleet report and write
    one HTML report per serial.

    Uses a fresh registry in a temporary folder unless --db is given. Exit 1 if a verdict is
    FAIL, 3 if a step could not run.
    """
    import tempfile

    from carmcheck.cli.output import console, notice
    from carmcheck.cli.simulate import default_engine
    from carmcheck.errors import InputError

    t_start = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="carmcheck-demo-")) if out_dir is None else out_dir
    work.mkdir(parents=True, exist_ok=True)
    db_path = db if db is not None else work / "registry.sqlite"
    out = console()

    def say(text: str) -> None:
        out.print(text, markup=False, soft_wrap=True)

    fleet_dir = locate_fleet(data)
    if data is not None and not (data / "fleet.json").is_file():
        raise InputError(f"{data} holds no fleet.json", hint="pass the sample_data/fleet folder")
    if fleet_dir is None:
        from carmcheck.synth.export import write_fleet

        fleet_dir = work / "fleet"
        notice("carmcheck demo: sample_data/fleet not found (not a source checkout?); rendering "
               f"the sample fleet into {fleet_dir} from its seeds (takes longer)")
        write_fleet(fleet_dir, serials=list(serials) or None)

    from carmcheck.synth.fleet import FleetSpec

    spec = FleetSpec.model_validate_json((fleet_dir / "fleet.json").read_text(encoding="utf-8"))
    unknown = sorted(set(serials) - {u.serial for u in spec.units})
    if unknown:
        raise typer.BadParameter(
            f"{unknown[0]} is not in the sample fleet; valid: "
            + ", ".join(u.serial for u in spec.units), param_hint="'--serial'")
    if serials:
        spec = spec.model_copy(update={"units": [u for u in spec.units if u.serial in serials]})
    engine = default_engine()
    say(f"carmcheck demo: {len(spec.units)} C-arms of the sample fleet ({fleet_dir}), registry "
        f"{db_path}")
    say(f"  tolerance studies: {trials} trials per level and pair, engine {engine}"
        + (" (perturb defaults to 1000; fewer here to keep the demo under a minute)"
           if trials < 1000 else ""))

    from carmcheck.store.registry import Registry

    Registry.open(db_path).close()  # create the schema once, before any worker opens it
    tasks = [_SerialTask(unit, fleet_dir, db_path, work, trials, engine) for unit in spec.units]
    n_jobs = max(1, min(jobs, len(tasks)))
    failures = errors = 0
    html_paths = []
    for res in _map_serials(tasks, n_jobs):
        for line in res.lines:
            say(line)
        failures += res.failures
        errors += res.errors
        html_paths += res.html

    code, so, se = _run(["report", "--db", str(db_path), "--all"])
    say("")
    out.print(so.rstrip(), markup=False, soft_wrap=True)
    say("")
    say("HTML reports:")
    for p in html_paths:
        say(f"  {p}")
    say(f"demo finished in {time.perf_counter() - t_start:.1f} s; registry {db_path}")
    if failures or code == 1:
        raise typer.Exit(1)
    if errors or code not in (0, 1):
        raise typer.Exit(3)
