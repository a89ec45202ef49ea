"""The ``official`` preset's elements, each against a hand-computed value, and the
pose refinement's parametrisation."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hndr_classic.bundle import load_bundle  # noqa: E402
from hndr_classic.lidar import z_avg  # noqa: E402
from hndr_classic.result import RefineRequest  # noqa: E402
from hndr_neural.api import refine_neural  # noqa: E402
from hndr_neural.config import load_config  # noqa: E402
from hndr_neural.data import build_frame_data  # noqa: E402
from hndr_neural.geometry import sample_patches_window_zero  # noqa: E402
from hndr_neural.model import (  # noqa: E402
    OffsetMLP,
    median_filter,
    normalise_pixels,
    positional_encoding,
    texture_confidence,
)
from hndr_neural.synthetic import make_planes_bundle  # noqa: E402
from hndr_neural.train import (  # noqa: E402
    DepthModel,
    Trainer,
    band_weights,
    pose_prior_sigmas,
    relative_poses,
    sample_centres,
)

FAST = {"num_samples": 256, "num_threads": 1}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("off") / "b.npz"
    make_planes_bundle(path, num_frames=4, image_shape=(48, 36), depth_shape=(32, 24),
                       baseline_mm=20.0, seed=5)
    return load_bundle(path)


def test_official_preset_is_the_codes_elements_and_paper_the_texts():
    o, p, q = load_config("official"), load_config("paper"), load_config("quick")
    code = {
        ("train", "loss_weights"): "uniform", ("confidence", "sample"): "patch",
        ("confidence", "median_size"): 11, ("confidence", "median_padding"): "zero",
        ("model", "pe_pi"): False, ("model", "coord_norm"): "code",
        ("model", "rgb_source"): "reference", ("model", "bias_init"): "default",
        ("recon", "jitter"): True, ("train", "out_of_bounds"): "zero",
        ("train", "sample_region"): "code", ("train", "refined_intrinsics"): "code",
        ("confidence", "init_borders"): "valid", ("confidence", "pool_scaling"): False,
    }
    for (sec, key), val in code.items():
        assert getattr(getattr(o, sec), key) == val, (sec, key)
        assert getattr(getattr(p, sec), key) != val, (sec, key)   # paper: the text / ours
    assert not o.train.refine_poses and not p.train.refine_poses
    assert o.train.lr == p.train.lr == 5e-5 and o.train.epochs == 200
    assert p.confidence.median_size == 5 and p.model.pe_pi
    assert q.model == p.model and q.confidence == p.confidence
    # the patch loss: fixed weights in the paper's text and the code, adaptive in quick
    assert o.train.support == p.train.support == "fixed" and q.train.support == "adaptive"
    # centred patches in the paper and the code, shiftable windows in quick
    assert o.train.windows == p.train.windows == "centred" and q.train.windows == "shiftable"
    # the LiDAR weight's lower bound: alpha (paper, code; alpha throughout anyway),
    # scaled down by the phone depth's blur variance in quick
    assert o.train.lidar_floor == p.train.lidar_floor == "alpha"
    assert q.train.lidar_floor == "blur_scaled"


def test_positional_encoding_with_and_without_pi():
    p = torch.tensor([[0.5]], dtype=torch.float64)
    code = positional_encoding(p, 2, True, with_pi=False)[0].tolist()
    assert code == pytest.approx([0.5, math.sin(0.5), math.cos(0.5), math.sin(1.0), math.cos(1.0)])
    paper = positional_encoding(p, 2, True, with_pi=True)[0].tolist()
    assert paper == pytest.approx([0.5, 1.0, 0.0, 0.0, -1.0], abs=1e-12)


def test_coordinate_normalisation_code_is_swapped():
    u, v = torch.tensor([359.0]), torch.tensor([479.0])
    un, vn = normalise_pixels(u, v, (480, 360), "code")
    assert float(un) == pytest.approx(359 / 479) and float(vn) == pytest.approx(479 / 359)
    un, vn = normalise_pixels(u, v, (480, 360), "wh")
    assert float(un) == pytest.approx(1.0) and float(vn) == pytest.approx(1.0)


@torch.no_grad()
def test_confidence_patch_average_unnormalised_gaussian_zero_padded():
    cfg = load_config("official")
    c0 = 0.01
    model = DepthModel(cfg, np.full((40, 30), c0, np.float32)).double()
    g1 = sum(math.exp(-d * d / (2 * 2.2**2)) for d in range(-5, 6))     # sigma = K / 5
    inside = float(model.confidence_at(torch.tensor([15.0], dtype=torch.float64),
                                       torch.tensor([20.0], dtype=torch.float64)))
    assert inside == pytest.approx(c0 * g1 * g1 / 121, rel=1e-6)
    assert g1 * g1 / 121 == pytest.approx(0.2455, abs=5e-4)   # "about 0.245 x C"
    half = sum(math.exp(-d * d / (2 * 2.2**2)) for d in range(0, 6))
    corner = float(model.confidence_at(torch.zeros(1, dtype=torch.float64),
                                       torch.zeros(1, dtype=torch.float64)))
    assert corner == pytest.approx(c0 * half * half / 121, rel=1e-6)   # zeros outside
    # relu after the average: a negative average gives 0, not a mean of relus
    neg = DepthModel(cfg, np.full((40, 30), -c0, np.float32)).double()
    assert float(neg.confidence_at(torch.tensor([15.0], dtype=torch.float64),
                                   torch.tensor([20.0], dtype=torch.float64))) == 0.0
    point = DepthModel(load_config("paper"), np.full((40, 30), c0, np.float32)).double()
    assert float(point.confidence_at(torch.tensor([15.0], dtype=torch.float64),
                                     torch.tensor([20.0], dtype=torch.float64))) == pytest.approx(c0)


def test_zero_padded_patch_sampler_matches_hand_values_and_grid_sample():
    img = torch.ones((4 * 5, 1), dtype=torch.float64)
    def at(u, v):
        return float(sample_patches_window_zero(img, (4, 5), torch.tensor([u], dtype=torch.float64),
                                                torch.tensor([v], dtype=torch.float64), 1)[0][0, 0, 0])
    assert at(-0.5, 1.0) == pytest.approx(0.5)       # half of the neighbours outside
    assert at(-0.5, -0.5) == pytest.approx(0.25)
    assert at(-1.5, 1.0) == 0.0 and at(4.25, 1.0) == pytest.approx(0.75)
    assert at(float("nan"), 1.0) == 0.0
    rng = np.random.default_rng(0)
    image = torch.as_tensor(rng.random((9, 7, 2)))
    u = torch.as_tensor(rng.uniform(-4, 10, 50))
    v = torch.as_tensor(rng.uniform(-4, 12, 50))
    got, _ = sample_patches_window_zero(image.reshape(63, 2), (9, 7), u, v, 3)
    off = torch.arange(-1, 2, dtype=torch.float64)
    uu = (u[:, None, None] + off[None, None, :]).expand(50, 3, 3)
    vv = (v[:, None, None] + off[None, :, None]).expand(50, 3, 3)
    grid = torch.stack([2 * uu / 6 - 1, 2 * vv / 8 - 1], dim=-1).reshape(1, 50, 9, 2)
    ref = torch.nn.functional.grid_sample(image.permute(2, 0, 1)[None], grid, mode="bilinear",
                                          padding_mode="zeros", align_corners=True)
    np.testing.assert_allclose(got.numpy(), ref[0].permute(1, 2, 0).numpy(), atol=1e-12)


def test_median_filter_zero_padding():
    x = torch.ones((5, 5), dtype=torch.float64)
    z = median_filter(x, 3, padding="zero")
    assert float(z[0, 0]) == 0.0          # corner: 4 ones, 5 zeros
    assert float(z[0, 2]) == 1.0          # edge: 6 ones, 3 zeros
    assert torch.equal(median_filter(x, 3, padding="reflect"), x)
    z11 = median_filter(torch.ones((30, 30), dtype=torch.float64), 11, padding="zero")
    assert float(z11[0, 0]) == 0.0 and float(z11[0, 5]) == 1.0 and float(z11[15, 15]) == 1.0


def test_bias_initialisation():
    torch.manual_seed(0)
    code = OffsetMLP(load_config("official").model)
    ours = OffsetMLP(load_config("paper").model)
    first = code.net[0]
    bound = 1 / math.sqrt(first.in_features)
    assert float(first.bias.detach().abs().max()) <= bound and float(first.bias.detach().abs().max()) > 0.5 * bound
    assert all(float(m.bias.detach().abs().max()) == 0.0 for m in ours.net if isinstance(m, torch.nn.Linear))


def test_uniform_loss_weights_and_code_sample_region(bundle):
    cfg = load_config("official", overrides={**FAST, "pool": 1})
    tr = Trainer(build_frame_data(bundle, [1, 2, 3]), cfg, progress=False)
    assert tr.weights.shape == (121,) and torch.allclose(tr.weights, torch.full((121,), 1 / 121))
    g = torch.Generator()
    g.manual_seed(0)
    u, v, _ = sample_centres(g, 20000, (20, 30), 5.0, "code")
    assert float(u.min()) >= 5 and float(u.max()) < 25 and float(u.max()) > 24.9   # up to W - m
    g.manual_seed(0)
    u2, _, _ = sample_centres(g, 20000, (20, 30), 5.0, "inside")
    assert float(u2.max()) <= 24.0


def test_texture_confidence_valid_borders_match_the_codes_pipeline():
    """Unpadded edge filter (summed over RGB), floor max-pool, unpadded blur,
    nearest stretch: the same steps written with torch ops."""
    cfg = load_config("official").confidence
    cfg.blur_taps, cfg.blur_sigma = 5, 2.0
    img = np.random.default_rng(1).integers(0, 255, size=(61, 45, 3)).astype(np.uint8)
    got = texture_confidence(img, cfg)
    F = torch.nn.functional
    x = torch.as_tensor(img, dtype=torch.float64).permute(2, 0, 1)[None] / 255
    edge = -torch.ones((1, 3, 3, 3), dtype=torch.float64)
    edge[0, :, 1, 1] = 8
    e = F.max_pool2d(torch.abs(F.conv2d(x, edge)), 4)
    d = np.arange(5) - 2.0
    g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / 8.0)
    b = F.conv2d(e, torch.as_tensor(g)[None, None])
    up = F.interpolate(b, (61, 45))[0, 0].numpy()
    ref = 1e-5 + 0.02 * up / up.max()
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-7)


def test_official_reconstruction_jitter_and_notebook_grid(bundle):
    cfg = load_config("official", overrides={**FAST, "pool": 1, "epochs": 1})
    tr = Trainer(build_frame_data(bundle, [1, 2, 3]), cfg, seed=2, progress=False)
    tr.train()
    z0 = z_avg(bundle)
    d1, _, _ = tr.reconstruct(z0)
    d2, _, _ = tr.reconstruct(z0)
    np.testing.assert_array_equal(d1, d2)                  # seeded jitter
    tr.cfg.recon.jitter = False
    d3, _, _ = tr.reconstruct(z0)
    assert 0 < np.abs(d1 - d3).max() < 1e-3                # jitter moves the query a little
    # Notebook grid: with C = 0 the output is Z sampled on the corner-aligned grid and
    # resized back; a linear Z survives both exactly.
    with torch.no_grad():
        tr.model.confidence.zero_()
    tr.cfg.recon.grid, tr.cfg.recon.rows, tr.cfg.recon.cols = "notebook", 24, 18
    ramp = (0.3 + 0.002 * np.arange(48)[:, None] + 0.001 * np.arange(36)[None, :]).astype(np.float32)
    d4, _, off = tr.reconstruct(ramp)
    assert d4.shape == (48, 36)
    np.testing.assert_allclose(d4, ramp, atol=2e-6)
    np.testing.assert_allclose(off, 0.0, atol=2e-6)


def test_pose_correction_parametrisation_and_prior_sigmas(bundle):
    cfg = load_config("quick", overrides={**FAST, "refine_poses": True})
    data = build_frame_data(bundle, [1, 2, 3], dtype=torch.float64)
    sig = pose_prior_sigmas(data, cfg)
    base = np.linalg.norm(data.T_qry_from_ref[:, :3, 3].numpy(), axis=1)
    np.testing.assert_allclose(sig[:, 0], 1e-4 + 0.03 * base)    # 0.1 mm + 3 % of baseline
    np.testing.assert_allclose(sig[:, 1], math.radians(0.01))
    model = DepthModel(cfg, np.zeros(data.shape, np.float32), sig).double()
    T, Tinv = relative_poses(model, data, 2)
    assert torch.equal(T, data.T_qry_from_ref[2])              # zero correction = stored
    with torch.no_grad():
        model.pose_delta[2].copy_(torch.tensor([1.0, 0, 0, 0, 0, 2.0]))
    with torch.no_grad():
        T, Tinv = relative_poses(model, data, 2)
    w = 2 * math.radians(0.01)
    C = np.array([[1 - w * w / 2, -w, 0, sig[2, 0]], [w, 1 - w * w / 2, 0, 0], [0, 0, 1, 0],
                  [0, 0, 0, 1]])
    np.testing.assert_allclose(T.numpy(), C @ data.T_qry_from_ref[2].numpy(), atol=1e-12)
    np.testing.assert_allclose((T @ Tinv).numpy(), np.eye(4), atol=1e-12)
    assert float(model.pose_prior(2).detach()) == pytest.approx(0.5 * 5)
    assert float(model.pose_prior(0).detach()) == 0.0


def test_coarse_to_fine_band_weights():
    cfg = load_config("quick", overrides={"pose_warmup_epochs": 6})
    np.testing.assert_allclose(band_weights(cfg, 0).numpy(), 0.0)
    np.testing.assert_allclose(band_weights(cfg, 3).numpy(), [1, 1, 1, 0, 0, 0])
    np.testing.assert_allclose(band_weights(cfg, 2.5).numpy()[2], 0.5, atol=1e-6)
    assert band_weights(cfg, 6) is None


def test_refine_poses_writes_refined_relative_poses(bundle):
    res = refine_neural(bundle, RefineRequest(
        preset="quick", overrides={**FAST, "epochs": 2, "refine_poses": True}, progress=False))
    T = res.T_qry_from_ref
    assert T.dtype == np.float64 and T.shape == (bundle.num_frames, 4, 4)
    np.testing.assert_array_equal(T[0], np.eye(4))
    stored = np.stack([bundle.T_qry_from_ref(i) for i in range(bundle.num_frames)])
    dt = np.linalg.norm(T[:, :3, 3] - stored[:, :3, 3], axis=1)
    assert dt[1:].max() > 0                                   # the poses were learned
    sig = 1e-4 + 0.03 * np.linalg.norm(stored[:, :3, 3], axis=1)
    assert (dt <= 5 * np.sqrt(3) * sig).all()                 # and stayed in the prior
    np.testing.assert_allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (bundle.num_frames, 3, 3)), atol=1e-9)
    off = refine_neural(bundle, RefineRequest(preset="quick", overrides={
        **FAST, "epochs": 1, "refine_poses": False}, progress=False))
    assert off.T_qry_from_ref is None  # hndr refine then writes the stored poses


def test_harness_ablations_offer_presets_and_pose_refinement():
    from compare.ablations import ABLATIONS, parse_ablations, variant_job
    from compare.harness import Job

    assert parse_ablations(["presets,poses"]) == ["presets", "poses"]
    base = Job("b.npz", "b", "neural", "hndr_neural.api:refine_neural", preset="quick")
    jobs = [variant_job(base, ABLATIONS["presets"], v, 30) for v in ABLATIONS["presets"].variants]
    assert [j.preset for j in jobs] == ["official", "paper", "quick"]
    assert len({j.key("f") for j in jobs}) == 3           # distinct cache entries
    refined = variant_job(base, ABLATIONS["poses"], ABLATIONS["poses"].variants[1], 30)
    assert dict(refined.overrides) == {"refine_poses": True} and refined.preset == "quick"
    for name in ("quick", "paper", "official"):          # every preset accepts the override
        assert load_config(name, overrides=dict(refined.overrides)).train.refine_poses


def test_support_ablation_is_the_mlp_patch_weighting():
    from compare.ablations import ABLATIONS
    from hndr_classic.errors import ConfigError
    from hndr_classic.explicit.config import load_config as classic_config

    v = {x.label: dict(x.overrides) for x in ABLATIONS["support"].variants}
    assert v == {"fixed": {"support": "fixed"}, "adaptive": {"support": "adaptive"}}
    for name in ("quick", "paper", "official"):
        assert load_config(name, overrides=v["adaptive"]).train.support == "adaptive"
        assert load_config(name, overrides=v["fixed"]).train.support == "fixed"
    with pytest.raises(ConfigError):             # the harness reports "not supported"
        classic_config(overrides=v["adaptive"])
    with pytest.raises(ConfigError, match="train.support"):
        load_config("quick", overrides={"support": "bilateral"})


def test_fast_zero_padded_paths_equal_the_masked_sampler():
    from hndr_neural.geometry import gaussian_patch_mean, sample_patches_zero_padded
    rng = np.random.default_rng(3)
    img = torch.tensor(rng.random((20 * 16, 3)), dtype=torch.float64, requires_grad=True)
    u = torch.as_tensor(rng.uniform(-8, 24, 300), dtype=torch.float64).requires_grad_()
    v = torch.as_tensor(rng.uniform(-8, 28, 300), dtype=torch.float64).requires_grad_()
    a, _ = sample_patches_window_zero(img, (20, 16), u, v, 5)
    b, _ = sample_patches_zero_padded(img, (20, 16), u, v, 5)
    ga = torch.autograd.grad(a.sum(), (img, u, v))
    gb = torch.autograd.grad(b.sum(), (img, u, v))
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-10)
    g1 = torch.as_tensor(np.exp(-np.arange(-2, 3) ** 2 / (2 * 1.0**2)))
    m = img[:, 0]
    fast = gaussian_patch_mean(m, (20, 16), u, v, g1)
    slow = (sample_patches_window_zero(m[:, None], (20, 16), u, v, 5)[0][..., 0]
            * (g1[:, None] * g1[None, :]).reshape(-1)).mean(dim=-1)
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.autograd.grad(fast.sum(), (img, u, v)),
                               torch.autograd.grad(slow.sum(), (img, u, v)), rtol=0, atol=1e-10)


def test_one_window_serves_the_image_patch_and_the_confidence_patch():
    """The training step computes the reference patches' window once and passes it
    to the confidence patch mean: same values and gradients as computing it twice;
    a window of another map shape or patch size is refused."""
    from hndr_neural.geometry import (gaussian_patch_mean, sample_patches_zero_padded,
                                      zero_padded_window)
    rng = np.random.default_rng(5)
    img = torch.tensor(rng.random((20 * 16, 3)), dtype=torch.float64)
    conf = torch.tensor(rng.random(20 * 16), dtype=torch.float64, requires_grad=True)
    u = torch.as_tensor(rng.uniform(-8, 24, 200), dtype=torch.float64).requires_grad_()
    v = torch.as_tensor(rng.uniform(-8, 28, 200), dtype=torch.float64).requires_grad_()
    g1 = torch.as_tensor(np.exp(-np.arange(-2, 3) ** 2 / 2.0))
    win = zero_padded_window(u, v, (20, 16), 5)
    assert 0 < len(win.edge) < 200                       # both kinds of window occur
    shared = (sample_patches_zero_padded(img, (20, 16), u, v, 5, window=win)[0].sum()
              + gaussian_patch_mean(conf, (20, 16), u, v, g1, window=win).sum())
    own = (sample_patches_zero_padded(img, (20, 16), u, v, 5)[0].sum()
           + gaussian_patch_mean(conf, (20, 16), u, v, g1).sum())
    torch.testing.assert_close(shared, own, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.autograd.grad(shared, (conf, u, v)),
                               torch.autograd.grad(own, (conf, u, v)), rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="window"):
        gaussian_patch_mean(conf, (16, 20), u, v, g1, window=win)
    with pytest.raises(ValueError, match="window"):
        sample_patches_zero_padded(img, (20, 16), u, v, 3, window=win)


def test_windows_ablation_and_config():
    """``--ablate windows``: the MLP's ``train.windows`` and the explicit sweep's
    minimum filter, each under its own key; a bad value is a one-line error."""
    from compare.ablations import ABLATIONS, parse_ablations, variant_job
    from compare.harness import Job
    from hndr_classic.errors import ConfigError
    from hndr_classic.explicit.config import load_config as classic_config
    from hndr_neural.config import load_config as neural_config

    assert parse_ablations(["windows"]) == ["windows"]
    abl = ABLATIONS["windows"]
    want = {"classic": {"centred": {"search_shift_px": 1}, "shiftable": {"search_shift_px": 3}},
            "neural": {"centred": {"windows": "centred"}, "shiftable": {"windows": "shiftable"}}}
    for method, per in want.items():
        base = Job(bundle="b.npz", bundle_key="b", method=method, target="m:f")
        got = {x.label: dict(variant_job(base, abl, x, 8).overrides) for x in abl.variants}
        assert got == per
    assert neural_config("quick", None, {"windows": "centred"}).train.windows == "centred"
    assert classic_config(overrides={"search_shift_px": 1}).search_shift_px == 1
    # the explicit default is the shiftable variant
    assert classic_config().search_shift_px == 3
    with pytest.raises(ConfigError, match="train.windows"):
        neural_config("quick", None, {"windows": "sliding"})
