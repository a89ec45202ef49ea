"""Explicit solver: derivatives vs finite differences and casadi, relief recovery,
the IPOPT agreement test, ablation switches and the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from hndr_classic.bundle import load_bundle
from hndr_classic.explicit.api import grey, refine_classic
from hndr_classic.explicit.casadi_ref import (
    exact_objective,
    pixel_residual_function,
    solve_reference,
)
from hndr_classic.explicit.model import (
    FrameGeometry,
    LevelProblem,
    bilinear_exact_grad,
    exact_patch_energy,
    remap_grad,
    robust_rho,
)
from hndr_classic.explicit.solver import (
    LevelState,
    LevelWeights,
    edge_weights,
    laplacian,
    pcg_jacobi,
    smooth_energy,
    solve_level,
)
from hndr_classic.explicit.toy import make_toy_bundle
from hndr_classic.geometry.projection import pixel_grid, reproject, reproject_jacobian_depth
from hndr_classic.lidar import z_avg
from hndr_classic.metrics import depth_metrics, evaluation_mask
from hndr_classic.result import RefineRequest


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    path = tmp_path_factory.mktemp("explicit") / "toy.npz"
    make_toy_bundle(path, shape=(96, 72), frames=12, seed=0)
    return path


@pytest.fixture(scope="module")
def bundle(toy):
    return load_bundle(toy)


# ----------------------------------------------------------------- derivatives
def test_warp_matches_projection_chain_and_its_jacobian(bundle):
    rng = np.random.default_rng(1)
    H, W = bundle.image_shape
    z = (0.3 + 0.2 * rng.random((H, W))).astype(np.float32)
    for i in (1, 5):
        T = bundle.T_qry_from_ref(i)
        fg = FrameGeometry.from_pose(i, bundle.K[0], T, bundle.K[i])
        uq, vq, du, dv, front = fg.warp(z)
        pix = pixel_grid((H, W))
        pq, _ = reproject(pix, z.astype(np.float64), bundle.K[0], T, bundle.K[i])
        assert front.all()
        np.testing.assert_allclose(uq, pq[..., 0], atol=2e-4)
        np.testing.assert_allclose(vq, pq[..., 1], atol=2e-4)
        J = reproject_jacobian_depth(pix, z.astype(np.float64), bundle.K[0], T, bundle.K[i])
        np.testing.assert_allclose(du, J[..., 0], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(dv, J[..., 1], rtol=1e-4, atol=1e-4)
        # finite differences of the warp itself
        h = 1e-4
        up, vp, *_ = fg.warp(z.astype(np.float64) + h)
        um, vm, *_ = fg.warp(z.astype(np.float64) - h)
        np.testing.assert_allclose((up - um) / (2 * h), du, rtol=1e-3, atol=1e-3)


def test_bilinear_gradient_is_the_interpolant_derivative():
    rng = np.random.default_rng(2)
    img = rng.random((20, 30))
    u = rng.uniform(0.2, 28.8, 200)
    v = rng.uniform(0.2, 18.8, 200)
    val, gu, gv = bilinear_exact_grad(img, u, v)
    h = 1e-6
    fu = (bilinear_exact_grad(img, u + h, v)[0] - bilinear_exact_grad(img, u - h, v)[0]) / (2 * h)
    fv = (bilinear_exact_grad(img, u, v + h)[0] - bilinear_exact_grad(img, u, v - h)[0]) / (2 * h)
    np.testing.assert_allclose(gu, fu, atol=1e-6)
    np.testing.assert_allclose(gv, fv, atol=1e-6)
    # the fast remap path agrees up to its 1/32 px coordinate quantisation
    img32 = img.astype(np.float32)
    rv, ru, rvv = remap_grad(img32, u.astype(np.float32).reshape(10, 20),
                             v.astype(np.float32).reshape(10, 20))
    assert np.abs(rv.ravel() - val).max() < 1.0 / 32
    assert np.abs(ru.ravel() - gu).max() < 1.0 / 16
    assert np.abs(rvv.ravel() - gv).max() < 1.0 / 16


def _level(bundle, qs, crop=None, patch_size=5):
    K_ref = bundle.K[0].copy()
    I0 = grey(bundle.image(0))
    za = z_avg(bundle).astype(np.float64)
    if crop is not None:
        v0, u0, h, w = crop
        K_ref[0, 2] -= u0
        K_ref[1, 2] -= v0
        I0 = I0[v0:v0 + h, u0:u0 + w]
        za = za[v0:v0 + h, u0:u0 + w]
    cams = [(K_ref, bundle.T_qry_from_ref(i), bundle.K[i]) for i in qs]
    fgs = [FrameGeometry.from_pose(i, *cam) for i, cam in zip(qs, cams)]
    imgs = {i: grey(bundle.image(i)) for i in qs}
    r = patch_size // 2
    mask = np.zeros(I0.shape, bool)
    mask[r:-r, r:-r] = True
    p = LevelProblem(I0, za, fgs, imgs.__getitem__, patch_size=patch_size, area=1.0,
                     photo_mask=mask)
    return p, cams, za


def test_data_term_matches_casadi_and_finite_differences(bundle):
    p, cams, za = _level(bundle, [2, 7], crop=(30, 20, 24, 24))
    z = za.astype(np.float32)
    for fg, cam in zip(p.frames, cams):
        e, j, mf, _ = p.frame_residuals(fg, z)
        f = pixel_residual_function(p.get_image(fg.index), *cam)
        for v, u in [(5, 5), (12, 17), (20, 9)]:
            out = f(np.array([u, v], float), float(z[v, u]), float(p.I_ref[v, u]))
            assert abs(float(out[0]) - e[v, u]) < 1e-5
            assert float(out[1]) == pytest.approx(float(j[v, u]), rel=1e-3, abs=1e-4)
            uq, vq, du, dv, _ = fg.warp(z)
            np.testing.assert_allclose(np.asarray(out[3]).ravel(), [du[v, u], dv[v, u]],
                                       rtol=1e-4)
    # patch energy: filtered products equal the exact K*K sum at locally constant
    # depth, and 2 sum_q w B is the gradient of the robust energy
    p.calibrate_scale(z)
    zc = np.full_like(z, float(np.median(z)))
    d = p.data_terms(zc)
    P = exact_patch_energy(p, zc)
    m = p.photo_mask
    Fe = robust_rho(P, p.s2, p.robust).mean(0)
    np.testing.assert_allclose(d.F[m], Fe[m], rtol=1e-3, atol=1e-8)
    h = 1e-3
    fd = (robust_rho(exact_patch_energy(p, zc + h), p.s2, p.robust).mean(0)
          - robust_rho(exact_patch_energy(p, zc - h), p.s2, p.robust).mean(0)) / (2 * h)
    g = 2 * d.g[m]
    assert np.corrcoef(fd[m], g)[0, 1] > 0.99
    assert (fd[m] * g).sum() / (g * g).sum() == pytest.approx(1.0, abs=0.05)


def test_laplacian_and_pcg():
    rng = np.random.default_rng(3)
    wx, wy = rng.random((6, 7)), rng.random((5, 8))
    L = laplacian(wx, wy)
    x = rng.random((6, 8))
    assert x.ravel() @ (L @ x.ravel()) == pytest.approx(smooth_energy(x, wx, wy))
    d = rng.random(48) + 0.1
    b = rng.random(48)
    A = L.toarray() + np.diag(d)
    xs, _ = pcg_jacobi((L + sp.diags(d)).tocsr(), b, np.zeros(48), 1e-12, 500)
    np.testing.assert_allclose(A @ xs, b, atol=1e-9)


# ----------------------------------------------------------- casadi / IPOPT
def test_fast_solver_reaches_the_ipopt_optimum(bundle):
    """Same objective (exact K x K patches) minimised by IPOPT and by the fast
    Gauss-Newton solver on a 16 x 16 crop, K = 5, 4 frames."""
    p, cams, za = _level(bundle, [1, 3, 6, 9], crop=(34, 24, 16, 16))
    h, w = p.shape
    wx, wy = edge_weights(p.I_ref, 0.05, 0.05)
    wts = LevelWeights(alpha=0.01, beta=1e-3, lam=0.3, kappa=0.01, conf_min=0.01,
                       update_c=True, max_step_px=0.5, lm_damping=1e-3, wx=wx, wy=wy,
                       cg_tol=1e-10, cg_maxiter=2000)
    st, _, log = solve_level(p, LevelState(np.zeros((h, w)), np.ones((h, w)), za.copy()),
                             wts, 30, init_c=np.zeros((h, w), bool))
    start = LevelState(np.zeros((h, w)), st.c0.copy(), za.copy(), st.c0.copy())
    ref = solve_reference(p, start, wts, cams, max_iter=150)
    E_fast = exact_objective(p, st, wts, cams)
    E_start = exact_objective(p, start, wts, cams)
    assert ref.objective < E_start
    # objective within 1 % (in fact ~1e-4) and most of the decrease achieved
    assert abs(E_fast - ref.objective) <= 0.01 * ref.objective
    assert (E_fast - ref.objective) <= 0.2 * (E_start - ref.objective)
    # depth: the two optima agree to a fraction of the refinement itself
    diff = np.sqrt(np.mean((st.depth() - ref.z) ** 2))
    moved = np.sqrt(np.mean((ref.z - za) ** 2))
    assert diff < 0.3e-3 and diff < 0.35 * moved


# ------------------------------------------------------------ end to end
def test_recovers_relief_better_than_zavg(bundle):
    # the toy bundle's stored poses are exact: this is the trusted-poses path (the
    # refined-poses path on bundles with tracking error: tests/test_explicit_poses.py)
    res = refine_classic(bundle, RefineRequest(progress=False,
                                               overrides={"refine_poses": False}))
    assert res.method == "classic" and res.depth.shape == bundle.image_shape
    assert np.isfinite(res.depth).all()
    assert 0 <= res.confidence.min() and res.confidence.max() <= 1
    ours = depth_metrics(res.depth, bundle.gt_depth)["gt_mae_mm"]
    base = depth_metrics(z_avg(bundle), bundle.gt_depth)["gt_mae_mm"]
    assert ours < 0.8 * base, (ours, base)
    H = bundle.image_shape[0]
    textured = res.confidence[16: H * 2 // 3].mean()
    flat = res.confidence[H * 5 // 6 + 3: -3].mean()
    assert flat < 0.3 * textured
    json.dumps(res.config)
    assert res.extras["level_seconds"]


def test_final_solve_weighs_the_lidar_by_its_measured_likelihood(bundle):
    """The final solve's LiDAR weight is the likelihood alpha' = tau / (a sigma_L^2 n)
    (never below alpha); it pulls the depth toward the phone depth and, on this
    bundle whose phone depth is blurred but unbiased, not away from the truth."""
    from hndr_classic.explicit.config import ClassicConfig

    common = {"refine_poses": False, "uncertainty": False}
    old = refine_classic(bundle, RefineRequest(progress=False, overrides={
        **common, "lidar_weight_final": "alpha"}))
    new = refine_classic(bundle, RefineRequest(progress=False, overrides=common))
    assert "final_alpha" not in old.extras
    alpha = new.extras["final_alpha"]
    assert alpha >= ClassicConfig().alpha
    # the toy's phone depth is off by ~1 mm where the depth is photometric: the
    # likelihood of such a sensor outweighs the paper's alpha (which would mean ~10 cm)
    sigma_l = new.extras["final_lidar_sigma_mm"]
    assert 0.05 < sigma_l < 20.0
    assert alpha > 2 * ClassicConfig().alpha, alpha
    zl = z_avg(bundle)
    m = evaluation_mask(bundle.gt_depth)
    pull_old = np.abs(old.depth - zl)[m].mean()
    pull_new = np.abs(new.depth - zl)[m].mean()
    assert pull_new < 0.9 * pull_old, (pull_new, pull_old)
    err_old = depth_metrics(old.depth, bundle.gt_depth)["gt_mae_mm"]
    err_new = depth_metrics(new.depth, bundle.gt_depth)["gt_mae_mm"]
    assert err_new < 1.1 * err_old, (err_new, err_old)
    # switched off, the run is the one without the stage
    off = refine_classic(bundle, RefineRequest(progress=False, overrides={
        **common, "final_iterations": 0}))
    assert np.array_equal(off.depth, old.depth)


def test_final_solve_on_a_path_too_short_for_its_tracking_error(tmp_path, monkeypatch):
    """A 0.6 mm hand shake with the default tracking error (0.05 mm per pose): no
    pixel's depth is mostly photometric, so the phone depth's error cannot be
    measured against the images; the final solve then weighs the LiDAR by its
    frame-to-frame scatter and stays below Z_avg's error. Without that weight the
    depth followed the photometric noise of the pose rounds (9.1 mm here against
    Z_avg's 2.4)."""
    import hndr_classic.lidar as lidar
    from hndr_classic.synth import SynthConfig
    from hndr_classic.synth.bundle import render_bundle

    cfg = SynthConfig("relief", num_frames=12, seed=3, scale=4, shake_baseline_mm=0.6)
    b = load_bundle(render_bundle(cfg, tmp_path / "short.npz"), warn=False)
    base = depth_metrics(z_avg(b), b.gt_depth)["gt_mae_mm"]
    ov = {"uncertainty": False}
    res = refine_classic(b, RefineRequest(progress=False, overrides=ov))
    assert res.extras["final_lidar_sigma_source"] == "frame_scatter"
    assert 0.1 < res.extras["final_lidar_sigma_mm"] < 5.0
    ours = depth_metrics(res.depth, b.gt_depth)["gt_mae_mm"]
    assert ours < base, (ours, base)
    monkeypatch.setattr(lidar, "phone_depth_frame_scatter", lambda *a, **k: None)
    without = refine_classic(b, RefineRequest(progress=False, overrides=ov))
    assert "final_lidar_sigma_source" not in without.extras
    assert depth_metrics(without.depth, b.gt_depth)["gt_mae_mm"] > 2 * base


def test_final_solve_measures_the_lidar_about_the_images_low_order_trend(tmp_path):
    """A shake a quarter of the default (1.5 mm) under the default tracking error:
    the photometric depth carries a smooth imprint of the pose error, and measured
    with it the phone depth's error came out twice its size, so the final solve
    weighed the LiDAR too little (1.07 x Z_avg here). Measured about the
    difference's quadratic trend (``lidar_noise_trend_degree = 2``, the default)
    the depth stays at the phone depth's error."""
    from hndr_classic.synth import SynthConfig
    from hndr_classic.synth.bundle import render_bundle

    cfg = SynthConfig("relief", num_frames=20, seed=7, scale=4, shake_baseline_mm=1.5)
    b = load_bundle(render_bundle(cfg, tmp_path / "short.npz"), warn=False)
    base = depth_metrics(z_avg(b), b.gt_depth)["gt_mae_mm"]
    runs = {}
    for degree in (0, 2):
        ov = {"uncertainty": False, "lidar_noise_trend_degree": degree}
        res = refine_classic(b, RefineRequest(progress=False, overrides=ov))
        assert res.extras["final_lidar_sigma_source"] == "photometric"
        runs[degree] = (depth_metrics(res.depth, b.gt_depth)["gt_mae_mm"],
                        res.extras["final_lidar_sigma_mm"])
    (before, sigma_before), (ours, sigma) = runs[0], runs[2]
    assert sigma < 0.7 * sigma_before, runs
    assert ours < 0.97 * before, (runs, base)
    assert ours < 1.03 * base, (runs, base)


def test_lidar_weight_ablation_and_config():
    from compare.ablations import ABLATIONS, parse_ablations
    from hndr_classic.errors import ConfigError
    from hndr_classic.explicit.config import load_config
    from hndr_neural.config import load_config as neural_config

    from compare.ablations import variant_job
    from compare.harness import Job

    assert parse_ablations(["lidar-weight"]) == ["lidar-weight"]
    abl = ABLATIONS["lidar-weight"]
    # each solver gets the variant under its own key, merged with the main job's
    want = {"classic": {"alpha throughout": {"lidar_weight_final": "alpha", "x": 1},
                        "measured likelihood": {"lidar_weight_final": "measured", "x": 1}},
            "neural": {"alpha throughout": {"lidar_weight": "alpha", "x": 1},
                       "measured likelihood": {"lidar_weight": "measured", "x": 1}}}
    for method, per in want.items():
        base = Job(bundle="b.npz", bundle_key="b", method=method, target="m:f",
                   overrides=(("x", 1),))
        got = {x.label: dict(variant_job(base, abl, x, 8).overrides) for x in abl.variants}
        assert got == per
    for over in (per["alpha throughout"], per["measured likelihood"]):
        neural_config("quick", None, {k: v for k, v in over.items() if k != "x"})
    assert load_config().lidar_weight_final == "measured"
    with pytest.raises(ConfigError, match="lidar_weight_final"):
        load_config(overrides={"lidar_weight_final": "double"})
    with pytest.raises(ConfigError, match="final_iterations"):
        load_config(overrides={"final_iterations": -1})
    with pytest.raises(ConfigError, match="lidar_weight_final"):   # not the MLP's key
        neural_config("quick", None, {"lidar_weight_final": "alpha"})


def test_deterministic(bundle):
    req = RefineRequest(progress=False, overrides={"iterations": [3]})
    a = refine_classic(bundle, req).depth
    b = refine_classic(bundle, req).depth
    assert np.array_equal(a, b)


@pytest.mark.parametrize("ov", [
    {"use_offsets": False},
    {"lidar_init": "constant_1m", "alpha": 0.0},
    {"patch_size": 5, "robust": "huber", "linear_solver": "amg"},
])
def test_ablation_switches_run(bundle, ov):
    res = refine_classic(bundle, RefineRequest(progress=False,
                                               overrides={**ov, "iterations": [3]}))
    assert np.isfinite(res.depth).all()
    for k, v in ov.items():
        assert res.config[k] == v


def test_fine_levels_use_the_largest_baselines_only(bundle):
    ov = {"iterations": [1], "fine_level_pixels": 3000, "fine_max_frames": 4,
          "min_level_width": 16}
    res = refine_classic(bundle, RefineRequest(progress=False, overrides=ov))
    shapes = res.extras["level_shapes"]
    frames = res.extras["level_frames"]
    assert len(frames) == len(shapes) >= 2
    for (h, w), n in zip(shapes, frames):
        assert n == (4 if h * w > 3000 else bundle.num_frames - 1)
    assert np.isfinite(res.depth).all()


def test_cli_refine_and_bad_config(toy, tmp_path):
    out = tmp_path / "o.npz"
    r = subprocess.run([sys.executable, "-m", "compare.cli", "refine", str(toy), "--method",
                        "classic", "--out", str(out), "--quiet", "--frames", "0:8"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with np.load(out) as z:
        assert z["depth"].shape == (96, 72) and str(z["method"]) == "classic"
        assert json.loads(str(z["config"]))["frames_used"] == 7
    bad = tmp_path / "bad.json"
    bad.write_text('{"alpah": 0.1}')
    r = subprocess.run([sys.executable, "-m", "compare.cli", "refine", str(toy), "--method",
                        "classic", "--out", str(out), "--config", str(bad), "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "alpah: unknown config field" in r.stderr
    assert "Traceback" not in r.stderr


# ------------------------------------------------------------ plane sweep
@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    from hndr_classic.synth import SynthConfig, render_bundle

    path = tmp_path_factory.mktemp("explicit_tt") / "tabletop.npz"
    return load_bundle(render_bundle(SynthConfig(scene="tabletop", num_frames=30, scale=4,
                                                 seed=1), path))


def _sweep_problem(b, cfg, k: float = 1.0):
    """The sweep's level problem as refine_classic builds it, with the scene scaled by
    ``k`` (phone depth and baselines times ``k``: the same images)."""
    from hndr_classic.explicit.api import search_radius_px
    from hndr_classic.lidar import upsample_depth, z_avg_lowres

    H, W = b.image_shape
    zlow = k * z_avg_lowres(b)[0]
    zl = upsample_depth(zlow, (H, W)).astype(np.float64)
    # the window from the phone depth's own edge blur, as refine_classic sizes it
    radius = search_radius_px(cfg, zlow, W)
    # the search frames of refine_classic: the largest baselines
    base = b.baselines_m()
    qs = sorted(range(1, b.num_frames), key=lambda i: -base[i])[: cfg.search_frames]

    def pose(i):
        T = b.T_qry_from_ref(i).copy()
        T[:3, 3] *= k
        return T

    fgs = [FrameGeometry.from_pose(i, b.K[0], pose(i), b.K[i]) for i in qs]
    imgs = {i: grey(b.image(i)) for i in [0] + qs}
    mask = np.zeros((H, W), bool)
    mask[1:-1, 1:-1] = True
    p = LevelProblem(imgs[0], zl, fgs, imgs.__getitem__, patch_size=cfg.search_patch_size,
                     area=(1440 / W) ** 2, photo_mask=mask, exact_sampling=False)
    p.calibrate_scale(zl)
    return p, zl, fgs, radius


def test_plane_sweep_recovers_depth_edges(tabletop):
    """The per-pixel sweep between the local LiDAR min/max fixes much of the blur of
    Z_avg at object silhouettes and leaves pixels away from depth edges alone
    (seed 1, not the seed the defaults were measured on)."""
    from scipy import ndimage

    from hndr_classic.explicit.config import ClassicConfig
    from hndr_classic.explicit.solver import plane_sweep

    b, cfg = tabletop, ClassicConfig()
    p, zl, fgs, radius = _sweep_problem(b, cfg)
    z, acc = plane_sweep(p, zl, fgs, cfg.search_candidates, radius,
                         cfg.search_margin_m, cfg.search_shift_px, cfg.search_accept,
                         cfg.search_min_range_m, cfg.alpha,
                         min_range_rel=cfg.search_min_range_rel)
    gt = b.gt_depth.astype(np.float64)
    m = evaluation_mask(gt)
    edge = np.hypot(*np.gradient(np.nan_to_num(gt, nan=2.0))) > 0.01
    near = ndimage.binary_dilation(edge, iterations=12) & m
    err_z = np.abs(zl - gt)[near].mean()
    err_s = np.abs(z - gt)[near].mean()
    print(f"near-edge GT MAE: Z_avg {err_z * 1e3:.1f} mm, sweep {err_s * 1e3:.1f} mm")
    assert err_s < 0.8 * err_z, (err_s, err_z)
    assert 0.02 < acc[m].mean() < 0.5
    np.testing.assert_array_equal(z[~acc], zl[~acc])
    # only where a depth edge is in the window
    r = max(1, int(round(radius)))
    span = (ndimage.maximum_filter(zl, 2 * r + 1, mode="nearest")
            - ndimage.minimum_filter(zl, 2 * r + 1, mode="nearest"))
    zmin = ndimage.minimum_filter(zl, 2 * r + 1, mode="nearest")
    assert (span[acc] > cfg.search_min_range_rel * zmin[acc]).all()


def test_plane_sweep_is_scale_equivariant(tabletop):
    """The same images with depths and baselines three times larger: the sweep must
    accept the same pixels and return three times the depth (the metric LiDAR
    weight and margin set to zero, the only terms that are not scale-free). A
    metric edge test (the earlier 2 cm) fails this."""
    from hndr_classic.explicit.config import ClassicConfig
    from hndr_classic.explicit.solver import plane_sweep

    cfg = ClassicConfig()
    out = []
    for k in (1.0, 3.0):
        p, zl, fgs, radius = _sweep_problem(tabletop, cfg, k)
        out.append(plane_sweep(p, zl, fgs, cfg.search_candidates, radius, 0.0,
                               cfg.search_shift_px, cfg.search_accept,
                               cfg.search_min_range_m, 0.0,
                               min_range_rel=cfg.search_min_range_rel))
    (z1, acc1), (z3, acc3) = out
    assert acc1.mean() > 0.02
    assert (acc1 != acc3).mean() < 1e-3
    same = acc1 & acc3
    # float32 warps and costs: equal to 1e-3 (0.3 % of the pixels differ at all)
    np.testing.assert_allclose(z3[same], 3.0 * z1[same], rtol=1e-3)


def test_scale_check_scales_the_scene_and_not_the_images(tabletop, tmp_path):
    """compare/scripts/scale_check.py's transform: depths and translations times k,
    rotations and every warp unchanged."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "compare" / "scripts" / "scale_check.py"
    spec = importlib.util.spec_from_file_location("scale_check", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    b = load_bundle(tabletop.path)
    T0, d0, g0 = b.T_cam_from_world.copy(), b.depths.copy(), b.gt_depth.copy()
    mod.scale_bundle(b, 3.0)
    np.testing.assert_allclose(b.T_cam_from_world[:, :3, :3], T0[:, :3, :3])
    np.testing.assert_allclose(b.T_cam_from_world[:, :3, 3], 3.0 * T0[:, :3, 3])
    np.testing.assert_allclose(b.depths, 3.0 * d0, rtol=1e-6)
    np.testing.assert_allclose(b.gt_depth, 3.0 * g0, rtol=1e-6)
    z = np.nan_to_num(g0, nan=0.5).astype(np.float32)
    i = 5
    u1, v1, *_ = FrameGeometry.from_pose(i, tabletop.K[0], tabletop.T_qry_from_ref(i),
                                         tabletop.K[i]).warp(z)
    u3, v3, *_ = FrameGeometry.from_pose(i, b.K[0], b.T_qry_from_ref(i), b.K[i]).warp(3 * z)
    np.testing.assert_allclose(u3, u1, atol=1e-3)
    np.testing.assert_allclose(v3, v1, atol=1e-3)
    with pytest.raises(SystemExit, match="--scales"):
        mod.main([str(tabletop.path), "--scales", "1,-3"])


def test_temporal_selection_averages_each_pixels_best_valid_frames(monkeypatch):
    """``_selected_frame_costs`` against hand-computed values: per pixel, the mean of
    the ``ceil(fraction F)`` lowest frame costs among the frames whose patch is
    inside the image; fewer valid frames are averaged as they are, none gives 0."""
    from hndr_classic.explicit import solver

    # 4 frames, 1 hypothesis, 3 pixels: frame costs per pixel, and validity
    frame_costs = np.array([[1.0, 4.0, 7.0], [5.0, 3.0, 8.0], [2.0, 9.0, 6.0],
                            [9.0, 1.0, 5.0]], np.float32)
    inside = np.array([[True, True, False], [True, True, False], [True, False, False],
                       [True, False, True]])

    def fake_cost(problem, fg, img, rays, zk, inside=False):
        return frame_costs[fg.index][None, :], inside_map[fg.index][None, :]

    inside_map = inside
    monkeypatch.setattr(solver, "_hypothesis_cost", fake_cost)

    class Problem:
        shape = (1, 3)

        @staticmethod
        def get_image(i):
            return None

        @staticmethod
        def rays(fg):
            return None

    from types import SimpleNamespace

    frames = [SimpleNamespace(index=f) for f in range(4)]
    calls = []
    out = solver._selected_frame_costs(Problem, frames, [np.zeros((1, 3))], 0.5,
                                       lambda: calls.append(1))
    # pixel 0: all valid, best two of (1, 5, 2, 9) -> 1.5
    # pixel 1: valid (4, 3), best two -> 3.5 (frame 3's 1.0 is outside the image)
    # pixel 2: only frame 3 valid -> 5.0
    np.testing.assert_allclose(out[0, 0], [1.5, 3.5, 5.0])
    assert len(calls) == 4  # once per frame, as the streamed sweep reports
    inside_map = np.zeros_like(inside)
    out = solver._selected_frame_costs(Problem, frames, [np.zeros((1, 3))], 0.5, None)
    np.testing.assert_array_equal(out[0, 0], 0.0)


def test_temporal_selection_reduces_foreground_fattening(tabletop):
    """Beside a foreground edge a background pixel is hidden in some frames; averaging
    each pixel's best half of the frames (the default) lowers the sweep's error on
    the background side of occluding edges, where the all-frames average gives the
    pixel the foreground's depth (seed 1, not a seed the option was measured on)."""
    from scipy import ndimage

    from hndr_classic.explicit.config import ClassicConfig
    from hndr_classic.explicit.solver import plane_sweep

    b, cfg = tabletop, ClassicConfig()
    p, zl, fgs, radius = _sweep_problem(b, cfg)
    gt = b.gt_depth.astype(np.float64)
    ok = evaluation_mask(gt)
    # background side: a pixel within 3 px is nearer by more than 5 %
    g = np.where(ok, gt, np.inf)
    bg = ok & (ndimage.minimum_filter(g, size=7) < 0.95 * gt)
    errs = {}
    for frac in (1.0, cfg.search_best_frames):
        z, _ = plane_sweep(p, zl, fgs, cfg.search_candidates, radius, cfg.search_margin_m,
                           cfg.search_shift_px, cfg.search_accept, cfg.search_min_range_m,
                           cfg.alpha, min_range_rel=cfg.search_min_range_rel,
                           best_frames=frac)
        errs[frac] = (float(np.mean(np.abs(z - gt)[bg])), float(np.mean(np.abs(z - gt)[ok])))
    print({k: tuple(round(1e3 * e, 3) for e in v) for k, v in errs.items()})
    (bg_all, all_all), (bg_sel, all_sel) = errs[1.0], errs[cfg.search_best_frames]
    assert cfg.search_best_frames < 1.0
    assert bg_sel < 0.95 * bg_all
    assert all_sel < all_all
