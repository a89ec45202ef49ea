"""Smooth hand motion and rolling-shutter rendering of synthetic bundles."""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest

from hndr_classic.bundle.reader import load_bundle
from hndr_classic.bundle.writer import Frame, write_bundle
from hndr_classic.errors import BundleError, ConfigError
from hndr_classic.geometry.pose import invert_rigid, so3_log
from hndr_classic.geometry.projection import pixel_grid, project, transform_points, unproject
from hndr_classic.geometry.rolling_shutter import project_rolling, unproject_rolling
from hndr_classic.synth import SynthConfig, plan_bundle, render_bundle
from hndr_classic.synth.bundle import readout_bands, render_true_view
from hndr_classic.synth.config import FPS
from hndr_classic.synth.motion import smooth_trajectory, trajectory_stats
from hndr_classic.synth.shake import poses_from_shake, shake_steps, simulate_shake


def test_smooth_motion_statistics_over_seeds():
    stats = [trajectory_stats(smooth_trajectory(120, np.random.default_rng([7, s]), 6.0, 0.3,
                                                FPS), 120, FPS) for s in range(300)]
    mb = np.median([s["max_baseline_mm"] for s in stats])
    mr = np.median([s["max_rotation_deg"] for s in stats])
    sp = np.median([s["median_speed_mm_s"] for s in stats])
    assert 5.4 < mb < 6.6
    assert 0.26 < mr < 0.34
    assert 6.0 < sp < 10.0            # a hand: ~8 mm/s, not the Brownian ~28 mm/s


def test_smooth_motion_has_tremor_and_is_smooth():
    traj = smooth_trajectory(120, np.random.default_rng(3), 6.0, 0.3, FPS)
    t = np.arange(0, 2.0, 1e-3)
    c, _ = traj.at(t)
    v = np.diff(c[:, 0]) / 1e-3
    spec = np.abs(np.fft.rfft(v - v.mean())) ** 2
    f = np.fft.rfftfreq(len(v), 1e-3)
    band = spec[(f >= 8) & (f <= 12)].sum()
    # the tremor band holds far more velocity power than a neighbouring band of equal width
    assert band > 5 * spec[(f >= 20) & (f <= 24)].sum()
    # correlated velocity: over one frame (1/60 s) it changes by a fraction of itself
    # (the Brownian model draws an independent velocity for every frame)
    c2, _ = traj.at(t[:, None] + np.array([0.0, 1e-3]))
    vel = (c2[:, 1] - c2[:, 0]) / 1e-3
    dv = np.linalg.norm(vel[17:] - vel[:-17], axis=1)
    assert np.median(dv) < 0.5 * np.median(np.linalg.norm(vel, axis=1))


def test_brownian_default_keeps_the_old_poses():
    cfg = SynthConfig("relief", num_frames=12, seed=5, scale=4)
    plan = plan_bundle(cfg)
    from hndr_classic.synth.bundle import _STREAM_SHAKE, _rng
    step_m, step_rad = shake_steps(cfg.shake_baseline_mm, cfg.tremor_deg)
    c, r = simulate_shake(12, _rng(5, _STREAM_SHAKE), step_m, step_rad)
    T_old = np.asarray(poses_from_shake(plan.T_ref_from_world, c, r), np.float32)
    np.testing.assert_array_equal(plan.T_true, T_old.astype(np.float64))
    assert readout_bands(plan) == []


def test_prefix_property_of_smooth_bundles():
    a = plan_bundle(SynthConfig("relief", num_frames=10, seed=2, scale=4, motion="smooth"))
    b = plan_bundle(SynthConfig("relief", num_frames=30, seed=2, scale=4, motion="smooth"))
    np.testing.assert_array_equal(a.T_true, b.T_true[:10])


