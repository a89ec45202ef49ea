"""The MLP's rolling-shutter option (hndr_neural/rolling.py, train.rolling_shutter)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hndr_classic.bundle import load_bundle  # noqa: E402
from hndr_classic.errors import ConfigError  # noqa: E402
from hndr_classic.geometry.camera import (  # noqa: E402
    IPHONE12PRO_K_LANDSCAPE,
    portrait_intrinsics,
    scale_intrinsics,
)
from hndr_classic.geometry.pose import so3_exp  # noqa: E402
from hndr_classic.geometry.rolling_shutter import RollingShutter  # noqa: E402
from hndr_classic.geometry.rolling_shutter import project_rolling as project_rolling_np  # noqa: E402
from hndr_classic.result import RefineRequest  # noqa: E402
from hndr_neural import rolling as R  # noqa: E402
from hndr_neural.api import refine_neural  # noqa: E402
from hndr_neural.config import load_config  # noqa: E402
from hndr_neural.data import build_frame_data  # noqa: E402
from hndr_neural.geometry import ray_directions, transform_points, unproject  # noqa: E402
from hndr_neural.synthetic import make_planes_bundle  # noqa: E402
from hndr_neural.train import Trainer, epoch_generator, training_step  # noqa: E402

FULL = (1920, 1440)
WORK = (480, 360)
K = portrait_intrinsics(scale_intrinsics(IPHONE12PRO_K_LANDSCAPE, 0.25), 360)
FAST = {"num_samples": 512, "num_threads": 1}


def _t(a):
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def _motion(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = so3_exp(rng.normal(size=3) * 0.003)
    T[:3, 3] = rng.normal(size=3) * 0.004
    nu = [np.concatenate([rng.normal(size=3) * np.radians(3.0), rng.normal(size=3) * 0.03])
          for _ in range(2)]
    return T, nu


def test_line_coefficients_follow_full_resolution_lines():
    sh = RollingShutter(0.015, FULL)
    c = R.line_coefficients(sh, WORK)
    px = np.array([[0.0, 0.0], [359.0, 10.0], [123.4, 400.0]])
    full = (px + 0.5) * 4 - 0.5
    np.testing.assert_allclose(c[0] + c[1] * px[:, 0] + c[2] * px[:, 1], sh.offset(full),
                               atol=1e-15)


def test_torch_projection_matches_the_exact_model():
    T, (nu, _) = _motion(1)
    sh = RollingShutter(0.03, WORK)
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(-0.2, 0.2, 50), rng.uniform(-0.25, 0.25, 50),
                         rng.uniform(0.3, 0.7, 50)])
    exact = project_rolling_np(X, K, T, nu, sh)
    coef = _t(R.line_coefficients(sh, WORK))
    u, v, p, tau = R.project_rolling(transform_points(_t(T), _t(X)), _t(K), _t(nu), coef)
    got = torch.stack([u, v], -1).numpy()
    ok = np.all(np.isfinite(exact.pixels), axis=1)
    np.testing.assert_allclose(got[ok], exact.pixels[ok], atol=1e-4)   # first order in tau
    np.testing.assert_allclose(tau.numpy()[ok], exact.tau[ok], atol=1e-8)


def test_query_reference_round_trip_returns_to_the_pixel():
    """What the training step does with dz = 0: a query pixel goes to the reference
    (its own line on each side) and back onto itself."""
    T_qr, (nu_q, nu_r) = _motion(3)
    coef = _t(R.line_coefficients(RollingShutter(0.03, WORK), WORK))
    rng = np.random.default_rng(4)
    u, v = _t(rng.uniform(20, 340, 40)), _t(rng.uniform(20, 460, 40))
    z = _t(rng.uniform(0.3, 0.6, 40))
    Kt, Tt = _t(K), _t(T_qr)
    T_rq = torch.linalg.inv(Tt)
    p_q = R.line_to_stored(unproject(u, v, z, Kt), R.line_time(u, v, coef), _t(nu_q))
    u_r, v_r, p_r, tau_r = R.project_rolling(transform_points(T_rq, p_q), Kt, _t(nu_r), coef,
                                             iterations=6)
    p_f = R.line_to_stored(ray_directions(u_r, v_r, Kt) * p_r[:, 2:3], tau_r, _t(nu_r))
    u_f, v_f, _, _ = R.project_rolling(transform_points(Tt, p_f), Kt, _t(nu_q), coef,
                                       iterations=6)
    # the first-order motion maps are inverse to second order: tau^2 |w|^2 ~ 2e-6 at
    # these (fast: 3 deg/s per axis) velocities, 7e-4 px at 400 px from the centre
    np.testing.assert_allclose(u_f.numpy(), u.numpy(), atol=2e-3)
    np.testing.assert_allclose(v_f.numpy(), v.numpy(), atol=2e-3)
    # and the rolling shutter does move the reference pixel
    u_g = (transform_points(T_rq, unproject(u, v, z, Kt)) @ Kt.T)
    assert (u_g[:, 0] / u_g[:, 2] - u_r).abs().max() > 0.05


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("nr") / "small.npz"
    make_planes_bundle(path, num_frames=4, image_shape=(48, 36), depth_shape=(32, 24),
                       baseline_mm=20.0, seed=5)
    return load_bundle(path)


def _step_loss(bundle, overrides, with_rolling=True):
    # the rolling model's own gradients (pose corrections are tested elsewhere)
    cfg = load_config("quick", overrides={**FAST, "refine_poses": False, **overrides})
    data = build_frame_data(bundle, [1, 2, 3])
    if with_rolling:
        t = cfg.train
        data.rolling = R.rolling_data(bundle, data.frame_ids, data.shape, t.readout_ms,
                                      t.readout_axis, t.pose_line, dtype=data.K.dtype)
    torch.manual_seed(0)
    tr = Trainer(data, cfg, progress=False)
    return training_step(tr.model, data, 1, cfg, epoch_generator(0, 0), tr.weights,
                         tr.win_offsets), tr


def test_training_step_with_the_rolling_model(small):
    off, _ = _step_loss(small, {}, with_rolling=False)
    zero, _ = _step_loss(small, {"rolling_shutter": True, "readout_ms": 0.0})
    on, tr = _step_loss(small, {"rolling_shutter": True, "readout_ms": 30.0})
    # a zero readout is the global shutter, to float32 rounding
    lz, lo = float(zero.loss.detach()), float(off.loss.detach())
    assert abs(lz - lo) < 1e-6 * max(lo, 1e-9)
    assert float(on.loss.detach()) != lo
    on.loss.backward()
    for name, p in tr.model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_rolling_option_without_velocities_is_a_clear_error(small):
    with pytest.raises(ConfigError, match="train.rolling_shutter"):
        _step_loss(small, {"rolling_shutter": True}, with_rolling=False)


def test_refine_neural_with_rolling_shutter(small):
    common = {**FAST, "epochs": 2, "num_samples": 256}
    res = refine_neural(small, RefineRequest(preset="quick", overrides={
        **common, "rolling_shutter": True, "readout_ms": 30.0}, progress=False))
    base = refine_neural(small, RefineRequest(preset="quick", overrides=common, progress=False))
    assert res.depth.shape == (48, 36) and np.isfinite(res.depth).all()
    assert np.abs(res.depth - base.depth).max() > 1e-5     # the option took effect


@pytest.mark.parametrize("key,value", [("readout_ms", -1.0), ("readout_axis", "x"),
                                       ("pose_line", "last"), ("rolling_shutter", 1)])
def test_bad_rolling_options(key, value):
    with pytest.raises(ConfigError, match=f"train.{key}"):
        load_config("quick", overrides={key: value})
