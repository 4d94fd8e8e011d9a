"""The batched Monte Carlo engine against the per-trial OpenCV reference and plain numpy.

Each batched building block is checked against a slow, obvious implementation (geometry.py,
OpenCV, finite differences); the whole engine against ``run_level(engine="opencv")`` on the same
draws: the simulation scene (exact observations) and a real-like pair with noisy observations and
held-out evaluation points (the minimum is not exact). Plus ``--jobs`` and the thread count.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carmcheck.study import batched as B
from carmcheck.geometry import projection as g
from carmcheck.study import montecarlo as mc

# the equality requirement: same draws, same RMSE / reprojection within these
TOL_MM = 1e-4
TOL_PX = 1e-4


def random_rotation(rng: np.random.Generator, max_deg: float = 180.0) -> np.ndarray:
    w = rng.normal(size=3)
    w *= np.deg2rad(rng.uniform(0, max_deg)) / np.linalg.norm(w)
    return g.rodrigues(w)


def real_like_pair(
    seed: int = 3, n: int = 32, noise_px: float = 0.2, holdout: int = 0, registration: str = "eval"
) -> mc.PairData:
    """A pair like the paper's real data: f 4800/4850 px, n BBs, tilted views, noisy detections.

    The baseline pose of each view is the reference PnP with the baseline K (as ``perturb`` has
    it). ``holdout`` BBs are scored but left out of the fit; ``registration`` says where the
    rigid fit onto the phantom is estimated (``PairData.registration``).
    """
    from carmcheck.geometry.pnp import solve_pnp

    rng = np.random.default_rng(seed)
    X = rng.uniform(-45, 45, size=(n, 3))
    fit = np.arange(n) >= holdout
    views, ev = [], []
    for f, base in ((4800.0, np.eye(3)), (4850.0, g.rotation_y(-np.pi / 2))):
        K = g.intrinsics(f, 511.5 + rng.normal(0, 6), 511.5 + rng.normal(0, 6))
        R = random_rotation(rng, 5.0) @ base
        t = np.array([rng.normal(0, 5), rng.normal(0, 5), rng.uniform(550, 650)])
        x = g.project(K, R, t, X) + rng.normal(0, noise_px, size=(n, 2))
        res = solve_pnp(K, X[fit], x[fit], R0=R, t0=t)
        assert res.ok
        views.append(mc.ViewData(K, X[fit], x[fit], res.R, res.t))
        ev.append(x)
    if holdout:
        return mc.PairData(views[0], views[1], X[~fit], ev[0][~fit], ev[1][~fit], registration)
    return mc.PairData.same_points(*views)


@pytest.fixture(scope="module")
def sim_pair(default_scene):
    return default_scene.pair()


def assert_same_metrics(ref: mc.TrialMetrics, bat: mc.TrialMetrics) -> None:
    assert np.array_equal(ref.failed, bat.failed)
    assert ref.reasons == bat.reasons
    ok = ~ref.failed
    assert np.max(np.abs(ref.rmse_mm[ok] - bat.rmse_mm[ok]), initial=0.0) < TOL_MM
    assert np.max(np.abs(ref.reproj_ap_px[ok] - bat.reproj_ap_px[ok]), initial=0.0) < TOL_PX
    assert np.max(np.abs(ref.reproj_lat_px[ok] - bat.reproj_lat_px[ok]), initial=0.0) < TOL_PX
    assert np.all(np.isnan(bat.rmse_mm[~ok]))


# ------------------------------------------------------------------------------------------
# building blocks


def test_project_batch_matches_geometry_project(rng):
    T, N = 7, 11
    X = rng.uniform(-50, 50, size=(N, 3))
    R = np.stack([random_rotation(rng, 10) for _ in range(T)])
    t = np.column_stack([rng.normal(0, 5, T), rng.normal(0, 5, T), rng.uniform(300, 700, T)])
    f, cx, cy = rng.uniform(4000, 5000, T), rng.uniform(400, 600, T), rng.uniform(400, 600, T)
    got = B.project_batch(f, cx, cy, R, t, X)
    for i in range(T):
        want = g.project(g.intrinsics(f[i], cx[i], cy[i]), R[i], t[i], X)
        np.testing.assert_allclose(got[i], want, rtol=0, atol=1e-9)
    # per-trial points, and a point behind the source is NaN as in geometry.project
    Xt = np.broadcast_to(X, (T, N, 3)).copy()
    Xt[0, 0] = [0, 0, -800]
    got = B.project_batch(f, cx, cy, R, t, Xt)
    assert np.all(np.isnan(got[0, 0])) and np.all(np.isfinite(got[1:]))


def test_shared_step_jacobian_matches_finite_differences(rng):
    """The Jacobian of the shared first step equals a numerically differentiated residual."""
    N = 9
    X = rng.uniform(-40, 40, size=(N, 3))
    R, t = random_rotation(rng, 20), np.array([3.0, -4.0, 450.0])
    depth = 450.0
    m = rng.normal(0, 0.05, size=(N, 2))  # normalised targets

    def residual(delta):
        E = g.rodrigues(delta[:3])
        P = (X @ R.T + t) @ E.T + depth * delta[3:]
        return np.concatenate([P[:, 0] / P[:, 2] - m[:, 0], P[:, 1] / P[:, 2] - m[:, 1]])

    h = 1e-7
    J = np.column_stack([(residual(h * e) - residual(-h * e)) / (2 * h) for e in np.eye(6)])
    P = X @ R.T + t
    a, b, w = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2], depth / P[:, 2]
    np.testing.assert_allclose(B._jacobian_rows(a, b, w), J, rtol=1e-6, atol=1e-9)


def test_pnp_batch_recovers_known_poses_from_exact_projections(rng):
    T, N = 30, 20
    X = rng.uniform(-60, 60, size=(N, 3))
    R = np.stack([random_rotation(rng, 8) for _ in range(T)])
    t = np.column_stack([rng.normal(0, 10, T), rng.normal(0, 10, T), rng.uniform(350, 700, T)])
    f, cx, cy = rng.uniform(4000, 5000, T), rng.uniform(400, 600, T), rng.uniform(400, 600, T)
    obs = B.project_batch(f, cx, cy, R, t, X)
    # start every trial a few degrees and ~30 mm away from its pose
    R0 = np.stack([random_rotation(rng, 4) @ Ri for Ri in R])
    t0 = t + rng.normal(0, 15, size=t.shape)
    res = B.solve_pnp_batch(X, obs, f, cx, cy, R0, t0)
    assert res.ok.all() and res.converged.all(), res.reasons
    np.testing.assert_allclose(res.R, R, atol=1e-9)
    np.testing.assert_allclose(res.t, t, atol=1e-6)
    assert res.rms_px.max() < 1e-5  # step_tol 1e-9 of a ~4500 px focal length: ~1e-5 px at most
    assert 2 <= res.iterations.min() and res.iterations.max() <= 10  # the shared step counts as one


def test_pnp_batch_equals_opencv_lm_on_noisy_data(rng):
    """Same objective as cv2.solvePnPRefineLM: the same minimum when it is not exact."""
    import cv2

    T, N = 12, 32
    X = rng.uniform(-45, 45, size=(N, 3))
    R_true, t_true = random_rotation(rng, 5), np.array([2.0, -3.0, 600.0])
    f = 4800 + rng.uniform(-700, 700, T)
    cx = 511.5 + rng.uniform(-200, 200, T)
    cy = 511.5 + rng.uniform(-200, 200, T)
    x = g.project(g.intrinsics(4800, 511.5, 511.5), R_true, t_true, X) + rng.normal(0, 0.3, (T, N, 2))
    res = B.solve_pnp_batch(X, x, f, cx, cy, R_true, t_true)
    assert res.ok.all()
    for i in range(T):
        K = g.intrinsics(f[i], cx[i], cy[i])
        rvec, tvec = cv2.solvePnPRefineLM(
            X, x[i], K, None, cv2.Rodrigues(R_true)[0], t_true.reshape(3, 1).copy(),
            (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-15),
        )
        np.testing.assert_allclose(res.R[i], cv2.Rodrigues(rvec)[0], atol=1e-8)
        np.testing.assert_allclose(res.t[i], tvec.ravel(), atol=1e-5)  # mm at ~600 mm
        err = np.linalg.norm(g.project(K, res.R[i], res.t[i], X) - x[i], axis=1)
        assert res.rms_px[i] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
        assert res.max_px[i] == pytest.approx(err.max(), rel=1e-9)


def test_pnp_batch_flags_what_it_cannot_vouch_for(rng):
    N = 16
    X = rng.uniform(-45, 45, size=(N, 3))
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    x = g.project(g.intrinsics(4500, 511.5, 511.5), R, t, X)
    f = np.array([4500.0, 4500.0])
    x_bad = np.stack([x, x + rng.normal(0, 40, size=x.shape)])  # trial 1: absurd residual
    res = B.solve_pnp_batch(X, x_bad, f, [511.5, 511.5], [511.5, 511.5], R, t)
    assert res.ok.tolist() == [True, False]
    assert res.reasons[0] is None
    assert res.reasons[1].startswith("reprojection residual too large (RMS ")
    # a pose that puts points behind the source is refused, with how many
    t_near = np.array([0.0, 0.0, 30.0])
    x_near = np.nan_to_num(g.project(g.intrinsics(4500, 511.5, 511.5), R, t_near, X))
    near = B.solve_pnp_batch(X, x_near, f, [511.5, 511.5], [511.5, 511.5], R, t_near)
    n_behind = int(np.sum(X[:, 2] + 30.0 <= 0))
    assert n_behind > 0 and not near.ok.any()
    assert near.reasons[0] == f"{n_behind} of {N} points lie behind the source after the solve"
    # an iteration limit too small to converge is a failure with its reason, not a result
    x_far = np.stack([x, x]) + 30.0
    res = B.solve_pnp_batch(X, x_far, f, [511.5, 511.5], [511.5, 511.5], R, t, max_iter=0)
    assert not res.converged.any()
    assert all("did not converge" in r for r in res.reasons)


def test_triangulate_batch_is_the_reference_dlt(rng):
    """The DLT of geometry.triangulate (unit rows, SVD), also when the rays do not meet."""
    T, M = 6, 25
    X = rng.uniform(-60, 60, size=(M, 3))
    Ps, obs, ref = [], [], []
    Ks = [g.intrinsics(4500, 511.5, 511.5), g.intrinsics(4550, 511.5, 511.5)]
    poses = [(np.eye(3), np.array([0, 0, 400.0])), (g.rotation_y(-np.pi / 2), np.array([0, 0, 400.0]))]
    for v in range(2):
        K, (R, t) = Ks[v], poses[v]
        obs.append(g.project(K, R, t, X) + rng.normal(0, 2.0, size=(T, M, 2)))
        # a different (wrong) K per trial, as in a perturbed trial
        Kt = [g.intrinsics(4500 + rng.uniform(-700, 700), 511.5 + rng.uniform(-200, 200), 511.5) for _ in range(T)]
        Ps.append(np.stack([g.projection_matrix(k, R, t) for k in Kt]))
    got = B.triangulate_batch(Ps, obs)
    for i in range(T):
        P = [Ps[0][i], Ps[1][i]]
        want = g.triangulate([np.eye(3)] * 2, [p[:, :3] for p in P], [p[:, 3] for p in P], [obs[0][i], obs[1][i]])
        np.testing.assert_allclose(got[i], want, rtol=0, atol=1e-9)


def test_triangulate_batch_is_the_dlt_also_for_rays_far_from_meeting(rng):
    """Baseline poses with badly wrong K: rays miss by centimetres; still the SVD's answer."""
    T, M = 20, 32
    X = rng.uniform(-45, 45, size=(M, 3))
    poses = [(np.eye(3), np.array([0, 0, 600.0])), (g.rotation_y(-np.pi / 2), np.array([0, 0, 600.0]))]
    Ps, obs = [], []
    for R, t in poses:
        obs.append(g.project(g.intrinsics(4800, 511.5, 511.5), R, t, X) + rng.normal(0, 0.3, (T, M, 2)))
        Ks = [g.intrinsics(4800 + rng.uniform(-700, 700), 511.5 + rng.uniform(-200, 200),
                           511.5 + rng.uniform(-200, 200)) for _ in range(T)]
        Ps.append(np.stack([g.projection_matrix(k, R, t) for k in Ks]))
    got = B.triangulate_batch(Ps, obs)
    for i in range(T):
        P = [Ps[0][i], Ps[1][i]]
        want = g.triangulate([np.eye(3)] * 2, [p[:, :3] for p in P], [p[:, 3] for p in P], [obs[0][i], obs[1][i]])
        np.testing.assert_allclose(got[i], want, rtol=0, atol=1e-7)


