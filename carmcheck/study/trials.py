"""What one trial of a tolerance study takes and gives, shared by both engines.

:class:`ViewData` and :class:`PairData` (the inputs), :class:`ObservationNoise` (per-trial
detection noise), :func:`perturbed_intrinsics` (a trial's K) and :class:`TrialMetrics` (the
per-trial outcome). :mod:`carmcheck.study.montecarlo` (the reference engine, the draws and the
result models) and :mod:`carmcheck.study.batched` (the batched engine) both build on this module
and neither on the other's internals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = [
    "ViewData",
    "PairData",
    "ObservationNoise",
    "TrialMetrics",
    "Registration",
    "perturbed_intrinsics",
]

Registration = Literal["eval", "fit"]


@dataclass(frozen=True)
class ViewData:
    """One view of the study.

    Attributes
    ----------
    K : (3, 3) ndarray
        Baseline (unperturbed) intrinsics, pixels.
    X_mm : (N, 3) ndarray
        Fit points (phantom frame, millimetres) for this view's PnP.
    points_px : (N, 2) ndarray
        Their observations, pixels.
    R0 : (3, 3) ndarray
        Baseline pose rotation; the PnP starts here.
    t0 : (3,) ndarray
        Baseline pose translation, millimetres.
    """

    K: np.ndarray
    X_mm: np.ndarray
    points_px: np.ndarray
    R0: np.ndarray
    t0: np.ndarray

    def __post_init__(self) -> None:
        for name, shape in (("K", (3, 3)), ("R0", (3, 3)), ("t0", (3,))):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != shape:
                raise ValueError(f"ViewData.{name} must have shape {shape}, got {v.shape}")
            object.__setattr__(self, name, v)
        X = np.asarray(self.X_mm, dtype=float)
        x = np.asarray(self.points_px, dtype=float)
        if X.ndim != 2 or X.shape[1] != 3 or x.shape != (X.shape[0], 2):
            raise ValueError(f"ViewData needs X_mm (N, 3) and points_px (N, 2), got {X.shape}, {x.shape}")
        object.__setattr__(self, "X_mm", X)
        object.__setattr__(self, "points_px", x)


@dataclass(frozen=True)
class PairData:
    """An AP/LAT pair: each view's fit data and the evaluation points.

    Attributes
    ----------
    ap, lat : ViewData
    eval_X_mm : (M, 3) ndarray
        True positions of the points that are triangulated and scored (by default the fit points;
        held-out BBs when the caller keeps some out of the fit).
    eval_ap_px, eval_lat_px : (M, 2) ndarray
        Their observations in each view.
    registration : {"eval", "fit"}
        Which points the rigid registration onto the phantom is estimated from (see the module
        docstring): the evaluation points themselves (default), or the points fit in both views
        (at least 3 of them; then a single evaluation point suffices).
    """

    ap: ViewData
    lat: ViewData
    eval_X_mm: np.ndarray
    eval_ap_px: np.ndarray
    eval_lat_px: np.ndarray
    registration: Registration = "eval"

    def __post_init__(self) -> None:
        X = np.asarray(self.eval_X_mm, dtype=float)
        a = np.asarray(self.eval_ap_px, dtype=float)
        b = np.asarray(self.eval_lat_px, dtype=float)
        if X.ndim != 2 or X.shape[1] != 3 or a.shape != (X.shape[0], 2) or b.shape != a.shape:
            raise ValueError("PairData needs eval_X_mm (M, 3), eval_ap_px and eval_lat_px (M, 2)")
        if self.registration == "eval":
            if X.shape[0] < 3:
                raise ValueError("at least 3 evaluation points are needed for the rigid alignment")
            reg = (np.zeros(0, dtype=int), np.zeros(0, dtype=int))
        elif self.registration == "fit":
            if X.shape[0] < 1:
                raise ValueError("at least 1 evaluation point is needed")
            reg = _common_rows(self.ap.X_mm, self.lat.X_mm)
            if reg[0].size < 3:
                raise ValueError(
                    f"registration on the fit points needs at least 3 points fit in both views, "
                    f"got {reg[0].size}"
                )
        else:
            raise ValueError(f"registration must be 'eval' or 'fit', got {self.registration!r}")
        object.__setattr__(self, "eval_X_mm", X)
        object.__setattr__(self, "eval_ap_px", a)
        object.__setattr__(self, "eval_lat_px", b)
        object.__setattr__(self, "_reg_index", reg)

    @property
    def reg_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Registration points as indices into the AP and into the LAT fit points, (R,) each.

        Empty with ``registration == "eval"``; otherwise the points fit in both views, in AP order.
        """
        return self._reg_index

    @property
    def reg_X_mm(self) -> np.ndarray:
        """(R, 3) true positions of the registration points (empty with ``"eval"``)."""
        return self.ap.X_mm[self._reg_index[0]]

    @classmethod
    def same_points(cls, ap: ViewData, lat: ViewData) -> PairData:
        """Evaluate on the fit points themselves (both views must fit the same points)."""
        if ap.X_mm.shape != lat.X_mm.shape or not np.array_equal(ap.X_mm, lat.X_mm):
            raise ValueError("same_points needs the same fit points in both views")
        return cls(ap, lat, ap.X_mm, ap.points_px, lat.points_px)

    def eval_is_fit(self, view: str) -> bool:
        """True when the evaluation observations of ``view`` are that view's fit observations."""
        v = self.ap if view == "AP" else self.lat
        obs = self.eval_ap_px if view == "AP" else self.eval_lat_px
        return v.X_mm.shape == self.eval_X_mm.shape and bool(
            np.array_equal(v.X_mm, self.eval_X_mm) and np.array_equal(v.points_px, obs)
        )


