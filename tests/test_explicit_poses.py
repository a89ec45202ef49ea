"""Pose refinement of the explicit solver: derivatives, recovery, gauge, end to end."""

from __future__ import annotations

import numpy as np
import pytest

from hndr_classic.bundle import load_bundle
from hndr_classic.explicit import api
from hndr_classic.explicit import poses as P
from hndr_classic.explicit.api import refine_classic
from hndr_classic.metrics import depth_metrics
from hndr_classic.pose_metrics import relative_pose_errors, relative_poses
from hndr_classic.result import RefineRequest
from hndr_classic.synth.bundle import render_bundle
from hndr_classic.synth.config import SynthConfig


@pytest.fixture(scope="module")
def relief_exact(tmp_path_factory):
    cfg = SynthConfig("relief", num_frames=6, seed=21, scale=4).with_exact_poses()
    return load_bundle(render_bundle(cfg, tmp_path_factory.mktemp("poses") / "r.npz"))


@pytest.fixture(scope="module")
def relief_tracked(tmp_path_factory):
    # realistic tracking error (the default), a seed no default was chosen on
    cfg = SynthConfig("relief", num_frames=12, seed=23, scale=4)
    return load_bundle(render_bundle(cfg, tmp_path_factory.mktemp("poses") / "t.npz"))


def _setup(bundle, blur=1.0):
    # the global-shutter pose step (these bundles are global-shutter renders; the
    # rolling-shutter model's own tests are in tests/test_explicit_rolling.py)
    req = RefineRequest(progress=False, overrides={"rolling_shutter": False})
    plan = api._plan(bundle, req)
    run = api._load(bundle, plan, req)
    lv = 0
    problem = api._pose_problem(run.problem(lv, run.z_lidar(lv)), blur)
    z = bundle.gt_depth.astype(np.float32)
    problem.calibrate_scale(z, problem.frames)
    return run, problem, z


def test_pose_gradient_matches_finite_differences(relief_exact):
    run, problem, z = _setup(relief_exact)
    i = run.plan.qry[-1]
    fp = run.poses.frames[i]
    fp.T = P.apply_correction(np.array([2e-5, -1e-5, 3e-5, 5e-5, -4e-5, 2e-5]), fp.T)
    K_q = run.poses.K_qry_levels[i][0]
    # keep every patch well inside both images, so that no pixel enters or leaves
    # the validity masks under the finite-difference steps (a step in the energy)
    problem.photo_mask = np.zeros(problem.shape, bool)
    problem.photo_mask[24:-24, 24:-24] = True

    def energy(delta):
        T0 = fp.T
        fp.T = P.apply_correction(delta, T0)
        problem._rays.clear()
        e = P.pose_normal_equations(problem, run.poses.geometry(i, 0), K_q, z).energy
        fp.T = T0
        problem._rays.clear()
        return e

    ne = P.pose_normal_equations(problem, run.poses.geometry(i, 0), K_q, z)
    fd = np.zeros(6)
    for k, h in enumerate([1e-5] * 3 + [2e-6] * 3):
        d = np.zeros(6)
        d[k] = h
        fd[k] = (energy(d) - energy(-d)) / (2 * h)
    # dE/dxi = 2 b (the patch weights spread onto pixels); N is the GN curvature
    np.testing.assert_allclose(2 * ne.b, fd, rtol=0.02, atol=0.005 * np.abs(fd).max())
    assert np.all(np.linalg.eigvalsh(ne.N) > 0)


def test_pose_step_recovers_a_perturbed_frame(relief_exact):
    run, problem, z = _setup(relief_exact)
    var = P.residual_variance(problem)
    T_true = relative_poses(relief_exact.gt_T_cam_from_world)
    i = run.plan.qry[2]
    fp = run.poses.frames[i]
    # a badly tracked frame: 0.4 mm and 0.03 deg off (several prior sigmas)
    fp.T_stored = P.apply_correction(np.r_[np.radians([0.03, -0.02, 0.01]), 4e-4, -2e-4, 1e-4],
                                     fp.T_stored)
    fp.T = fp.T_stored.copy()
    before = relative_pose_errors(fp.T[None], T_true[i][None], frames=[0])
    for _ in range(3):
        P.refine_frame_pose(problem, run.poses, i, 0, z, var, 3, 0.5)
        problem._rays.clear()
    after = relative_pose_errors(fp.T[None], T_true[i][None], frames=[0])
    assert before["translation_rms_mm"] > 0.4
    assert after["translation_rms_mm"] < 0.1 * before["translation_rms_mm"], after
    assert after["rotation_rms_deg"] < 0.2 * before["rotation_rms_deg"], after