def test_kabsch_batch_matches_geometry_and_guards_reflections(rng):
    T, M = 10, 15
    target = rng.uniform(-50, 50, size=(M, 3))
    src = np.empty((T, M, 3))
    for i in range(T):
        src[i] = (target - 7.0) @ random_rotation(rng).T + rng.normal(0, 0.5, size=(M, 3))
    src[3] = target * np.array([-1.0, 1.0, 1.0])  # a mirror image: det H < 0
    src[4, :, 2] = 0.0  # planar: one singular value ~0
    R, t = B.kabsch_batch(src, target)
    for i in range(T):
        Rr, tr = g.kabsch(src[i], target)
        np.testing.assert_allclose(R[i], Rr, atol=1e-9)
        np.testing.assert_allclose(t[i], tr, atol=1e-7)
        assert np.linalg.det(R[i]) == pytest.approx(1.0, abs=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    st.lists(st.floats(-100.0, 100.0), min_size=3, max_size=3),
    st.integers(0, 2**31 - 1),
)
def test_kabsch_batch_recovers_any_rigid_motion(w, shift, seed):
    pts = np.random.default_rng(seed).uniform(-50, 50, size=(8, 3))
    R_true = g.rodrigues(np.array(w))
    moved = pts @ R_true.T + np.array(shift)
    R, t = B.kabsch_batch(pts[None], moved)
    np.testing.assert_allclose(R[0], R_true, atol=1e-8)
    np.testing.assert_allclose(t[0], shift, atol=1e-6)
    assert np.linalg.det(R[0]) > 0


