"""The routine constancy check of one AP/LAT pair against a serial's baseline and tolerance bound.

What it does, for one AP image and one LAT image of the phantom:

1. PnP in each view with the **baseline** intrinsics (the way a navigation system uses the unit);
2. triangulate the BBs seen in both views, align rigidly to the phantom model, RMSE in mm;
3. re-estimate **today's** intrinsics from the single image of each view (possible because the
   phantom is three-dimensional) and report the drift from the baseline: df in px and mm, dcx, dcy;
4. the verdict (see :func:`verdict_for`).

Verdict semantics
-----------------
PASS needs every one of:

- both PnP solves with the baseline intrinsics are trustworthy (residual checked, see
  :mod:`carmcheck.geometry.pnp`);
- the 3D RMSE is at most ``max_rmse_mm``;
- in each view, ``|df|`` is at most the tolerance bound of the serial's latest tolerance study,
  and ``|dcx|`` and ``|dcy|`` are at most the largest principal-point level that study tested
  (the bound was established at that level; a larger shift is outside what the study vouches for);
- today's intrinsics could be re-estimated from the image.

Anything else is FAIL, with one reason per failed condition. A study whose verdict gave no bound
(it failed already at its smallest focal level) vouches for no drift at all, so every check
against it FAILs until the unit is recalibrated and studied again. Without any tolerance study
the check cannot judge the drift; the command refuses (exit 3) rather than guess -- that case is
the caller's, not this module's.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.geometry import projection
from carmcheck.errors import AnalysisError
from carmcheck.match.phantom import Phantom

__all__ = [
    "VIEWS",
    "MIN_COMMON_BBS",
    "MIN_VIEW_ANGLE_DEG",
    "ViewObservation",
    "BaselineView",
    "StudyBound",
    "CheckCriteria",
    "ViewFit",
    "ViewDrift",
    "CheckResult",
    "run_check",
    "verdict_for",
    "undistort_points",
]

View = Literal["AP", "LAT"]
VIEWS: tuple[View, View] = ("AP", "LAT")
#: triangulation + Procrustes need points in general position; fewer would make a RMSE meaningless
MIN_COMMON_BBS = 6
#: AP and LAT beams are about 90 degrees apart; closer than this, the "pair" is one view twice
MIN_VIEW_ANGLE_DEG = 30.0


class ViewObservation(BaseModel):
    """Matched BB detections of one image: phantom ids and their pixel positions."""

    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)

    view: View
    ids: list[str]
    points_px: list[tuple[float, float]]
    sha256: str | None = None
    acquired_at: dt.datetime | None = None
    #: detector pixel pitch (ImagerPixelSpacing), mm/px; needed for df in mm
    pixel_spacing_mm: float | None = None
    image_shape: tuple[int, int] | None = None


class BaselineView(BaseModel):
    """A view's baseline intrinsics (the serial's current calibration)."""

    model_config = ConfigDict(frozen=True)

    f_px: float = Field(gt=0)
    cx_px: float
    cy_px: float
    dist_k: tuple[float, float] | None = None  # radial k1, k2 when calibrated with --distortion
    pixel_spacing_mm: float | None = None
    calibrated_at: dt.datetime | None = None

    def K(self) -> np.ndarray:  # noqa: N802 - the matrix is called K everywhere
        return projection.intrinsics(self.f_px, self.cx_px, self.cy_px)


class StudyBound(BaseModel):
    """What the latest tolerance study of the serial vouches for."""

    model_config = ConfigDict(frozen=True)

    bound_focal_px: float | None
    max_pp_px: float
    verdict: Literal["PASS", "FAIL"]
    tolerance_study_at: dt.datetime | None = None
    tolerance_study_id: int | None = None


class CheckCriteria(BaseModel):
    model_config = ConfigDict(frozen=True)

    max_rmse_mm: float = Field(default=0.5, gt=0)


class ViewFit(BaseModel):
    """PnP of one view with the baseline intrinsics."""

    ok: bool
    reason: str | None = None
    rms_px: float | None = None
    max_px: float | None = None
    n_points: int
    source_phantom_mm: float | None = None  # distance from the source to the phantom origin


class ViewDrift(BaseModel):
    """Today's intrinsics of one view, re-estimated from the check image, against the baseline."""

    ok: bool
    reason: str | None = None
    f_px: float | None = None
    cx_px: float | None = None
    cy_px: float | None = None
    std_f_px: float | None = None
    std_cx_px: float | None = None
    std_cy_px: float | None = None
    df_px: float | None = None
    df_mm: float | None = None  # df x pixel spacing: change of the source-to-detector distance
    dcx_px: float | None = None
    dcy_px: float | None = None
    within_bound: bool | None = None


