"""carmcheck detect: find the phantom's BBs in one image, refine them, and name them."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from carmcheck.cli.app import app


def _bad(option: str, message: str) -> typer.BadParameter:
    return typer.BadParameter(message, param_hint=f"'{option}'")


def parse_diameter_range(text: str) -> tuple[float, float]:
    """``MIN,MAX`` pixels with 2 <= MIN <= MAX <= 1000, or a usage error naming the option."""
    valid = "MIN,MAX in pixels with 2 <= MIN <= MAX <= 1000, e.g. 15,60"
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2:
        raise _bad("--bb-diameter-px", f"{text!r} is not two numbers; valid: {valid}")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise _bad("--bb-diameter-px", f"{text!r} is not two numbers; valid: {valid}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 2 <= lo <= hi <= 1000):
        raise _bad("--bb-diameter-px", f"{text} is out of range; valid: {valid}")
    return lo, hi


def _field_from_shutter(meta):
    from carmcheck.image.detect import FieldMask

    sh = meta.shutter
    if sh is None:
        return None
    if sh.kind == "circular" and sh.centre_xy is not None and sh.radius_px:
        return FieldMask(kind="circle", centre_xy=sh.centre_xy, radius_px=sh.radius_px, source="dicom shutter")
    if sh.vertices_xy and len(sh.vertices_xy) >= 3:
        return FieldMask(kind="polygon", vertices_xy=sh.vertices_xy, source="dicom shutter")
    return None


@app.command("detect")
def detect_command(
    image: Path = typer.Argument(..., help="Image file: DICOM, PNG, TIFF or BMP."),
    phantom_file: Path | None = typer.Option(
        None, "--phantom", help="Phantom file (JSON/YAML); default: the bundled carmcheck-default."
    ),
    json_out: bool = typer.Option(False, "--json", help="Write the result as JSON to stdout."),
    overlay: Path | None = typer.Option(
        None, "--overlay", help="Write a PNG with each detection circled and labelled with its id."
    ),
    frame: int | None = typer.Option(None, "--frame", min=0, help="Frame of a multi-frame file (0-based)."),
    bb_diameter_px: str | None = typer.Option(
        None, "--bb-diameter-px", metavar="MIN,MAX",
        help="BB shadow diameters to look for, pixels (default: from the phantom and the SID / spacing).",
    ),
    polarity: str = typer.Option(
        "auto", "--polarity", help="auto, dark (BBs darker than the background) or bright."
    ),
    pixel_spacing: float | None = typer.Option(
        None, "--pixel-spacing", min=0.01, max=5.0,
        help="Detector pixel pitch in mm (overrides ImagerPixelSpacing).",
    ),
    view: str | None = typer.Option(None, "--view", help="AP or LAT (overrides the positioner angles)."),
    no_match: bool = typer.Option(False, "--no-match", help="Only detect; do not match to the phantom."),
) -> None:
    """Detect the phantom's BBs in IMAGE to sub-pixel accuracy and match them to phantom ids.

    Exit 0 when the BBs were found and matched (or --no-match), 3 when the image cannot be used,
    no BBs are found, or the match cannot be trusted (the reason is printed).
    """
    from carmcheck.cli.detect_models import DetectedBB, DetectOutput, MatchSummary, RejectedBlob
    from carmcheck.cli.output import console, emit_json, notice
    from carmcheck.errors import AnalysisError
    from carmcheck.match.phantom import MIN_BBS

    if polarity not in ("auto", "dark", "bright"):
        raise _bad("--polarity", f"{polarity!r} is not allowed; valid: auto, dark, bright")
    if view is not None:
        view = view.upper()
        if view not in ("AP", "LAT"):
            raise _bad("--view", f"{view!r} is not allowed; valid: AP, LAT")
    drange = parse_diameter_range(bb_diameter_px) if bb_diameter_px is not None else None
    if overlay is not None and overlay.suffix.lower() != ".png":
        # the overlay is always PNG: a .jpg or .dcm name would hold bytes of another format
        raise _bad("--overlay", f"{overlay} does not end in .png; valid: a file name ending in .png")

    from carmcheck.image.detect import detect_bbs
    from carmcheck.image.load import DEFAULT_SID_MM, approximate_K, load_image
    from carmcheck.qa.ingest import diameter_range_px

    from carmcheck.cli.phantom import load_phantom_file

    ph = load_phantom_file(phantom_file)
    loaded = load_image(image, frame=frame)
    meta = loaded.meta
    K = approximate_K(meta, pixel_spacing_mm=pixel_spacing)
    f_guess = float(K[0, 0])
    notes = list(meta.notes)
    if drange is None:
        sid = meta.sid_mm if meta.sid_mm else DEFAULT_SID_MM
        drange = diameter_range_px(ph, f_guess, sid, source_object_mm=meta.source_patient_mm)
        if meta.sid_mm is None or (meta.pixel_spacing_mm is None and pixel_spacing is None):
            notes.append(
                f"BB sizes assumed from f = {f_guess:.0f} px (9-inch C-arm defaults for what the header "
                "lacks); pass --bb-diameter-px MIN,MAX if BBs are missed"
            )
    field = _field_from_shutter(meta)
    det = detect_bbs(loaded.pixels, diameter_px_range=drange, polarity=polarity, field=field)  # type: ignore[arg-type]

    the_view, view_source = (view, "option") if view else ((meta.view, "tags") if meta.view else (None, None))
    ids: list[str | None] | None = None
    residuals: list[float | None] = [None] * len(det.bbs)
    match = None
    failure: AnalysisError | None = None
    if not det.bbs:
        reasons = ", ".join(sorted({r.reason for r in det.rejected}))
        failure = AnalysisError(
            f"no BBs found in {image}" + (f" ({len(det.rejected)} blobs rejected: {reasons})" if det.rejected else ""),
            hint="check that the image shows the phantom; try --polarity or --bb-diameter-px MIN,MAX",
        )
    elif not no_match:
        from carmcheck.match.matcher import match_bbs

        if len(det.bbs) < MIN_BBS:
            failure = AnalysisError(
                f"only {len(det.bbs)} BBs found in {image}; matching needs at least {MIN_BBS}",
                hint="put the whole phantom in the field, or check --bb-diameter-px and --polarity",
            )
        else:
            m = match_bbs(
                det.points_px(), ph, K, diameters_px=det.diameters_px(), view_hint=the_view,  # type: ignore[arg-type]
                image_shape=det.shape,
            )
            if not m.ok:
                failure = AnalysisError(
                    f"{image}: {m.reason or 'the BBs could not be matched to the phantom'}",
                    hint=m.hint or f"check that the image shows phantom {ph.name!r} (--phantom)",
                )
            else:
                ids = list(m.ids)
                if m.residuals_px:
                    residuals = list(m.residuals_px)
                match = MatchSummary(matched=m.matched, missing=list(m.missing), rms_px=float(m.rms_px))
                if the_view is None and m.view is not None:
                    the_view, view_source = m.view, "match"

    if overlay is not None:  # also on failure: it shows what was found
        from carmcheck.image.overlay import write_overlay

        write_overlay(overlay, loaded.pixels, det, ids)
        notice(f"carmcheck: wrote {overlay}")
    if failure is not None:
        raise failure

    out = DetectOutput(
        image=str(image), sha256=meta.sha256, shape=det.shape, polarity=det.polarity, view=the_view,
        view_source=view_source, field=det.field.model_dump(mode="json"),
        diameter_px_range=det.diameter_px_range, f_guess_px=f_guess,
        bbs=[
            DetectedBB(x=b.x, y=b.y, diameter_px=b.diameter_px, contrast=b.contrast, snr=b.snr,
                       id=ids[k] if ids else None, roundness=b.roundness, fit_residual=b.fit_residual,
                       residual_px=residuals[k] if k < len(residuals) else None,
                       centre_method=b.centre_method)
            for k, b in enumerate(det.bbs)
        ],
        rejected=[RejectedBlob(x=r.x, y=r.y, reason=r.reason) for r in det.rejected],
        response=None if det.response is None else det.response.model_dump(mode="json"),
        match=match, notes=notes,
    )
    if json_out:
        emit_json(out)
        return
    con = console()
    con.print(f"{image}: {det.shape[1]} x {det.shape[0]} px, polarity {det.polarity}, "
              f"view {the_view or 'unknown'}, field {det.field.kind} ({det.field.source})")
    from rich.table import Table

    t = Table(show_edge=False)
    for col in ("id", "x px", "y px", "diam px", "contrast", "SNR", "resid px"):
        t.add_column(col, justify="right")
    for b in out.bbs:
        t.add_row(b.id or "-", f"{b.x:.3f}", f"{b.y:.3f}", f"{b.diameter_px:.1f}", f"{b.contrast:.3f}",
                  f"{b.snr:.0f}", "" if b.residual_px is None else f"{b.residual_px:.2f}")
    con.print(t)
    if match is not None:
        con.print(f"matched {match.matched} of {len(ph.bbs)} BBs of {ph.name!r}, RMS {match.rms_px:.2f} px"
                  + (f"; missing {', '.join(match.missing)}" if match.missing else ""))
    if det.response is not None:
        rc = det.response
        con.print(f"response: white knee from grey level {rc.knee_grey_level:.0f}, undone (measured from the "
                  f"image noise); pixels beyond {rc.clipped_grey_level:.0f} are clipped and not used")
    if det.rejected:
        counts: dict[str, int] = {}
        for r in det.rejected:
            counts[r.reason] = counts.get(r.reason, 0) + 1
        con.print("rejected: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())))
    for n in notes:
        notice(f"carmcheck: note: {n}")