# ------------------------------------------------------------------------------------------
# the engine against the reference


@pytest.mark.parametrize("level", [(0.0, 0.0), (100.0, 20.0), (700.0, 200.0)])
def test_simulation_scene_batched_equals_opencv(sim_pair, level):
    draws = mc.draw_perturbations(mc.study_rngs(0).perturbations, 12)
    ref = mc.run_level(sim_pair, *level, draws, engine="opencv")
    bat = mc.run_level(sim_pair, *level, draws, engine="batched")
    assert_same_metrics(ref, bat)
    if level == (0.0, 0.0):  # exact data, exact intrinsics: nothing to reconstruct wrongly
        assert bat.rmse_mm.max() < 1e-6
        assert max(bat.reproj_ap_px.max(), bat.reproj_lat_px.max()) < 1e-6
    else:
        assert bat.rmse_mm.mean() > 1e-3  # the test can see a wrong engine


@pytest.mark.parametrize("holdout", [0, 8])
def test_noisy_real_like_pair_batched_equals_opencv(holdout):
    pair = real_like_pair(holdout=holdout)
    rngs = mc.study_rngs(5)
    draws = mc.draw_perturbations(rngs.perturbations, 10)
    noise = mc.draw_noise(rngs.noise, 10, pair, 0.3)  # per-trial detections as well
    for level in ((500.0, 100.0), (700.0, 200.0)):
        ref = mc.run_level(pair, *level, draws, noise=noise, engine="opencv")
        bat = mc.run_level(pair, *level, draws, noise=noise, engine="batched")
        assert_same_metrics(ref, bat)
        assert bat.n_failed == 0


