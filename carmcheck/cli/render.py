"""carmcheck render: synthetic radiographs of a phantom (one image, or the whole sample fleet)."""

from __future__ import annotations

from datetime import datetime
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from carmcheck.cli.app import app


class _View(str, Enum):
    AP = "AP"
    LAT = "LAT"


class _Polarity(str, Enum):
    dark = "dark"
    bright = "bright"


class _Format(str, Enum):
    dicom = "dicom"
    png = "png"
    tiff = "tiff"


class _Photometric(str, Enum):
    MONOCHROME2 = "MONOCHROME2"
    MONOCHROME1 = "MONOCHROME1"


class _Syntax(str, Enum):
    explicit = "explicit"
    deflate = "deflate"
    rle = "rle"


def _check(cond: bool, option: str, what: str) -> None:
    if not cond:
        raise typer.BadParameter(what, param_hint=f"'{option}'")


@app.command("render")
def render_cmd(
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Image file to write (its truth goes to <out>.truth.json)."
    ),
    fleet: Optional[Path] = typer.Option(
        None, "--fleet", help="Write the whole sample fleet (5 units x 4 AP/LAT pairs) into DIR."
    ),
    phantom_file: Optional[Path] = typer.Option(
        None, "--phantom", help="Phantom file (JSON/YAML); the bundled default when omitted."
    ),
    view: _View = typer.Option(_View.AP, "--view", help="AP (primary angle 0) or LAT (90)."),
    f_px: Optional[float] = typer.Option(
        None, "--f-px", help="Focal length, px (default 4800 for AP, 4850 for LAT)."
    ),
    cx_px: Optional[float] = typer.Option(None, "--cx-px", help="Principal point x, px (default image centre)."),
    cy_px: Optional[float] = typer.Option(None, "--cy-px", help="Principal point y, px (default image centre)."),
    source_iso_mm: float = typer.Option(650.0, "--source-iso-mm", help="Source to isocentre distance, mm."),
    shift_mm: tuple[float, float, float] = typer.Option(
        (0.0, 0.0, 0.0), "--shift-mm", help="Phantom shift from the isocentre, X Y Z mm."
    ),
    tilt_deg: tuple[float, float, float] = typer.Option(
        (0.0, 0.0, 0.0), "--tilt-deg", help="Phantom tilt about the isocentre x, y, z axes, deg."
    ),
    width: int = typer.Option(1024, "--width", help="Image columns."),
    height: int = typer.Option(1024, "--height", help="Image rows."),
    pixel_spacing_mm: float = typer.Option(0.21, "--pixel-spacing-mm", help="Detector pixel pitch, mm."),
    field_radius_px: float = typer.Option(490.0, "--field-radius-px", help="Radius of the circular II field, px."),
    dose: float = typer.Option(3000.0, "--dose", help="Photons per pixel at the unattenuated field centre."),
    distractors: int = typer.Option(0, "--distractors", help="Number of screws/clips (0-50)."),
    distortion_k1: float = typer.Option(0.0, "--distortion-k1", help="Radial distortion k1 (pincushion > 0)."),
    dead_pixels: int = typer.Option(0, "--dead-pixels", help="Stuck pixels to add."),
    background: float = typer.Option(0.25, "--background", help="Anatomy-like background amplitude (attenuation)."),
    polarity: _Polarity = typer.Option(_Polarity.dark, "--polarity", help="dark: BBs dark (as displayed)."),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Poisson quantum noise."),
    fmt: _Format = typer.Option(_Format.dicom, "--format", help="dicom, png (16-bit) or tiff (16-bit)."),
    photometric: _Photometric = typer.Option(
        _Photometric.MONOCHROME2, "--photometric", help="DICOM PhotometricInterpretation."
    ),
    transfer_syntax: _Syntax = typer.Option(
        _Syntax.explicit, "--transfer-syntax", help="DICOM transfer syntax (fleet: rle)."
    ),
    serial: Optional[str] = typer.Option(
        None, "--serial", help="DeviceSerialNumber to write (default SIM0001); with --fleet, only this unit."
    ),
    pair: Optional[int] = typer.Option(None, "--pair", help="With --fleet: only this pair (1-4)."),
    acquired_at: Optional[datetime] = typer.Option(
        None, "--acquired-at", help="AcquisitionDateTime (default 2025-01-06T09:00:00)."
    ),
    seed: int = typer.Option(0, "--seed", help="Random seed: same seed, same image bit for bit."),
    json_out: bool = typer.Option(False, "--json", help="Write a summary as JSON to stdout."),
) -> None:
    """Render a physically based synthetic radiograph of a BB phantom with its truth sidecar.

    With --fleet DIR, write the sample fleet instead (regenerates sample_data/fleet bit for bit).
    """
    from carmcheck.cli.output import emit_json, notice, progress

    if fleet is not None:
        if out is not None:
            raise typer.BadParameter("give either --out FILE or --fleet DIR, not both", param_hint="'--fleet'")
        if fleet.exists() and not fleet.is_dir():
            raise typer.BadParameter(f"{fleet} is a file; give a directory", param_hint="'--fleet'")
        from carmcheck.synth.export import write_fleet
        from carmcheck.synth.fleet import PAIRS_PER_UNIT, SERIALS
        from carmcheck.match.phantom import load_phantom

        _check(pair is None or 1 <= pair <= PAIRS_PER_UNIT, "--pair", f"valid range is 1..{PAIRS_PER_UNIT}")
        _check(serial is None or serial in SERIALS, "--serial",
               "the fleet's serials are " + ", ".join(SERIALS))
        ph = load_phantom(phantom_file) if phantom_file is not None else None
        total = (1 if serial else len(SERIALS)) * (1 if pair else PAIRS_PER_UNIT) * 2
        with progress(total, "rendering the fleet", enabled=not json_out) as advance:
            written = write_fleet(fleet, phantom=ph, transfer_syntax="rle",
                                  serials=[serial] if serial else None,
                                  pairs=[pair] if pair else None,
                                  on_image=lambda p: advance())
        summary = {"fleet": str(fleet), "images": [str(p) for p in written],
                   "manifest": str(fleet / "fleet.json")}
        if json_out:
            emit_json(summary)
        else:
            units = 1 if serial else len(SERIALS)
            notice(f"carmcheck: wrote {len(written)} images of {units} unit{'s' if units > 1 else ''} to {fleet} "
                   f"(truth sidecars beside them; {fleet / 'fleet.json'} holds the true intrinsics)")
        return

    if out is None:
        raise typer.BadParameter("an output file is needed (or --fleet DIR)", param_hint="'--out'")
    if out.is_dir():
        raise typer.BadParameter(f"{out} is a directory; give a file name", param_hint="'--out'")
    _check(pair is None, "--pair", "applies to --fleet only")
    serial = serial or "SIM0001"
    _check(width >= 16 and height >= 16 and width <= 8192 and height <= 8192,
           "--width/--height", "image size must be 16..8192 px")
    _check(f_px is None or f_px > 0, "--f-px", "must be > 0 px")
    _check(source_iso_mm > 0, "--source-iso-mm", "must be > 0 mm")
    _check(pixel_spacing_mm > 0, "--pixel-spacing-mm", "must be > 0 mm")
    _check(field_radius_px > 0, "--field-radius-px", "must be > 0 px")
    _check(dose > 0, "--dose", "must be > 0 photons per pixel")
    _check(0 <= distractors <= 50, "--distractors", "valid range is 0..50")
    _check(0 <= dead_pixels <= 10000, "--dead-pixels", "valid range is 0..10000")
    _check(background >= 0, "--background", "must be >= 0")
    _check(abs(distortion_k1) <= 10, "--distortion-k1", "valid range is -10..10")
    _check(all(abs(v) <= 45 for v in tilt_deg), "--tilt-deg", "valid range is -45..45 deg per axis")
    _check(all(abs(v) <= 500 for v in shift_mm), "--shift-mm", "valid range is -500..500 mm per axis")
    _check(fmt == _Format.dicom or photometric == _Photometric.MONOCHROME2, "--photometric",
           "MONOCHROME1 applies to DICOM output only")
    # the file holds what --format says: a suffix naming another format would mislead every reader
    suffixes, valid = {"dicom": (("", ".dcm", ".dicom"), "'.dcm', '.dicom' or none"),
                       "png": ((".png",), "'.png'"), "tiff": ((".tif", ".tiff"), "'.tif' or '.tiff'")}[fmt.value]
    _check(out.suffix.lower() in suffixes, "--out",
           f"{out.name} does not fit --format {fmt.value}; valid suffixes: {valid}")

    import numpy as np

    from carmcheck.synth.export import AcquisitionTags, truth_path, write_image, write_truth
    from carmcheck.synth.fleet import NOMINAL_F_PX, Placement, view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom, load_phantom
    from carmcheck.synth.render import RenderSettings, render

    ph = load_phantom(phantom_file) if phantom_file is not None else default_phantom()
    v = view.value
    K = intrinsics(
        f_px if f_px is not None else NOMINAL_F_PX[v],
        cx_px if cx_px is not None else (width - 1) / 2,
        cy_px if cy_px is not None else (height - 1) / 2,
    )
    placement = Placement(shift_mm=shift_mm, tilt_deg=tilt_deg)
    R, t = view_pose(v, source_iso_mm=source_iso_mm, placement=placement)
    settings = RenderSettings(
        dose=dose, pixel_spacing_mm=pixel_spacing_mm, field_radius_px=field_radius_px,
        distortion_k1=distortion_k1, distractors=distractors, dead_pixels=dead_pixels,
        background_amplitude=background, polarity=polarity.value, noise=noise,
    )
    r = render(ph, K, R, t, shape=(height, width), settings=settings, rng=np.random.default_rng(seed))
    truth = r.truth.model_copy(update={"view": v, "serial": serial, "seed": seed})
    at = acquired_at or datetime(2025, 1, 6, 9, 0, 0)
    meta = AcquisitionTags(
        serial=serial, view=v, pixel_spacing_mm=pixel_spacing_mm,
        sid_mm=round(float(K[0, 0]) * pixel_spacing_mm, 2), source_patient_mm=source_iso_mm,
        acquired_at=at, shutter_centre_px=truth.field_centre_px, shutter_radius_px=field_radius_px,
    )
    path = write_image(out, r.image, fmt=fmt.value, meta=meta, photometric=photometric.value,
                       transfer_syntax=transfer_syntax.value)
    tpath = write_truth(truth_path(path), truth)
    inside = sum(b.inside_field for b in truth.bbs)
    if json_out:
        emit_json({"image": str(path), "truth": str(tpath), "view": v, "bbs": len(truth.bbs),
                   "bbs_inside_field": inside, "distractors": len(truth.distractors)})
    else:
        notice(f"carmcheck: wrote {path} and {tpath}: {v}, {inside} of {len(truth.bbs)} BBs inside the field")
