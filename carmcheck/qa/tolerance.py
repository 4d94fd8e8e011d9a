"""The per-serial tolerance study (``carmcheck perturb``): the seed paper's real-data protocol.

For every stored AP/LAT pair of a serial, starting from the serial's baseline intrinsics: each
trial perturbs each view's focal length by ``U(-1,1) Df`` and each principal-point coordinate by
``U(-1,1) Dc`` (independently per view), re-estimates both poses by PnP on the matched BBs,
triangulates, aligns rigidly to the phantom and scores RMSE (mm) and reprojection (px). The
engine is :mod:`carmcheck.study.montecarlo`; this module builds its inputs from stored detections,
runs the levels, aggregates per level (all pairs pooled) and per pair, and decides.

Verdict and bound
-----------------
- A level **passes** when none of its trials failed, its p95 RMSE is at most ``max_rmse_mm``
  and the mean reprojection error of each view is at most ``max_reproj_px``. A failed trial is
  one whose PnP (or triangulation) could not be trusted; it is counted in ``failed`` and left
  out of the statistics, and it makes its level fail: a tolerance that holds only once the
  untrustworthy solves are dropped is not a tolerance.
- The study **PASSes** when every level passes.
- The **tolerance bound** ``bound_focal_px`` is the largest focal level ``F`` such that every
  level with ``focal_px <= F`` passes at every principal-point level up to the largest one
  studied (so it holds at the largest principal-point level, as the paper's protocol asks, and
  at all smaller ones). None when even the smallest focal level fails. ``bound_pp_px`` is the
  largest principal-point level (the shift the bound was established at).

Held-out targets (``holdout = K``)
----------------------------------
The paper scores the BBs that were also used for the PnP fit, which understates the error at a
target. With ``K > 0`` the BBs seen in both views are split into folds of ``K`` (rotating through
them in phantom order; the last fold wraps around to stay ``K`` long). Trial ``i`` uses fold
``i mod n_folds``, as a navigation system would use the phantom: PnP of each view on every other
BB of that view; the BBs fit in both views are triangulated and give the rigid registration onto
the phantom (Kabsch, ``PairData(registration="fit")``); the ``K`` held-out BBs are triangulated,
moved by that registration, and RMSE and reprojection are scored on them only. The registration
never sees the targets, so nothing absorbs their error and any ``K >= 1`` is meaningful (``K =
1``: leave-one-out). ``K`` is refused when it leaves fewer than :data:`MIN_FIT_BBS` fit BBs in a
view.

Random numbers: pair ``p`` draws its ``(trials, 2, 3)`` unit perturbations from child ``p`` of
``SeedSequence(seed)``; the draws are shared by every level of the pair (common random
numbers). Results depend only on the inputs and the seed, never on ``jobs``.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.qa.check import VIEWS, BaselineView, ViewObservation, undistort_points
from carmcheck.errors import AnalysisError, InputError
from carmcheck.study.montecarlo import (
    LevelResult,
    PairData,
    TrialMetrics,
    ViewData,
    draw_perturbations,
    run_level,
    summarise_level,
)
from carmcheck.match.phantom import Phantom

__all__ = [
    "DEFAULT_PP_LEVELS",
    "MIN_FIT_BBS",
    "StudyPair",
    "PerturbCriteria",
    "PerturbLevel",
    "PairSummary",
    "StudyParams",
    "ToleranceStudy",
    "default_focal_levels",
    "default_pp_levels",
    "build_pair_folds",
    "run_pair",
    "run_study",
    "level_passes",
    "tolerance_bound",
]

DEFAULT_PP_LEVELS = (20.0, 50.0, 100.0, 200.0)
#: PnP needs six points; fewer fit BBs in a view after the hold-out is refused
MIN_FIT_BBS = 6


# --------------------------------------------------------------------------------------------
# models


class PerturbCriteria(BaseModel):
    """Acceptance criteria of a tolerance study."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_rmse_mm: float = Field(gt=0)
    max_reproj_px: float = Field(gt=0)


class PerturbLevel(LevelResult):
    """One level of a study: the simulation's level fields plus the pass decision."""

    passed: bool = Field(description="no failed trial, p95 RMSE and mean reprojection within criteria")
    failure_example: str | None = Field(
        default=None, description="the reason of the first failed trial, when any failed"
    )