@pytest.mark.parametrize("holdout", [1, 4])
@pytest.mark.parametrize("sigma", [0.0, 0.3])
def test_fit_registration_batched_equals_opencv(holdout, sigma):
    """Held-out targets registered with the fit BBs: the batched engine is the reference."""
    pair = real_like_pair(holdout=holdout, registration="fit")
    assert pair.reg_X_mm.shape == (32 - holdout, 3)
    rngs = mc.study_rngs(6)
    draws = mc.draw_perturbations(rngs.perturbations, 9)
    noise = mc.draw_noise(rngs.noise, 9, pair, sigma)
    for level in ((0.0, 0.0), (500.0, 100.0), (700.0, 200.0)):
        ref = mc.run_level(pair, *level, draws, noise=noise, engine="opencv")
        bat = mc.run_level(pair, *level, draws, noise=noise, engine="batched")
        assert_same_metrics(ref, bat)
        assert bat.n_failed == 0
        assert bat.rmse_mm.mean() > 1e-3  # noisy detections: a wrong engine would show
    # and it is not the eval-registration answer (which absorbs part of the error)
    if holdout >= 3:
        own = real_like_pair(holdout=holdout)
        m_own = mc.run_level(own, 500.0, 100.0, draws, noise=noise, engine="batched")
        m_fit = mc.run_level(pair, 500.0, 100.0, draws, noise=noise, engine="batched")
        assert not np.allclose(m_own.rmse_mm, m_fit.rmse_mm)