def test_scale_gauge_combines_lidar_and_path():
    z_l = np.full((20, 20), 0.5)
    z = 1.02 * z_l
    z[0, 0] = 10.0  # an outlier does not move a weighted median
    assert P.lidar_scale(z, z_l, np.ones_like(z)) == pytest.approx(1.02)
    # textureless pixels (weight 0) do not vote, and a pixel whose depth is only
    # partly photometric (weight w) shows only the fraction w of the scale error
    w = np.ones_like(z)
    w[:10] = 0
    w[10:15] = 0.6
    z2 = z.copy()
    z2[:10] = z_l[:10]
    z2[10:15] = z_l[10:15] * (1 + 0.6 * 0.02)
    assert P.lidar_scale(z2, z_l, w) == pytest.approx(1.02)
    g = P.combined_scale(1.02, 1.0, 0.01, 0.03)
    assert np.log(g) == pytest.approx(0.9 * np.log(1.02), rel=1e-9)
    prior = P.PosePrior(np.radians(0.01), 2e-4)
    T = np.eye(4)
    T[:3, 3] = [3e-3, 1e-3, 0]
    ps = P.PoseSet({1: P.FramePose(1, T.copy(), T.copy(), prior)}, [np.eye(3)], {1: [np.eye(3)]})
    g_applied, dgamma = P.fix_scale(ps, z, z_l, np.ones_like(z), 0.01, 0.03)
    assert g_applied == pytest.approx(g)
    assert dgamma == 0.0
    np.testing.assert_allclose(ps.frames[1].T[:3, 3], T[:3, 3] / g)


def _mode_pose_set(rng, n=8, sigma_rot_deg=0.01):
    frames = {}
    for i in range(1, n + 1):
        T = np.eye(4)
        T[:3, :3] = P.so3_exp(rng.normal(0, 2e-3, 3))
        T[:3, 3] = rng.normal(0, 2e-3, 3)
        frames[i] = P.FramePose(i, T.copy(), T.copy(), P.PosePrior(np.radians(sigma_rot_deg), 2e-4))
    return P.PoseSet(frames, [np.eye(3)], {i: [np.eye(3)] for i in frames})


