"""carmcheck phantom: show and validate phantom files (and the loader the other commands use)."""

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

#: BB ids named in a warning before "..."
_NAMED = 6


def load_phantom_file(file: Optional[Path], *, notices: bool = True):
    """The phantom of ``--phantom FILE`` (the bundled default without it).

    Its load warnings (carmcheck.match.phantom.PhantomWarning, e.g. a coplanar phantom) become
    one stderr line each, ``carmcheck: warning: FILE: ...``; ``notices=False`` drops them (for a
    command that handles the case itself).

    Raises
    ------
    InputError
        The file is missing, unreadable or not a valid phantom.
    """
    from carmcheck.cli.output import notice
    from carmcheck.match.phantom import PhantomWarning, default_phantom, load_phantom

    if file is None:
        return default_phantom()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PhantomWarning)
        ph = load_phantom(file)
    for w in caught:
        if issubclass(w.category, PhantomWarning) and notices:
            notice(f"carmcheck: warning: {file}: {w.message}")
        elif not issubclass(w.category, PhantomWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return ph


def _load(file: Optional[Path]):
    from carmcheck.match.phantom import default_phantom_path

    path = file if file is not None else default_phantom_path()
    return load_phantom_file(path), path


def _sizes(ph) -> str:
    from collections import Counter

    counts = Counter(round(bb.diameter_mm, 3) for bb in ph.bbs)
    return ", ".join(f"{n} x {d:g} mm" for d, n in sorted(counts.items(), reverse=True))


def _examine(ph, path):
    """The phantom's symmetry report, and the warnings it calls for (one line each).

    Raises
    ------
    InputError
        A symmetry keeps every BB's size: no image of the phantom can be matched.
    """
    from carmcheck.errors import InputError
    from carmcheck.match.symmetry import symmetric_reason, symmetric_under, symmetry_report

    g = symmetric_under(ph.xyz_mm, ph.diameters_mm)
    if g is not None:
        reason, hint = symmetric_reason(ph.name, g, ph.xyz_mm, ph.diameters_mm, ph.ids)
        raise InputError(f"phantom file {path}: {reason}", hint=hint)
    rep = symmetry_report(ph.xyz_mm, ph.diameters_mm, ph.ids)
    size_of = {bb.id: bb.diameter_mm for bb in ph.bbs}
    lines = []
    near = [s for s in rep.near if s.size_breaks]
    for group, what in ((rep.geometry_only, "symmetr"), (near, "near-symmetr")):
        if not group:
            continue
        top = group[0]
        moved = [a for a, b in top.moves if abs(size_of[a] - size_of[b]) > 1e-6]
        named = ", ".join(moved[:_NAMED]) + (", ..." if len(moved) > _NAMED else "")
        if len(group) == 1:
            which = f"its {what}y, a {top.label()}"
        else:
            which = f"{len(group)} {what}ies, " + ("the largest" if top.mapped < top.of else "among them") + f" a {top.label()}"
        if top.mapped < top.of:
            which += f" putting {top.mapped} of its {top.of} BBs on BBs"
        lines.append(
            f"phantom {ph.name!r}: only the BB sizes break {which}: every view relies on the BBs it "
            f"moves onto a BB of another size being visible ({len(moved)} of them: {named})"
        )
    return rep, lines


def _axes(group) -> list[tuple[int, object]]:
    """Full symmetries (rotations about axes through the centroid) as (order, axis, the smallest
    rotation) per axis: the rotations about one axis form a cyclic group, named by its order."""
    axes: dict[tuple, list] = {}
    for s in group:
        a = list(s.axis)
        if a[max(range(3), key=lambda k: abs(a[k]))] < 0:
            a = [-v for v in a]
        key = tuple(round(v, 3) + 0.0 for v in a) + tuple(round(v, 1) + 0.0 for v in s.point_mm)
        axes.setdefault(key, []).append(s)
    out = []
    for key, rots in axes.items():
        smallest = min(rots, key=lambda s: s.angle_deg)
        n = round(360.0 / smallest.angle_deg)
        out.append((n if abs(360.0 / n - smallest.angle_deg) < 1.0 else 0, key[:3], smallest))
    return sorted(out, key=lambda r: -r[0])


def _symmetry_lines(rep) -> list[str]:
    """Human-readable lines of a SymmetryReport."""
    tol = f"{rep.tol_mm:g} mm"
    out = []
    if not rep.with_sizes and not rep.geometry_only:
        out.append(f"symmetries (every BB on a BB within {tol}): none")
    for n, axis, s in _axes(rep.geometry_only):
        ax = "(" + ", ".join(f"{v:.2f}" for v in axis) + ")"
        pt = "(" + ", ".join(f"{v:.1f}" for v in s.point_mm) + ") mm"
        turn = f"{n}-fold axis" if n else f"axis of a {s.angle_deg:.1f} deg rotation"
        out.append(f"symmetry of the positions within {tol}, broken by the sizes: {turn} {ax} through {pt} "
                   f"({s.size_breaks} of {s.of} BBs land on a BB of another size)")
    near_pct = f"{100 * rep.near_fraction:.0f} %"
    if not rep.near:
        out.append(f"near-symmetries (at least {near_pct} of the BBs on BBs within {tol}): none")
    else:
        s = rep.near[0]
        out.append(
            f"near-symmetries (at least {near_pct} of the BBs on BBs within {tol}): {len(rep.near)}; the "
            f"largest, a {s.label()}, puts {s.mapped} of {s.of} BBs on BBs, "
            + (f"{s.size_breaks} of them on a BB of another size" if s.size_breaks else "every one on a BB of its size")
        )
    return out


def _views_line(ph) -> str:
    if ph.views is None:
        return "views: not declared (the view of an image comes from its tags or --view)"
    parts = []
    for v in ("AP", "LAT"):
        b = ph.views[v].beam
        parts.append(f"{v} beam ({', '.join(f'{c:g}' for c in b)})")
    return "views: " + ", ".join(parts)


@phantom_app.command("show")
def show(
    file: Optional[Path] = typer.Argument(
        None, help="Phantom file (JSON or YAML); the bundled default phantom when omitted."
    ),
    json_out: bool = typer.Option(
        False, "--json", help="Write the phantom as JSON to stdout, with its symmetries."
    ),
) -> None:
    """Print the phantom's BBs (id, x, y, z in mm, diameter in mm), views and symmetries."""
    from carmcheck.cli.output import console, emit_json, notice

    ph, path = _load(file)
    rep, warn = _examine(ph, path)
    for line in warn:
        notice(f"carmcheck: warning: {path}: {line}")
    if json_out:
        emit_json({**ph.model_dump(mode="json"), "symmetries": rep.model_dump(mode="json")})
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
    out.print(_views_line(ph))
    for line in _symmetry_lines(rep):
        out.print(line)
    out.print(f"file: {path}")


@phantom_app.command("validate")
def validate(
    file: Path = typer.Argument(..., help="Phantom file (JSON or YAML) to check."),
    json_out: bool = typer.Option(False, "--json", help="Write the verdict as JSON to stdout."),
) -> None:
    """Check a phantom file: exit 0 when valid (warnings on stderr), 3 with the fault when not.

    Reports the symmetries (rotations putting every BB on a BB within 0.5 mm, with and without
    the sizes) and near-symmetries; a phantom symmetric with its sizes too cannot be matched
    and is refused.
    """
    import numpy as np

    from carmcheck.cli.output import emit_json, notice

    ph, path = _load(file)
    rep, warn = _examine(ph, path)
    for line in warn:
        notice(f"carmcheck: warning: {path}: {line}")
    span = np.ptp(ph.xyz_mm, axis=0)
    planar = "coplanar" if ph.is_coplanar() else "non-coplanar"
    if json_out:
        emit_json({
            "valid": True, "file": str(path), "name": ph.name, "bbs": len(ph.bbs), "sizes": _sizes(ph),
            "coplanar": ph.is_coplanar(), "extent_mm": [float(v) for v in span],
            "views": None if ph.views is None else {v: list(b.beam) for v, b in ph.views.items()},
            "symmetries": rep.model_dump(mode="json"), "warnings": warn,
        })
        return
    typer.echo(
        f"valid: {len(ph.bbs)} BBs ({_sizes(ph)}), {planar}, extent "
        f"{span[0]:.1f} x {span[1]:.1f} x {span[2]:.1f} mm, phantom {ph.name!r} in {path}"
    )
    typer.echo(_views_line(ph))
    for line in _symmetry_lines(rep):
        typer.echo(line)