def test_failures_are_the_references_failures(sim_pair):
    """Residual limits and impossible intrinsics fail the same trials, with the same reasons."""
    draws = mc.draw_perturbations(mc.study_rngs(1).perturbations, 16)
    ref = mc.run_level(sim_pair, 700.0, 200.0, draws, engine="opencv", max_rms_px=2.0)
    bat = mc.run_level(sim_pair, 700.0, 200.0, draws, engine="batched", max_rms_px=2.0)
    assert 0 < ref.n_failed < 16
    assert_same_metrics(ref, bat)
    assert all(r is None or "reprojection residual too large" in r for r in bat.reasons)
    # a focal level above the focal length makes f' <= 0 for some trials
    ref = mc.run_level(sim_pair, 6000.0, 0.0, draws, engine="opencv")
    bat = mc.run_level(sim_pair, 6000.0, 0.0, draws, engine="batched")
    assert ref.n_failed > 0
    assert_same_metrics(ref, bat)


def test_without_fallback_flagged_trials_fail_with_the_batched_reason(sim_pair):
    draws = mc.draw_perturbations(mc.study_rngs(1).perturbations, 16)
    ref = mc.run_level(sim_pair, 700.0, 200.0, draws, engine="opencv", max_rms_px=2.0)
    bat = B.run_level_batched(sim_pair, 700.0, 200.0, draws, max_rms_px=2.0, fallback=False)
    assert np.array_equal(ref.failed, bat.failed)
    for r in bat.reasons:
        assert r is None or r.startswith(("AP PnP: reprojection residual too large", "LAT PnP: reprojection"))


def test_chunks_do_not_change_the_result(sim_pair):
    draws = mc.draw_perturbations(mc.study_rngs(2).perturbations, 40)
    whole = B.run_level_batched(sim_pair, 400.0, 100.0, draws)
    parts = B.run_level_batched(sim_pair, 400.0, 100.0, draws, chunk=7)
    np.testing.assert_allclose(parts.rmse_mm, whole.rmse_mm, rtol=0, atol=1e-10)
    np.testing.assert_allclose(parts.reproj_ap_px, whole.reproj_ap_px, rtol=0, atol=1e-9)


def test_non_square_pixels_are_refused(sim_pair):
    K = sim_pair.ap.K.copy()
    K[1, 1] += 1.0
    ap = mc.ViewData(K, sim_pair.ap.X_mm, sim_pair.ap.points_px, sim_pair.ap.R0, sim_pair.ap.t0)
    pair = mc.PairData(ap, sim_pair.lat, sim_pair.eval_X_mm, sim_pair.eval_ap_px, sim_pair.eval_lat_px)
    with pytest.raises(ValueError, match="square pixels"):
        B.run_level_batched(pair, 100.0, 20.0, mc.draw_perturbations(np.random.default_rng(0), 2))


# ------------------------------------------------------------------------------------------
# --jobs


def test_parallel_map_keeps_order_and_raises():
    from carmcheck.parallel import parallel_map

    seen = []
    assert parallel_map(math.factorial, range(6), jobs=1, on_result=seen.append) == [1, 1, 2, 6, 24, 120]
    assert seen == [1, 1, 2, 6, 24, 120]
    assert parallel_map(math.factorial, [5, 3, 4], jobs=2) == [120, 6, 24]
    with pytest.raises(ValueError):
        parallel_map(math.factorial, [3, -1], jobs=2)