class CheckResult(BaseModel):
    """The routine check of one AP/LAT pair (the JSON, the registry row and the report row)."""

    kind: Literal["check"] = "check"
    serial: str
    acquired_at: dt.datetime | None
    images: dict[str, dict[str, str | None]]  # view -> {"sha256", "acquired_at"}
    criteria: CheckCriteria
    bound: StudyBound
    points: int
    rmse_mm: float | None
    max_error_mm: float | None
    fits: dict[str, ViewFit]
    drift: dict[str, ViewDrift]
    verdict: Literal["PASS", "FAIL"]
    reasons: list[str]
    notes: list[str] = []


def _pnp(K, dist, X, x):
    from carmcheck.geometry.pnp import solve_pnp

    return solve_pnp(K, X, x, dist_coeffs=dist)


def _dist_coeffs(k: tuple[float, float] | None) -> np.ndarray | None:
    if k is None:
        return None
    return np.array([k[0], k[1], 0.0, 0.0, 0.0])


def _reestimate(obs: ViewObservation, X_mm: np.ndarray, base: BaselineView) -> ViewDrift:
    """Today's f, cx, cy from the one image of the 3D phantom (:func:`carmcheck.geometry.calibrate.calibrate_view`).

    Observations are first corrected with the baseline's radial distortion (if any): one image
    cannot pin down distortion and intrinsics together, and the drift asked about is the
    pinhole's.
    """
    from carmcheck.geometry.calibrate import ViewObservation as CalObservation
    from carmcheck.geometry.calibrate import calibrate_view
    from carmcheck.errors import CarmcheckError

    try:
        cal = calibrate_view(
            [
                CalObservation(
                    tuple(obs.ids),
                    X_mm,
                    undistort_points(np.asarray(obs.points_px, float), base),
                    source=obs.view,
                )
            ],
            view=obs.view,
            image_shape=obs.image_shape,
        )
    except CarmcheckError as exc:
        return ViewDrift(ok=False, reason=exc.message)
    return ViewDrift(
        ok=True,
        f_px=cal.f_px,
        cx_px=cal.cx_px,
        cy_px=cal.cy_px,
        std_f_px=cal.std.f_px,
        std_cx_px=cal.std.cx_px,
        std_cy_px=cal.std.cy_px,
    )


def verdict_for(
    *,
    fits: dict[str, ViewFit],
    rmse_mm: float | None,
    drift: dict[str, ViewDrift],
    bound: StudyBound,
    criteria: CheckCriteria,
) -> tuple[Literal["PASS", "FAIL"], list[str], dict[str, ViewDrift]]:
    """Apply the rules of the module docstring.

    Returns
    -------
    verdict : "PASS" or "FAIL"
    reasons : list of str
        One sentence per failed condition (empty for PASS).
    drift : dict
        The drift entries with ``within_bound`` filled in.
    """
    reasons: list[str] = []
    for v in VIEWS:
        if not fits[v].ok:
            reasons.append(f"{v} PnP with the baseline intrinsics failed: {fits[v].reason}")
    if rmse_mm is None:
        if all(fits[v].ok for v in VIEWS):
            reasons.append("no 3D RMSE could be computed")
    elif not rmse_mm <= criteria.max_rmse_mm:
        reasons.append(
            f"3D RMSE {rmse_mm:.3f} mm exceeds the criterion {criteria.max_rmse_mm:g} mm"
        )
    judged: dict[str, ViewDrift] = {}
    when = f" of {bound.tolerance_study_at.date().isoformat()}" if bound.tolerance_study_at else ""
    for v in VIEWS:
        d = drift[v]
        if not d.ok:
            reasons.append(f"{v} intrinsics could not be re-estimated: {d.reason}")
            judged[v] = d
            continue
        inside = True
        if bound.bound_focal_px is None:
            inside = False
            reasons.append(
                f"{v} focal drift {d.df_px:+.1f} px cannot be judged: the tolerance study{when} "
                "tolerated no focal perturbation (verdict FAIL, no bound)"
            )
        elif not abs(d.df_px) <= bound.bound_focal_px:
            inside = False
            mm = f" ({d.df_mm:+.1f} mm)" if d.df_mm is not None else ""
            reasons.append(
                f"{v} focal drift {d.df_px:+.1f} px{mm} exceeds the tolerance bound "
                f"±{bound.bound_focal_px:g} px of the study{when}"
            )
        for name, val in (("cx", d.dcx_px), ("cy", d.dcy_px)):
            if not abs(val) <= bound.max_pp_px:
                inside = False
                reasons.append(
                    f"{v} principal-point drift d{name} {val:+.1f} px exceeds the largest level "
                    f"±{bound.max_pp_px:g} px the study{when} tested"
                )
        judged[v] = d.model_copy(update={"within_bound": inside})
    return ("PASS" if not reasons else "FAIL"), reasons, judged


