"""The MLP's pose-refinement scale gauge: the corrections carry no path scale, and
the path scale is set from the LiDAR (docs/neural-solver.md, "Pose refinement")."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hndr_classic.bundle import load_bundle  # noqa: E402
from hndr_classic.errors import ConfigError  # noqa: E402
from hndr_classic.lidar import z_avg  # noqa: E402
from hndr_neural.config import load_config  # noqa: E402
from hndr_neural.data import build_frame_data  # noqa: E402
from hndr_neural.synthetic import make_planes_bundle  # noqa: E402
from hndr_neural.train import (  # noqa: E402
    Trainer,
    apply_rotation_mode,
    project_out_path_scale,
    refined_poses,
    remove_scale_component,
    rotation_mode_state,
)

FAST = {"num_samples": 256, "num_threads": 1}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("gauge") / "b.npz"
    make_planes_bundle(path, num_frames=8, image_shape=(96, 72), depth_shape=(64, 48),
                       baseline_mm=15.0, seed=3)
    return load_bundle(path)


def _path_scale(T_now: np.ndarray, T_stored: np.ndarray) -> float:
    """Least-squares ratio of current to stored translations (PoseSet.path_scale)."""
    a, b = T_now[1:, :3, 3], T_stored[1:, :3, 3]
    return float((a * b).sum() / (b * b).sum())


def _scaled_path(data, factor: float):
    """The frame data with every stored translation multiplied by ``factor`` (a
    known path-scale error; the images and depths are unchanged)."""
    T = data.T_qry_from_ref.clone()
    T[1:, :3, 3] *= factor
    data.T_qry_from_ref = T
    data.T_ref_from_qry = torch.linalg.inv(T.double()).to(T.dtype)
    return data


def test_remove_scale_component_hand_values():
    t_st = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    t_c = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.3, 0.0], [0.1, 0.4, 0.7]], dtype=torch.float64)
    out, s = remove_scale_component(t_c, t_st)
    # s = (0.5 * 1 + 0.4 * 2) / (1 + 4) = 0.26
    assert float(s) == pytest.approx(0.26)
    assert out.numpy() == pytest.approx(np.array([[0, 0, 0], [0.24, 0.3, 0], [0.1, -0.12, 0.7]]))
    assert float((out * t_st).sum()) == pytest.approx(0.0, abs=1e-15)
    # a pure path-scale correction is removed entirely; an orthogonal one is kept
    pure, s2 = remove_scale_component(0.02 * t_st, t_st)
    assert float(s2) == pytest.approx(0.02) and float(pure.abs().max()) < 1e-15
    keep, s3 = remove_scale_component(out, t_st)
    assert abs(float(s3)) < 1e-15 and torch.allclose(keep, out)


@pytest.mark.parametrize("gauge", [True, False])
def test_corrections_carry_no_path_scale_after_steps(bundle, gauge):
    """After real training steps the refined poses' path scale is exactly the gauge's
    factor (the corrections' common component is projected out); without the gauge
    the corrections do move the path scale (so the check can fail)."""
    cfg = load_config("quick", overrides={**FAST, "refine_poses": True,
                                          "pose_scale_gauge": gauge, "pose_lr": 2.0})
    data = build_frame_data(bundle, list(range(1, bundle.num_frames)), 1)
    T_stored = data.T_qry_from_ref.double().numpy().copy()
    tr = Trainer(data, cfg, seed=0, progress=False, z_lidar=z_avg(bundle))
    tr.train(2)
    T_now = refined_poses(tr.model, data)
    moved = np.abs(T_now[1:, :3, 3] - T_stored[1:, :3, 3] * float(tr.model.path_scale)).max()
    assert moved > 1e-6                      # the corrections are not zero
    rel = _path_scale(T_now, T_stored) / float(tr.model.path_scale) - 1.0
    if gauge:
        assert abs(rel) < 1e-6, rel
        assert len(tr.history) == 2 and "path_scale" in tr.history[-1]
        assert float(tr.model.path_scale) == pytest.approx(tr.history[-1]["path_scale"])
    else:
        assert abs(rel) > 1e-4, rel
        assert float(tr.model.path_scale) == 1.0 and "path_scale" not in tr.history[-1]


def test_projection_removes_an_injected_scale_component(bundle):
    cfg = load_config("quick", overrides={**FAST, "refine_poses": True})
    data = build_frame_data(bundle, list(range(1, bundle.num_frames)), 1)
    tr = Trainer(data, cfg, seed=0, progress=False, z_lidar=z_avg(bundle))
    sig = tr.model.pose_sigmas[:, 0].double()
    with torch.no_grad():   # every correction = +3 % of its stored translation
        for row in range(1, data.num_query + 1):
            t = data.T_qry_from_ref[row, :3, 3].double()
            tr.model.pose_delta[row][:3] = (0.03 * t / sig[row]).float()
    T0 = data.T_qry_from_ref.double().numpy()
    assert _path_scale(refined_poses(tr.model, data), T0) == pytest.approx(1.03, abs=1e-6)
    s = project_out_path_scale(tr.model, data)
    assert s == pytest.approx(0.03, rel=1e-5)
    assert _path_scale(refined_poses(tr.model, data), T0) == pytest.approx(1.0, abs=1e-6)


def _constant_offset_trainer(bundle, offset_m: float, **overrides):
    """A trainer with pose refinement (gauge sigmas 1 % LiDAR, 3 % path) whose model
    puts every depth at ``Z_avg + offset_m`` (C = 1, the MLP's output a constant)."""
    cfg = load_config("quick", overrides={**FAST, "refine_poses": True, "lidar_scale_sigma": 0.01,
                                          "pose_sigma_t_frac": 0.03, **overrides})
    data = build_frame_data(bundle, list(range(1, bundle.num_frames)), 1)
    tr = Trainer(data, cfg, seed=0, progress=False, z_lidar=z_avg(bundle))
    last = tr.model.mlp.net[-1]
    with torch.no_grad():
        tr.model.confidence.fill_(1.0)
        last.weight.zero_()
        last.bias.fill_(offset_m)
    return tr, data


def test_gauge_step_is_the_lidar_path_log_mean(bundle):
    """A model whose depth is Z_avg + 2 cm everywhere (C = 1, constant MLP output):
    s_lidar = median((z + 0.02) / z) over the gauge pixels, and the path is divided
    by exp((w_l log s_lidar + w_p log 1) / (w_l + w_p)) with w = sigma^-2."""
    tr, _ = _constant_offset_trainer(bundle, 0.02)
    z = tr.gauge_z.double().numpy()
    assert z.size > 100
    s_expected = float(np.median((z + 0.02) / z))
    assert s_expected > 1.02               # a real scale error to correct
    row = tr.apply_scale_gauge()
    assert row["lidar_scale"] == pytest.approx(s_expected, rel=1e-6)
    wl, wp = 0.01 ** -2, 0.03 ** -2
    g = math.exp(wl * math.log(s_expected) / (wl + wp))
    assert row["path_scale"] == pytest.approx(1.0 / g, rel=1e-6)
    assert row["path_scale"] == pytest.approx(s_expected ** -0.9, rel=1e-6)
    # the stored path weighs back in: a second step at the same depth moves less
    row2 = tr.apply_scale_gauge()
    assert row["path_scale"] > row2["path_scale"] > row["path_scale"] ** 2


def _slide_along_mode(tr, data, a_rel: float, z_ref: float) -> None:
    """Set every row's rotation correction to ``gamma (t_y, -t_x, 0)`` with
    ``gamma = a_rel / z_ref`` (a slide of ``a_rel`` in relative depth)."""
    sig_r = tr.model.pose_sigmas[:, 1].double()
    with torch.no_grad():
        for row in range(1, data.num_query + 1):
            t = data.T_qry_from_ref[row, :3, 3].double()
            w = (a_rel / z_ref) * torch.stack([t[1], -t[0], torch.zeros((), dtype=t.dtype)])
            tr.model.pose_delta[row][3:] = (w / sig_r[row]).float()


def test_rotation_mode_state_reads_and_undoes_a_slide(bundle):
    """Rotations set along the inverse-depth mode by a known gamma read back as
    that gamma; the width is sigma_rot / sqrt(sum |m_i|^2); rotating by -gamma
    returns the rotations to the stored ones."""
    cfg = load_config("quick", overrides={**FAST, "refine_poses": True})
    data = build_frame_data(bundle, list(range(1, bundle.num_frames)), 1)
    tr = Trainer(data, cfg, seed=0, progress=False, z_lidar=z_avg(bundle))
    assert rotation_mode_state(tr.model, data)[0] == 0.0
    _slide_along_mode(tr, data, 0.03, 0.5)            # gamma = 0.06 / m
    gamma, sigma = rotation_mode_state(tr.model, data)
    assert gamma == pytest.approx(0.06, rel=1e-5)
    t = data.T_qry_from_ref[1:, :3, 3].double().numpy()
    m2 = (t[:, 0] ** 2 + t[:, 1] ** 2).sum()
    assert sigma == pytest.approx(math.radians(cfg.train.pose_sigma_rot_deg) / math.sqrt(m2),
                                  rel=1e-6)
    T0 = data.T_qry_from_ref.double().numpy()
    R_slid = refined_poses(tr.model, data)[1:, :3, :3]
    assert np.abs(R_slid - T0[1:, :3, :3]).max() > 1e-6
    apply_rotation_mode(tr.model, data, -gamma)
    assert abs(rotation_mode_state(tr.model, data)[0]) < 1e-7
    np.testing.assert_allclose(refined_poses(tr.model, data)[1:, :3, :3], T0[1:, :3, :3],
                               atol=1e-9)


@pytest.mark.parametrize("mode", ["scale", "scale_gamma"])
def test_two_mode_gauge_moves_a_slid_mode_into_the_path_scale(bundle, mode):
    """Depth at the LiDAR's level (the MLP outputs 0, C = 1: z = Z_avg) while the
    rotations have slid a = 3 % along the mode, as an MLP does when its
    corrections follow the LiDAR with a wrong stored path scale: the scale-only
    gauge sees nothing to do; the two-mode gauge gives the rotations' slide to the
    path scale by the MAP of the three priors, closed form
    ``u = w_a a / (w_a (w_p + w_l) / w_l + w_p)``, ``v = -(w_p + w_l) u / w_l``."""
    tr, data = _constant_offset_trainer(bundle, 0.0, pose_gauge=mode)
    z_med = float(np.median(tr.gauge_z.double().numpy()))
    a = 0.03
    _slide_along_mode(tr, data, a, z_med)
    row = tr.apply_scale_gauge()
    assert row["lidar_scale"] == pytest.approx(1.0, abs=1e-6)
    if mode == "scale":
        assert row["path_scale"] == pytest.approx(1.0, abs=1e-9)
        assert "mode_before" not in row
        return
    _, sigma_gamma = rotation_mode_state(tr.model, data)
    wl, wp = 0.01 ** -2, 0.03 ** -2
    # the width before the rescale (the gauge reads it first): m_i scales with g
    wa = (sigma_gamma * row["path_scale"] * z_med) ** -2
    u = wa * a / (wa * (wp + wl) / wl + wp)
    v = -(wp + wl) * u / wl
    assert u > 0.5 * a                               # most of the slide goes to the path
    assert row["mode_before"] == pytest.approx(a, rel=1e-5)
    assert row["path_scale"] == pytest.approx(math.exp(-u), rel=1e-6)
    assert row["mode_after"] == pytest.approx(a + v, rel=1e-4, abs=1e-7)


def test_gauge_restores_a_known_path_scale_error(bundle):
    """Stored path 6 % too short on a small bundle with exact images: with the gauge
    the learned path scale moves most of the way back to 1 / 0.94 and the depth's
    mean error shrinks; without it the depth follows the short path.

    30 epochs since stop 31 (12 before): on this toy the depth's mean error swings by
    a few millimetres with the schedule while the MLP catches up with the path the
    gauge moves once per epoch (measured with the gauge's 0.3 % LiDAR weight, gauge
    on / off, mean error mm: 12 epochs -2.5 / -1.7, 20 -3.0 / -1.0, 24 -2.6, 30 -0.8 /
    +1.9, 36 -0.1 / +1.9; with the old 1 %: 12 epochs -0.1, 30 -4.0), so a short
    schedule tests the phase of that swing, not the gauge."""
    z0 = z_avg(bundle)
    gt = bundle.gt_depth
    ok = np.isfinite(gt)
    out = {}
    for gauge in (True, False):
        # the paper's LiDAR weight and plain MSE, to see the gauge alone: with the
        # measured weight the LiDAR pins the depth hard enough that the uncorrected
        # path scale is pushed back too (1.048 against the gauge's 1.044)
        cfg = load_config("quick", overrides={**FAST, "epochs": 30, "refine_poses": True,
                                              "pose_scale_gauge": gauge,
                                              "lidar_weight": "alpha", "robust": "none"})
        data = _scaled_path(build_frame_data(bundle, list(range(1, bundle.num_frames)), 1), 0.94)
        T_short = data.T_qry_from_ref.double().numpy().copy()
        tr = Trainer(data, cfg, seed=0, progress=False, z_lidar=z0)
        tr.train()
        depth, _, _ = tr.reconstruct(z0)
        out[gauge] = (_path_scale(refined_poses(tr.model, data), T_short),
                      float(np.mean((depth - gt)[ok])))
    (scale_on, bias_on), (scale_off, bias_off) = out[True], out[False]
    truth = 1.0 / 0.94
    assert abs(scale_on - truth) < 0.5 * abs(1.0 - truth), out
    assert abs(scale_off - truth) > abs(scale_on - truth), out
    assert abs(bias_on) < abs(bias_off), out


def test_gauge_config_validation():
    with pytest.raises(ConfigError, match="train.lidar_scale_sigma"):
        load_config("quick", overrides={"lidar_scale_sigma": 0.0})
    with pytest.raises(ConfigError, match="train.pose_gauge"):
        load_config("quick", overrides={"pose_gauge": "gamma"})
    # inert without refinement, not an error (the poses ablation switches it off)
    assert load_config("paper", overrides={"pose_gauge": "scale_gamma"}).train.refine_poses is False
    assert load_config("quick", overrides={"pose_gauge": "scale_gamma"}).train.pose_gauge \
        == "scale_gamma"
    with pytest.raises(ConfigError, match="train.gauge_pixels"):
        load_config("quick", overrides={"gauge_pixels": 3})
    with pytest.raises(ConfigError, match="train.pose_sigma_t_frac"):
        load_config("quick", overrides={"refine_poses": True, "pose_sigma_t_frac": 0.0})
    assert load_config("quick", overrides={"refine_poses": False, "pose_sigma_t_frac": 0.0}
                       ).train.pose_sigma_t_frac == 0


def test_resume_with_gauge_restores_the_path_scale(bundle, tmp_path):
    """The gauge's path scale is checkpointed: a run interrupted after epoch 1 and
    resumed ends with the same weights, corrections and path scale."""
    from hndr_classic.result import RefineRequest
    from hndr_neural.api import prepare_trainer

    ov = {**FAST, "epochs": 3, "refine_poses": True}

    def req(name, resume=False):
        return RefineRequest(preset="quick", overrides=ov, progress=False, seed=2,
                             work_dir=str(tmp_path / name), resume=resume)

    full, _ = prepare_trainer(bundle, req("full"))
    full.train()
    assert float(full.model.path_scale) != 1.0   # the gauge moved it

    class Stop(Exception):
        pass

    def stop(trainer):
        if trainer.epoch == 1:
            raise Stop

    part, _ = prepare_trainer(bundle, req("run"))
    with pytest.raises(Stop):
        part.train(on_epoch_end=stop)
    resumed, _ = prepare_trainer(bundle, req("run", resume=True))
    assert resumed.epoch == 1
    assert float(resumed.model.path_scale) == pytest.approx(part.history[0]["path_scale"])
    resumed.train()
    a, b = full.model.state_dict(), resumed.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_refined_poses_at_full_precision(bundle):
    """With the stored poses in float64 the refined ones are composed exactly: the
    same poses as the working-dtype path to its precision, rotations orthonormal to
    rounding, the reference the identity."""
    cfg = load_config("quick", overrides={**FAST, "refine_poses": True, "pose_lr": 2.0})
    data = build_frame_data(bundle, list(range(1, bundle.num_frames)), 1)
    tr = Trainer(data, cfg, seed=0, progress=False, z_lidar=z_avg(bundle))
    tr.train(2)
    T64 = np.stack([bundle.T_qry_from_ref(i, data.frame_ids[0]) for i in data.frame_ids])
    fast = refined_poses(tr.model, data)
    exact = refined_poses(tr.model, data, T_stored=T64)
    assert np.abs(exact[1:, :3, 3] - T64[1:, :3, 3] * float(tr.model.path_scale)).max() > 1e-7
    np.testing.assert_allclose(exact, fast, atol=2e-6)
    R = exact[:, :3, :3]
    assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-12
    np.testing.assert_array_equal(exact[0], np.eye(4))
    with pytest.raises(ValueError, match="T_stored"):
        refined_poses(tr.model, data, T_stored=T64[1:])


def test_checkpoints_before_pose_gauge_still_resume():
    """A checkpoint written before ``train.pose_gauge`` existed has no such key: it
    was trained with the scale-only gauge and compares equal at ``"scale"`` only."""
    from hndr_neural.train import _same_config

    cur = load_config("quick").model_dict()
    old = {k: dict(v) if isinstance(v, dict) else v for k, v in cur.items()}
    del old["train"]["pose_gauge"]
    assert _same_config(old, cur)
    two = load_config("quick", overrides={"pose_gauge": "scale_gamma"}).model_dict()
    assert not _same_config(old, two)
    assert not _same_config(None, cur)


def test_mode_state_and_rotation_agree_with_the_explicit_solver(bundle):
    """The MLP's mode position and mode rotation against the explicit solver's
    ``gamma_state`` / ``apply_gamma`` on the same poses (path scale 1.04, random
    corrections, a slide along the mode): gamma within 3 % (the MLP leaves the
    corrections' own translation out of ``m_i``), the rotations after the same
    ``dgamma`` within 1 % of the change."""
    from hndr_classic.explicit import poses as P

    cfg = load_config("quick", overrides={**FAST, "refine_poses": True})
    data = build_frame_data(bundle, list(range(1, bundle.num_frames)), 1)
    tr = Trainer(data, cfg, seed=0, progress=False, z_lidar=z_avg(bundle))
    m = tr.model
    rng = np.random.default_rng(4)
    with torch.no_grad():
        m.path_scale.fill_(1.04)
        for row in range(1, len(m.pose_delta)):
            m.pose_delta[row][:] = torch.as_tensor(0.3 * rng.normal(size=6), dtype=torch.float32)
    project_out_path_scale(m, data)
    apply_rotation_mode(m, data, 0.1)        # and a slide along the mode
    T_st = data.T_qry_from_ref.double().numpy()
    T_now = refined_poses(m, data, T_st)
    sig = m.pose_sigmas.double().numpy()
    frames = {i: P.FramePose(i, T_st[i].copy(), T_now[i].copy(), P.PosePrior(sig[i, 1], sig[i, 0]))
              for i in range(1, len(T_st))}
    ps = P.PoseSet(frames, [], {})
    g_mlp, s_mlp = rotation_mode_state(m, data)
    g_exp, s_exp = P.gamma_state(ps)
    assert g_mlp == pytest.approx(g_exp, rel=0.03) and abs(g_exp) > 0.05
    assert s_mlp == pytest.approx(s_exp, rel=0.03)
    apply_rotation_mode(m, data, -0.08)
    P.apply_gamma(ps, -0.08)
    R_mlp = refined_poses(m, data, T_st)[1:, :3, :3]
    R_exp = np.stack([ps.frames[i].T[:3, :3] for i in range(1, len(T_st))])
    change = np.abs(R_mlp - T_now[1:, :3, :3]).max()
    assert change > 1e-5
    assert np.abs(R_mlp - R_exp).max() < 0.01 * change
