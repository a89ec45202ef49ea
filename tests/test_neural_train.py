"""Training behaviour of the neural solver on tiny ray-cast bundles: gradient flow,
the identity-pose case, photometric improvement, exact resume, the CLI."""

import csv
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hndr_classic.bundle import load_bundle  # noqa: E402
from hndr_classic.errors import ConfigError, HndrError  # noqa: E402
from hndr_classic.lidar import z_avg  # noqa: E402
from hndr_classic.photometric import photometric_error  # noqa: E402
from hndr_classic.result import RefineRequest  # noqa: E402
from hndr_neural.api import prepare_trainer, refine_neural  # noqa: E402
from hndr_neural.config import load_config  # noqa: E402
from hndr_neural.data import build_frame_data  # noqa: E402
from hndr_neural.model import encoding_dim, texture_confidence  # noqa: E402
from hndr_neural.synthetic import make_planes_bundle  # noqa: E402
from hndr_neural.train import CHECKPOINT_NAME, Trainer, epoch_generator, training_step  # noqa: E402

FAST = {"num_samples": 1024, "num_threads": 1}


@pytest.fixture(scope="module")
def parallax_bundle(tmp_path_factory):
    """96x72, 8 frames, 30 mm baseline, blurred noisy LiDAR: Z_avg is clearly off at the
    foreground edges and PE(gt) << PE(Z_avg)."""
    path = tmp_path_factory.mktemp("nb") / "parallax.npz"
    make_planes_bundle(path, num_frames=8, image_shape=(96, 72), depth_shape=(64, 48),
                       baseline_mm=30.0, lidar_blur_px=3.0, lidar_noise_m=0.002, seed=3)
    return load_bundle(path)


@pytest.fixture(scope="module")
def small_bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("nb") / "small.npz"
    make_planes_bundle(path, num_frames=4, image_shape=(48, 36), depth_shape=(32, 24),
                       baseline_mm=20.0, seed=5)
    return load_bundle(path)


def test_shapes_and_gradient_flow(small_bundle):
    # the MLP's own parameters (pose corrections: tests/test_neural_official.py)
    cfg = load_config("quick", overrides={**FAST, "refine_poses": False})
    data = build_frame_data(small_bundle, [1, 2, 3])
    assert data.images.dtype == torch.uint8 and data.images.shape == (4, 48 * 36, 3)
    tr = Trainer(data, cfg, progress=False)
    assert tr.model.confidence.shape == (48, 36)
    assert tr.model.mlp.net[0].in_features == encoding_dim(cfg.model) == 42
    n_linear = sum(isinstance(m, torch.nn.Linear) for m in tr.model.mlp.net)
    assert n_linear == 1 + 4 + 1
    res = training_step(tr.model, data, 1, cfg, epoch_generator(0, 0), tr.weights, tr.win_offsets)
    assert res is not None and res.n_valid > 100
    assert res.loss.ndim == 0 and torch.isfinite(res.loss)
    res.loss.backward()
    for name, p in tr.model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().max()) > 0, name
    z0 = z_avg(small_bundle)
    depth, conf, off = tr.reconstruct(z0, chunk=100)   # tiny chunks: chunking is exact
    d2, c2, _ = tr.reconstruct(z0)
    assert depth.shape == conf.shape == (48, 36)
    np.testing.assert_allclose(depth, d2, atol=1e-6)
    assert conf.min() >= 0 and conf.max() <= 1
    np.testing.assert_allclose(depth, z0 + off, atol=1e-6)


def test_texture_confidence_init():
    cfg = load_config("paper").confidence
    img = np.full((96, 72, 3), 120, np.uint8)
    img[:, :36] = np.random.default_rng(0).integers(0, 255, size=(96, 36, 3))
    c = texture_confidence(img, cfg)
    assert c.shape == (96, 72) and c.dtype == np.float32
    assert c.min() >= cfg.eps - 1e-9 and c.max() == pytest.approx(cfg.eps + cfg.scale)
    assert c[:, :20].mean() > 3 * c[:, 55:].mean()
    flat = texture_confidence(np.full((96, 72, 3), 7, np.uint8), cfg)
    np.testing.assert_allclose(flat, cfg.eps)


