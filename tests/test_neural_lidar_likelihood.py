"""The MLP's measured LiDAR weight (``train.lidar_weight = "measured"``,
hndr_neural/lidar_likelihood.py): its formulas by hand, and a short training run
that measures it, uses it and resumes it."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hndr_classic.bundle import load_bundle  # noqa: E402
from hndr_classic.errors import ConfigError, HndrError  # noqa: E402
from hndr_classic.lidar import z_avg  # noqa: E402
from hndr_neural.config import load_config  # noqa: E402
from hndr_neural.data import build_frame_data  # noqa: E402
from hndr_neural.lidar_likelihood import (  # noqa: E402
    LidarLikelihood,
    alpha_map,
    edge_pixels,
    effective_frames,
    kish_rho,
    phone_depth_sigma,
)
from hndr_neural.synthetic import make_planes_bundle  # noqa: E402
from hndr_neural.train import Trainer, epoch_generator, training_step  # noqa: E402

FAST = {"num_samples": 512, "num_threads": 1}


def _lik(**kw) -> LidarLikelihood:
    base = dict(sigma_e2=1e-4, sigma_l_m=1e-3, rho=0.1, q_eff=4.0, footprint_px=25.0,
                blur_px=2.0, alpha_flat=1.0, pixels=500)
    base.update(kw)
    return LidarLikelihood(**base)


# ------------------------------------------------------------------ formulas
def test_kish_rho_hand_value_and_limits():
    # sums (4, 6): f = mean(16, 36) / mean(1 + 9, 4 + 16) = 26 / 15, rho = f - 1 (k = 2)
    assert kish_rho(np.array([[1.0, 2.0], [3.0, 4.0]])) == pytest.approx(26 / 15 - 1)
    rng = np.random.default_rng(0)
    c = rng.standard_normal(200_000)
    assert kish_rho(np.stack([c, c, c])) == pytest.approx(1.0)
    indep = rng.standard_normal((6, 200_000))
    assert kish_rho(indep) < 0.01
    # b_q = a c + sqrt(1 - a^2) e_q has pairwise correlation a^2
    a = math.sqrt(0.3)
    mixed = a * c + math.sqrt(1 - a * a) * indep
    assert kish_rho(mixed) == pytest.approx(0.3, abs=0.01)
    assert kish_rho(np.zeros((3, 10))) == 0.0 and kish_rho(np.ones((1, 10))) == 0.0
    with pytest.raises(ValueError, match="scores"):
        kish_rho(np.ones(5))


def test_effective_frames():
    assert effective_frames(29, 0.0) == 29
    assert effective_frames(29, 1.0) == pytest.approx(1.0)
    assert effective_frames(29, 0.1) == pytest.approx(29 / 3.8)


def test_alpha_map_hand_values():
    # kappa = 1e-4 / (4 * 25) = 1e-6; alpha = kappa / (1e-6 + v_b)
    lik = _lik()
    v_b = np.array([[0.0, 3e-6]])
    assert alpha_map(lik, v_b, 0.01) == pytest.approx(np.array([[1.0, 0.25]]))
    assert alpha_map(lik, v_b, 0.5) == pytest.approx(np.array([[1.0, 0.5]]))   # the floor
    assert alpha_map(lik, np.array([[-1.0]]), 0.0) == pytest.approx(np.array([[1.0]]))


def test_edge_pixels_follow_the_step():
    z = np.full((40, 60), 0.5)
    z[:, 30:] = 0.6          # a 10 cm step at column 30, 20 % of the near depth
    near = edge_pixels(z, blur_px=2.0)          # window radius 6 px
    assert near[:, 24:36].all()
    assert not near[:, :23].any() and not near[:, 37:].any()
    assert not edge_pixels(np.full((20, 20), 0.5) + 0.01 * np.arange(20)[None] / 20, 2.0).any()


def test_phone_depth_sigma_is_robust():
    rng = np.random.default_rng(1)
    r = 0.002 * rng.standard_normal(20_000)
    r[:200] = 0.5                                    # 1 % gross outliers
    assert phone_depth_sigma(0.4 + r + 0.003, np.full(r.shape, 0.4)) == pytest.approx(0.002, rel=0.05)
    assert phone_depth_sigma(np.ones(99), np.zeros(99)) is None


def test_phone_depth_sigma_about_the_low_order_trend():
    # scattered distinct pixels of a 120x160 image: 1 mm noise on a smooth 6 mm
    # bowl-and-tilt field (a pose error's imprint), 2 % gross outliers
    rng = np.random.default_rng(4)
    shape = (120, 160)
    idx = rng.choice(shape[0] * shape[1], 3000, replace=False)
    rows, cols = idx // shape[1], idx % shape[1]
    x = 2.0 * cols / (shape[1] - 1) - 1.0
    y = 2.0 * rows / (shape[0] - 1) - 1.0
    field = 0.003 * (x * x + y * y) + 0.002 * x - 0.001 * y * x
    noise = 0.001 * rng.standard_normal(idx.size)
    noise[:60] = 0.2
    z_avg = np.full(idx.size, 0.5)
    z = z_avg + field + noise
    flat = phone_depth_sigma(z, z_avg)
    trend = phone_depth_sigma(z, z_avg, pixels=(rows, cols, shape), trend_degree=2)
    assert trend == pytest.approx(0.001, rel=0.08)
    assert flat > 1.5 * trend                       # the field read as per-cell error
    # a field of degree 1 is taken off by degree 1 already
    tilt = z_avg + 0.004 * x + noise
    assert phone_depth_sigma(tilt, z_avg, pixels=(rows, cols, shape),
                             trend_degree=1) == pytest.approx(0.001, rel=0.08)
    with pytest.raises(ValueError, match="positions"):
        phone_depth_sigma(z, z_avg, trend_degree=2)
    with pytest.raises(ValueError, match="same size"):
        phone_depth_sigma(z[:-1], z_avg)


def test_likelihood_state_round_trip_and_bad_states():
    lik = _lik()
    assert LidarLikelihood.from_state(lik.state()) == lik
    bad = lik.state()
    del bad["rho"]
    with pytest.raises(HndrError, match="fields"):
        LidarLikelihood.from_state(bad)
    for value in (float("nan"), True, "0.1"):
        st = lik.state()
        st["rho"] = value
        with pytest.raises(HndrError, match="lidar_likelihood.rho"):
            LidarLikelihood.from_state(st)


def test_config_checks():
    with pytest.raises(ConfigError, match="lidar_weight"):
        load_config("quick", overrides={"lidar_weight": "often"})
    with pytest.raises(ConfigError, match="lidar_weight_start"):
        load_config("quick", overrides={"lidar_weight_start": 1.5})
    for bad in (3, -1, True, 1.5):
        with pytest.raises(ConfigError, match="lidar_noise_trend_degree"):
            load_config("quick", overrides={"lidar_noise_trend_degree": bad})
    assert load_config("quick").train.lidar_weight == "measured"
    assert load_config("quick").train.robust == "cauchy"
    assert load_config("paper").train.robust == "none" == load_config("official").train.robust
    with pytest.raises(ConfigError, match="train.robust"):
        load_config("quick", overrides={"robust": "huber"})
    with pytest.raises(ConfigError, match="robust_scale"):
        load_config("quick", overrides={"robust_scale": 0.0})
    assert load_config("paper").train.lidar_weight == "alpha"
    assert load_config("official").train.lidar_weight == "alpha"


# ------------------------------------------------------------------ training
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("lidarlik") / "b.npz"
    make_planes_bundle(path, num_frames=8, image_shape=(96, 72), depth_shape=(64, 48),
                       baseline_mm=15.0, seed=5)
    return load_bundle(path)


def _trainer(bundle, tmp_path=None, resume=False, **over):
    cfg = load_config("quick", overrides={**FAST, "epochs": 4, "lidar_weight": "measured",
                                          **over})
    data = build_frame_data(bundle, list(range(1, bundle.num_frames)), 1)
    return Trainer(data, cfg, seed=0, progress=False, z_lidar=z_avg(bundle), work_dir=tmp_path,
                   resume=resume)


def test_a_constant_weight_map_is_alpha(bundle):
    """The per-sample weight path gives the same loss as ``alpha`` when the map is
    constant at ``alpha`` (same draws)."""
    tr = _trainer(bundle, alpha=0.37)
    flat = torch.full((96 * 72,), 0.37, dtype=tr.data.K.dtype)
    a = training_step(tr.model, tr.data, 2, tr.cfg, epoch_generator(0, 0), tr.weights,
                      tr.win_offsets)
    b = training_step(tr.model, tr.data, 2, tr.cfg, epoch_generator(0, 0), tr.weights,
                      tr.win_offsets, alpha_map=flat)
    assert a is not None and b is not None
    assert float(b.loss.detach()) == pytest.approx(float(a.loss.detach()), rel=1e-9)
    c = training_step(tr.model, tr.data, 2, tr.cfg, epoch_generator(0, 0), tr.weights,
                      tr.win_offsets, alpha_map=2 * flat)
    assert c is not None and float(c.loss.detach()) > float(a.loss.detach())


def test_training_measures_and_uses_the_weight(bundle, tmp_path):
    tr = _trainer(bundle, tmp_path)
    rows = tr.train()
    lik = tr.lidar_likelihood
    assert lik is not None and tr.alpha_map is not None
    # measured at epoch 2 of 4: the first two rows have no measurement yet
    assert [math.isnan(r["alpha_measured"]) for r in rows] == [True, True, False, False]
    assert rows[-1]["lidar_sigma_mm"] == pytest.approx(1e3 * lik.sigma_l_m)
    assert 0.0 <= lik.rho <= 1.0 and 1.0 <= lik.q_eff <= 7.0
    assert lik.sigma_l_m > 0 and lik.sigma_e2 > 0 and lik.pixels >= 100
    # the map: the likelihood of the measured inputs, over quick's floor (alpha scaled
    # by sigma_L^2 / (sigma_L^2 + v_b): alpha on smooth surfaces, less over the depth
    # edge, the blur's own variance)
    assert tr.cfg.train.lidar_floor == "blur_scaled"
    amap = tr.alpha_map.numpy().reshape(96, 72)
    z_work, blur_px, v_b = tr._phone_depth_maps()
    kappa = lik.sigma_e2 / (lik.q_eff * lik.footprint_px)
    total = lik.sigma_l_m ** 2 + v_b
    floor = tr.cfg.train.alpha * lik.sigma_l_m ** 2 / total
    want = np.maximum(kappa / total, floor)
    assert amap == pytest.approx(want, rel=1e-6)
    assert (amap >= floor * (1 - 1e-6)).all()
    smooth = v_b < lik.sigma_l_m ** 2          # the blur adds less than the noise
    assert smooth.sum() > 100 and amap[smooth].min() >= 0.5 * tr.cfg.train.alpha
    assert amap.min() < tr.cfg.train.alpha    # below alpha somewhere on the edge
    assert amap.max() > 2 * tr.cfg.train.alpha      # the measurement strengthened it
    edge = edge_pixels(z_work, blur_px)
    assert np.median(amap[edge]) < 0.5 * np.median(amap[~edge])
    # the checkpoint keeps it: a resumed trainer has the same measurement and map
    again = _trainer(bundle, tmp_path, resume=True)
    assert again.lidar_likelihood == lik and again.lidar_measured
    assert torch.equal(again.alpha_map, tr.alpha_map)
    assert (tmp_path / "losses.csv").read_text().splitlines()[0].endswith(
        "lidar_sigma_mm,alpha_measured,frame_rho")
    # a crafted checkpoint record is refused in one line
    from hndr_neural.train import CHECKPOINT_NAME

    ck = tmp_path / CHECKPOINT_NAME
    good = torch.load(ck, weights_only=True)
    for key, value, msg in (("lidar_measured", [1], "'lidar_measured' is not true or false"),
                            ("lidar_likelihood", {"rho": 0.1}, "lidar_likelihood must have")):
        torch.save({**good, key: value}, ck)
        with pytest.raises(HndrError, match=msg):
            _trainer(bundle, tmp_path, resume=True)


def test_no_lidar_ablation_keeps_alpha(bundle):
    """Without a phone depth (Z = 1 m) nothing is measured: the paper's no-LiDAR
    ablation runs unchanged under ``quick``."""
    tr = _trainer(bundle, epochs=2, lidar_init="constant_1m", alpha=0.0)
    rows = tr.train()
    assert tr.lidar_likelihood is None and tr.alpha_map is None
    assert all(math.isnan(r["alpha_measured"]) for r in rows)


def test_robust_patch_mean_hand_values():
    from hndr_neural.train import robust_patch_mean

    e = torch.tensor([1.0, 1.0, 1.0, 100.0, 1e6], dtype=torch.float64)
    valid = torch.tensor([True, True, True, True, False])
    # median of the valid 1, 1, 1, 100 is 1 -> s^2 = 4
    want = (3 * 4 * math.log(1.25) + 4 * math.log(26.0)) / 4
    assert float(robust_patch_mean(e, valid, 4.0)) == pytest.approx(want)
    # equal residuals sit at s^2 / 4: the loss is 4 log(1.25) = 0.89 of the plain mean,
    # whatever their size (the scale follows the data)
    for level in (1e-6, 1e-3):
        flat = torch.full((8,), level, dtype=torch.float64)
        loss = robust_patch_mean(flat, torch.ones(8, dtype=torch.bool), 4.0)
        assert float(loss) == pytest.approx(level * 4 * math.log(1.25), rel=1e-12)
    x = e.clone().requires_grad_(True)
    robust_patch_mean(x, valid, 4.0).backward()
    assert float(x.grad[3]) == pytest.approx(1 / (1 + 25) / 4)   # d/de = 1 / (1 + e / s^2) / n
    assert float(x.grad[4]) == 0.0


def test_cauchy_step_is_bounded_by_the_plain_one(bundle):
    """Same draws: the robust step's loss is below the plain one's (log(1 + x) <= x),
    while the logged photometric mean is the same plain MSE."""
    plain = _trainer(bundle, robust="none")
    robust = _trainer(bundle, robust="cauchy")
    a = training_step(plain.model, plain.data, 3, plain.cfg, epoch_generator(0, 1),
                      plain.weights, plain.win_offsets)
    b = training_step(robust.model, robust.data, 3, robust.cfg, epoch_generator(0, 1),
                      robust.weights, robust.win_offsets)
    assert a is not None and b is not None
    assert float(b.photometric) == pytest.approx(float(a.photometric), rel=1e-12)
    assert float(b.loss.detach()) < float(a.loss.detach())


def test_total_is_the_minimised_loss(bundle):
    """The loss log's ``total`` is the mean of what the steps minimised: with the
    paper's loss it is photometric + alpha * lidar, and with quick's robust loss it
    is below that (log(1 + x) <= x) while ``photometric`` stays the plain MSE."""
    plain = _trainer(bundle, epochs=1, refine_poses=False, robust="none",
                     lidar_weight="alpha", alpha=0.2)
    row = plain.train()[0]
    assert row["total"] == pytest.approx(row["photometric"] + 0.2 * row["lidar"], rel=1e-6)
    robust = _trainer(bundle, epochs=1, refine_poses=False, robust="cauchy",
                      lidar_weight="alpha", alpha=0.2)
    row = robust.train()[0]
    assert row["total"] < row["photometric"] + 0.2 * row["lidar"]