def test_inverse_depth_mode_keeps_the_image_centre_in_place():
    # an inverse-depth offset gamma and the rotation gamma * m move the centre of
    # the image alike (exact to first order when t_z = 0): derived in
    # inverse_depth_mode's docstring, checked here by projection
    from hndr_classic.geometry.projection import reproject

    K = np.array([[1400.0, 0, 720], [0, 1400.0, 960], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = P.so3_exp(np.array([1e-3, -2e-3, 5e-4]))
    T[:3, 3] = [2e-3, -1.5e-3, 0.0]
    px = np.array([[720.0, 960.0], [730.0, 950.0]])
    z = np.array([0.4, 0.45])
    gamma = 0.02  # 1/m: 0.8 % of the depth at 0.4 m
    z_shift = z / (1 + gamma * z)
    T_mode = P.apply_correction(np.r_[gamma * P.inverse_depth_mode(T), 0, 0, 0], T)
    p0 = reproject(px, z, K, T, K)[0]
    moved = np.abs(reproject(px, z_shift, K, T, K)[0] - p0).max()
    back = np.abs(reproject(px, z_shift, K, T_mode, K)[0] - p0).max()
    assert moved > 0.03  # pixels: the offset alone is visible
    assert back < 0.02 * moved


def test_gamma_state_round_trip_and_prior_width():
    ps = _mode_pose_set(np.random.default_rng(4))
    assert P.gamma_state(ps)[0] == pytest.approx(0.0, abs=1e-12)
    P.apply_gamma(ps, 0.05)
    gamma, sigma = P.gamma_state(ps)
    assert gamma == pytest.approx(0.05, rel=1e-3)
    # the prior width against draws of the rotation error it models: each
    # frame's correction independent, with the pose step's rotation prior
    rng = np.random.default_rng(5)
    ps = _mode_pose_set(rng)
    sig = np.radians(0.01)
    draws = []
    for _ in range(3000):
        for fp in ps.frames.values():
            fp.T = P.apply_correction(np.r_[rng.normal(0, sig, 3), 0, 0, 0], fp.T_stored)
        draws.append(P.gamma_state(ps)[0])
    assert np.std(draws) == pytest.approx(P.gamma_state(ps)[1], rel=0.06)


def test_split_gauge_is_the_map_of_its_three_terms():
    from scipy.optimize import minimize

    args = (0.03, 0.01, -0.004, 0.01, 0.03, 0.008)
    u, v = P.split_gauge(*args)
    ls_l, ls_p, a, sl, sp, sa = args

    def cost(x):
        return ((ls_p - x[0]) / sp) ** 2 + ((a + x[1]) / sa) ** 2 \
            + ((ls_l - x[0] - x[1]) / sl) ** 2

    ref = minimize(cost, [0.0, 0.0], tol=1e-14).x
    np.testing.assert_allclose([u, v], ref, atol=1e-7)
    # no rotation prior information: the scale-only gauge
    u_inf, v_inf = P.split_gauge(0.03, 0.01, 0.0, 0.01, 0.03, float("inf"))
    assert v_inf == 0.0
    # inverse-variance weights 0.9 / 0.1 for sigmas 1 % / 3 %
    assert u_inf == pytest.approx(0.9 * 0.03 + 0.1 * 0.01, rel=1e-12)
    # a disagreement the rotation mode caused is given back to it: the path is
    # already at its stored scale and the rotations sit 2 % along the mode
    u2, v2 = P.split_gauge(0.02, 0.0, -0.02, 0.01, 0.03, 0.008)
    assert v2 == pytest.approx(0.02, abs=2e-3)
    assert abs(u2) < 2e-3


@pytest.mark.parametrize("a_sigma", [0.008, float("inf")])
def test_gauge_path_share_is_the_level_derivative_and_does_not_compound(a_sigma):
    # the share is d(u + v) / d log_s_path of split_gauge (a linear map): a
    # central difference of the MAP itself
    base = (0.03, 0.01, -0.004, 0.003, 0.03, a_sigma)
    h = 1e-4
    hi = P.split_gauge(base[0], base[1] + h, *base[2:])
    lo = P.split_gauge(base[0], base[1] - h, *base[2:])
    fd = (sum(hi) - sum(lo)) / (2 * h)
    assert P.gauge_path_share(0.003, 0.03, a_sigma) == pytest.approx(fd, rel=1e-6)
    # and the closed form of its docstring, derived by hand from the 2x2 MAP
    wl, wp, wa = 0.003 ** -2, 0.03 ** -2, a_sigma ** -2
    closed = wp / (wp + wl) if wa == 0 else wp * wa / (wp * wa + wp * wl + wa * wl)
    assert P.gauge_path_share(0.003, 0.03, a_sigma) == pytest.approx(closed, rel=1e-9)
    if not np.isfinite(a_sigma):
        assert P.gauge_path_share(0.01, 0.03, a_sigma) == pytest.approx(0.1, rel=1e-12)
    # applied twice at the same state, the gauge moves nothing the second time:
    # its path prior is centred on the stored path each time, so the path's share
    # of the level does not shrink with the number of applications
    z_l = np.full((20, 20), 0.5)
    T = np.eye(4)
    T[:3, 3] = [3e-3, 1e-3, 0]
    ps = P.PoseSet({1: P.FramePose(1, T.copy(), T.copy(), P.PosePrior(np.radians(0.01), 2e-4))},
                   [np.eye(3)], {1: [np.eye(3)]})
    z = 1.02 * z_l
    g1, _ = P.fix_scale(ps, z, z_l, np.ones_like(z), 0.003, 0.03)
    g2, _ = P.fix_scale(ps, z / g1, z_l, np.ones_like(z), 0.003, 0.03)
    assert g1 != pytest.approx(1.0, abs=1e-3)
    assert g2 == pytest.approx(1.0, abs=1e-12)
    # the level keeps the path's share of the disagreement: log(1.02) of the depth's
    # excess over the LiDAR at the stored path, w_p / (w_p + w_l) of it stays
    share = P.gauge_path_share(0.003, 0.03, float("inf"))
    assert np.log(1.02 / g1) == pytest.approx(share * np.log(1.02), rel=1e-9)
    assert ps.scale_history[-1]["path_share"] == pytest.approx(share, rel=1e-12)


def test_refining_poses_beats_trusting_them(relief_tracked):
    b = relief_tracked
    T_true = relative_poses(b.gt_T_cam_from_world)
    stored = relative_pose_errors(relative_poses(b.T_cam_from_world), T_true)
    on = refine_classic(b, RefineRequest(progress=False))
    off = refine_classic(b, RefineRequest(progress=False, overrides={"refine_poses": False}))
    # the output contract: (N, 4, 4), identity first; stored poses when not refined
    assert on.T_qry_from_ref.shape == (b.num_frames, 4, 4)
    np.testing.assert_allclose(on.T_qry_from_ref[0], np.eye(4))
    np.testing.assert_allclose(off.T_qry_from_ref, relative_poses(b.T_cam_from_world),
                               atol=1e-12)
    refined = relative_pose_errors(on.T_qry_from_ref, T_true)
    assert refined["translation_rms_mm"] <= 0.5 * stored["translation_rms_mm"], (refined, stored)
    assert refined["rotation_rms_deg"] <= 1.1 * stored["rotation_rms_deg"], (refined, stored)
    # "LiDAR fixes the scale, photometry the shape": the refined depth's mean
    # follows the LiDAR's (whose own global offset no photometric method can see;
    # on this seed the LiDAR is 2-3 mm shallow while the stored path's scale is
    # nearly right, so the refined MAE is not lower here) and its shape, the error
    # around its mean, is much better than with the trusted stored poses
    from hndr_classic.lidar import z_avg
    from hndr_classic.metrics import evaluation_mask

    mask = evaluation_mask(b.gt_depth)

    def shape_error(d):
        e = (d - b.gt_depth)[mask]
        return float(np.abs(e - e.mean()).mean() * 1e3)

    zavg_bias = depth_metrics(z_avg(b), b.gt_depth)["gt_bias_mm"]
    m_on = depth_metrics(on.depth, b.gt_depth)
    assert abs(m_on["gt_bias_mm"] - zavg_bias) < 1.0, (m_on["gt_bias_mm"], zavg_bias)
    assert shape_error(on.depth) < 0.8 * shape_error(off.depth), (
        shape_error(on.depth), shape_error(off.depth))


def test_flow_jacobian_matches_projection_jacobian():
    from hndr_classic.explicit.model import FrameGeometry
    from hndr_classic.geometry.pose import so3_exp
    from hndr_classic.geometry.projection import (
        pixel_grid,
        project_jacobian_pose,
        transform_points,
        unproject,
    )

    K = np.array([[390.0, 0, 180], [0, 395, 240], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = so3_exp([0.001, -0.002, 0.0005])
    T[:3, 3] = [3e-3, -2e-3, 5e-4]
    rng = np.random.default_rng(0)
    z = 0.3 + 0.2 * rng.random((48, 36))
    fg = FrameGeometry.from_pose(1, K, T, K)
    a = fg.rays(z.shape)
    h = [(z * a[r] + fg.k[r]).astype(np.float32) for r in range(3)]
    du, dv = P.flow_jacobian_pose(*h, K)
    pq = transform_points(T, unproject(pixel_grid(z.shape).reshape(-1, 2), z.ravel(), K))
    J = project_jacobian_pose(pq, K)
    for k in range(6):
        np.testing.assert_allclose(du[k].ravel(), J[:, 0, k], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(dv[k].ravel(), J[:, 1, k], rtol=1e-4, atol=1e-3)


def test_poses_ablation_switches_refinement_both_ways():
    from compare.ablations import ABLATIONS
    from hndr_classic.explicit.config import load_config

    v = {x.label: dict(x.overrides) for x in ABLATIONS["poses"].variants}
    assert v == {"stored poses": {"refine_poses": False},
                 "refined poses": {"refine_poses": True}}
    # classic refines by default, so the "stored" variant must switch it off
    assert load_config().refine_poses is True
    assert load_config(overrides=v["stored poses"]).refine_poses is False


def test_fast_pose_step_reaches_the_ipopt_optimum(relief_exact):
    """The per-frame pose step (patch 1, no robust loss, no blur) against IPOPT on the
    same objective, on a 28x28 crop of a perturbed frame."""
    from hndr_classic.explicit.casadi_ref import solve_pose_reference
    from hndr_classic.explicit.model import FrameGeometry, LevelProblem

    b = relief_exact
    i = 4
    I_ref = api.grey(b.image(0))
    I_q = api.grey(b.image(i))
    z = b.gt_depth.astype(np.float32)
    T_true = relative_poses(b.gt_T_cam_from_world)[i]
    # stored pose 0.1 mm and 0.01 deg off: the optimum lies between it and the truth
    T_stored = P.apply_correction(np.r_[np.radians([0.01, -0.005, 0.004]), 1e-4, -6e-5, 3e-5],
                                  T_true)
    mask = np.zeros(I_ref.shape, bool)
    mask[200:228, 150:178] = True
    problem = LevelProblem(I_ref, z, [FrameGeometry.from_pose(i, b.K[0], T_stored, b.K[i])],
                           lambda _: I_q, patch_size=1, photo_mask=mask, robust="none", s2=1.0)
    var = 1e-4
    prior = P.PosePrior(np.radians(0.01), 2e-4)
    ps = P.PoseSet({i: P.FramePose(i, T_stored.copy(), T_stored.copy(), prior)}, [b.K[0]],
                   {i: [b.K[i]]})
    E_fast = P.refine_frame_pose(problem, ps, i, 0, z, var, iterations=15, max_step_px=2.0)
    xi_fast = ps.frames[i].xi
    xi_ref, E_ref = solve_pose_reference(problem, T_stored, b.K[0], b.K[i], z, var, prior)
    # both reach the same objective, and the same pose to a small part of the step
    assert E_fast == pytest.approx(E_ref, rel=1e-4, abs=1e-3)
    step = np.linalg.norm(xi_ref[3:])
    assert step > 1e-5  # the data moved the pose
    assert np.linalg.norm(xi_fast[3:] - xi_ref[3:]) < 0.05 * step
    assert np.linalg.norm(xi_fast[:3] - xi_ref[:3]) < 0.05 * np.linalg.norm(xi_ref[:3]) + 1e-7


def _gauge_compare():
    """``compare/scripts/gauge_compare.py`` as a module (the scripts are not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "compare" / "scripts" / "gauge_compare.py"
    spec = importlib.util.spec_from_file_location("gauge_compare", path)
    assert spec is not None and spec.loader is not None
    gc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gc)
    return gc


def test_gauge_compare_reads_the_scale_and_the_rotation_mode_back():
    # compare/scripts/gauge_compare.py's decomposition, on poses moved by a known
    # path scale and a known rotation along the mode
    gc = _gauge_compare()
    rng = np.random.default_rng(8)
    T_true = np.stack([np.eye(4)] + [P.apply_correction(np.r_[rng.normal(0, 2e-3, 3),
                                                              rng.normal(0, 2e-3, 3)], np.eye(4))
                                     for _ in range(10)])
    gamma, z_med = 0.03, 0.4
    T_est = T_true.copy()
    for i in range(1, len(T_true)):
        T_est[i] = P.apply_correction(np.r_[gamma * P.inverse_depth_mode(T_true[i]), 0, 0, 0],
                                      T_true[i])
        T_est[i][:3, 3] *= 1.02
    out = gc.mode_offsets(T_est, T_true, z_med)
    assert out["gamma_z_pct"] == pytest.approx(100 * gamma * z_med, rel=1e-3)
    assert out["scale_pct"] == pytest.approx(2.0, abs=1e-3)
    assert out["rotation_rms_off_mode_deg"] < 1e-3 * out["rotation_rms_deg"]


def test_gauge_compare_scores_existing_results(tmp_path, capsys):
    """``gauge_compare.py B --results OUT.npz``: an output holding the true depth and
    the true poses scores 0 mm and no scale or mode error; a file that is not a refine
    output, or a second bundle, ends in one line."""
    gc = _gauge_compare()
    cfg = SynthConfig("relief", num_frames=4, seed=5, scale=4)
    bpath = render_bundle(cfg, tmp_path / "b.npz")
    b = load_bundle(bpath)
    T_true = relative_poses(b.gt_T_cam_from_world)
    good = tmp_path / "truth.npz"
    np.savez(good, depth=b.gt_depth, T_qry_from_ref=T_true)
    row = gc.score_result(b, str(good))
    assert row["mae_mm"] == 0.0 and abs(row["refined"]["scale_pct"]) < 1e-6
    assert abs(row["refined"]["gamma_z_pct"]) < 1e-6
    assert abs(row["stored"]["scale_pct"]) > 0.01       # the stored poses are off
    assert gc.main([str(bpath), "--results", str(good)]) == 0
    assert "truth.npz" in capsys.readouterr().out
    bad = tmp_path / "bad.npz"
    np.savez(bad, depth=b.gt_depth)
    with pytest.raises(SystemExit, match="no T_qry_from_ref"):
        gc.score_result(b, str(bad))
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:200])          # a truncated file: one line
    with pytest.raises(SystemExit, match="cut.npz"):
        gc.score_result(b, str(cut))
    warped = tmp_path / "warped.npz"                  # poses that are not rigid
    T_bad = T_true.copy()
    T_bad[1, :3, :3] *= 1.1
    np.savez(warped, depth=b.gt_depth, T_qry_from_ref=T_bad)
    with pytest.raises(SystemExit, match="warped.npz"):
        gc.score_result(b, str(warped))
    with pytest.raises(SystemExit, match="one bundle"):
        gc.main([str(bpath), str(bpath), "--results", str(good)])
    with pytest.raises(SystemExit, match="--exact"):
        gc.main([str(bpath), "--exact", "--results", str(good)])


def test_pose_problem_high_pass_removes_a_camera_fixed_gradient(relief_exact):
    """The pose step's images with ``pose_highpass_frac``: a smooth pattern fixed to
    the camera (a quadratic, as vignetting is near the centre) leaves no gradient in
    the interior (the high-pass of a quadratic is a constant), the scene's texture
    is kept, and the mean brightness is unchanged (the frames' gains and offsets
    keep their meaning); with 0 the pattern's gradient stays."""
    run, _, _ = _setup(relief_exact, blur=2.0)
    base = run.problem(0, run.z_lidar(0))
    H, W = base.I_ref.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    quad = 30.0 * (((xx - W / 2) / W) ** 2 + ((yy - H / 2) / H) ** 2)
    import dataclasses

    with_pattern = dataclasses.replace(base, I_ref=base.I_ref + quad)
    m = 40                                     # away from the mirrored border
    for frac, expect_flat in ((0.022, True), (0.0, False)):
        a = api._pose_problem(with_pattern, 2.0, frac).I_ref
        b = api._pose_problem(base, 2.0, frac).I_ref
        gx = np.gradient((a - b)[m:-m, m:-m])[1]
        g_pat = float(np.abs(np.gradient(quad[m:-m, m:-m])[1]).mean())
        if expect_flat:
            assert float(np.abs(gx).mean()) < 0.02 * g_pat
            assert float(np.mean(b)) == pytest.approx(float(np.mean(base.I_ref)), rel=1e-4)
            # what registration uses, the image gradient, is mostly kept
            tex = api._pose_problem(base, 2.0, 0.0).I_ref
            r = np.corrcoef(np.gradient(b[m:-m, m:-m])[1].ravel(),
                            np.gradient(tex[m:-m, m:-m])[1].ravel())[0, 1]
            assert r > 0.8, r
        else:
            assert float(np.abs(gx).mean()) > 0.5 * g_pat


def test_shared_correction_is_the_precision_weighted_mean_with_frame_0s_prior():
    # hand-computed: equal precisions P and P_0 = P give sum(delta) / (Q + 1)
    deltas = np.array([[1.0, 0, 0, 2.0, 0, 0], [3.0, 0, 0, 0.0, 0, 0], [2.0, 0, 0, 1.0, 0, 0]])
    prec = np.ones((3, 6))
    c = P.shared_correction(deltas, prec, np.ones(6))
    np.testing.assert_allclose(c, [1.5, 0, 0, 0.75, 0, 0])
    # a frame with four times the precision counts four times
    prec[0, 0] = 4.0
    c = P.shared_correction(deltas, prec, np.ones(6))
    assert c[0] == pytest.approx((4 * 1 + 3 + 2) / (4 + 1 + 1 + 1))
    # a pure common error is recovered as Q P / (Q P + P_0) of itself
    common = np.array([1e-5, -2e-5, 3e-6, 1e-5, 0, -4e-5])
    c = P.shared_correction(np.tile(common, (29, 1)), np.ones((29, 6)), np.ones(6))
    np.testing.assert_allclose(c, common * 29 / 30)
    with pytest.raises(ValueError, match="deltas and precisions"):
        P.shared_correction(np.zeros((3, 5)), np.ones((3, 5)), np.ones(6))
    with pytest.raises(ValueError, match="ref_precision"):
        P.shared_correction(np.zeros((3, 6)), np.ones((3, 6)), np.ones(3))


def test_frame_0s_error_is_a_common_correction_of_every_relative_pose():
    # the derivation behind shared_correction, checked by composing poses: world
    # poses of a millimetre shake, frame 0 stored with an error; the correction
    # from every stored relative pose to the true one is (nearly) the same vector
    rng = np.random.default_rng(4)
    T_true = []
    for _ in range(9):
        T = np.eye(4)
        T[:3, :3] = P.so3_exp(rng.normal(0, np.radians(0.2), 3))
        T[:3, 3] = rng.normal(0, 2e-3, 3)
        T_true.append(T)
    err = np.eye(4)
    err[:3, :3] = P.so3_exp(np.radians([0.004, -0.003, 0.002]))
    err[:3, 3] = [5e-5, -3e-5, 2e-5]
    T0_stored = err @ T_true[0]
    deltas = []
    for Tq in T_true[1:]:
        rel_true = Tq @ np.linalg.inv(T_true[0])
        rel_stored = Tq @ np.linalg.inv(T0_stored)
        deltas.append(P.pose_correction(rel_true, rel_stored))
    deltas = np.array(deltas)
    spread = deltas - deltas.mean(0)
    # every frame sees the same rotation up to the adjoint's R_q (a 0.2 deg shake:
    # under a percent of its size) and the same translation to a few percent (the
    # adjoint's t x omega term, below a micron here)
    assert np.abs(spread[:, :3]).max() < 1e-2 * np.abs(deltas[:, :3]).max()
    assert np.abs(spread[:, 3:]).max() < 0.02 * np.abs(deltas[:, 3:]).max()
    # and with frame 0's prior weak, the shared correction is that vector
    c = P.shared_correction(deltas, np.ones_like(deltas), np.full(6, 1e-9))
    np.testing.assert_allclose(c, deltas.mean(0), rtol=1e-6)


def test_shared_reference_priors_keep_each_frames_marginal_and_centre_on_the_common_part():
    rng = np.random.default_rng(5)
    T_stored = {}
    for i in range(1, 6):
        T = np.eye(4)
        T[:3, 3] = rng.normal(0, 2e-3, 3)
        T_stored[i] = T
    base = {i: float(np.linalg.norm(T[:3, 3])) for i, T in T_stored.items()}
    K = [np.eye(3)]
    indep = P.make_pose_set(T_stored, base, K, {i: K for i in T_stored}, 0.01, 0.2, 0.03, 3.0)
    shared = P.make_pose_set(T_stored, base, K, {i: K for i in T_stored}, 0.01, 0.2, 0.03, 3.0,
                             shared_reference=True)
    assert indep.ref_prior is None and shared.ref_prior is not None
    for i in T_stored:
        a, b = indep.frames[i].prior, shared.frames[i].prior
        # own + frame 0's variance = the independent prior's
        assert b.sigma_rot_rad ** 2 + shared.ref_prior.sigma_rot_rad ** 2 == pytest.approx(
            a.sigma_rot_rad ** 2)
        assert b.sigma_t_m ** 2 + shared.ref_prior.sigma_t_m ** 2 == pytest.approx(a.sigma_t_m ** 2)
    # every frame moved by the same correction: the priors centre on it, so each
    # frame's own correction is what the shared part leaves
    common = np.array([np.radians(0.003), 0, 0, 0, 4e-5, 0])
    for fp in shared.frames.values():
        fp.T = P.apply_correction(common, fp.T)
    assert np.all(indep.update_shared_correction() == 0)
    c = shared.update_shared_correction()
    rot_w = shared.frames[1].prior.precision[0]
    np.testing.assert_allclose(c[:3], common[:3] * 5 * rot_w / (5 * rot_w + shared.ref_prior.precision[0]),
                               rtol=1e-6)
    for fp in shared.frames.values():
        np.testing.assert_allclose(fp.xi, common - c, atol=1e-9)