def test_identity_pose_leaves_depth_unchanged(tmp_path):
    """Identical frames at one pose: every depth is photometrically perfect, so the
    photometric loss is zero at every step and training can only pull the depth
    towards Z_avg (the LiDAR term), never away from it."""
    path = tmp_path / "id.npz"
    make_planes_bundle(path, num_frames=4, image_shape=(64, 48), depth_shape=(32, 24),
                       identity=True, lidar_noise_m=0.0, seed=0)
    b = load_bundle(path)
    assert photometric_error(b, b.gt_depth).mae < 1e-4
    cfg = load_config("quick", overrides={**FAST, "epochs": 4, "refine_poses": False})
    tr = Trainer(build_frame_data(b, [1, 2, 3]), cfg, progress=False)
    z0 = z_avg(b)
    _, _, off0 = tr.reconstruct(z0)
    hist = tr.train()
    assert all(r["photometric"] < 1e-12 for r in hist)
    depth, _, off1 = tr.reconstruct(z0)
    assert np.abs(off1).mean() < np.abs(off0).mean()
    assert np.abs(off1).max() <= np.abs(off0).max()
    assert np.abs(depth - z0).max() < 3e-3
    assert photometric_error(b, depth).mae < 1e-4


def test_few_epochs_reduce_photometric_error(parallax_bundle):
    b = parallax_bundle
    z0 = z_avg(b)
    pe0 = photometric_error(b, z0).mae
    assert photometric_error(b, b.gt_depth).mae < 0.85 * pe0   # the bundle has signal
    # the paper's LiDAR weight, plain MSE and centred patches: the test is about the
    # photometric training itself. (quick's measured weight pins this bundle's depth to
    # its phone depth from epoch 3 on, on purpose; its Cauchy loss, which discounts the
    # samples with the largest residuals, reaches PE 2.024 in these 6 epochs, above the
    # 0.95 x Z_avg = 1.993 asked here; its shiftable windows start slower on this
    # bundle, PE 2.261 after 6 epochs, and end lower, 1.743 against 1.802 after 20.)
    res = refine_neural(b, RefineRequest(preset="quick", progress=False, overrides={
        **FAST, "epochs": 6, "lidar_weight": "alpha", "robust": "none",
        "windows": "centred"}))
    assert res.method == "neural" and res.depth.shape == b.image_shape
    pe1 = photometric_error(b, res.depth).mae
    assert pe1 < 0.95 * pe0
    assert res.config["epochs_run"] == 6
    assert res.config["lidar_likelihood"] is None      # alpha throughout


def test_mlp_lowers_ground_truth_error_below_z_avg(parallax_bundle):
    """Exact poses, fixed seed, short schedule: the refined depth is closer to the
    ground truth than Z_avg (measured 3.46 mm vs 8.00 mm mean absolute error, 3.93 mm
    with the LiDAR floor at alpha, 5.51 mm with centred windows; a model that learns
    nothing gives the Z_avg error, ratio 1)."""
    b = parallax_bundle
    z0 = z_avg(b)
    e0 = float(np.abs(z0 - b.gt_depth).mean())
    res = refine_neural(b, RefineRequest(preset="quick", seed=0, progress=False,
                                         overrides={**FAST, "epochs": 20}))
    e1 = float(np.abs(res.depth - b.gt_depth).mean())
    assert e1 < 0.6 * e0, (e1, e0)   # measured 0.43 (centred windows: 0.69)
    # quick's measured LiDAR weight is recorded with the result (and in its file)
    lik = res.config["lidar_likelihood"]
    assert set(lik) >= {"sigma_l_m", "sigma_e2", "rho", "q_eff", "alpha_flat"}
    assert lik["sigma_l_m"] > 0 and 0.0 <= lik["rho"] <= 1.0
    assert json.loads(json.dumps(res.config))["lidar_likelihood"] == lik


