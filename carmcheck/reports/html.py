"""Self-contained HTML renderings of the report models: one file, figures as base64 PNG, CSS for
screen and print, no script, no external resource, and no path of any acquisition.

Sections of the serial report (each a ``<section id=...>``): ``status``, ``baseline``, ``study``,
``checks``, ``overlays``.
"""

from __future__ import annotations

import base64
from collections.abc import Mapping, Sequence
from html import escape

from carmcheck.reports.model import FleetReport, SerialReport
from carmcheck.reports.text import PAIR_HEADERS, STUDY_HEADERS, pair_rows, study_rows

__all__ = ["serial_html", "fleet_html", "SECTIONS"]

SECTIONS = ("status", "baseline", "study", "checks", "overlays")

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 60em; color: #111; line-height: 1.35; }
h1 { font-size: 1.5em; margin-bottom: 0.1em; } h2 { font-size: 1.15em; border-bottom: 1px solid #999;
     margin-top: 1.6em; } .meta { color: #555; font-size: 0.9em; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.85em; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: right; }
th:first-child, td:first-child { text-align: left; } th { background: #eee; }
.PASS { color: #0a6b12; font-weight: bold; } .FAIL { color: #b00000; font-weight: bold; }
.STALE { color: #9a6400; font-weight: bold; } .none { color: #777; }
.badge { display: inline-block; padding: 0.1em 0.6em; border: 2px solid currentColor; border-radius: 0.3em; }
figure { margin: 0.6em 0; } figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
.overlays { display: flex; flex-wrap: wrap; gap: 1em; } .overlays figure { width: 46%; }
ul.why { margin: 0.3em 0; }
@media print {
  body { margin: 0; max-width: none; font-size: 10pt; }
  section { break-inside: avoid-page; } figure, table { break-inside: avoid; }
  h2 { break-after: avoid; } a { color: inherit; text-decoration: none; }
  .FAIL, .PASS, .STALE { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
}
"""


def _v(verdict: str | None) -> str:
    if verdict is None:
        return '<span class="none">none</span>'
    return f'<span class="{escape(verdict)}">{escape(verdict)}</span>'


def _f(v: float | None, digits: int = 3, *, sign: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]], *, raw: bool = False) -> str:
    head = "".join(f"<th>{escape(h)}</th>" for h in headers)
    body = "".join(
        "<tr>" + "".join(f"<td>{c if raw else escape(str(c))}</td>" for c in row) + "</tr>"
        for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(png: bytes | None, alt: str) -> str:
    if not png:
        return ""
    data = base64.b64encode(png).decode("ascii")
    return f'<figure><img alt="{escape(alt)}" src="data:image/png;base64,{data}"><figcaption>{escape(alt)}</figcaption></figure>'


def _ul(items: Sequence[str]) -> str:
    if not items:
        return ""
    return '<ul class="why">' + "".join(f"<li>{escape(i)}</li>" for i in items) + "</ul>"


def _page(title: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{escape(title)}</title><style>{_CSS}</style></head><body>{body}</body></html>\n"
    )


def serial_html(r: SerialReport, figures: Mapping[str, bytes]) -> str:
    """The serial report as one HTML document.

    Parameters
    ----------
    r : SerialReport
    figures : mapping
        PNG bytes by key: ``"study"``, ``"trend"``, ``"overlay:AP"``, ``"overlay:LAT"`` (each
        optional; see :mod:`carmcheck.reports.figures`).
    """
    dev = " ".join(x for x in (r.manufacturer, r.model) if x)
    parts = [
        f"<h1>C-arm {escape(r.serial)}{' &mdash; ' + escape(dev) if dev else ''}</h1>",
        f'<p class="meta">Calibration QA report generated {r.generated_at:%Y-%m-%d %H:%M} UTC by '
        f"carmcheck {escape(r.carmcheck_version)}.</p>",
    ]
    st = r.status
    parts.append(
        '<section id="status"><h2>Status</h2>'
        f'<p>Overall: <span class="badge {escape(st.overall)}">{escape(st.overall)}</span> '
        f"&nbsp; tolerance study {_v(st.study)}, latest check {_v(st.last_check)}"
        + (f" ({st.last_check_at:%Y-%m-%d})" if st.last_check_at else "")
        + "</p>"
        + _ul(st.why)
        + f'<p class="meta">STALE means: no check within {r.max_age_days:g} days, or a missing '
        "baseline, study or check, or one that predates the current baseline. Only the current "
        "verdicts (latest study, latest check) decide the status; older checks are history.</p>"
        "</section>"
    )
    if r.baseline:
        rows = [
            [v, f"{b.f_px:.1f} ± {_f(b.std_f_px, 1)}", _f(b.f_mm, 1),
             f"{b.cx_px:.1f} ± {_f(b.std_cx_px, 1)}", f"{b.cy_px:.1f} ± {_f(b.std_cy_px, 1)}",
             _f(b.rms_px), str(b.n_images), b.phantom, f"{b.calibrated_at:%Y-%m-%d}"]
            for v, b in r.baseline.items()
        ]
        base = _table(("view", "f (px)", "f (mm, SID)", "cx (px)", "cy (px)", "RMS (px)",
                       "images", "phantom", "calibrated"), rows)
        base += '<p class="meta">± values are 1-sigma standard errors from the calibration fit.</p>'
    else:
        base = "<p>No baseline calibration. Run <code>carmcheck calibrate</code>.</p>"
    parts.append(f'<section id="baseline"><h2>Baseline calibration</h2>{base}</section>')

    if r.study:
        s = r.study.result
        bound = ("none" if s.bound_focal_px is None
                 else f"±{s.bound_focal_px:g} px focal at ±{s.bound_pp_px:g} px principal point")
        rows = study_rows(s.levels)
        for row in rows:
            row[-1] = _v("PASS" if row[-1] == "yes" else "FAIL")
        rows = [[escape(c) for c in row[:-1]] + [row[-1]] for row in rows]
        study = (
            f"<p>Study of {r.study.created_at:%Y-%m-%d}: verdict {_v(s.verdict)}; tolerance bound "
            f"<b>{escape(bound)}</b>. {s.pairs} stored AP/LAT pairs, {s.params.trials} trials per "
            f"level and pair, seed {s.params.seed}, engine {escape(s.params.engine)}, held-out BBs "
            f"{s.params.holdout or 'none (scored on the fit BBs, as the paper)'}.</p>"
            f"<p>Criteria per level: p95 RMSE &le; {s.criteria.max_rmse_mm:g} mm, mean "
            f"reprojection &le; {s.criteria.max_reproj_px:g} px in each view, and no failed "
            "trial.</p>"
            + _table(STUDY_HEADERS, rows, raw=True)
            + _ul(s.reasons)
            + (f"<p>Per stored pair, at the largest level:</p>" + _table(PAIR_HEADERS, pair_rows(s))
               if s.per_pair else "")
            + _img(figures.get("study"), "RMSE and reprojection against the focal perturbation")
        )
    else:
        study = (f"<p>No tolerance study. Run <code>carmcheck perturb --serial {escape(r.serial)} "
                 "--focal 500</code>.</p>")
    parts.append(f'<section id="study"><h2>Tolerance study</h2>{study}</section>')

    if r.checks:
        rows = []
        for c in r.checks:
            x = c.result
            rows.append([
                f"{c.created_at:%Y-%m-%d %H:%M}", _v(x.verdict), _f(x.rmse_mm),
                _f(x.drift["AP"].df_px, 1, sign=True), _f(x.drift["AP"].df_mm, 1, sign=True),
                _f(x.drift["LAT"].df_px, 1, sign=True), _f(x.drift["LAT"].df_mm, 1, sign=True),
                f'{_f(x.drift["AP"].dcx_px, 1, sign=True)} / {_f(x.drift["AP"].dcy_px, 1, sign=True)}',
                f'{_f(x.drift["LAT"].dcx_px, 1, sign=True)} / {_f(x.drift["LAT"].dcy_px, 1, sign=True)}',
                "none" if x.bound.bound_focal_px is None else f"±{x.bound.bound_focal_px:g}",
                escape("; ".join(x.reasons)) or "&ndash;",
            ])
        checks = _table(("checked", "verdict", "RMSE (mm)", "AP Δf (px)", "AP Δf (mm)",
                         "LAT Δf (px)", "LAT Δf (mm)", "AP Δcx / Δcy", "LAT Δcx / Δcy",
                         "bound (px)", "reasons"), rows, raw=True)
        checks += _img(figures.get("trend"), "Drift of the focal length and 3D RMSE over the checks")
    else:
        checks = (f"<p>No check yet. Run <code>carmcheck check --serial {escape(r.serial)} AP LAT"
                  "</code>.</p>")
    parts.append(f'<section id="checks"><h2>Check history</h2>{checks}</section>')

    figs = []
    notes = []
    for o in r.overlays:
        when = f"{o.acquired_at:%Y-%m-%d}" if o.acquired_at else "date unknown"
        figs.append(_img(figures.get(f"overlay:{o.view}"),
                         f"{o.view}: {o.origin}, acquired {when}, image sha256 {o.sha256_12}…, "
                         f"{len(o.detections)} matched BBs"))
        if not o.image_available:
            notes.append(f"{o.view}: image not drawn ({o.note}); detections shown on a blank field")
    overlays = (f'<div class="overlays">{"".join(figs)}</div>{_ul(notes)}' if r.overlays
                else "<p>No stored detections to draw.</p>")
    parts.append(f'<section id="overlays"><h2>Detection overlays</h2>{overlays}</section>')
    return _page(f"carmcheck report {r.serial}", "".join(parts))


def fleet_html(r: FleetReport) -> str:
    """``report --all`` as one HTML document."""
    rows = [
        [
            escape(row.serial),
            f"{row.last_calibration_at:%Y-%m-%d}" if row.last_calibration_at else "never",
            "none" if row.bound_focal_px is None else f"±{row.bound_focal_px:g}",
            _v(row.study_verdict),
            f"{row.last_check_at:%Y-%m-%d}" if row.last_check_at else "never",
            _v(row.last_check_verdict),
            _f(row.last_check_rmse_mm),
            f'<span class="badge {row.overall}">{row.overall}</span>',
            escape("; ".join(row.why)) or "&ndash;",
        ]
        for row in r.rows
    ]
    body = (
        f"<h1>C-arm fleet calibration QA</h1><p class=\"meta\">{len(r.rows)} serials, generated "
        f"{r.generated_at:%Y-%m-%d %H:%M} UTC by carmcheck {escape(r.carmcheck_version)}. STALE: no "
        f"check within {r.max_age_days:g} days, or a missing or outdated study or check.</p>"
        '<section id="fleet">'
        + _table(("serial", "calibrated", "bound (px)", "study", "last check", "verdict",
                  "RMSE (mm)", "overall", "why"), rows, raw=True)
        + "</section>"
    )
    return _page("carmcheck fleet report", body)