class PairSummary(BaseModel):
    """One stored AP/LAT pair of the study and its per-level results."""

    model_config = ConfigDict(frozen=True)

    index: int
    date: dt.date | None
    ap_sha256: str | None
    lat_sha256: str | None
    fit_bbs: dict[str, int]  # view -> BBs in that view's PnP (per fold, with a hold-out)
    scored_bbs: int  # BBs triangulated and scored per trial
    # BBs the rigid registration onto the phantom is estimated from, per trial (the scored BBs
    # without a hold-out; the BBs fit in both views with one); None in studies stored before it
    registered_bbs: int | None = None
    folds: int
    levels: list[PerturbLevel]


class StudyParams(BaseModel):
    model_config = ConfigDict(frozen=True)

    trials: int
    seed: int
    focal_levels: list[float]
    pp_levels: list[float]
    holdout: int
    engine: str


@dataclass(frozen=True)
class StudyPair:
    """A stored AP/LAT pair: matched detections of both views (input of :func:`run_study`)."""

    ap: ViewObservation
    lat: ViewObservation
    date: dt.date | None = None


class ToleranceStudy(BaseModel):
    """The result of ``carmcheck perturb`` (JSON contract in docs/cli.md; stored in the registry)."""

    kind: Literal["perturb"] = "perturb"
    serial: str
    pairs: int
    levels: list[PerturbLevel]
    verdict: Literal["PASS", "FAIL"]
    bound_focal_px: float | None
    bound_pp_px: float | None
    criteria: PerturbCriteria
    reasons: list[str]
    failed_trials: int
    params: StudyParams
    phantom: str
    baseline: dict[str, dict[str, float | None]]
    per_pair: list[PairSummary]
    notes: list[str] = []


# --------------------------------------------------------------------------------------------
# levels


def default_focal_levels(max_focal_px: float) -> list[float]:
    """100, 200, ... up to ``max_focal_px`` (which ends the list even off the 100 px grid)."""
    if not max_focal_px > 0:
        raise ValueError("the focal perturbation must be positive")
    levels = [float(f) for f in np.arange(100.0, max_focal_px + 1e-9, 100.0)]
    if not levels or abs(levels[-1] - max_focal_px) > 1e-9:
        levels.append(float(max_focal_px))
    return levels


def default_pp_levels(max_pp_px: float) -> list[float]:
    """20, 50, 100, 200 px up to ``max_pp_px`` (which ends the list)."""
    if not max_pp_px >= 0:
        raise ValueError("the principal-point perturbation must be >= 0")
    levels = [p for p in DEFAULT_PP_LEVELS if p < max_pp_px - 1e-9]
    levels.append(float(max_pp_px))
    return levels


def level_passes(level: LevelResult, criteria: PerturbCriteria) -> bool:
    """The pass rule of the module docstring for one level."""
    if level.failed > 0 or level.rmse_mm.p95 is None:
        return False
    reproj = (level.reproj_px.AP.mean, level.reproj_px.LAT.mean)
    if any(r is None or not r <= criteria.max_reproj_px for r in reproj):
        return False
    return level.rmse_mm.p95 <= criteria.max_rmse_mm


def tolerance_bound(levels: Sequence[PerturbLevel]) -> float | None:
    """Largest focal level whose every level at or below it (any pp level) passed, or None."""
    bound = None
    for f in sorted({lv.focal_px for lv in levels}):
        if all(lv.passed for lv in levels if lv.focal_px <= f):
            bound = f
        else:
            break
    return bound


# --------------------------------------------------------------------------------------------
# inputs


def _xyz(phantom: Phantom, ids: Sequence[str]) -> np.ndarray:
    return phantom.xyz_mm[[phantom.index(i) for i in ids]]