def test_resume_matches_uninterrupted_run(small_bundle, tmp_path):
    overrides = {**FAST, "epochs": 3, "num_samples": 512}
    req = RefineRequest(preset="quick", overrides=overrides, progress=False, seed=4,
                        work_dir=str(tmp_path / "full"))
    full, _ = prepare_trainer(small_bundle, req)
    full.train()

    class Stop(Exception):
        pass

    def stop_after_1(trainer):
        if trainer.epoch == 1:
            raise Stop

    req_a = RefineRequest(preset="quick", overrides=overrides, progress=False, seed=4,
                          work_dir=str(tmp_path / "run"))
    part, _ = prepare_trainer(small_bundle, req_a)
    with pytest.raises(Stop):
        part.train(on_epoch_end=stop_after_1)
    assert (tmp_path / "run" / CHECKPOINT_NAME).exists()
    req_b = RefineRequest(preset="quick", overrides=overrides, progress=False, seed=4,
                          work_dir=str(tmp_path / "run"), resume=True)
    resumed, _ = prepare_trainer(small_bundle, req_b)
    assert resumed.epoch == 1
    resumed.train()
    assert resumed.epoch == 3
    a, b = full.model.state_dict(), resumed.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [r["photometric"] for r in full.history] == [r["photometric"] for r in resumed.history]
    rows = list(csv.DictReader(open(tmp_path / "run" / "losses.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    # no temporary files left behind by the atomic writes
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [CHECKPOINT_NAME, "losses.csv"]
    # a checkpoint of another config or seed is refused
    with pytest.raises(ConfigError, match="different config"):
        prepare_trainer(small_bundle, RefineRequest(
            preset="quick", overrides={**overrides, "lr": 1e-3}, progress=False, seed=4,
            work_dir=str(tmp_path / "run"), resume=True))
    with pytest.raises(ConfigError, match="seed"):
        prepare_trainer(small_bundle, RefineRequest(
            preset="quick", overrides=overrides, progress=False, seed=5,
            work_dir=str(tmp_path / "run"), resume=True))


def test_same_seed_same_weights_on_cpu(small_bundle):
    cfg = load_config("quick", overrides={**FAST, "epochs": 1, "num_samples": 256})
    runs = []
    for _ in range(2):
        tr = Trainer(build_frame_data(small_bundle, [1, 2, 3]), cfg, seed=9, progress=False)
        tr.train()
        runs.append(tr.model.state_dict())
    for k in runs[0]:
        assert torch.equal(runs[0][k], runs[1][k]), k


def test_request_errors(small_bundle, tmp_path):
    with pytest.raises(ConfigError, match="work"):
        prepare_trainer(small_bundle, RefineRequest(preset="quick", resume=True))
    with pytest.raises(HndrError, match="frames"):
        prepare_trainer(small_bundle, RefineRequest(preset="quick", frames=[9]))
    with pytest.raises(ConfigError, match="patch_size"):
        prepare_trainer(small_bundle, RefineRequest(preset="quick",
                                                    overrides={"patch_size": 51}))


def test_cli_refine_neural(small_bundle, tmp_path):
    from compare.cli import main

    cfgfile = tmp_path / "c.json"
    cfgfile.write_text(json.dumps({"epochs": 1, "num_samples": 256, "num_threads": 1}))
    out = tmp_path / "out.npz"
    rc = main(["refine", str(small_bundle.path), "--method", "neural", "--preset", "quick",
               "--config", str(cfgfile), "--out", str(out), "--device", "cpu", "--quiet",
               "--work-dir", str(tmp_path / "w"), "--save-png", str(tmp_path / "png")])
    assert rc == 0
    with np.load(out) as f:
        assert f["depth"].shape == (48, 36) and str(f["method"]) == "neural"
        cfg = json.loads(str(f["config"]))
    assert cfg["epochs_run"] == 1 and cfg["device"] == "cpu"
    state = torch.load(tmp_path / "w" / CHECKPOINT_NAME, weights_only=True)
    assert state["epoch"] == 1 and len(state["history"]) == 1
    assert any((tmp_path / "png").iterdir())
    # resume of a finished run retrains nothing and gives the same depth
    out2 = tmp_path / "out2.npz"
    rc = main(["refine", str(small_bundle.path), "--method", "neural", "--preset", "quick",
               "--config", str(cfgfile), "--out", str(out2), "--quiet", "--device", "cpu",
               "--work-dir", str(tmp_path / "w"), "--resume"])
    assert rc == 0
    with np.load(out) as a, np.load(out2) as b:
        np.testing.assert_array_equal(a["depth"], b["depth"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"lr": -1}))
    assert main(["refine", str(small_bundle.path), "--method", "neural", "--config", str(bad),
                 "--out", str(tmp_path / "x.npz"), "--quiet"]) == 2


def test_paper_ablation_variants_run(small_bundle):
    """The harness's ablation overrides (compare/ablations.py) are understood."""
    base = {**FAST, "epochs": 1, "num_samples": 256}
    direct = refine_neural(small_bundle, RefineRequest(
        preset="quick", overrides={**base, "use_offsets": False}, progress=False))
    assert np.isfinite(direct.depth).all() and direct.depth.min() >= 0.05
    nolidar = refine_neural(small_bundle, RefineRequest(
        preset="quick", overrides={**base, "alpha": 0.0, "lidar_init": "constant_1m"},
        progress=False))
    np.testing.assert_allclose(nolidar.extras["z_avg"], 1.0)
    # One epoch moves the 1 m plane by at most relu(C) |dz| (C <= 0.02): measured 14 mm.
    off = np.abs(nolidar.depth - 1.0)
    assert 1e-4 < off.mean() and off.max() < 0.03
    # Direct depth is not an offset: the untrained MLP's output is far from Z_avg
    # (measured 83 mm mean), where offsets stay within ~7 mm.
    assert np.abs(direct.depth - direct.extras["z_avg"]).mean() > 0.02
    base_run = refine_neural(small_bundle, RefineRequest(preset="quick", overrides=base,
                                                         progress=False))
    assert np.abs(base_run.depth - base_run.extras["z_avg"]).max() < 0.02
    k5 = refine_neural(small_bundle, RefineRequest(
        preset="quick", overrides={**base, "patch_size": 5}, progress=False))
    assert np.abs(k5.depth - base_run.depth).max() > 1e-4   # the patch size took effect
    with pytest.raises(ConfigError, match="lidar_init"):
        load_config("quick", overrides={"lidar_init": "zero"})


def test_killed_cli_run_resumes_to_the_same_weights(small_bundle, tmp_path):
    """SIGKILL a real ``hndr refine`` process after its first checkpoint, resume it,
    and compare with an uninterrupted run (epochs do not enter the schedule, so a
    1000-epoch run stopped at epoch k and resumed to k+2 equals a (k+2)-epoch run)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    base = {"preset": "quick", "num_samples": 256, "num_threads": 1}
    long_cfg = tmp_path / "long.json"
    long_cfg.write_text(json.dumps({**base, "epochs": 1000}))
    work = tmp_path / "w"
    proc = subprocess.Popen(
        [sys.executable, "-m", "compare.cli", "refine", str(small_bundle.path), "--method",
         "neural", "--config", str(long_cfg), "--out", str(tmp_path / "never.npz"),
         "--work-dir", str(work), "--quiet", "--device", "cpu", "--seed", "3"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 90
        while not (work / CHECKPOINT_NAME).exists():
            assert proc.poll() is None and time.time() < deadline
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    state = torch.load(work / CHECKPOINT_NAME, weights_only=True)   # never half-written
    k = int(state["epoch"])
    assert 1 <= k < 1000
    overrides = {"num_samples": 256, "num_threads": 1, "epochs": k + 2}
    resumed, _ = prepare_trainer(small_bundle, RefineRequest(
        preset="quick", overrides=overrides, progress=False, seed=3, work_dir=str(work),
        resume=True))
    assert resumed.epoch == k
    resumed.train()
    fresh, _ = prepare_trainer(small_bundle, RefineRequest(
        preset="quick", overrides=overrides, progress=False, seed=3))
    fresh.train()
    a, b = fresh.model.state_dict(), resumed.model.state_dict()
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def variant_bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("nv") / "v.npz"
    make_planes_bundle(path, num_frames=3, image_shape=(64, 48), depth_shape=(32, 24), seed=7)
    b = load_bundle(path)
    base = refine_neural(b, RefineRequest(
        preset="quick", overrides={**FAST, "epochs": 2, "num_samples": 256}, progress=False))
    return b, base


@pytest.mark.parametrize("overrides", [
    {"offset_direction": "z"},
    {"rgb_source": "reference", "median_size": 11},
    {"downscale": 2, "patch_size": 5},
    {"init": "constant", "learnable": False},
    {"preset": "official", "pool": 1},
    {"refine_poses": True, "pose_warmup_epochs": 2},
])
def test_config_variants_train_and_reconstruct(variant_bundle, overrides):
    b, base = variant_bundle
    overrides = dict(overrides)
    preset = overrides.pop("preset", "quick")
    schedule = {"epochs": 2, "lr": 5e-4, "lr_decay": 0.95}   # quick's, for every preset
    res = refine_neural(b, RefineRequest(
        preset=preset, overrides={**FAST, **schedule, "num_samples": 256, **overrides},
        progress=False))
    assert res.depth.shape == (64, 48) and np.isfinite(res.depth).all()
    assert 0 <= res.confidence.min() and res.confidence.max() <= 1
    # Two epochs of offsets weighted by relu(C) <= 0.02: measured at most 15 mm.
    assert np.abs(res.depth - res.extras["z_avg"]).max() < 0.03
    assert np.abs(res.depth - base.depth).max() > 1e-4      # the variant took effect
