"""The per-serial tolerance study on synthetic stored pairs (pure core)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from carmcheck.study import montecarlo as mc
from carmcheck.qa import tolerance
from carmcheck.qa.check import BaselineView, ViewObservation
from carmcheck.errors import AnalysisError, InputError
from carmcheck.study.montecarlo import MeanStd, ReprojStats, Stats
from carmcheck.qa.tolerance import (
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
from carmcheck.match.phantom import Phantom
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
        # the phantom registration comes from the BBs fit in both views, never the targets
        assert f.registration == "fit"
        assert {tuple(p) for p in f.reg_X_mm} == fit
    assert build_pair_folds(PAIRS[0], PH, BASE)[0].registration == "eval"  # the paper's protocol
    s = run_study("E0284", PAIRS, PH, BASE, focal_levels=[500], pp_levels=[200], trials=24,
                  seed=0, holdout=6, criteria=CRIT)
    assert s.params.holdout == 6 and s.per_pair[0].folds == 6 and s.per_pair[0].scored_bbs == 6
    assert s.per_pair[0].registered_bbs == 26
    assert s.levels[0].failed == 0


def _fold_rmse(pairs, holdout, level, trials=64):
    """Per-trial RMSE of every fold of every pair, pooled (trial i on fold i mod n_folds)."""
    out = []
    for p in pairs:
        folds = build_pair_folds(p, PH, BASE, holdout=holdout)
        draws = mc.draw_perturbations(np.random.default_rng(0), trials)
        for j, f in enumerate(folds):
            out.append(mc.run_level(f, *level, draws[j::len(folds)], engine="batched").rmse_mm)
    return np.concatenate(out)


@pytest.mark.parametrize("level", [(0.0, 0.0), (500.0, 200.0)])
def test_held_out_error_is_at_least_the_in_fit_error_with_noisy_detections(level):
    """The point of --holdout: with noisy detections the fit BBs understate a target's error.

    Compared as the RMS over trials (the pooled RMS over targets): with K = 1 a trial's RMSE is
    one target's distance, whose mean is below its RMS whatever the registration.
    """
    noisy = _pairs(noise=0.3)

    def rms(v):
        return float(np.sqrt(np.mean(v * v)))

    in_fit = rms(_fold_rmse(noisy, 0, level))
    for k in (1, 4):
        held = rms(_fold_rmse(noisy, k, level))
        assert held > 1.05 * in_fit, (k, held, in_fit)
    # exact detections and intrinsics: nothing to understate, both are exact
    assert rms(_fold_rmse(_pairs(noise=0.0), 4, (0.0, 0.0), trials=8)) < 1e-6


def test_a_displaced_target_shows_at_its_full_size():
    """One BB sits 0.8 mm from where the model says: held out, it is scored with the registration
    of the other (consistent) BBs, so its error is the whole 0.8 mm; a rigid fit on held-out
    points themselves (the old protocol) would absorb part of it."""
    d = np.array([0.8, 0.0, 0.0])
    moved = Phantom(name=PH.name, bbs=[
        bb.model_copy(update={"xyz_mm": tuple(np.add(bb.xyz_mm, d if bb.id == "B05" else 0.0))})
        for bb in PH.bbs
    ])
    obs = {}
    for v in ("AP", "LAT"):
        R, t = pose(v, tilt_deg=3.0)
        ids, x = observe(moved, BASE[v].K(), R, t)  # exact images of the real (moved) phantom
        obs[v] = ViewObservation(view=v, ids=ids, points_px=[tuple(p) for p in x])
    pair = StudyPair(obs["AP"], obs["LAT"])
    folds = build_pair_folds(pair, PH, BASE, holdout=1)  # the study knows only the model PH
    draws = mc.draw_perturbations(np.random.default_rng(0), 2)
    j = PH.ids.index("B05")
    assert folds[j].eval_X_mm.tolist() == [list(PH.xyz_mm[j])]
    for engine in ("opencv", "batched"):
        m = mc.run_level(folds[j], 0.0, 0.0, draws, engine=engine)
        np.testing.assert_allclose(m.rmse_mm, 0.8, atol=1e-6)
        # the view sees the BB where it really is: reprojection shows nothing
        assert m.reproj_ap_px.max() < 1e-6 and m.reproj_lat_px.max() < 1e-6
    # a fold of 3 holding B05: registered with the other BBs its RMSE is exactly 0.8 / sqrt(3);
    # aligned onto themselves (the old protocol) the three absorb a good part of it (0.36 mm)
    f3 = build_pair_folds(pair, PH, BASE, holdout=3)[j // 3]
    assert any(np.array_equal(row, PH.xyz_mm[j]) for row in f3.eval_X_mm)
    np.testing.assert_allclose(mc.run_level(f3, 0.0, 0.0, draws).rmse_mm, 0.8 / np.sqrt(3), atol=1e-6)
    own = mc.PairData(f3.ap, f3.lat, f3.eval_X_mm, f3.eval_ap_px, f3.eval_lat_px)
    assert np.all(mc.run_level(own, 0.0, 0.0, draws).rmse_mm < 0.9 * 0.8 / np.sqrt(3))


def test_registration_on_fit_points_needs_three_common_fit_points():
    f = build_pair_folds(PAIRS[0], PH, BASE, holdout=4)[0]
    lat_other = mc.ViewData(f.lat.K, f.lat.X_mm + 1.0, f.lat.points_px, f.lat.R0, f.lat.t0)
    with pytest.raises(ValueError, match="needs at least 3 points fit in both views, got 0"):
        mc.PairData(f.ap, lat_other, f.eval_X_mm, f.eval_ap_px, f.eval_lat_px, "fit")
    with pytest.raises(ValueError, match="registration must be 'eval' or 'fit'"):
        mc.PairData(f.ap, f.lat, f.eval_X_mm, f.eval_ap_px, f.eval_lat_px, "eval-points")
    with pytest.raises(ValueError, match="at least 3 evaluation points"):
        mc.PairData(f.ap, f.lat, f.eval_X_mm[:2], f.eval_ap_px[:2], f.eval_lat_px[:2])


@pytest.mark.parametrize("holdout", [0, 4])
def test_all_levels_of_a_fold_in_one_batch_give_the_level_by_level_json(monkeypatch, holdout):
    kw = dict(focal_levels=[100, 300, 500], pp_levels=[20, 200], trials=30, seed=2,
              criteria=CRIT, holdout=holdout, engine="batched")
    fast = run_study("E0284", PAIRS, PH, BASE, **kw).model_dump_json()
    monkeypatch.setattr(tolerance, "run_pair", tolerance.run_pair_by_level)
    slow = run_study("E0284", PAIRS, PH, BASE, **kw).model_dump_json()
    assert fast == slow


def test_bad_holdout_and_empty_input_are_refused():
    with pytest.raises(InputError, match="--holdout must be >= 0"):
        build_pair_folds(PAIRS[0], PH, BASE, holdout=-1)
    assert len(build_pair_folds(PAIRS[0], PH, BASE, holdout=1)) == 32  # leave-one-out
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
