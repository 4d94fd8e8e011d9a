"""The tolerance-study engine shared by ``carmcheck simulate`` and ``carmcheck perturb``.

One trial of a level ``(focal_px = Df, pp_px = Dc)``, following the seed paper:

1. perturb each view's intrinsics independently, ``f' = f + u0 Df``, ``cx' = cx + u1 Dc``,
   ``cy' = cy + u2 Dc`` with ``u ~ U(-1, 1)`` (the draws, :func:`draw_perturbations`);
2. re-estimate each view's pose by PnP (:func:`carmcheck.geometry.pnp.solve_pnp`, started from the view's
   baseline pose ``R0, t0``) from that view's fit points and observations, with the perturbed K;
3. triangulate the evaluation points (DLT) from their AP and LAT observations with the perturbed
   intrinsics and the re-estimated poses;
4. score: RMSE (mm) of the triangulated points after a rigid Procrustes fit (Kabsch, no scaling)
   onto the true evaluation points; reprojection error (px) per view = mean distance between the
   evaluation observations and the triangulated points reprojected with that view's perturbed K
   and re-estimated pose ("observed vs back-projected from the reconstruction").

Registration (``PairData.registration``)
----------------------------------------
``"eval"`` (the default, the paper's protocol): the rigid fit of step 4 is estimated on the
evaluation points themselves. ``"fit"`` (held-out targets, what a navigation system does): the
registration points are the BBs that are fit points in *both* views (matched by their phantom
coordinates, in AP order); they are triangulated beside the evaluation points, the rigid fit is
estimated from them alone onto their true positions and applied to the triangulated evaluation
points, and RMSE and reprojection are scored on the evaluation points only. Their observations
are the views' fit observations (with the same per-trial noise: the same detections). A trial
fails when any triangulated point (evaluation or registration) is non-finite or behind a source.

A trial whose PnP (either view) or triangulation fails is marked failed with its reason, left out
of the statistics and counted in the level's ``failed``; it is never averaged in.

Random numbers (seeding scheme)
-------------------------------
:func:`study_rngs` splits ``np.random.SeedSequence(seed)`` into three independent child streams:
``points`` (the simulated scene), ``perturbations`` and ``noise``. The perturbation draws
``(trials, 2, 3)`` and the noise draws are made once per study and shared by every level: common
random numbers, so a level's result depends only on ``(seed, trials, level)`` and never on which
other levels were asked for, and differences between levels are not blurred by sampling noise.
The first ``k`` trials of a study with ``trials >= k`` are the same trials.

Engines
-------
``engine="opencv"`` is the reference loop here. ``engine="batched"`` dispatches to
:func:`carmcheck.study.batched.run_level_batched` (compiled loops over all trials at once), which
returns the same :class:`TrialMetrics` within 1e-4 from the same draws. The inputs and the
per-trial outcome both engines share (:class:`ViewData`, :class:`PairData`,
:class:`ObservationNoise`, :class:`TrialMetrics`) live in :mod:`carmcheck.study.trials` and are
re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.geometry.projection import kabsch, procrustes_align, project, rmse_mm, triangulate
from carmcheck.geometry.pnp import DEFAULT_MAX_ERR_PX, DEFAULT_MAX_RMS_PX, solve_pnp
from carmcheck.study.batched import run_level_batched, run_levels_batched
from carmcheck.study.trials import (
    ObservationNoise,
    PairData,
    Registration,
    TrialMetrics,
    ViewData,
    perturbed_intrinsics,
)

__all__ = [
    "ViewData",
    "PairData",
    "ObservationNoise",
    "TrialMetrics",
    "StudyRngs",
    "study_rngs",
    "draw_perturbations",
    "draw_noise",
    "perturbed_intrinsics",
    "run_level",
    "run_levels",
    "score_trial",
    "Stats",
    "MeanStd",
    "ReprojStats",
    "LevelResult",
    "summarise_level",
    "Engine",
    "Registration",
]

Engine = Literal["opencv", "batched"]
VIEWS = ("AP", "LAT")
#: trials per call of the batched engine in :func:`run_levels` (whole levels)
_LEVEL_GROUP_TRIALS = 16_384


# --------------------------------------------------------------------------------------------
# random numbers


@dataclass(frozen=True)
class StudyRngs:
    """Independent random streams of one study (see the module docstring)."""

    points: np.random.Generator
    perturbations: np.random.Generator
    noise: np.random.Generator


def study_rngs(seed: int) -> StudyRngs:
    """The three child generators of ``np.random.SeedSequence(seed)``: points, perturbations, noise.

    Parameters
    ----------
    seed : int
        Non-negative study seed.
    """
    if seed < 0:
        raise ValueError("seed must be >= 0")
    children = np.random.SeedSequence(int(seed)).spawn(3)
    return StudyRngs(*(np.random.default_rng(c) for c in children))


def draw_perturbations(rng: np.random.Generator, trials: int) -> np.ndarray:
    """Unit perturbation draws ``U(-1, 1)``, shared by every level of a study.

    Parameters
    ----------
    rng : numpy Generator
    trials : int

    Returns
    -------
    draws : (trials, 2, 3) ndarray
        ``draws[i, v] = (u_f, u_cx, u_cy)`` of trial ``i``, view ``v`` (0 AP, 1 LAT).
    """
    if trials < 1:
        raise ValueError("trials must be >= 1")
    return rng.uniform(-1.0, 1.0, size=(int(trials), 2, 3))


def draw_noise(
    rng: np.random.Generator, trials: int, pair: PairData, sigma_px: float
) -> ObservationNoise | None:
    """Gaussian observation noise for every trial, or None when ``sigma_px == 0``.

    Draw order (fixed, so another engine can reproduce it): AP fit ``(T, N_ap, 2)``, LAT fit
    ``(T, N_lat, 2)``, then for each view whose evaluation points are not its fit points
    (:meth:`PairData.eval_is_fit`) AP eval ``(T, M, 2)``, LAT eval ``(T, M, 2)``; all standard
    normal, times ``sigma_px``.
    """
    if sigma_px < 0 or not np.isfinite(sigma_px):
        raise ValueError("sigma_px must be finite and >= 0")
    if sigma_px == 0:
        return None
    T, M = int(trials), pair.eval_X_mm.shape[0]
    fit_ap = rng.standard_normal((T, pair.ap.X_mm.shape[0], 2)) * sigma_px
    fit_lat = rng.standard_normal((T, pair.lat.X_mm.shape[0], 2)) * sigma_px
    ev_ap = fit_ap if pair.eval_is_fit("AP") else rng.standard_normal((T, M, 2)) * sigma_px
    ev_lat = fit_lat if pair.eval_is_fit("LAT") else rng.standard_normal((T, M, 2)) * sigma_px
    return ObservationNoise(fit_ap, fit_lat, ev_ap, ev_lat)


# --------------------------------------------------------------------------------------------
# one level


def score_trial(
    pair: PairData,
    K_ap: np.ndarray,
    R_ap: np.ndarray,
    t_ap: np.ndarray,
    K_lat: np.ndarray,
    R_lat: np.ndarray,
    t_lat: np.ndarray,
    eval_ap_px: np.ndarray,
    eval_lat_px: np.ndarray,
    reg_ap_px: np.ndarray | None = None,
    reg_lat_px: np.ndarray | None = None,
) -> tuple[float, float, float, str | None]:
    """Triangulate, align and score one trial from its intrinsics and re-estimated poses.

    Parameters
    ----------
    reg_ap_px, reg_lat_px : (R, 2) ndarray, optional
        Observations of the registration points (``pair.reg_X_mm``), needed when
        ``pair.registration == "fit"``: the trial's fit observations at ``pair.reg_index``.

    Returns
    -------
    rmse_mm, reproj_ap_px, reproj_lat_px : float
        NaN when the reconstruction failed.
    reason : str or None
        Why it failed.
    """
    if pair.registration == "fit":
        return _score_trial_fit_registration(
            pair, K_ap, R_ap, t_ap, K_lat, R_lat, t_lat, eval_ap_px, eval_lat_px, reg_ap_px, reg_lat_px
        )
    X_hat = triangulate([K_ap, K_lat], [R_ap, R_lat], [t_ap, t_lat], [eval_ap_px, eval_lat_px])
    if not np.all(np.isfinite(X_hat)):
        return np.nan, np.nan, np.nan, "triangulation gave non-finite points"
    p_ap = project(K_ap, R_ap, t_ap, X_hat)
    p_lat = project(K_lat, R_lat, t_lat, X_hat)
    if not (np.all(np.isfinite(p_ap)) and np.all(np.isfinite(p_lat))):
        return np.nan, np.nan, np.nan, "triangulated points lie behind a source"
    rmse = rmse_mm(procrustes_align(X_hat, pair.eval_X_mm), pair.eval_X_mm)
    e_ap = float(np.mean(np.linalg.norm(p_ap - eval_ap_px, axis=1)))
    e_lat = float(np.mean(np.linalg.norm(p_lat - eval_lat_px, axis=1)))
    return rmse, e_ap, e_lat, None


def _score_trial_fit_registration(
    pair, K_ap, R_ap, t_ap, K_lat, R_lat, t_lat, eval_ap_px, eval_lat_px, reg_ap_px, reg_lat_px
):
    """:func:`score_trial` with the registration estimated on the fit points (held-out targets)."""
    if reg_ap_px is None or reg_lat_px is None:
        raise ValueError("registration on the fit points needs reg_ap_px and reg_lat_px")
    M = pair.eval_X_mm.shape[0]
    obs_ap = np.vstack([eval_ap_px, reg_ap_px])
    obs_lat = np.vstack([eval_lat_px, reg_lat_px])
    X_all = triangulate([K_ap, K_lat], [R_ap, R_lat], [t_ap, t_lat], [obs_ap, obs_lat])
    if not np.all(np.isfinite(X_all)):
        return np.nan, np.nan, np.nan, "triangulation gave non-finite points"
    p_ap = project(K_ap, R_ap, t_ap, X_all)
    p_lat = project(K_lat, R_lat, t_lat, X_all)
    if not (np.all(np.isfinite(p_ap)) and np.all(np.isfinite(p_lat))):
        return np.nan, np.nan, np.nan, "triangulated points lie behind a source"
    # the phantom registration comes from the fit BBs only; the targets just follow it
    R, t = kabsch(X_all[M:], pair.reg_X_mm)
    rmse = rmse_mm(X_all[:M] @ R.T + t, pair.eval_X_mm)
    e_ap = float(np.mean(np.linalg.norm(p_ap[:M] - eval_ap_px, axis=1)))
    e_lat = float(np.mean(np.linalg.norm(p_lat[:M] - eval_lat_px, axis=1)))
    return rmse, e_ap, e_lat, None


def _check_level_args(focal_px: float, pp_px: float, draws: np.ndarray) -> np.ndarray:
    draws = np.asarray(draws, dtype=float)
    if draws.ndim != 3 or draws.shape[1:] != (2, 3) or draws.shape[0] < 1:
        raise ValueError(f"draws must have shape (trials, 2, 3), got {draws.shape}")
    for name, v in (("focal_px", focal_px), ("pp_px", pp_px)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    return draws


def _run_level_opencv(
    pair: PairData,
    focal_px: float,
    pp_px: float,
    draws: np.ndarray,
    noise: ObservationNoise | None,
    max_rms_px: float,
    max_err_px: float,
) -> TrialMetrics:
    T = draws.shape[0]
    rmse = np.full(T, np.nan)
    e_ap = np.full(T, np.nan)
    e_lat = np.full(T, np.nan)
    failed = np.zeros(T, dtype=bool)
    reasons: list[str | None] = [None] * T
    views = (pair.ap, pair.lat)
    for i in range(T):
        Ks, poses, fit_obs, why = [], [], [], None
        for v, (name, view) in enumerate(zip(VIEWS, views)):
            K = perturbed_intrinsics(view.K, draws[i, v], focal_px, pp_px)
            obs = view.points_px
            if noise is not None:
                obs = obs + (noise.fit_ap_px if v == 0 else noise.fit_lat_px)[i]
            fit_obs.append(obs)
            res = solve_pnp(
                K, view.X_mm, obs, R0=view.R0, t0=view.t0, max_rms_px=max_rms_px, max_err_px=max_err_px
            )
            if not res.ok:
                why = f"{name} PnP: {res.reason}"
                break
            Ks.append(K)
            poses.append((res.R, res.t))
        if why is None:
            ev_ap, ev_lat = pair.eval_ap_px, pair.eval_lat_px
            if noise is not None:
                ev_ap = ev_ap + noise.eval_ap_px[i]
                ev_lat = ev_lat + noise.eval_lat_px[i]
            reg = {}
            if pair.registration == "fit":
                ia, ib = pair.reg_index
                reg = {"reg_ap_px": fit_obs[0][ia], "reg_lat_px": fit_obs[1][ib]}
            r, a, b, why = score_trial(
                pair, Ks[0], *poses[0], Ks[1], *poses[1], ev_ap, ev_lat, **reg
            )
            if why is None:
                rmse[i], e_ap[i], e_lat[i] = r, a, b
        if why is not None:
            failed[i] = True
            reasons[i] = why
    return TrialMetrics(rmse, e_ap, e_lat, failed, tuple(reasons))


def run_level(
    pair: PairData,
    focal_px: float,
    pp_px: float,
    draws: np.ndarray,
    *,
    noise: ObservationNoise | None = None,
    engine: Engine = "opencv",
    max_rms_px: float = DEFAULT_MAX_RMS_PX,
    max_err_px: float = DEFAULT_MAX_ERR_PX,
) -> TrialMetrics:
    """Run every trial of one perturbation level.

    Parameters
    ----------
    pair : PairData
    focal_px : float
        Focal-length perturbation scale ``Df``, pixels (>= 0).
    pp_px : float
        Principal-point perturbation scale ``Dc``, pixels (>= 0).
    draws : (T, 2, 3) ndarray
        Unit draws from :func:`draw_perturbations`.
    noise : ObservationNoise, optional
        Per-trial observation offsets from :func:`draw_noise`.
    engine : {"opencv", "batched"}
        ``"opencv"``: the reference loop (one :func:`solve_pnp` per view and trial);
        ``"batched"``: :mod:`carmcheck.study.batched`, all trials at once.
    max_rms_px, max_err_px : float
        PnP residual limits above which a trial is a failure (opencv engine).

    Returns
    -------
    TrialMetrics
    """
    draws = _check_level_args(focal_px, pp_px, draws)
    if engine == "opencv":
        return _run_level_opencv(pair, float(focal_px), float(pp_px), draws, noise, max_rms_px, max_err_px)
    if engine == "batched":
        return run_level_batched(
            pair, float(focal_px), float(pp_px), draws, noise=noise, max_rms_px=max_rms_px, max_err_px=max_err_px
        )
    raise ValueError(f"unknown engine {engine!r}")


def run_levels(
    pair: PairData,
    levels: Sequence[tuple[float, float]],
    draws: np.ndarray,
    *,
    noise: ObservationNoise | None = None,
    engine: Engine = "opencv",
    on_level: Callable[[], None] | None = None,
    map_fn: Callable[[Callable[[Any], Any], list[Any]], list[Any]] | None = None,
) -> list[LevelResult]:
    """:func:`run_level` and :func:`summarise_level` for each ``(focal_px, pp_px)`` in order.

    ``on_level`` is called after each level (progress reporting). ``map_fn(func, items) -> list``
    (in order), e.g. :func:`carmcheck.parallel.parallel_map` for ``--jobs``, runs the levels
    instead of the plain loop (``on_level`` is then not called: the map reports progress); the
    results are the same either way.
    """
    if map_fn is not None:  # issue 7: levels in parallel processes
        tasks = [(pair, float(f), float(c), draws, noise, engine) for f, c in levels]
        return list(map_fn(_level_task, tasks))
    if engine == "batched":
        # groups of levels in one call (enough trials to keep every thread busy between the
        # progress calls; each level's result is the same as alone)
        levels = [(float(f), float(c)) for f, c in levels]
        for f, c in levels:
            draws = _check_level_args(f, c, draws)
        group = max(1, -(-_LEVEL_GROUP_TRIALS // draws.shape[0]))
        out = []
        for k in range(0, len(levels), group):
            part = levels[k:k + group]
            for (f, c), m in zip(part, run_levels_batched(pair, part, draws, noise=noise)):
                out.append(summarise_level(f, c, m))
                if on_level is not None:
                    on_level()
        return out
    out = []
    for focal_px, pp_px in levels:
        metrics = run_level(pair, focal_px, pp_px, draws, noise=noise, engine=engine)
        out.append(summarise_level(focal_px, pp_px, metrics))
        if on_level is not None:
            on_level()
    return out


def _level_task(task: tuple) -> LevelResult:
    """One level of :func:`run_levels` for a process pool (module level, so workers import it)."""
    pair, focal_px, pp_px, draws, noise, engine = task
    metrics = run_level(pair, focal_px, pp_px, draws, noise=noise, engine=engine)
    return summarise_level(focal_px, pp_px, metrics)


# --------------------------------------------------------------------------------------------
# result models (the JSON contract of docs/cli.md)


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Stats(_Model):
    """Summary of one metric over the successful trials; None when no trial succeeded.

    ``std`` is the population standard deviation (``ddof=0``); ``p95`` is numpy's linear
    interpolation percentile.
    """

    mean: float | None
    std: float | None
    p95: float | None
    max: float | None

    @classmethod
    def of(cls, values: np.ndarray) -> Stats:
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return cls(mean=None, std=None, p95=None, max=None)
        return cls(
            mean=float(np.mean(v)),
            std=float(np.std(v)),
            p95=float(np.percentile(v, 95)),
            max=float(np.max(v)),
        )


class MeanStd(_Model):
    """Mean and population standard deviation over the successful trials (None if none)."""

    mean: float | None
    std: float | None

    @classmethod
    def of(cls, values: np.ndarray) -> MeanStd:
        s = Stats.of(values)
        return cls(mean=s.mean, std=s.std)


class ReprojStats(_Model):
    """Mean reprojection error per view, pixels."""

    AP: MeanStd
    LAT: MeanStd


class LevelResult(_Model):
    """One perturbation level: the ``levels`` items of ``simulate`` and ``perturb`` JSON."""

    focal_px: float = Field(description="focal-length perturbation scale: f' = f + U(-1,1) * focal_px")
    pp_px: float = Field(description="principal-point perturbation scale, per coordinate")
    trials: int = Field(description="trials run, including failed ones")
    failed: int = Field(description="trials whose PnP or triangulation failed (not in the statistics)")
    rmse_mm: Stats
    reproj_px: ReprojStats


def summarise_level(focal_px: float, pp_px: float, metrics: TrialMetrics) -> LevelResult:
    """The :class:`LevelResult` of one level's :class:`TrialMetrics` (failed trials excluded)."""
    ok = ~np.asarray(metrics.failed, dtype=bool)
    return LevelResult(
        focal_px=float(focal_px),
        pp_px=float(pp_px),
        trials=metrics.trials,
        failed=metrics.n_failed,
        rmse_mm=Stats.of(metrics.rmse_mm[ok]),
        reproj_px=ReprojStats(
            AP=MeanStd.of(metrics.reproj_ap_px[ok]), LAT=MeanStd.of(metrics.reproj_lat_px[ok])
        ),
    )