def run_check(
    serial: str,
    ap: ViewObservation,
    lat: ViewObservation,
    phantom: Phantom,
    baseline: dict[str, BaselineView],
    bound: StudyBound,
    *,
    criteria: CheckCriteria | None = None,
) -> CheckResult:
    """Check one AP/LAT pair.

    Parameters
    ----------
    serial : str
    ap, lat : ViewObservation
        Matched detections of the AP and the LAT image (``view`` must be "AP" and "LAT").
    phantom : Phantom
        The phantom the images show; ids in the observations refer to it.
    baseline : dict
        ``{"AP": BaselineView, "LAT": BaselineView}``.
    bound : StudyBound
        From the serial's latest tolerance study.
    criteria : CheckCriteria, optional

    Returns
    -------
    CheckResult

    Raises
    ------
    AnalysisError
        The observations are not an AP and a LAT view, their beams are less than
        :data:`MIN_VIEW_ANGLE_DEG` apart (one view twice), or they share fewer than
        :data:`MIN_COMMON_BBS` BBs.
    """
    criteria = criteria or CheckCriteria()
    pair = _pair_points(ap, lat, phantom)
    fits, poses = _fit_views(pair, baseline)
    recon = _reconstruct(pair, poses, baseline)
    drift, notes = _drifts(pair, baseline, bound)
    verdict, reasons, drift = verdict_for(
        fits=fits, rmse_mm=recon.rmse_mm, drift=drift, bound=bound, criteria=criteria
    )
    return CheckResult(
        serial=serial,
        acquired_at=ap.acquired_at or lat.acquired_at,
        images={
            v: {
                "sha256": o.sha256,
                "acquired_at": o.acquired_at.isoformat() if o.acquired_at else None,
            }
            for v, o in pair.obs.items()
        },
        criteria=criteria,
        bound=bound,
        points=len(pair.common),
        rmse_mm=recon.rmse_mm,
        max_error_mm=recon.max_error_mm,
        fits=fits,
        drift=drift,
        verdict=verdict,
        reasons=reasons,
        notes=notes,
    )


@dataclass(frozen=True)
class _Pair:
    """A validated AP/LAT pair: the observations, each view's phantom points, the common ids."""

    obs: dict[str, ViewObservation]
    X_mm: dict[str, np.ndarray]  # view -> (N_view, 3) phantom positions of the view's ids
    common: list[str]  # ids matched in both views, in AP order
    X_common_mm: np.ndarray  # (N_common, 3)


@dataclass(frozen=True)
class _Reconstruction:
    rmse_mm: float | None = None
    max_error_mm: float | None = None


def _pair_points(ap: ViewObservation, lat: ViewObservation, phantom: Phantom) -> _Pair:
    """Stage 1: the observations are an AP and a LAT view of ``phantom``'s BBs."""
    if ap.view != "AP" or lat.view != "LAT":
        raise AnalysisError(
            f"expected an AP and a LAT image, got {ap.view} and {lat.view}",
            hint="give the AP image first and the LAT image second",
        )
    obs = {"AP": ap, "LAT": lat}
    index = {bb: i for i, bb in enumerate(phantom.ids)}
    for v, o in obs.items():
        unknown = [i for i in o.ids if i not in index]
        if unknown:
            raise AnalysisError(
                f"{v} detections name BBs {', '.join(unknown[:5])} that phantom "
                f"{phantom.name!r} does not have",
                hint="pass the phantom the images were taken with (--phantom)",
            )
        if len(o.ids) != len(o.points_px):
            raise AnalysisError(f"{v} observation has {len(o.ids)} ids but {len(o.points_px)} points")
    common = [i for i in ap.ids if i in set(lat.ids)]
    return _Pair(
        obs=obs,
        X_mm={v: phantom.xyz_mm[[index[i] for i in o.ids]] for v, o in obs.items()},
        common=common,
        X_common_mm=phantom.xyz_mm[[index[i] for i in common]],
    )


