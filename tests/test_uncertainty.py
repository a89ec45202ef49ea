"""depth_std of the explicit solver (hndr_classic/explicit/uncertainty.py), its file
contract and the uncertainty metrics of ``hndr evaluate``."""

from __future__ import annotations

import numpy as np
import pytest

from hndr_classic.errors import HndrError
from hndr_classic.explicit.config import ClassicConfig
from hndr_classic.explicit.solver import edge_weights, laplacian
from hndr_classic.explicit.uncertainty import (
    LevelSystem,
    diag_inverse_rbmc,
    hypothesis_moments,
    local_inverse_diag,
    pcg_jacobi_block,
    photometric_variance,
    tie_variance,
)
from hndr_classic.metrics import near_depth_edge, sparsification, uncertainty_metrics
from hndr_classic.result import DepthResult, load_depth_std, save_result


def _system(seed=1, shape=(20, 28)):
    rng = np.random.default_rng(seed)
    H, W = shape
    I = (rng.random(shape) * 0.2).astype(np.float32)
    I[:, W // 2:] += 0.5  # an image edge: the smoothness is cut there
    wx, wy = edge_weights(I, 0.05, 0.05)
    # photometric curvature: textured left half, weak right half
    curv = np.exp(rng.normal(0.0, 1.0, shape)) * np.where(np.arange(W) < W // 2, 50.0, 0.5)
    return curv, wx, wy


def test_block_pcg_solves_every_column():
    curv, wx, wy = _system()
    A = (3.0 * laplacian(wx, wy)).toarray() + np.diag(curv.ravel())
    B = np.random.default_rng(0).standard_normal((A.shape[0], 5))
    import scipy.sparse as sp

    X, it = pcg_jacobi_block(sp.csr_matrix(A), B, 1e-10, 5000)
    assert it < 5000
    np.testing.assert_allclose(A @ X, B, atol=1e-7)


def _rbmc_errors(curv, lam, wx, wy, exact, samples):
    est = diag_inverse_rbmc(curv, lam, wx, wy, samples=samples, tol=1e-8, maxiter=5000, seed=3)
    return np.abs(est / exact - 1.0), np.abs(np.sqrt(est / exact) - 1.0)


def test_rbmc_matches_the_dense_inverse_diagonal():
    curv, wx, wy = _system()
    lam = 3.0
    exact = np.diag(np.linalg.inv((lam * laplacian(wx, wy)).toarray()
                                  + np.diag(curv.ravel()))).reshape(curv.shape)
    rel64, rel_std64 = _rbmc_errors(curv, lam, wx, wy, exact, 64)
    # measured at 64 samples: variance median 0.3 %, 90th percentile < 10 %; std 95th
    # percentile ~5 %, the weakly textured half (strong coupling) being the worst
    assert np.median(rel64) < 0.05 and np.percentile(rel64, 90) < 0.10
    assert np.percentile(rel_std64, 95) < 0.10
    # at the default sample count (what every solve uses): std 95th percentile
    # measured 0.066-0.081 over seeds 0-4 (16 samples gave 0.097-0.113)
    n = ClassicConfig().uncertainty_samples
    rel, rel_std = _rbmc_errors(curv, lam, wx, wy, exact, n)
    assert np.median(rel) < 0.05 and np.percentile(rel_std, 95) < 0.10
    # the local part alone (1/A_ii) is overconfident wherever neighbours share information
    local = local_inverse_diag(curv, lam, wx, wy)
    assert np.all(local <= exact * (1 + 1e-9))
    W = curv.shape[1]
    assert np.median((exact / local)[:, W // 2:]) > 1.3  # weak texture: strongly coupled


def test_photometric_variance_is_the_gaussian_posterior():
    # linear Gaussian problem with known noise: z = x + c dz observed through
    # curvature H (noise variance sigma2 per pixel, Q independent frames); the
    # Laplace posterior is exact and equals c^2 tau A^-1
    curv, wx, wy = _system(seed=2)
    rng = np.random.default_rng(5)
    c = np.clip(rng.random(curv.shape), 0.2, 1.0)
    sigma2, Q, area, alpha, lam = 2e-4, 10, 4.0, 0.01, 3.0
    sys_ = LevelSystem(H=curv, c=c, raw_energy=np.full(curv.shape, sigma2),
                       photo_mask=np.ones(curv.shape, bool), alpha=alpha, area=area, lam=lam,
                       wx=wx, wy=wy, n_frames=Q, rho=0.0)
    A = (lam * laplacian(wx, wy)).toarray() + np.diag(sys_.diag().ravel())
    exact = (c.ravel() ** 2 * area * sigma2 / Q * np.diag(np.linalg.inv(A))).reshape(c.shape)
    est = photometric_variance(sys_, None, samples=64, tol=1e-8, maxiter=5000, seed=4)
    rel = np.abs(np.sqrt(est / exact) - 1.0)
    assert np.percentile(rel, 95) < 0.10
    # correlated frames count less (Kish): rho = 1 is one frame
    sys_.rho = 1.0
    est1 = photometric_variance(sys_, None, samples=64, tol=1e-8, maxiter=5000, seed=4)
    np.testing.assert_allclose(est1, est * Q, rtol=1e-6)


def test_tie_of_two_hypotheses_spans_the_gap():
    shape = (3, 3)
    hyp = [np.full(shape, z) for z in (0.30, 0.35, 0.40, 0.45)]
    costs = np.stack([np.full(shape, v) for v in (1.0, 9.0, 9.0, 1.0)])  # 0.30 and 0.45 tie
    m1, m2 = hypothesis_moments(costs, hyp, temperature=0.1)
    v = tie_variance(m1, m2, np.ones(shape, bool), np.full(shape, 0.30))
    np.testing.assert_allclose(np.sqrt(v), 0.15 / np.sqrt(2), rtol=1e-3)
    # a clear winner: no spread
    costs[3] = 5.0
    m1, m2 = hypothesis_moments(costs, hyp, temperature=0.1)
    assert np.sqrt(tie_variance(m1, m2, np.ones(shape, bool), np.full(shape, 0.30))).max() < 1e-4


def test_phone_depth_likelihood_settles_a_tie_only_where_it_is_sharp():
    """With the LiDAR's likelihood in the sweep's posterior, a tie between 0.30 and
    0.45 m is settled towards the phone depth when its error is a millimetre, and
    left as it was when its error is metres; the weights are those of the
    product, checked by hand on one pixel."""
    shape = (3, 3)
    hyp = [np.full(shape, z) for z in (0.30, 0.35, 0.40, 0.45)]
    costs = np.stack([np.full(shape, v) for v in (1.0, 9.0, 9.0, 1.0)])
    z_l = np.full(shape, 0.30)
    active, z = np.ones(shape, bool), np.full(shape, 0.30)
    sharp = hypothesis_moments(costs, hyp, 0.1, prior=(z_l, np.full(shape, 1e-6)))
    assert np.sqrt(tie_variance(*sharp, active, z)).max() < 1e-6
    vague = hypothesis_moments(costs, hyp, 0.1, prior=(z_l, np.full(shape, 1e6)))
    np.testing.assert_allclose(np.sqrt(tie_variance(*vague, active, z)), 0.15 / np.sqrt(2),
                               rtol=1e-3)
    # one LiDAR sigma of 0.1 m: the weights of 0.30 and 0.45 are 1 : exp(-1.125)
    m1, _ = hypothesis_moments(costs, hyp, 0.1, prior=(z_l, np.full(shape, 0.01)))
    w = np.exp(-np.array([0.0, 80.0, 80.0, 0.0]) - (np.array([0.0, 0.05, 0.1, 0.15]) ** 2
                                                     / 0.02))
    np.testing.assert_allclose(m1, (w @ [0.30, 0.35, 0.40, 0.45]) / w.sum(), rtol=1e-12)


def test_lidar_local_variance_at_a_step_and_on_planes():
    """The blur's share of the phone depth's error: 0 on a fronto-parallel plane,
    slope^2 sigma^2 on a tilted one, h^2 / 4 at the edge of a step of height h
    (the blurred step's error there), falling off within a few footprints."""
    from hndr_classic.explicit.uncertainty import lidar_local_variance

    yy, xx = np.mgrid[0:40, 0:60].astype(np.float64)
    assert lidar_local_variance(np.full((40, 60), 0.5), 3.0).max() < 1e-15
    tilted = lidar_local_variance(0.5 + 1e-4 * xx, 3.0)[13:-13, 13:-13]
    np.testing.assert_allclose(tilted, (1e-4 * 3.0) ** 2, rtol=0.02)
    step = np.where(xx < 29.5, 0.4, 0.6)                  # the edge half-way 29 | 30
    v = lidar_local_variance(step, 3.0)
    assert 0.5 * (v[20, 29] + v[20, 30]) == pytest.approx(0.2**2 / 4, rel=0.05)
    assert v[20, 29] > v[20, 25] > v[20, 20] > 0 and v[20, 5] < 1e-10


def test_uncertainty_metrics_on_gaussian_errors():
    rng = np.random.default_rng(0)
    H, W = 120, 90
    gt = np.full((H, W), 0.4)
    gt[:, W // 2:] = 0.3  # a depth edge
    sig = np.exp(rng.normal(np.log(2e-3), 0.7, (H, W)))
    est = gt + sig * rng.standard_normal((H, W))
    m = uncertainty_metrics(est, sig, gt)
    assert abs(m["gt_within_1sigma"] - 0.683) < 0.02
    assert abs(m["gt_within_2sigma"] - 0.954) < 0.01
    assert m["gt_mae_drop20_pct"] > 30  # the sigma ranks the errors
    assert 0 <= m["gt_ause_mm"] < 0.5
    assert np.all(np.array(m["sparsification_oracle_mm"])
                  <= np.array(m["sparsification_mae_mm"]) + 1e-12)
    # twice-too-small sigma is caught
    assert uncertainty_metrics(est, sig / 2, gt)["gt_within_1sigma"] < 0.45
    near = near_depth_edge(gt)
    assert near[:, W // 2].all() and not near[:, 0].any()


def test_sparsification_oracle_is_decreasing():
    e = np.random.default_rng(1).random(1000)
    curve = sparsification(e, e)
    assert np.all(np.diff(curve) <= 1e-12)


def test_depth_std_file_contract(tmp_path):
    d = np.full((6, 5), 0.4, np.float32)
    res = DepthResult(d, np.ones_like(d), "classic", 1.0, depth_std=np.full((6, 5), 1e-3))
    p = tmp_path / "r.npz"
    save_result(p, res)
    np.testing.assert_allclose(load_depth_std(p), 1e-3)
    save_result(tmp_path / "n.npz", DepthResult(d, np.ones_like(d), "zavg", 1.0))
    assert load_depth_std(tmp_path / "n.npz") is None
    for bad, msg in ((np.full((6, 4), 1e-3), "shape"), (np.full((6, 5), np.nan), "NaN"),
                     (np.full((6, 5), -1.0), "negative")):
        with pytest.raises(HndrError, match=f"depth_std: .*{msg}"):
            DepthResult(d, np.ones_like(d), "classic", 1.0, depth_std=bad)
    # a file whose depth_std was tampered with is refused on load
    np.savez(tmp_path / "t.npz", depth=d, depth_std=np.full((6, 5), -1.0, np.float32))
    with pytest.raises(HndrError, match="depth_std: contains negative"):
        load_depth_std(tmp_path / "t.npz")


def test_refine_classic_reports_depth_std_that_covers_the_truth(tmp_path):
    from hndr_classic.bundle import load_bundle
    from hndr_classic.explicit.api import refine_classic
    from hndr_classic.explicit.toy import make_toy_bundle
    from hndr_classic.result import RefineRequest

    make_toy_bundle(tmp_path / "toy.npz", shape=(96, 72), frames=12, seed=0)
    b = load_bundle(tmp_path / "toy.npz")
    res = refine_classic(b, RefineRequest(progress=False))
    assert res.depth_std is not None and res.depth_std.shape == res.depth.shape
    assert np.isfinite(res.depth_std).all() and (res.depth_std > 0).all()
    m = uncertainty_metrics(res.depth, res.depth_std, b.gt_depth)
    # on this 72-px-wide toy the error bar is wide (measured: all pixels within
    # 1 sigma); it must at least not be overconfident
    assert m["gt_within_2sigma"] >= 0.9
    # hndr evaluate's path: the same metrics from the saved file
    from compare.commands.bundle_tools import evaluate_depth

    save_result(tmp_path / "r.npz", res)
    ev = evaluate_depth(b, res.depth, frames=[1, 2], depth_std=load_depth_std(tmp_path / "r.npz"))
    assert ev["gt_within_1sigma"] == pytest.approx(m["gt_within_1sigma"], abs=1e-6)
    with pytest.raises(HndrError, match="depth_std: shape"):
        evaluate_depth(b, res.depth, frames=[1], depth_std=res.depth_std[:-1])
    off = refine_classic(b, RefineRequest(progress=False, overrides={"uncertainty": False}))
    assert off.depth_std is None
    np.testing.assert_array_equal(off.depth, res.depth)  # the estimate does not move the depth


def test_depth_std_does_not_move_the_depth_on_a_scene_with_edges(tmp_path):
    """On a scene where the plane sweep runs and the final solve measures the phone
    depth's error outside the sweep's edge windows, asking for depth_std or not
    gives the same depth (the windows were once kept only with depth_std, and an
    ``uncertainty=false`` run measured the error over the edges too)."""
    from hndr_classic.bundle import load_bundle
    from hndr_classic.explicit.api import refine_classic
    from hndr_classic.result import RefineRequest
    from hndr_classic.synth import SynthConfig
    from hndr_classic.synth.bundle import render_bundle

    b = load_bundle(render_bundle(SynthConfig("tabletop", num_frames=12, seed=5, scale=4),
                                  tmp_path / "t.npz"), warn=False)
    on = refine_classic(b, RefineRequest(progress=False))
    off = refine_classic(b, RefineRequest(progress=False, overrides={"uncertainty": False}))
    assert on.depth_std is not None and off.depth_std is None
    assert on.extras["search_accepted_fraction"] > 0   # the sweep ran and moved pixels
    assert on.extras["final_lidar_sigma_mm"] == off.extras["final_lidar_sigma_mm"]
    np.testing.assert_array_equal(off.depth, on.depth)


def test_report_uncertainty_section(tmp_path):
    from compare.report import reliability_curve, uncertainty_section

    rng = np.random.default_rng(2)
    gt = np.full((80, 60), 0.4)
    gt[:, 30:] = 0.3
    sig = np.full(gt.shape, 2e-3)
    est = gt + sig * rng.standard_normal(gt.shape)
    exp, obs = reliability_curve((est - gt).ravel(), sig.ravel())
    assert np.abs(obs - exp).max() < 0.03
    (tmp_path / "figures").mkdir()
    parts, figs = uncertainty_section(tmp_path / "figures", "b", est, sig, gt, "classic")
    assert len(figs) == 3 and all((tmp_path / f).stat().st_size > 1000 for f in figs)
    assert "within 1/2/3 sigma" in "".join(parts)


def test_level_sigma_is_the_gauge_posterior_with_its_own_sigmas():
    """With the gauge's own sigmas and a vote without scatter, the level's error
    bar is the posterior of two Gaussian opinions of the level, the phone depth's
    and the stored path's: ``(sigma_L^-2 + sigma_P^-2)^-1/2``."""
    from hndr_classic.explicit.config import load_config, uncertainty_level_sigma
    from hndr_classic.explicit.poses import gauge_path_share
    from hndr_classic.explicit.uncertainty import scale_log_sigma

    cfg = load_config()
    assert cfg.uncertainty_lidar_scale_sigma is None
    s_l = uncertainty_level_sigma(cfg)
    assert s_l == cfg.lidar_scale_sigma
    assert uncertainty_level_sigma(load_config(None, {"uncertainty_lidar_scale_sigma": 0})) == 0.0
    s_p = cfg.pose_sigma_rel
    z = np.full((40, 40), 0.4)
    w = gauge_path_share(s_l, s_p, float("inf"))
    got = scale_log_sigma(z, z.copy(), np.ones_like(z), 400, w, s_p, s_l)
    assert got == pytest.approx((s_l ** -2 + s_p ** -2) ** -0.5, rel=1e-9)
    # stored poses trusted (the path alone sets the level): the LiDAR's level
    # error does not enter, the path's does in full
    assert scale_log_sigma(z, z.copy(), np.ones_like(z), 400, 1.0, s_p, s_l) == pytest.approx(s_p)
    # without the LiDAR's level error only the vote's scatter and the path's share stay
    assert scale_log_sigma(z, z.copy(), np.ones_like(z), 400, w, s_p, 0.0) == pytest.approx(w * s_p)


@pytest.mark.parametrize("bad", [{"uncertainty_samples": 0}, {"uncertainty_samples": 10**6},
                                 {"uncertainty_lidar_scale_sigma": -1.0},
                                 {"uncertainty_lidar_scale_sigma": "0.01"},
                                 {"uncertainty_lidar_scale_sigma": True},
                                 {"uncertainty_lidar_scale_sigma": 2.0},
                                 {"uncertainty": "yes"}, {"uncertainty_max_pixels": 3}])
def test_uncertainty_config_bounds(bad, tmp_path):
    import json

    from hndr_classic.errors import ConfigError
    from hndr_classic.explicit.config import load_config

    p = tmp_path / "c.json"
    p.write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match=next(iter(bad))):
        load_config(p)


def test_mode_shape_variance_is_the_gauge_move_with_the_level_pinned():
    """Draws of the inverse-depth / rotation mode ``v`` with the depth level pinned
    (``u = -v``), applied as the gauge applies them to the photometric share of
    the depth (divide by ``exp(u)``, then add ``v / z_ref`` to the inverse depth):
    their spread is :func:`mode_shape_variance` (first order), zero at ``z_ref``."""
    from hndr_classic.explicit.uncertainty import mode_shape_variance

    rng = np.random.default_rng(3)
    z = np.linspace(0.2, 0.66, 24)[:, None] * np.ones((1, 5))
    share = np.linspace(0.3, 1.0, 5)[None, :] * np.ones((24, 1))
    z_ref, sigma_v = 0.4, 0.01
    moved = []
    for v in rng.normal(0.0, sigma_v, 4000):
        u = -v
        z1 = z * (1.0 + share * (np.exp(-u) - 1.0))
        dgamma = v / z_ref
        moved.append(z1 + share * (z1 / (1.0 + dgamma * z1) - z1) - z)
    sd_mc = np.std(np.array(moved), axis=0)
    sd = np.sqrt(mode_shape_variance(z, share, z_ref, sigma_v))
    far = np.abs(z / z_ref - 1.0) > 0.1
    np.testing.assert_allclose(sd[far], sd_mc[far], rtol=0.06)
    assert sd[np.argmin(np.abs(z[:, 0] - z_ref)), 0] < 0.1 * sd.max()
    # 4 mm at 0.66 m with full share: the tilt a 1 % mode error leaves on a tabletop
    assert sd[-1, -1] == pytest.approx(0.66 * 0.65 * 0.01, rel=1e-6)


def test_sweep_tie_term_is_sharp_away_from_edges_and_still_covers_them(tmp_path):
    """A tabletop with depth edges (480x360, 8 frames, realistic tracking error):
    with the phone depth's likelihood in the sweep's posterior the error bars
    rank the errors (removing the 20 % largest sigma removes >= 40 % of the MAE,
    AUSE < 2.5 mm; measured 51.5 % and 1.99 mm, without the likelihood 32.6 % and
    3.20 mm) and near the edges still cover the truth (within 2 sigma >= 0.85;
    measured 0.909)."""
    from hndr_classic.bundle import load_bundle
    from hndr_classic.explicit.api import refine_classic
    from hndr_classic.result import RefineRequest
    from hndr_classic.synth import SynthConfig, render_bundle

    b = load_bundle(render_bundle(SynthConfig("tabletop", num_frames=8, seed=5, scale=4),
                                  tmp_path / "t.npz"))
    res = refine_classic(b, RefineRequest(progress=False))
    m = uncertainty_metrics(res.depth, res.depth_std, b.gt_depth)
    assert m["gt_mae_drop20_pct"] >= 40.0
    assert m["gt_ause_mm"] < 2.5
    assert m["gt_within_2sigma_near_edge"] >= 0.85
    assert 0.6 <= m["gt_within_1sigma"] <= 0.9


def test_image_trend_basis_columns_and_range():
    from hndr_classic.explicit.uncertainty import image_trend_basis

    rows = np.array([0, 9, 0, 9, 4])
    cols = np.array([0, 0, 19, 19, 10])
    A = image_trend_basis(rows, cols, (10, 20), 2)
    assert A.shape == (5, 6)
    # corners at +-1, columns 1, x, y, x^2, xy, y^2
    np.testing.assert_allclose(A[3], [1, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(A[1], [1, -1, 1, 1, -1, 1])
    np.testing.assert_allclose(A[4, 1:3], [2 * 10 / 19 - 1, 2 * 4 / 9 - 1])
    assert image_trend_basis(rows, cols, (10, 20), 0).shape == (5, 1)
    assert image_trend_basis(rows, cols, (10, 20), 1).shape == (5, 3)
    with pytest.raises(ValueError, match="degree"):
        image_trend_basis(rows, cols, (10, 20), 3)


def test_robust_trend_residual_removes_a_quadratic_and_ignores_outliers():
    from hndr_classic.explicit.uncertainty import image_trend_basis, robust_trend_residual

    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(np.ones((60, 80), bool))
    A = image_trend_basis(rows, cols, (60, 80), 2)
    trend = A @ np.array([1e-3, 4e-3, -2e-3, 3e-3, 1e-3, -5e-3])
    noise = rng.normal(0, 1e-3, trend.shape)
    v = trend + noise
    # a tenth of the pixels far off (a depth edge's band): Huber weights keep them
    # from bending the fit
    bad = rng.random(v.shape) < 0.1
    v[bad] += 0.05
    e = robust_trend_residual(v, A)
    np.testing.assert_allclose(e[~bad], noise[~bad], atol=4e-4)
    with pytest.raises(ValueError, match="A must be"):
        robust_trend_residual(v, A[:10])


def test_lidar_noise_var_measures_the_per_cell_error_about_a_smooth_field():
    # the difference z - Z_lidar = a smooth pose-like bowl (a few mm) + the phone
    # depth's own per-pixel error (1.5 mm): the LiDAR's own part is what is
    # measured; degree 0 (the median only, as before) takes the bowl in too
    from hndr_classic.explicit.uncertainty import lidar_noise_var

    rng = np.random.default_rng(1)
    H, W = 90, 120
    y, x = np.mgrid[0:H, 0:W]
    xn, yn = 2 * x / (W - 1) - 1, 2 * y / (H - 1) - 1
    z_lidar = 0.4 + rng.normal(0, 1.5e-3, (H, W))
    z = np.full((H, W), 0.4) + 4e-3 * (xn ** 2 + 0.5 * yn ** 2) + 2e-3 * xn
    share = np.ones((H, W))
    sigma = np.sqrt(lidar_noise_var(z, z_lidar, share))
    assert sigma == pytest.approx(1.5e-3, rel=0.05)
    sigma0 = np.sqrt(lidar_noise_var(z, z_lidar, share, trend_degree=0))
    assert sigma0 > 1.5 * 1.5e-3
    # too few photometric pixels: no measurement
    assert lidar_noise_var(z, z_lidar, np.zeros((H, W))) is None
    # a trend needs image coordinates; flat samples take the median only
    with pytest.raises(ValueError, match="needs"):
        lidar_noise_var(z.ravel(), z_lidar.ravel(), share.ravel())
    assert lidar_noise_var(z.ravel(), z_lidar.ravel(), share.ravel(), trend_degree=0) == \
        pytest.approx(sigma0 ** 2)
