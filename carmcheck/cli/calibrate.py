"""carmcheck calibrate: a serial's baseline intrinsics (AP and LAT) from phantom images.

Every image goes through :func:`carmcheck.qa.ingest.ingest_image` (load, detect, match); each view's
images are calibrated jointly by :func:`carmcheck.geometry.calibrate.calibrate_view`; the acquisitions and
both calibrations are then written to the registry in one transaction. Nothing is written unless
every step succeeded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from carmcheck.cli.app import app
from carmcheck.cli.history import db_option

VIEWS = ("AP", "LAT")
#: a directory argument takes the files with these suffixes, and extension-less DICOM files
IMAGE_SUFFIXES = {".dcm", ".dicom", ".dic", ".ima", ".png", ".tif", ".tiff", ".bmp"}


def _is_dicom(path: Path) -> bool:
    try:
        with path.open("rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:] == b"DICM"


def expand_inputs(paths: list[Path]) -> list[Path]:
    """Files as given; a directory becomes its image files (not recursive), sorted by name.

    Raises
    ------
    InputError
        A path does not exist, or a directory holds no image file.
    """
    from carmcheck.errors import InputError

    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(
                q
                for q in p.iterdir()
                if q.is_file()
                and not q.name.startswith(".")
                and (q.suffix.lower() in IMAGE_SUFFIXES or (q.suffix == "" and _is_dicom(q)))
            )
            if not found:
                raise InputError(
                    f"directory {p} holds no image files (DICOM, PNG, TIFF, BMP)",
                    hint="check the path",
                )
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise InputError(f"file {p} does not exist", hint="check the path")
    return out


def _view_json(cal: Any) -> dict:
    """The per-view JSON contract of docs/cli.md (plus ``poses``; ``k1``/``k2`` with --distortion)."""
    d: dict = {
        "f_px": cal.f_px,
        "cx_px": cal.cx_px,
        "cy_px": cal.cy_px,
        "f_mm": cal.f_mm,
        "std": {"f_px": cal.std.f_px, "cx_px": cal.std.cx_px, "cy_px": cal.std.cy_px},
        "rms_px": cal.rms_px,
        "images": cal.n_images,
        "dropped": [
            {"image": d.source, "id": d.id, "residual_px": d.residual_px} for d in cal.dropped
        ],
    }
    if cal.distortion:
        d["k1"], d["k2"] = cal.k1, cal.k2
        d["std"]["k1"], d["std"]["k2"] = cal.std.k1, cal.std.k2
    d["poses"] = [
        {
            "image": im.source,
            "bbs_used": im.n_used,
            "bbs_matched": im.n_matched,
            "rvec": list(im.rvec),
            "t_mm": list(im.t_mm),
            "source_to_phantom_mm": im.source_to_phantom_mm,
            "rms_px": im.rms_px,
        }
        for im in cal.images
    ]
    return d


def _render(serial: str, phantom_name: str, cals: dict, stored: dict, no_baseline: bool, db: Path) -> None:
    from rich import box
    from rich.table import Table

    from carmcheck.cli.output import console

    out = console()
    if not out.is_terminal:
        out.width = max(out.width, 200)  # files and pipes: do not squeeze the tables
    out.print(f"Calibration of {serial} with phantom {phantom_name}")
    t = Table(box=box.SIMPLE_HEAD, pad_edge=False, title_justify="left")
    for col in ("view", "f (px)", "±1σ", "f (mm)", "cx (px)", "±1σ", "cy (px)", "±1σ",
                "RMS (px)", "images", "dropped"):
        t.add_column(col, justify="left" if col == "view" else "right", no_wrap=True)
    for v, c in cals.items():
        t.add_row(
            v, f"{c.f_px:.1f}", f"{c.std.f_px:.2f}", "-" if c.f_mm is None else f"{c.f_mm:.1f}",
            f"{c.cx_px:.1f}", f"{c.std.cx_px:.2f}", f"{c.cy_px:.1f}", f"{c.std.cy_px:.2f}",
            f"{c.rms_px:.3f}", str(c.n_images), str(len(c.dropped)),
        )
    out.print(t)
    if any(c.distortion for c in cals.values()):
        for v, c in cals.items():
            out.print(f"{v} radial distortion: k1 = {c.k1:.4g} ± {c.std.k1:.2g}, "
                      f"k2 = {c.k2:.4g} ± {c.std.k2:.2g}")
    p = Table(title="Images", box=box.SIMPLE_HEAD, pad_edge=False, title_justify="left")
    for col in ("view", "image", "BBs used", "source-phantom (mm)", "RMS (px)"):
        p.add_column(col, justify="left" if col in ("view", "image") else "right", no_wrap=True)
    for v, c in cals.items():
        for im in c.images:
            p.add_row(v, str(im.source), f"{im.n_used}/{im.n_matched}",
                      f"{im.source_to_phantom_mm:.1f}", f"{im.rms_px:.3f}")
    out.print(p)
    for v, c in cals.items():
        for d in c.dropped:
            out.print(f"{v}: dropped BB {d.id} in {d.source}: residual {d.residual_px:.2f} px "
                      f"> {d.threshold_px:.2f} px")
    ids = ", ".join(f"{v} #{i}" for v, i in stored.items())
    if no_baseline:
        out.print(f"Stored as calibrations {ids} in {db} (--no-baseline: the baseline is unchanged)")
    else:
        out.print(f"Stored as calibrations {ids} in {db}; they are the new baseline of {serial}")


@app.command("calibrate")
def calibrate_command(
    files: Optional[list[Path]] = typer.Argument(
        None, help="Images or directories of images (each directory: every image file in it).",
        metavar="FILES_OR_DIRS", show_default=False,
    ),
    ap: list[Path] = typer.Option(
        [], "--ap", help="An AP image whose tags do not say the view (repeatable).",
        metavar="FILE", show_default=False,
    ),
    lat: list[Path] = typer.Option(
        [], "--lat", help="A LAT image whose tags do not say the view (repeatable).",
        metavar="FILE", show_default=False,
    ),
    serial: Optional[str] = typer.Option(
        None, "--serial", help="C-arm serial when the files have no DeviceSerialNumber.",
        metavar="SERIAL", show_default=False,
    ),
    phantom_file: Optional[Path] = typer.Option(
        None, "--phantom", help="Phantom definition (JSON/YAML); default: the bundled phantom. "
        "Stored with the calibration: perturb and check use it from then on.",
        metavar="FILE", dir_okay=False, show_default=False,
    ),
    pixel_spacing: Optional[float] = typer.Option(
        None, "--pixel-spacing", help="Detector pixel pitch in mm when ImagerPixelSpacing is missing "
        "(overrides the tag); needed for f in mm.", metavar="MM", show_default=False,
    ),
    distortion: bool = typer.Option(
        False, "--distortion", help="Also fit radial distortion k1, k2 (image-intensifier C-arms)."
    ),
    no_baseline: bool = typer.Option(
        False, "--no-baseline", help="Store the calibration without making it the serial's baseline."
    ),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help="Write the result as JSON to stdout."),
) -> None:
    """Calibrate f, cx, cy of the AP and LAT views of one C-arm from phantom images.

    Each view (from the PositionerPrimaryAngle tag, or --ap / --lat) may have several images; one
    K per view and one pose per image are fitted jointly. Outlier BBs are dropped and listed. The
    acquisitions and both calibrations are stored in the registry in one transaction; the new
    calibration becomes the serial's baseline unless --no-baseline. Exit 3 (nothing stored) when an
    image has fewer than 6 matched BBs, a view is missing, the files come from two serials, or the
    fit cannot be trusted.
    """
    from carmcheck.errors import InputError

    if pixel_spacing is not None and not (0.01 <= pixel_spacing <= 5.0):
        raise typer.BadParameter(
            f"{pixel_spacing:g} is outside the valid range 0.01 to 5 mm", param_hint="--pixel-spacing"
        )
    both = {p.resolve() for p in ap} & {p.resolve() for p in lat}
    if both:
        raise typer.BadParameter(
            f"{sorted(both)[0]} is given as both AP and LAT", param_hint="--ap/--lat"
        )
    if not (files or ap or lat):
        raise typer.BadParameter("give at least one image file or directory", param_hint="FILES_OR_DIRS")

    from carmcheck.geometry.calibrate import calibrate_view
    from carmcheck.cli.output import notice, progress
    from carmcheck.qa.ingest import ingest_image
    from carmcheck.cli.phantom import load_phantom_file
    from carmcheck.qa.records import phantom_file_text
    from carmcheck.store.registry import Registry

    # a coplanar phantom is handled below: several tilted images per view, or a refusal
    phantom = load_phantom_file(phantom_file, notices=False)
    # the file's text is stored with the calibrations: later commands use this very phantom
    phantom_text, phantom_format = phantom_file_text(phantom_file, phantom)
    jobs: list[tuple[Path, str | None]] = []
    for p in expand_inputs(list(files or [])):
        jobs.append((p, None))
    for view, paths in (("AP", ap), ("LAT", lat)):
        for p in expand_inputs(list(paths)):
            jobs.append((p, view))

    # everything is computed first: a refusal leaves the registry (and its file) untouched
    acqs = []
    seen: dict[str, Path] = {}
    with progress(len(jobs), "ingesting images", enabled=not as_json) as advance:
        for path, view in jobs:
            acq = ingest_image(path, phantom=phantom, view=view, pixel_spacing_mm=pixel_spacing)
            advance()
            if acq.sha256 in seen:
                notice(f"carmcheck: {path} has the same content as {seen[acq.sha256]}; used once")
                continue
            seen[acq.sha256] = path
            acqs.append(acq)

    # one C-arm per call
    serials = sorted({a.meta.serial for a in acqs if a.meta.serial})
    if serial is not None:
        other = [a for a in acqs if a.meta.serial and a.meta.serial != serial]
        if other:
            raise InputError(
                f"{other[0].path} has DeviceSerialNumber {other[0].meta.serial}, not {serial}",
                hint="give the images of one C-arm, or drop --serial",
            )
    elif len(serials) > 1:
        raise InputError(
            f"the files come from {len(serials)} serials ({', '.join(serials)})",
            hint="calibrate one C-arm per command",
        )
    elif not serials:
        raise InputError("the files have no DeviceSerialNumber", hint="pass --serial")
    elif len(serials) == 1 and any(a.meta.serial is None for a in acqs):
        untagged = next(a for a in acqs if a.meta.serial is None)
        raise InputError(
            f"{untagged.path} has no DeviceSerialNumber while the others say {serials[0]}",
            hint=f"pass --serial {serials[0]} if they are all from that C-arm",
        )
    the_serial = serial if serial is not None else serials[0]

    by_view: dict[str, list] = {v: [] for v in VIEWS}
    for a in acqs:
        if a.view is None:
            guess = f"; the matched pose looks {a.match_view}" if a.match_view else ""
            raise InputError(
                f"cannot tell the view of {a.path} (no usable PositionerPrimaryAngle{guess})",
                hint="pass the file with --ap FILE or --lat FILE",
            )
        by_view[a.view].append(a)
    missing = [v for v in VIEWS if not by_view[v]]
    if missing:
        have = [v for v in VIEWS if by_view[v]]
        raise InputError(
            f"only {have[0]} images were given; a baseline needs AP and LAT images",
            hint=f"add the {missing[0]} images (or mark them with --{missing[0].lower()})",
        )

    for v in VIEWS:  # every image matched before any notice about the views: one error line
        for a in by_view[v]:
            a.require_matched()
    cals = {}
    for v in VIEWS:
        group = by_view[v]
        shapes = {a.meta.shape for a in group}
        if len(shapes) > 1:
            raise InputError(
                f"the {v} images differ in size ({', '.join(f'{c}x{r}' for r, c in sorted(shapes))})",
                hint="calibrate images of one detector format together",
            )
        spacings = {a.pixel_spacing_mm for a in group if a.pixel_spacing_mm is not None}
        if len(spacings) > 1:
            raise InputError(
                f"the {v} images give different ImagerPixelSpacing ({', '.join(f'{s:g}' for s in sorted(spacings))} mm)",
                hint="pass --pixel-spacing MM if they are the same detector",
            )
        spacing = spacings.pop() if spacings else None
        if spacing is None:
            notice(f"carmcheck: {v}: no ImagerPixelSpacing and no --pixel-spacing; f is reported in px only "
                   "(f_mm is null)")
        obs = [a.observation(phantom) for a in group]
        f_init = None
        sids = {a.meta.sid_mm for a in group if a.meta.sid_mm}
        if phantom.is_coplanar() and spacing and len(sids) == 1:
            f_init = sids.pop() / spacing  # a planar phantom is better started from SID
        cals[v] = calibrate_view(
            obs, view=v, pixel_spacing_mm=spacing, f_init_px=f_init, distortion=distortion,
            image_shape=next(iter(shapes)),
        )

    ph_sha = phantom.sha256()
    stored: dict[str, int] = {}
    with Registry.open(db) as reg:
        with reg.transaction():
            acq_ids: dict[str, int] = {}
            for a in acqs:
                acq_ids[a.sha256], _ = reg.add_acquisition(
                    the_serial, a.path, a.sha256, view=a.view, tags=a.registry_tags(),
                    detections=a.registry_detections(),
                    acquired_at=a.meta.acquired_at.isoformat() if a.meta.acquired_at else None,
                    pixel_spacing_mm=a.pixel_spacing_mm,
                )
            for v in VIEWS:
                stored[v] = reg.add_calibration(
                    the_serial, v, cals[v],
                    acquisition_ids=[acq_ids[a.sha256] for a in by_view[v]],
                    phantom_name=phantom.name, phantom_sha256=ph_sha, phantom_text=phantom_text,
                    phantom_format=phantom_format, no_baseline=no_baseline,
                )
        db_path = reg.path

    if as_json:
        from carmcheck.cli.output import emit_json

        emit_json({"serial": the_serial, "phantom": phantom.name,
                   "views": {v: _view_json(cals[v]) for v in VIEWS}})
    else:
        _render(the_serial, phantom.name, cals, stored, no_baseline, db_path)