def _bilinear(img, px):
    m = px.astype(np.float32).reshape(-1, 1, 2)
    out = cv2.remap(img.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    return out.reshape(-1, 3)


def _velocity(plan, i, h=1e-4):
    """Finite-difference velocity (omega, v) of frame i in its camera frame."""
    A = plan.T_line_from_scene(i, -h)
    B = plan.T_line_from_scene(i, h)
    D = B @ invert_rigid(A)
    return np.concatenate([so3_log(D[:3, :3]), D[:3, 3]]) / (2 * h)


QRY = 2


def test_rolling_render_is_consistent_under_the_rolling_model():
    """Frame 0 unprojected at its line poses and projected into frame 1 with the
    rolling-shutter projection matches frame 1; the global-shutter model does not."""
    # Brownian motion: per-frame velocities differ by tens of mm/s, so the rolling
    # shutter moves pixels by ~1 px here (the smooth model's ~0.05 px is below what
    # interpolated colours resolve in a unit test)
    cfg = SynthConfig("relief", num_frames=QRY + 1, seed=4, scale=4, motion="brownian",
                      readout_ms=30.0)
    plan = plan_bundle(cfg)
    v0, v1 = render_true_view(plan, 0), render_true_view(plan, QRY)
    sh = plan.shutter
    px = pixel_grid(plan.image_shape)[30:-30:2, 30:-30:2].reshape(-1, 2)
    z = v0.depth[30:-30:2, 30:-30:2].reshape(-1).astype(np.float64)
    # a slight blur keeps bilinear interpolation of pixel-scale texture from dominating
    blur = lambda im: cv2.GaussianBlur(im, (0, 0), 1.5)   # noqa: E731
    I0 = blur(v0.rgb)[30:-30:2, 30:-30:2].reshape(-1, 3)
    T0, T1 = plan.T_cam_from_scene(0), plan.T_cam_from_scene(QRY)
    nu0, nu1 = _velocity(plan, 0), _velocity(plan, QRY)
    X = unproject_rolling(px, z, plan.K, T0, nu0, sh)
    rs = project_rolling(X, plan.K, T1, nu1, sh).pixels
    gs = project(transform_points(T1 @ invert_rigid(T0), unproject(px, z, plan.K)), plan.K)
    e_rs = np.nanmean(np.abs(_bilinear(blur(v1.rgb), rs) - I0))
    e_gs = np.nanmean(np.abs(_bilinear(blur(v1.rgb), gs) - I0))
    shift = np.nanmax(np.linalg.norm(rs - gs, axis=1))
    assert shift > 0.5                 # the rolling shutter matters at this motion
    assert e_rs < 0.4 * e_gs
    assert e_rs < 0.5                  # DN, interpolation error of the blurred texture


def test_band_error_is_negligible():
    """The pose error of posing a whole band at its centre time, in pixels."""
    cfg = SynthConfig("tabletop", num_frames=4, seed=1, scale=4, motion="smooth",
                      readout_ms=30.0)
    plan = plan_bundle(cfg)
    view = render_true_view(plan, 3)
    H, W = plan.image_shape
    half = 0.5 * cfg.readout_band_px / W * cfg.readout_ms * 1e-3
    worst = 0.0
    for sl, tau in readout_bands(plan)[::10]:
        v, u = np.mgrid[0:H:8, sl]
        px = np.stack([u, v], -1).reshape(-1, 2).astype(np.float64)
        p = unproject(px, view.depth[0:H:8, sl].reshape(-1).astype(np.float64), plan.K)
        T_c = plan.T_line_from_scene(3, tau)
        for dt in (-half, half):
            T_e = plan.T_line_from_scene(3, tau + dt)
            moved = project(transform_points(T_e @ invert_rigid(T_c), p), plan.K)
            worst = max(worst, float(np.max(np.linalg.norm(moved - px, axis=1))))
    assert 0 < worst < 0.005


def test_rolling_metadata_round_trips(tmp_path):
    cfg = SynthConfig("relief", num_frames=2, seed=1, scale=4, motion="smooth",
                      readout_ms=15.0)
    with load_bundle(render_bundle(cfg, tmp_path / "rs.npz")) as b:
        assert b.gt_readout_s == pytest.approx(0.015)
        assert (b.readout_axis, b.pose_line, b.motion_model) == ("u_desc", "middle", "smooth")


def _minimal_frames(n=2):
    rng = np.random.default_rng(0)
    for i in range(n):
        info = {"timestamp": i / 60.0, "euler_angles": np.zeros(3, np.float32),
                "world_pose": np.eye(4, dtype=np.float32),
                "intrinsics": np.array([[400, 0, 240], [0, 400, 180], [0, 0, 1]], np.float32),
                "world_to_camera": np.eye(4, dtype=np.float32)}
        yield Frame(rng.integers(0, 255, (480, 360, 3), dtype=np.uint8),
                    np.ones((256, 192), np.float32), np.full((256, 192), 2, np.uint8), info)


def test_bundle_without_metadata_loads(tmp_path):
    write_bundle(tmp_path / "plain.npz", _minimal_frames())
    with load_bundle(tmp_path / "plain.npz", warn=False) as b:
        assert b.gt_readout_s is None and b.readout_axis is None and b.motion_model is None


@pytest.mark.parametrize("extra,key", [
    ({"gt_readout_s": np.array(-0.01)}, "gt_readout_s"),
    ({"gt_readout_s": np.array([0.01])}, "gt_readout_s"),
    ({"readout_axis": np.array("sideways")}, "readout_axis"),
    ({"motion_model": np.array("jerky")}, "motion_model"),
])
def test_bad_metadata_is_rejected(tmp_path, extra, key):
    write_bundle(tmp_path / "bad.npz", _minimal_frames(), extra=extra)
    with pytest.raises(BundleError, match=key):
        load_bundle(tmp_path / "bad.npz", warn=False)


def test_extra_keys_cannot_replace_bundle_keys(tmp_path):
    with pytest.raises(BundleError, match="num_frames"):
        write_bundle(tmp_path / "x.npz", _minimal_frames(), extra={"num_frames": np.array(3)})


@pytest.mark.parametrize("kwargs,key", [
    ({"motion": "jerky"}, "motion"), ({"readout_ms": -1.0}, "readout_ms"),
    ({"readout_axis": "x"}, "readout_axis"), ({"pose_line": "last"}, "pose_line"),
    ({"readout_band_px": 0}, "readout_band_px"),
])
def test_bad_rolling_config(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        SynthConfig("relief", **kwargs)


def test_cli_renders_rolling_shutter(tmp_path, capsys):
    from hndr_classic.synth.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "cli.npz"
    args = parser.parse_args(["synth", "--scene", "relief", "--frames", "2", "--scale", "4",
                              "--motion", "smooth", "--readout-ms", "15", "--no-progress",
                              "--out", str(out)])
    assert args.func(args) == 0
    assert "motion: smooth, rolling shutter 15 ms (u_desc, pose at the middle line)" \
        in capsys.readouterr().out
    with load_bundle(out) as b:
        assert b.gt_readout_s == pytest.approx(0.015)