def test_simulate_json_is_the_same_with_jobs_and_threads(runner, monkeypatch):
    from carmcheck.cli import app

    args = ["simulate", "--trials", "6", "--focal-levels", "100,700", "--pp-levels", "20,200", "--json"]
    one = runner.invoke(app, args)
    two = runner.invoke(app, [*args, "--jobs", "3"])
    monkeypatch.setenv(B.THREADS_VAR, "1")
    single = runner.invoke(app, args)
    monkeypatch.setenv(B.THREADS_VAR, "4")
    four = runner.invoke(app, args)
    assert {r.exit_code for r in (one, two, single, four)} == {0}, (one.stderr, two.stderr)
    assert one.stdout == two.stdout == single.stdout == four.stdout  # byte for byte
    ref = json.loads(runner.invoke(app, [*args, "--engine", "opencv"]).stdout)
    fast = json.loads(one.stdout)
    assert (fast["params"]["engine"], ref["params"]["engine"]) == ("batched", "opencv")
    for a, b in zip(fast["levels"], ref["levels"]):
        assert a["rmse_mm"]["mean"] == pytest.approx(b["rmse_mm"]["mean"], abs=TOL_MM)
        assert a["rmse_mm"]["max"] == pytest.approx(b["rmse_mm"]["max"], abs=TOL_MM)
        for v in ("AP", "LAT"):
            assert a["reproj_px"][v]["mean"] == pytest.approx(b["reproj_px"][v]["mean"], abs=TOL_PX)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--jobs", "0"], "Invalid value for '--jobs': 0 is out of range; valid: an integer >= 1 and <= 256"),
        (["--jobs", "two"], "Invalid value for '--jobs': 'two' is not an integer; valid: an integer >= 1 and <= 256"),
        (["--engine", "gpu"], "Invalid value for '--engine': 'gpu' is not an engine; valid: batched or opencv"),
    ],
)
def test_simulate_bad_engine_or_jobs_exit_2(runner, args, message):
    from carmcheck.cli import app

    res = runner.invoke(app, ["simulate", *args])
    assert res.exit_code == 2
    assert res.stderr == f"carmcheck simulate: usage error: {message} (see 'carmcheck simulate --help')\n"


@pytest.mark.parametrize("which", ["sim", "real", "real-fit-registration"])
def test_a_trials_result_does_not_depend_on_its_batch(sim_pair, which):
    """Bit for bit: alone, in chunks, on threads, or among all levels at once (what makes
    --jobs and the thread count exact)."""
    pair = {"sim": sim_pair, "real": real_like_pair(holdout=5),
            "real-fit-registration": real_like_pair(holdout=2, registration="fit")}[which]
    rngs = mc.study_rngs(4)
    draws = mc.draw_perturbations(rngs.perturbations, 23)
    noise = None if which == "sim" else mc.draw_noise(rngs.noise, 23, pair, 0.3)
    levels = [(100.0, 20.0), (700.0, 200.0), (300.0, 50.0)]
    together = B.run_levels_batched(pair, levels, draws, noise=noise, threads=1)
    assert all(m.n_failed == 0 for m in together)
    threaded = B.run_levels_batched(pair, levels, draws, noise=noise, threads=3, chunk=5)
    for (f, c), m, th in zip(levels, together, threaded):
        runs = [th] + [B.run_level_batched(pair, f, c, draws, noise=noise, chunk=chunk, threads=threads)
                       for chunk, threads in ((None, 1), (7, 2), (1, 1), (2, 4))]
        for other in runs:
            assert other.rmse_mm.tobytes() == m.rmse_mm.tobytes()
            assert other.reproj_ap_px.tobytes() == m.reproj_ap_px.tobytes()
            assert other.reproj_lat_px.tobytes() == m.reproj_lat_px.tobytes()


def test_engine_threads_come_from_the_environment(monkeypatch):
    monkeypatch.setenv(B.THREADS_VAR, "3")
    assert B.engine_threads() == 3
    monkeypatch.setenv(B.THREADS_VAR, "two")
    with pytest.raises(ValueError, match="CARMCHECK_THREADS"):
        B.engine_threads()
    monkeypatch.delenv(B.THREADS_VAR)
    assert B.engine_threads() >= 1


def test_public_score_helpers_match_geometry(rng):
    T, M = 5, 12
    X = rng.uniform(-50, 50, size=(M, 3))
    est = X + rng.normal(0, 0.3, size=(T, M, 3))
    want = [g.rmse_mm(est[i], X) for i in range(T)]
    np.testing.assert_allclose(B.rmse_batch(est, X), want, rtol=1e-12)
    R = np.stack([random_rotation(rng, 5) for _ in range(T)])
    t = np.column_stack([np.zeros(T), np.zeros(T), rng.uniform(400, 600, T)])
    f, c = rng.uniform(4000, 5000, T), np.full(T, 511.5)
    obs = g.project(g.intrinsics(4500, 511.5, 511.5), np.eye(3), [0, 0, 500.0], X)
    got = B.reprojection_batch(f, c, c, R, t, est, obs)
    for i in range(T):
        K = g.intrinsics(f[i], c[i], c[i])
        assert got[i] == pytest.approx(g.mean_reprojection_error_px(K, R[i], t[i], est[i], obs), rel=1e-12)
