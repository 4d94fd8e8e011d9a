"""The per-serial tolerance study on synthetic stored pairs (pure core)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from carmcheck.check import BaselineView, ViewObservation
from carmcheck.errors import AnalysisError, InputError
from carmcheck.montecarlo import MeanStd, ReprojStats, Stats
from carmcheck.tolerance import (
    PerturbCriteria,
    PerturbLevel,
    StudyPair,
    build_pair_folds,
    default_focal_levels,
    default_pp_levels,
    level_passes,
    run_study,
    tolerance_bound,
)
from synthetic_pairs import observe, pose, random_phantom

PH = random_phantom(32, seed=3)
BASE = {
    "AP": BaselineView(f_px=4800.0, cx_px=512.0, cy_px=512.0),
    "LAT": BaselineView(f_px=4850.0, cx_px=512.0, cy_px=512.0),
}
CRIT = PerturbCriteria(max_rmse_mm=0.5, max_reproj_px=5.0)


def _pairs(n=2, noise=0.05):
    out = []
    for k in range(n):
        obs = {}
        for v in ("AP", "LAT"):
            R, t = pose(v, tilt_deg=3.0 * k, shift_mm=(2.0 * k, -k, k))
            ids, x = observe(PH, BASE[v].K(), R, t, noise_px=noise, seed=10 * k + (v == "LAT"))
            obs[v] = ViewObservation(view=v, ids=ids, points_px=[tuple(p) for p in x],
                                     sha256=f"{v}{k}")
        out.append(StudyPair(obs["AP"], obs["LAT"], dt.date(2026, 1, 1 + k)))
    return out


PAIRS = _pairs()


def test_default_levels_follow_the_issue():
    assert default_focal_levels(500) == [100, 200, 300, 400, 500]
    assert default_focal_levels(250) == [100, 200, 250]
    assert default_focal_levels(50) == [50]
    assert default_pp_levels(200) == [20, 50, 100, 200]
    assert default_pp_levels(100) == [20, 50, 100]
    assert default_pp_levels(70) == [20, 50, 70]
    assert default_pp_levels(300) == [20, 50, 100, 200, 300]


def test_zero_perturbation_of_exact_data_is_exact():
    s = run_study("E0284", _pairs(noise=0.0), PH, BASE, focal_levels=[0.0], pp_levels=[0.0],
                  trials=3, criteria=CRIT)
    lv = s.levels[0]
    assert lv.rmse_mm.max < 1e-6
    assert lv.reproj_px.AP.mean < 1e-6 and lv.reproj_px.LAT.mean < 1e-6


def test_healthy_unit_passes_with_bound_at_the_largest_level():
    s = run_study("E0284", PAIRS, PH, BASE, focal_levels=[100, 500], pp_levels=[20, 200],
                  trials=40, seed=1, criteria=CRIT)
    assert s.kind == "perturb" and s.pairs == 2
    assert [(lv.focal_px, lv.pp_px) for lv in s.levels] == [
        (100, 20), (500, 20), (100, 200), (500, 200)]
    assert all(lv.trials == 80 and lv.failed == 0 and lv.passed for lv in s.levels)
    assert s.verdict == "PASS" and s.bound_focal_px == 500 and s.bound_pp_px == 200
    assert s.reasons == []
    # RMSE grows with the focal perturbation, and stays sub-millimetre (the paper's claim)
    assert s.levels[0].rmse_mm.mean < s.levels[1].rmse_mm.mean < 0.5
    assert [p.levels[0].trials for p in s.per_pair] == [40, 40]
    assert s.per_pair[0].date == dt.date(2026, 1, 1)


def test_strict_criterion_fails_and_gives_a_lower_bound():
    tight = PerturbCriteria(max_rmse_mm=0.06, max_reproj_px=5.0)
    s = run_study("E0284", PAIRS, PH, BASE, focal_levels=[100, 300, 500], pp_levels=[20],
                  trials=40, seed=1, criteria=tight)
    passed = [lv.passed for lv in s.levels]
    assert passed[0] and not passed[-1]
    assert s.verdict == "FAIL"
    assert s.bound_focal_px == 100 if not passed[1] else 300
    assert any(r.startswith("level ±500 px focal / ±20 px principal point: p95 RMSE")
               for r in s.reasons)


def test_same_seed_gives_identical_json_and_another_seed_does_not():
    kw = dict(focal_levels=[300], pp_levels=[50], trials=20, criteria=CRIT)
    a = run_study("E0284", PAIRS, PH, BASE, seed=7, **kw).model_dump_json()
    b = run_study("E0284", PAIRS, PH, BASE, seed=7, **kw).model_dump_json()
    c = run_study("E0284", PAIRS, PH, BASE, seed=8, **kw).model_dump_json()
    assert a == b and a != c


def test_levels_do_not_depend_on_which_other_levels_ran():
    one = run_study("E0284", PAIRS, PH, BASE, focal_levels=[300], pp_levels=[50], trials=20,
                    criteria=CRIT)
    many = run_study("E0284", PAIRS, PH, BASE, focal_levels=[100, 300], pp_levels=[20, 50],
                     trials=20, criteria=CRIT)
    assert one.levels[0] == [lv for lv in many.levels if (lv.focal_px, lv.pp_px) == (300, 50)][0]


def test_a_map_function_gives_the_same_result():
    kw = dict(focal_levels=[200], pp_levels=[20], trials=15, seed=3, criteria=CRIT)
    seq = run_study("E0284", PAIRS, PH, BASE, **kw)
    mapped = run_study("E0284", PAIRS, PH, BASE, map_fn=lambda f, xs: [f(x) for x in reversed(xs)][::-1], **kw)
    assert seq == mapped


def _level(failed=0, p95=0.1, ap=1.0, lat=1.0, focal=100.0, pp=20.0):
    return PerturbLevel(
        focal_px=focal, pp_px=pp, trials=100, failed=failed,
        rmse_mm=Stats(mean=p95 / 2, std=0.01, p95=p95, max=p95 * 1.2),
        reproj_px=ReprojStats(AP=MeanStd(mean=ap, std=0.1), LAT=MeanStd(mean=lat, std=0.1)),
        passed=True,
    )


def test_level_pass_rule():
    assert level_passes(_level(), CRIT)
    assert not level_passes(_level(failed=1), CRIT)  # a failed trial never passes silently
    assert not level_passes(_level(p95=0.51), CRIT)
    assert level_passes(_level(p95=0.5), CRIT)
    assert not level_passes(_level(lat=5.01), CRIT)
    empty = _level().model_copy(update={"rmse_mm": Stats(mean=None, std=None, p95=None, max=None)})
    assert not level_passes(empty, CRIT)


def test_bound_needs_every_level_at_or_below_it():
    def lv(f, pp, ok):
        return _level(focal=f, pp=pp).model_copy(update={"passed": ok})

    levels = [lv(100, 20, True), lv(200, 20, True), lv(300, 20, True),
              lv(100, 200, True), lv(200, 200, True), lv(300, 200, False)]
    assert tolerance_bound(levels) == 200
    levels[1] = lv(200, 20, False)  # a smaller pp level failing also limits the bound
    assert tolerance_bound(levels) == 100
    assert tolerance_bound([lv(100, 20, False), lv(200, 20, True)]) is None


def test_holdout_scores_only_held_out_bbs_and_rotates():
    folds = build_pair_folds(PAIRS[0], PH, BASE, holdout=6)
    assert len(folds) == 6  # ceil(32 / 6), last fold wraps around
    held = [tuple(map(tuple, f.eval_X_mm)) for f in folds]
    covered = {p for h in held for p in h}
    assert len(covered) == 32
    for f in folds:
        assert f.ap.X_mm.shape[0] == 26 and f.eval_X_mm.shape[0] == 6
        fit = {tuple(p) for p in f.ap.X_mm}
        assert not fit & {tuple(p) for p in f.eval_X_mm}
    s = run_study("E0284", PAIRS, PH, BASE, focal_levels=[500], pp_levels=[200], trials=24,
                  seed=0, holdout=6, criteria=CRIT)
    assert s.params.holdout == 6 and s.per_pair[0].folds == 6 and s.per_pair[0].scored_bbs == 6
    assert s.levels[0].failed == 0


def test_bad_holdout_and_empty_input_are_refused():
    with pytest.raises(InputError, match="--holdout 2 is too small"):
        build_pair_folds(PAIRS[0], PH, BASE, holdout=2)
    with pytest.raises(InputError, match="leaves 4 BBs for the AP PnP"):
        build_pair_folds(PAIRS[0], PH, BASE, holdout=28)
    with pytest.raises(AnalysisError, match="has no stored AP/LAT pair"):
        run_study("E0284", [], PH, BASE, focal_levels=[100], pp_levels=[20], trials=2,
                  criteria=CRIT)


def test_failed_trials_are_counted_and_fail_their_level():
    # a +-4000 px focal error leaves PnP residuals far over the limit in many trials
    s = run_study("E0284", PAIRS[:1], PH, BASE, focal_levels=[100, 4000], pp_levels=[20],
                  trials=30, seed=0, criteria=CRIT)
    ok, bad = s.levels
    assert ok.failed == 0 and ok.passed
    assert 0 < bad.failed <= 30 and not bad.passed
    assert bad.failure_example and "PnP" in bad.failure_example
    assert s.failed_trials == bad.failed
    assert s.verdict == "FAIL" and s.bound_focal_px == 100
    assert any(f"{bad.failed} of 30 trials failed" in r for r in s.reasons)