def _fit_views(
    pair: _Pair, baseline: dict[str, BaselineView]
) -> tuple[dict[str, ViewFit], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Stage 2: PnP of each view with the baseline intrinsics; the poses of the trustworthy ones."""
    fits: dict[str, ViewFit] = {}
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for v in VIEWS:
        res = _pnp(baseline[v].K(), _dist_coeffs(baseline[v].dist_k), pair.X_mm[v],
                   np.asarray(pair.obs[v].points_px))
        if res.ok:
            poses[v] = (res.R, res.t)
            dist = float(np.linalg.norm(projection.camera_centre_mm(res.R, res.t)))
        else:
            dist = None
        fits[v] = ViewFit(
            ok=bool(res.ok),
            reason=None if res.ok else res.reason,
            rms_px=_finite(res.rms_px),
            max_px=_finite(res.max_px),
            n_points=int(res.n_points),
            source_phantom_mm=dist,
        )
    return fits, poses


def _reconstruct(
    pair: _Pair, poses: dict[str, tuple[np.ndarray, np.ndarray]], baseline: dict[str, BaselineView]
) -> _Reconstruction:
    """Stage 3: triangulate the common BBs, align rigidly to the phantom, RMSE (both poses needed)."""
    if len(pair.common) < MIN_COMMON_BBS:
        raise AnalysisError(
            f"the AP and LAT images share only {len(pair.common)} matched BBs; at least "
            f"{MIN_COMMON_BBS} are needed to reconstruct",
            hint="retake the pair with the whole phantom inside both fields",
        )
    if len(poses) < 2:
        return _Reconstruction()
    beams = [poses[v][0].T @ np.array([0.0, 0.0, 1.0]) for v in VIEWS]
    angle = float(np.degrees(np.arccos(np.clip(beams[0] @ beams[1], -1.0, 1.0))))
    if angle < MIN_VIEW_ANGLE_DEG:
        raise AnalysisError(
            f"the AP and LAT images look at the phantom from the same direction (beams "
            f"{angle:.0f} degrees apart): the same view twice",
            hint="give the AP image and the LAT image of one pair",
        )
    obs = pair.obs
    pts = {
        v: undistort_points(
            np.array([obs[v].points_px[obs[v].ids.index(i)] for i in pair.common]), baseline[v]
        )
        for v in VIEWS
    }
    X_hat = projection.triangulate(
        [baseline[v].K() for v in VIEWS],
        [poses[v][0] for v in VIEWS],
        [poses[v][1] for v in VIEWS],
        [pts[v] for v in VIEWS],
    )
    aligned = projection.procrustes_align(X_hat, pair.X_common_mm)
    return _Reconstruction(
        rmse_mm=projection.rmse_mm(aligned, pair.X_common_mm),
        max_error_mm=float(np.max(np.linalg.norm(aligned - pair.X_common_mm, axis=1))),
    )


def _drifts(
    pair: _Pair, baseline: dict[str, BaselineView], bound: StudyBound
) -> tuple[dict[str, ViewDrift], list[str]]:
    """Stage 4: today's intrinsics of each view against the baseline; notes near the bound."""
    drift: dict[str, ViewDrift] = {}
    notes: list[str] = []
    for v in VIEWS:
        o = pair.obs[v]
        d = _reestimate(o, pair.X_mm[v], baseline[v])
        if d.ok:
            spacing = o.pixel_spacing_mm or baseline[v].pixel_spacing_mm
            df = d.f_px - baseline[v].f_px
            d = d.model_copy(
                update={
                    "df_px": df,
                    "df_mm": df * spacing if spacing else None,
                    "dcx_px": d.cx_px - baseline[v].cx_px,
                    "dcy_px": d.cy_px - baseline[v].cy_px,
                }
            )
            if (
                bound.bound_focal_px is not None
                and d.std_f_px is not None
                and abs(d.df_px) <= bound.bound_focal_px < abs(d.df_px) + 3 * d.std_f_px
            ):
                notes.append(
                    f"{v} focal drift {d.df_px:+.1f} ± {d.std_f_px:.1f} px (1 sigma) is within "
                    f"3 sigma of the bound ±{bound.bound_focal_px:g} px"
                )
        drift[v] = d
    return drift, notes


def undistort_points(points_px: np.ndarray, base: BaselineView) -> np.ndarray:
    """Remove the baseline's radial distortion so that the pinhole triangulation applies."""
    if base.dist_k is None or base.dist_k == (0.0, 0.0):
        return points_px
    import cv2

    K = base.K()
    und = cv2.undistortPoints(
        points_px.reshape(-1, 1, 2).astype(np.float64), K, _dist_coeffs(base.dist_k), P=K
    )
    return und.reshape(-1, 2)


def _finite(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