def build_pair_folds(
    pair: StudyPair, phantom: Phantom, baseline: dict[str, BaselineView], *, holdout: int = 0
) -> list[PairData]:
    """The engine inputs of one stored pair: one :class:`PairData` per hold-out fold.

    Parameters
    ----------
    pair : StudyPair
    phantom : Phantom
    baseline : dict
        ``{"AP": BaselineView, "LAT": BaselineView}``; observations are corrected for its
        radial distortion (if any) so the pinhole engine applies.
    holdout : int
        ``K`` BBs held out of the fit per fold (0: score the fit BBs, as the paper).

    Returns
    -------
    list of PairData
        One element without a hold-out.

    Raises
    ------
    InputError
        ``holdout`` is negative, or leaves fewer than :data:`MIN_FIT_BBS` fit BBs in a view.
    AnalysisError
        The views share fewer than 6 BBs, or the baseline PnP of a view fails.
    """
    from carmcheck.geometry.pnp import solve_pnp

    obs = {"AP": pair.ap, "LAT": pair.lat}
    pts = {
        v: dict(zip(obs[v].ids, map(tuple, undistort_points(np.asarray(obs[v].points_px, float), baseline[v]))))
        for v in VIEWS
    }
    common = [i for i in phantom.ids if i in pts["AP"] and i in pts["LAT"]]
    where = f"pair of {pair.date.isoformat()}" if pair.date else "pair"
    if len(common) < 6:
        raise AnalysisError(
            f"the {where} shares only {len(common)} matched BBs between AP and LAT; at least 6 "
            "are needed",
            hint="recalibrate with images that show the whole phantom in both views",
        )
    if holdout < 0:
        raise InputError("--holdout must be >= 0")

    # baseline pose of each view from all its BBs: the start of every trial's PnP
    poses = {}
    for v in VIEWS:
        ids = [i for i in phantom.ids if i in pts[v]]
        res = solve_pnp(baseline[v].K(), _xyz(phantom, ids), np.array([pts[v][i] for i in ids]))
        if not res.ok:
            raise AnalysisError(
                f"{v} PnP with the baseline intrinsics fails on the {where}: {res.reason}",
                hint="recalibrate the serial (carmcheck calibrate) before a tolerance study",
            )
        poses[v] = (res.R, res.t)

    if holdout == 0:
        folds = [[]]
    else:
        n = len(common)
        if holdout >= n:
            raise InputError(
                f"--holdout {holdout} holds out every one of the {n} BBs the {where} shares",
                hint=f"use at most {n - MIN_FIT_BBS}",
            )
        n_folds = -(-n // holdout)
        folds = [[common[(j * holdout + k) % n] for k in range(holdout)] for j in range(n_folds)]

    out = []
    for held in folds:
        held_set = set(held)
        views = {}
        for v in VIEWS:
            fit = [i for i in phantom.ids if i in pts[v] and i not in held_set]
            if len(fit) < MIN_FIT_BBS:
                raise InputError(
                    f"--holdout {holdout} leaves {len(fit)} BBs for the {v} PnP on the {where}; "
                    f"at least {MIN_FIT_BBS} are needed",
                    hint="use a smaller --holdout",
                )
            views[v] = ViewData(
                baseline[v].K(),
                _xyz(phantom, fit),
                np.array([pts[v][i] for i in fit]),
                *poses[v],
            )
        scored = held if held else common
        out.append(
            PairData(
                views["AP"],
                views["LAT"],
                _xyz(phantom, scored),
                np.array([pts["AP"][i] for i in scored]),
                np.array([pts["LAT"][i] for i in scored]),
                # held-out targets are registered with the fit BBs, never with themselves
                registration="fit" if held else "eval",
            )
        )
    return out


# --------------------------------------------------------------------------------------------
# running


@dataclass(frozen=True)
class _PairTask:
    folds: list[PairData]
    levels: list[tuple[float, float]]
    draws: np.ndarray
    engine: str


def _merge(parts: list[tuple[np.ndarray, TrialMetrics]], trials: int) -> TrialMetrics:
    rmse = np.full(trials, np.nan)
    ap = np.full(trials, np.nan)
    lat = np.full(trials, np.nan)
    failed = np.zeros(trials, dtype=bool)
    reasons: list[str | None] = [None] * trials
    for idx, m in parts:
        rmse[idx], ap[idx], lat[idx], failed[idx] = m.rmse_mm, m.reproj_ap_px, m.reproj_lat_px, m.failed
        for k, r in zip(idx, m.reasons):
            reasons[int(k)] = r
    return TrialMetrics(rmse, ap, lat, failed, tuple(reasons))


def run_pair(task: _PairTask) -> list[TrialMetrics]:
    """Every level of one pair: trial ``i`` runs on fold ``i mod n_folds`` (top level: picklable).

    With the batched engine each fold runs all its levels in one call
    (:func:`carmcheck.study.batched.run_levels_batched`: large batches, and a trial's result does not
    depend on its batch, so this is exactly the level-by-level answer); the reference engine
    runs level by level.
    """
    T = task.draws.shape[0]
    n_folds = len(task.folds)
    per_fold = []  # (trial indices, one TrialMetrics per level)
    for j, fold in enumerate(task.folds):
        idx = np.arange(j, T, n_folds)
        if idx.size == 0:
            continue
        if task.engine == "batched":
            from carmcheck.study.batched import run_levels_batched
            from carmcheck.study.montecarlo import _check_level_args

            for f, c in task.levels:
                _check_level_args(f, c, task.draws)
            ms = run_levels_batched(fold, task.levels, task.draws[idx])
        else:
            ms = [run_level(fold, f, c, task.draws[idx], engine=task.engine) for f, c in task.levels]
        per_fold.append((idx, ms))
    return [_merge([(idx, ms[k]) for idx, ms in per_fold], T) for k in range(len(task.levels))]


def run_pair_by_level(task: _PairTask) -> list[TrialMetrics]:
    """:func:`run_pair` one :func:`run_level` call per level and fold (the slow reference order)."""
    T = task.draws.shape[0]
    n_folds = len(task.folds)
    out = []
    for focal_px, pp_px in task.levels:
        parts = []
        for j, fold in enumerate(task.folds):
            idx = np.arange(j, T, n_folds)
            if idx.size == 0:
                continue
            m = run_level(fold, focal_px, pp_px, task.draws[idx], engine=task.engine)
            parts.append((idx, m))
        out.append(_merge(parts, T))
    return out


def _concat(ms: Sequence[TrialMetrics]) -> TrialMetrics:
    return TrialMetrics(
        np.concatenate([m.rmse_mm for m in ms]),
        np.concatenate([m.reproj_ap_px for m in ms]),
        np.concatenate([m.reproj_lat_px for m in ms]),
        np.concatenate([m.failed for m in ms]),
        tuple(r for m in ms for r in m.reasons),
    )


def _level(focal_px: float, pp_px: float, m: TrialMetrics, criteria: PerturbCriteria) -> PerturbLevel:
    base = summarise_level(focal_px, pp_px, m)
    first = next((r for r in m.reasons if r), None)
    return PerturbLevel(
        **base.model_dump(), passed=level_passes(base, criteria), failure_example=first
    )


def _why(level: PerturbLevel, criteria: PerturbCriteria) -> str:
    parts = []
    if level.failed:
        parts.append(f"{level.failed} of {level.trials} trials failed ({level.failure_example})")
    p95 = level.rmse_mm.p95
    if p95 is not None and p95 > criteria.max_rmse_mm:
        parts.append(f"p95 RMSE {p95:.3f} mm > {criteria.max_rmse_mm:g} mm")
    for v in VIEWS:
        r = getattr(level.reproj_px, v).mean
        if r is not None and r > criteria.max_reproj_px:
            parts.append(f"mean {v} reprojection {r:.2f} px > {criteria.max_reproj_px:g} px")
    if p95 is None:
        parts.append("no trial succeeded")
    return f"level ±{level.focal_px:g} px focal / ±{level.pp_px:g} px principal point: " + "; ".join(parts)


def run_study(
    serial: str,
    pairs: Sequence[StudyPair],
    phantom: Phantom,
    baseline: dict[str, BaselineView],
    *,
    focal_levels: Sequence[float],
    pp_levels: Sequence[float],
    trials: int = 1000,
    seed: int = 0,
    criteria: PerturbCriteria,
    holdout: int = 0,
    engine: str = "opencv",
    map_fn: Callable[[Callable[[Any], Any], list[Any]], list[Any]] | None = None,
    on_pair: Callable[[], None] | None = None,
    notes: Sequence[str] = (),
) -> ToleranceStudy:
    """Run the tolerance study of one serial.

    Parameters
    ----------
    serial : str
    pairs : sequence of StudyPair
        The serial's stored AP/LAT pairs (at least one).
    phantom : Phantom
    baseline : dict
        ``{"AP": BaselineView, "LAT": BaselineView}``.
    focal_levels, pp_levels : sequence of float
        Perturbation scales, pixels; every combination is a level.
    trials : int
        Trials per level and pair.
    seed : int
    criteria : PerturbCriteria
    holdout : int
        Held-out BBs per fold (see the module docstring); 0 scores the fit BBs.
    engine : {"opencv", "batched"}
    map_fn : callable, optional
        ``map_fn(func, items) -> list`` in order (a process pool for ``--jobs``); default
        the built-in ``map``.
    on_pair : callable, optional
        Called after each pair (progress); only with the default ``map_fn``.
    notes : sequence of str
        Remarks of the caller kept with the result (e.g. stored images left out of the pairs).

    Returns
    -------
    ToleranceStudy
    """
    if not pairs:
        raise AnalysisError(
            f"serial {serial} has no stored AP/LAT pair",
            hint=f"calibrate it first: carmcheck calibrate --serial {serial} FILES...",
        )
    if trials < 1:
        raise InputError("--trials must be >= 1")
    if not focal_levels or not pp_levels:
        raise InputError("at least one focal level and one principal-point level are needed")
    levels = [(float(f), float(p)) for p in pp_levels for f in focal_levels]
    children = np.random.SeedSequence(int(seed)).spawn(len(pairs))
    tasks = []
    summaries_in = []
    for p, (pair, child) in enumerate(zip(pairs, children)):
        folds = build_pair_folds(pair, phantom, baseline, holdout=holdout)
        draws = draw_perturbations(np.random.default_rng(child), trials)
        tasks.append(_PairTask(folds, levels, draws, engine))
        summaries_in.append((p, pair, folds))

    if map_fn is None:
        results = []
        for t in tasks:
            results.append(run_pair(t))
            if on_pair is not None:
                on_pair()
    else:
        results = list(map_fn(run_pair, tasks))

    pooled = [
        _level(f, pp, _concat([res[k] for res in results]), criteria)
        for k, (f, pp) in enumerate(levels)
    ]
    per_pair = []
    for (p, pair, folds), res in zip(summaries_in, results):
        per_pair.append(
            PairSummary(
                index=p + 1,
                date=pair.date,
                ap_sha256=pair.ap.sha256,
                lat_sha256=pair.lat.sha256,
                fit_bbs={"AP": folds[0].ap.X_mm.shape[0], "LAT": folds[0].lat.X_mm.shape[0]},
                scored_bbs=folds[0].eval_X_mm.shape[0],
                registered_bbs=(
                    folds[0].reg_X_mm.shape[0] if folds[0].registration == "fit"
                    else folds[0].eval_X_mm.shape[0]
                ),
                folds=len(folds),
                levels=[_level(f, pp, res[k], criteria) for k, (f, pp) in enumerate(levels)],
            )
        )
    verdict = "PASS" if all(lv.passed for lv in pooled) else "FAIL"
    bound = tolerance_bound(pooled)
    return ToleranceStudy(
        serial=serial,
        pairs=len(pairs),
        levels=pooled,
        verdict=verdict,
        bound_focal_px=bound,
        bound_pp_px=max(float(p) for p in pp_levels) if bound is not None else None,
        criteria=criteria,
        reasons=[_why(lv, criteria) for lv in pooled if not lv.passed],
        failed_trials=sum(lv.failed for lv in pooled),
        params=StudyParams(
            trials=trials,
            seed=seed,
            focal_levels=[float(f) for f in focal_levels],
            pp_levels=[float(p) for p in pp_levels],
            holdout=holdout,
            engine=engine,
        ),
        phantom=phantom.name,
        baseline={
            v: {"f_px": baseline[v].f_px, "cx_px": baseline[v].cx_px, "cy_px": baseline[v].cy_px}
            for v in VIEWS
        },
        per_pair=per_pair,
        notes=list(notes),
    )
