"""carmcheck phantom: show and validate phantom files."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Optional

import typer

from carmcheck.cli.app import app

phantom_app = typer.Typer(
    help="Show or validate a BB phantom file (JSON or YAML; docs/phantom.md).",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(phantom_app, name="phantom")


def _load(file: Optional[Path]):
    """Load ``file`` (or the bundled default); coplanar warnings become one stderr line."""
    from carmcheck.cli.output import notice
    from carmcheck.match.phantom import CoplanarPhantomWarning, default_phantom_path, load_phantom

    path = file if file is not None else default_phantom_path()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CoplanarPhantomWarning)
        ph = load_phantom(path)
    for w in caught:
        if issubclass(w.category, CoplanarPhantomWarning):
            notice(f"carmcheck: warning: {path}: {w.message}")
    return ph, path


def _sizes(ph) -> str:
    from collections import Counter

    counts = Counter(round(bb.diameter_mm, 3) for bb in ph.bbs)
    return ", ".join(f"{n} x {d:g} mm" for d, n in sorted(counts.items(), reverse=True))


@phantom_app.command("show")
def show(
    file: Optional[Path] = typer.Argument(
        None, help="Phantom file (JSON or YAML); the bundled default phantom when omitted."
    ),
    json_out: bool = typer.Option(False, "--json", help="Write the phantom as JSON to stdout."),
) -> None:
    """Print the phantom's BBs: id, x, y, z (mm), diameter (mm)."""
    from carmcheck.cli.output import console, emit_json

    ph, path = _load(file)
    if json_out:
        emit_json(ph)
        return
    from rich.table import Table

    table = Table(title=f"{ph.name}: {len(ph.bbs)} BBs ({_sizes(ph)})", title_justify="left")
    for col in ("id", "x_mm", "y_mm", "z_mm", "diameter_mm", "material"):
        table.add_column(col, justify="left" if col in ("id", "material") else "right")
    for bb in ph.bbs:
        x, y, z = bb.xyz_mm
        table.add_row(bb.id, f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", f"{bb.diameter_mm:.2f}", bb.material)
    out = console()
    if ph.description:
        out.print(ph.description)
    out.print(table)
    if ph.body is not None:
        b = ph.body
        out.print(
            f"body: {b.material} {b.shape} {' x '.join(f'{v:g}' for v in b.size_mm)} mm "
            f"centred at ({', '.join(f'{v:g}' for v in b.center_mm)}) mm"
        )
    out.print(f"file: {path}")


@phantom_app.command("validate")
def validate(
    file: Path = typer.Argument(..., help="Phantom file (JSON or YAML) to check."),
) -> None:
    """Check a phantom file: exit 0 when valid, 3 with the BB and field at fault when not."""
    import numpy as np

    ph, path = _load(file)
    span = np.ptp(ph.xyz_mm, axis=0)
    planar = "coplanar" if ph.is_coplanar() else "non-coplanar"
    typer.echo(
        f"valid: {len(ph.bbs)} BBs ({_sizes(ph)}), {planar}, extent "
        f"{span[0]:.1f} x {span[1]:.1f} x {span[2]:.1f} mm, phantom {ph.name!r} in {path}"
    )