def _common_rows(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` of the rows of ``A`` (in order) that also occur in ``B`` exactly."""
    where = {tuple(r): j for j, r in enumerate(B.tolist())}
    ia, ib = [], []
    for i, r in enumerate(A.tolist()):
        j = where.get(tuple(r))
        if j is not None:
            ia.append(i)
            ib.append(j)
    return np.array(ia, dtype=int), np.array(ib, dtype=int)


@dataclass(frozen=True)
class ObservationNoise:
    """Per-trial pixel offsets added to the observations (Gaussian detection noise).

    Attributes
    ----------
    fit_ap_px, fit_lat_px : (T, N_view, 2) ndarray
        Added to each view's fit observations.
    eval_ap_px, eval_lat_px : (T, M, 2) ndarray
        Added to the evaluation observations. When the evaluation points are a view's fit points
        these are the same offsets (the same detections), see :func:`draw_noise`.
    """

    fit_ap_px: np.ndarray
    fit_lat_px: np.ndarray
    eval_ap_px: np.ndarray
    eval_lat_px: np.ndarray


def perturbed_intrinsics(K: np.ndarray, u: np.ndarray, focal_px: float, pp_px: float) -> np.ndarray:
    """``K`` with ``f += u[0] focal_px`` (both axes), ``cx += u[1] pp_px``, ``cy += u[2] pp_px``.

    Parameters
    ----------
    K : (3, 3) ndarray
    u : (3,) ndarray
        Unit draws for (f, cx, cy).
    focal_px, pp_px : float
        Level scales, pixels.

    Returns
    -------
    K_perturbed : (3, 3) ndarray
    """
    Kp = np.array(K, dtype=float, copy=True)
    df = u[0] * focal_px
    Kp[0, 0] += df
    Kp[1, 1] += df
    Kp[0, 2] += u[1] * pp_px
    Kp[1, 2] += u[2] * pp_px
    return Kp


@dataclass(frozen=True)
class TrialMetrics:
    """Per-trial outcome of one level; failed trials hold NaN metrics.

    Attributes
    ----------
    rmse_mm : (T,) ndarray
    reproj_ap_px, reproj_lat_px : (T,) ndarray
    failed : (T,) bool ndarray
    reasons : tuple of (str or None), length T
        Why each failed trial failed (None for good trials).
    """

    rmse_mm: np.ndarray
    reproj_ap_px: np.ndarray
    reproj_lat_px: np.ndarray
    failed: np.ndarray
    reasons: tuple[str | None, ...]

    @property
    def trials(self) -> int:
        return int(self.failed.shape[0])

    @property
    def n_failed(self) -> int:
        return int(np.count_nonzero(self.failed))
