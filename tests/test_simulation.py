"""The paper's simulated scene and the study built on it."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from carmcheck.geometry.projection import camera_centre_mm, project
from carmcheck.study.simulation import (
    SimulationParams,
    TooFewPointsError,
    build_scene,
    filter_points,
    levels_of,
    run_simulation,
)

SMALL = dict(trials=6, focal_levels_px=(100.0, 400.0, 700.0), pp_levels_px=(20.0, 200.0))


def filter_loop(params, ap_px, lat_px):
    """Slow reference of the two filters, one point at a time."""
    W, H = params.width_px, params.height_px
    keep = []
    for a, b in zip(ap_px, lat_px):
        ok = True
        for x, y in (a, b):
            if not (np.isfinite(x) and np.isfinite(y)):
                ok = False
                break
            # distance from the position to the image's outer border on each side
            if min(x - (-0.5), (W - 0.5) - x, y - (-0.5), (H - 0.5) - y) < params.edge_margin_px:
                ok = False
        if ok and np.hypot(a[0] - b[0], a[1] - b[1]) < params.min_disparity_px:
            ok = False
        keep.append(ok)
    return np.array(keep)


def test_scene_geometry_follows_the_conventions(default_scene):
    s = default_scene
    np.testing.assert_array_equal(s.K_ap, [[4500, 0, 511.5], [0, 4500, 511.5], [0, 0, 1]])
    np.testing.assert_array_equal(s.K_lat, [[4550, 0, 511.5], [0, 4550, 511.5], [0, 0, 1]])
    np.testing.assert_array_equal(s.R_ap, np.eye(3))
    np.testing.assert_array_equal(s.R_lat, [[0, 0, -1], [0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(s.t_ap, [0, 0, 400])
    np.testing.assert_array_equal(s.t_lat, [0, 0, 400])
    np.testing.assert_allclose(camera_centre_mm(s.R_ap, s.t_ap), [0, 0, -400])
    np.testing.assert_allclose(camera_centre_mm(s.R_lat, s.t_lat), [-400, 0, 0])
    assert s.samples_mm.shape == (500, 3)
    assert np.all(np.abs(s.samples_mm) <= 75.0)
    np.testing.assert_allclose(s.ap_px, project(s.K_ap, s.R_ap, s.t_ap, s.X_mm))


def test_filters_match_the_loop_reference(default_scene):
    s, p = default_scene, default_scene.params
    ap_all = project(s.K_ap, s.R_ap, s.t_ap, s.samples_mm)
    lat_all = project(s.K_lat, s.R_lat, s.t_lat, s.samples_mm)
    np.testing.assert_array_equal(filter_points(p, ap_all, lat_all), filter_loop(p, ap_all, lat_all))
    np.testing.assert_array_equal(s.kept, filter_loop(p, ap_all, lat_all))
    # each filter removes points on its own in this scene, so both are exercised
    no_disp = p.model_copy(update={"min_disparity_px": 0.0})
    no_edge = p.model_copy(update={"edge_margin_px": 0.0})
    assert filter_points(no_disp, ap_all, lat_all).sum() > s.n_kept
    assert filter_points(no_edge, ap_all, lat_all).sum() > s.n_kept


def test_points_kept_match_the_paper_at_400_mm(default_scene):
    # the paper keeps 74 of 500; carmcheck's seed 0 keeps 82 and the mean over seeds is ~78
    assert default_scene.n_kept == 82
    counts = [build_scene(SimulationParams(seed=s)).n_kept for s in range(20)]
    assert 70 <= np.mean(counts) <= 86
    # a longer source distance shrinks the magnification, so more of the cube fits the images
    assert build_scene(SimulationParams(source_iso_mm=500)).n_kept > 120


def test_params_validation():
    with pytest.raises(ValidationError):
        SimulationParams(f_ap_px=0)
    with pytest.raises(ValidationError):
        SimulationParams(trials=0)
    with pytest.raises(ValidationError, match="below the smaller focal length"):
        SimulationParams(focal_levels_px=(4500.0,))
    with pytest.raises(ValidationError, match="outside the cube"):
        SimulationParams(source_iso_mm=75.0)
    with pytest.raises(ValidationError):
        SimulationParams(pp_levels_px=(-1.0,))
    with pytest.raises(ValidationError):
        SimulationParams(unknown=1)  # type: ignore[call-arg]


def test_levels_order():
    p = SimulationParams(focal_levels_px=(1.0, 2.0), pp_levels_px=(10.0, 20.0))
    assert levels_of(p) == [(1.0, 10.0), (2.0, 10.0), (1.0, 20.0), (2.0, 20.0)]


def test_too_few_points_raises():
    with pytest.raises(TooFewPointsError, match="keeps 0 of 500 points, at least 6 are needed"):
        run_simulation(SimulationParams(edge_margin_px=600, trials=1))


def test_zero_perturbation_gives_zero_error():
    r = run_simulation(SimulationParams(trials=3, focal_levels_px=(0.0,), pp_levels_px=(0.0,)))
    lv = r.levels[0]
    assert lv.failed == 0
    assert lv.rmse_mm.max < 1e-6
    assert lv.reproj_px.AP.mean < 1e-6 and lv.reproj_px.LAT.mean < 1e-6


@pytest.fixture(scope="module")
def small_result():
    return run_simulation(SimulationParams(**SMALL))


def test_rmse_grows_with_focal_perturbation(small_result):
    for pp in (20.0, 200.0):
        means = [lv.rmse_mm.mean for lv in small_result.levels if lv.pp_px == pp]
        assert np.all(np.diff(means) > 0), means
        reproj = [lv.reproj_px.AP.mean for lv in small_result.levels if lv.pp_px == pp]
        assert np.all(np.diff(reproj) > 0), reproj
    assert all(lv.failed == 0 for lv in small_result.levels)


def test_paper_claims_hold_on_a_small_run(small_result):
    by = {(lv.focal_px, lv.pp_px): lv for lv in small_result.levels}
    assert by[(700.0, 20.0)].rmse_mm.mean < 0.5  # Figure 2: below 0.5 mm at +-700 px
    assert by[(700.0, 200.0)].reproj_px.LAT.mean < 5.0  # Figure 3: below 5 px


def test_same_seed_same_json_and_level_independence(small_result):
    again = run_simulation(SimulationParams(**SMALL))
    assert again.model_dump_json() == small_result.model_dump_json()
    other = run_simulation(SimulationParams(**{**SMALL, "seed": 1}))
    assert other.model_dump_json() != small_result.model_dump_json()
    # one level asked for alone gives the same numbers as within the full list
    alone = run_simulation(SimulationParams(**{**SMALL, "focal_levels_px": (400.0,), "pp_levels_px": (200.0,)}))
    within = [lv for lv in small_result.levels if (lv.focal_px, lv.pp_px) == (400.0, 200.0)]
    assert alone.levels[0] == within[0]


def test_noise_option_adds_error():
    exact = run_simulation(SimulationParams(trials=4, focal_levels_px=(0.0,), pp_levels_px=(0.0,)))
    noisy = run_simulation(
        SimulationParams(trials=4, focal_levels_px=(0.0,), pp_levels_px=(0.0,), noise_px=0.5)
    )
    assert exact.levels[0].rmse_mm.mean < 1e-6
    assert 0.01 < noisy.levels[0].rmse_mm.mean < 0.5
    assert noisy.levels[0].reproj_px.AP.mean > 0.05


def test_result_json_contract(small_result):
    doc = small_result.model_dump(mode="json")
    assert list(doc) == ["kind", "points", "params", "levels"]
    assert doc["kind"] == "simulation" and doc["points"] == 82
    assert len(doc["levels"]) == 6
    assert doc["params"]["source_iso_mm"] == 400.0 and doc["params"]["trials"] == 6
