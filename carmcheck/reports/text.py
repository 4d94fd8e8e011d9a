"""Plain-text renderings of the report models (terminal, ``--out FILE.txt``, and email bodies)."""

from __future__ import annotations

from collections.abc import Sequence

from carmcheck.reports.model import FleetReport, SerialReport

__all__ = ["serial_text", "fleet_text", "table", "study_rows", "pair_rows", "STUDY_HEADERS", "PAIR_HEADERS"]


def _f(v: float | None, digits: int = 3, *, sign: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def _d(t) -> str:
    return "never" if t is None else t.strftime("%Y-%m-%d %H:%M")


def table(headers: Sequence[str], rows: Sequence[Sequence[str]], *, indent: str = "  ") -> list[str]:
    """Columns padded to width; the first column left-aligned, the rest right-aligned."""
    widths = [max(len(str(x)) for x in col) for col in zip(headers, *rows)] if rows else [len(h) for h in headers]
    def line(cells):
        out = []
        for k, (c, w) in enumerate(zip(cells, widths)):
            out.append(str(c).ljust(w) if k == 0 else str(c).rjust(w))
        return indent + "  ".join(out).rstrip()
    return [line(headers), indent + "  ".join("-" * w for w in widths)] + [line(r) for r in rows]


STUDY_HEADERS = ("±f px", "±pp px", "trials", "failed", "RMSE mm", "p95 mm", "max mm", "AP px", "LAT px", "pass")


def study_rows(levels) -> list[list[str]]:
    """Table rows of a study's levels (shared by ``perturb`` and the report)."""
    return [
        [
            f"{lv.focal_px:g}", f"{lv.pp_px:g}", str(lv.trials), str(lv.failed),
            f"{_f(lv.rmse_mm.mean)}±{_f(lv.rmse_mm.std)}", _f(lv.rmse_mm.p95), _f(lv.rmse_mm.max),
            _f(lv.reproj_px.AP.mean, 2), _f(lv.reproj_px.LAT.mean, 2),
            "yes" if lv.passed else "NO",
        ]
        for lv in levels
    ]


PAIR_HEADERS = ("pair", "date", "fit BBs AP/LAT", "scored", "trials", "failed", "RMSE mm", "p95 mm", "max mm")


def pair_rows(study) -> list[list[str]]:
    """Per stored pair, the statistics at the study's largest level (focal, then pp)."""
    rows = []
    for p in study.per_pair:
        lv = max(p.levels, key=lambda x: (x.focal_px, x.pp_px))
        rows.append([
            str(p.index), p.date.isoformat() if p.date else "?",
            f"{p.fit_bbs.get('AP', 0)}/{p.fit_bbs.get('LAT', 0)}", str(p.scored_bbs),
            str(lv.trials), str(lv.failed), f"{_f(lv.rmse_mm.mean)}±{_f(lv.rmse_mm.std)}",
            _f(lv.rmse_mm.p95), _f(lv.rmse_mm.max),
        ])
    return rows


def serial_text(r: SerialReport) -> str:
    """The whole serial report as text."""
    out = [
        f"carmcheck report: C-arm {r.serial}"
        + (f" ({' '.join(x for x in (r.manufacturer, r.model) if x)})" if (r.manufacturer or r.model) else ""),
        f"generated {_d(r.generated_at)} UTC by carmcheck {r.carmcheck_version}",
        "",
        f"STATUS: {r.status.overall}"
        + f"   (tolerance study: {r.status.study or 'none'}; latest check: "
        + f"{r.status.last_check or 'none'} {'' if r.status.last_check_at is None else _d(r.status.last_check_at)})",
    ]
    out += [f"  - {w}" for w in r.status.why]
    out += ["", "Baseline calibration (1-sigma standard errors)"]
    if not r.baseline:
        out.append("  none: run carmcheck calibrate")
    else:
        rows = [
            [
                v, f"{b.f_px:.1f} ± {_f(b.std_f_px, 1)}",
                "n/a" if b.f_mm is None else f"{b.f_mm:.1f}",
                f"{b.cx_px:.1f} ± {_f(b.std_cx_px, 1)}", f"{b.cy_px:.1f} ± {_f(b.std_cy_px, 1)}",
                _f(b.rms_px, 3), str(b.n_images), b.calibrated_at.strftime("%Y-%m-%d"),
            ]
            for v, b in r.baseline.items()
        ]
        out += table(("view", "f px", "f mm", "cx px", "cy px", "RMS px", "images", "calibrated"), rows)
    out += ["", "Latest tolerance study"]
    if r.study is None:
        out.append("  none: run carmcheck perturb --serial " + r.serial + " --focal 500")
    else:
        s = r.study.result
        bound = "none" if s.bound_focal_px is None else f"±{s.bound_focal_px:g} px (at principal point ±{s.bound_pp_px:g} px)"
        out.append(
            f"  {r.study.created_at.strftime('%Y-%m-%d')}: verdict {s.verdict}, tolerance bound {bound}; "
            f"{s.pairs} pairs, {s.params.trials} trials per level and pair, seed {s.params.seed}, "
            f"hold-out {s.params.holdout or 'off'}"
        )
        out.append(
            f"  criteria: p95 RMSE <= {s.criteria.max_rmse_mm:g} mm, mean reprojection <= "
            f"{s.criteria.max_reproj_px:g} px per view, no failed trial"
        )
        out += table(STUDY_HEADERS, study_rows(s.levels))
        out += [f"  - {w}" for w in s.reasons]
        if s.per_pair:
            top = max(s.levels, key=lambda x: (x.focal_px, x.pp_px))
            out.append(f"  per stored pair, at ±{top.focal_px:g} px focal / ±{top.pp_px:g} px principal point:")
            out += table(PAIR_HEADERS, pair_rows(s))
    out += ["", "Check history (drift of today's intrinsics from the baseline)"]
    if not r.checks:
        out.append("  none: run carmcheck check --serial " + r.serial + " AP LAT")
    else:
        rows = []
        for c in r.checks:
            res = c.result
            rows.append([
                c.created_at.strftime("%Y-%m-%d %H:%M"), res.verdict, _f(res.rmse_mm),
                _f(res.drift["AP"].df_px, 1, sign=True), _f(res.drift["LAT"].df_px, 1, sign=True),
                _f(res.drift["AP"].dcx_px, 1, sign=True) + "/" + _f(res.drift["AP"].dcy_px, 1, sign=True),
                _f(res.drift["LAT"].dcx_px, 1, sign=True) + "/" + _f(res.drift["LAT"].dcy_px, 1, sign=True),
                "n/a" if res.bound.bound_focal_px is None else f"±{res.bound.bound_focal_px:g}",
            ])
        out += table(("checked", "verdict", "RMSE mm", "AP Δf px", "LAT Δf px", "AP Δcx/Δcy", "LAT Δcx/Δcy", "bound px"), rows)
        last = r.checks[-1].result
        out += [f"  - latest: {w}" for w in last.reasons + last.notes]
    out += ["", "Detection overlays"]
    if not r.overlays:
        out.append("  none: no stored detections")
    for o in r.overlays:
        when = o.acquired_at.strftime("%Y-%m-%d") if o.acquired_at else "date unknown"
        out.append(
            f"  {o.view}: {o.origin}, acquired {when}, image {o.sha256_12}, {len(o.detections)} matched BBs"
            + ("" if o.image_available else f" (image not drawn: {o.note})")
        )
    return "\n".join(out) + "\n"


def fleet_text(r: FleetReport) -> str:
    """``report --all`` as text: one row per serial."""
    rows = [
        [
            row.serial,
            _d(row.last_calibration_at)[:10],
            "none" if row.bound_focal_px is None else f"±{row.bound_focal_px:g}",
            row.study_verdict or "none",
            _d(row.last_check_at)[:10],
            row.last_check_verdict or "none",
            _f(row.last_check_rmse_mm),
            row.overall,
        ]
        for row in r.rows
    ]
    out = [
        f"carmcheck fleet report: {len(r.rows)} serials, generated {_d(r.generated_at)} UTC; "
        f"STALE = no check within {r.max_age_days:g} days, or a missing or outdated study or check",
    ]
    out += table(("serial", "calibrated", "bound px", "study", "last check", "verdict", "RMSE mm", "overall"), rows)
    for row in r.rows:
        if row.why:
            out.append(f"  {row.serial}: " + "; ".join(row.why))
    return "\n".join(out) + "\n"
