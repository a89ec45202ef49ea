"""Tests of the synthetic bundle renderer (hndr_classic.synth).

All renders are at scale 4 (480 x 360) with few frames so the file runs in well
under a minute on two cores.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest

from hndr_classic.bundle.reader import load_bundle
from hndr_classic.errors import HndrError
from hndr_classic.geometry.camera import (
    IPHONE12PRO_K_LANDSCAPE,
    opencv_from_arkit,
    portrait_intrinsics,
    scale_intrinsics,
)
from hndr_classic.geometry.pose import invert_rigid, relative_pose, rotation_angle_deg
from hndr_classic.geometry.projection import pixel_grid, project, transform_points, unproject
from hndr_classic.synth import SynthConfig, get_scene, list_scenes, plan_bundle, render_bundle
from hndr_classic.synth.render import render_pixels
from hndr_classic.synth.shake import (
    R_LANDSCAPE_FROM_PORTRAIT,
    euler_from_world_pose,
    max_baseline_m,
)

N_FRAMES = 6
SEED = 3


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    """One small bundle per scene: {scene: (config, Bundle)}."""
    root = tmp_path_factory.mktemp("synth")
    out = {}
    for scene in list_scenes():
        cfg = SynthConfig(scene, num_frames=N_FRAMES, seed=SEED, scale=4)
        out[scene] = (cfg, load_bundle(render_bundle(cfg, root / f"{scene}.npz")))
    yield out
    for _, b in out.values():
        b.close()


def _frame_arrays(b):
    return [b.image(i) for i in range(b.num_frames)], b.depths, b.confs


def _bilinear(img: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Float bilinear sample of an (H, W, 3) image at (N, 2) pixels (N = 320 k)."""
    m = pixels.astype(np.float32).reshape(-1, 320, 2)
    out = cv2.remap(img.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    return out.reshape(-1, 3)


# ----------------------------------------------------------------- format
def test_scene_list():
    assert {"relief", "tabletop", "motorcycle"} <= set(list_scenes())


@pytest.mark.parametrize("scene", ["relief", "tabletop", "motorcycle"])
def test_bundle_loads_with_expected_layout(bundles, scene):
    cfg, b = bundles[scene]
    assert b.num_frames == N_FRAMES
    assert b.image_shape == (480, 360) and b.depth_shape == (256, 192)
    assert b.scene_name == scene
    assert b.gt_depth.shape == (480, 360) and b.gt_depth.dtype == np.float32
    assert np.all(np.isfinite(b.gt_depth))
    np.testing.assert_allclose(b.timestamps, np.arange(N_FRAMES) / 60.0, atol=1e-12)
    K_expected = portrait_intrinsics(scale_intrinsics(IPHONE12PRO_K_LANDSCAPE, 0.25), 360)
    np.testing.assert_allclose(b.K[0], K_expected, atol=1e-4)
    assert np.all(b.depths > 0) and b.confs.dtype == np.uint8
    assert set(np.unique(b.confs)) <= {1, 2}
    # Stored poses carry the default (realistic) tracking error: close to the
    # truth, never equal to it.
    from hndr_classic.pose_metrics import relative_pose_errors, relative_poses

    err = relative_pose_errors(relative_poses(b.T_cam_from_world),
                               relative_poses(b.gt_T_cam_from_world))
    assert 0.005 < err["translation_rms_mm"] < 1.0
    assert 1e-4 < err["rotation_rms_deg"] < 0.05
    # The world frame is not the reference camera.
    T0 = b.T_cam_from_world[0]
    assert rotation_angle_deg(T0[:3, :3]) > 10.0 or np.linalg.norm(T0[:3, 3]) > 0.1


def test_gt_depth_ranges(bundles):
    relief = bundles["relief"][1].gt_depth
    assert 0.30 < relief.min() and relief.max() < 0.47
    table = bundles["tabletop"][1].gt_depth
    assert 0.18 < table.min() < 0.25 and 0.6 < table.max() < 0.7
    moto = bundles["motorcycle"][1].gt_depth
    assert 0.249 < moto.min() < 0.3 and 0.5 < moto.max() < 0.601


# ------------------------------------------------------------ geometry
@pytest.mark.parametrize("scene,min_visible", [("relief", 0.99), ("tabletop", 0.9),
                                               ("motorcycle", 0.9)])
def test_ray_cast_is_consistent_across_views(bundles, scene, min_visible):
    """A frame-0 surface point, moved into frame i with the stored true poses and
    intrinsics of the file, is hit again by frame i's own ray cast at the same
    depth and with the same noise-free colour, unless something occludes it."""
    cfg, b = bundles[scene]
    plan = plan_bundle(cfg)
    sc = get_scene(cfg.scene, cfg.scale)
    rng = np.random.default_rng(0)
    px0 = rng.uniform([5, 5], [355, 475], size=(3000, 2))
    v0 = render_pixels(sc, plan.K, plan.T_cam_from_scene(0), px0)
    pts0 = unproject(px0, v0.depth.astype(np.float64), b.K[0])
    for i in (1, b.num_frames - 1):
        T_i0 = relative_pose(b.gt_T_cam_from_world[i], b.gt_T_cam_from_world[0])
        pts_i = transform_points(T_i0, pts0)
        px_i = project(pts_i, b.K[i])
        vi = render_pixels(sc, plan.K, plan.T_cam_from_scene(i), px_i)
        dz = vi.depth - pts_i[:, 2]
        visible = np.abs(dz) < 2e-5
        assert visible.mean() >= min_visible
        # Where the point is not seen, something must be in front of it.
        assert np.all(dz[~visible] < 0)
        assert np.percentile(np.abs(dz[visible]), 99) < 3e-6
        colour_err = np.abs(vi.rgb[visible] - v0.rgb[visible])
        assert np.percentile(colour_err, 99) < 0.2 and colour_err.max() < 1.0


def test_scales_see_the_same_geometry(bundles):
    """Scale-4 pixel centres are scale-2 positions (u + 0.5) * 2 - 0.5: ray casting
    the scale-2 camera there gives the scale-4 gt depth (intrinsics are scaled with
    area alignment, and the world does not depend on the scale)."""
    cfg, b = bundles["tabletop"]
    plan2 = plan_bundle(SynthConfig("tabletop", num_frames=2, seed=SEED, scale=2))
    np.testing.assert_array_equal(plan2.T_true[0], plan_bundle(cfg).T_true[0])
    rng = np.random.default_rng(1)
    px4 = rng.integers([0, 0], [360, 480], size=(2000, 2))
    view = render_pixels(get_scene("tabletop", 2), plan2.K, plan2.T_cam_from_scene(0),
                         (px4 + 0.5) * 2.0 - 0.5)
    d4 = b.gt_depth[px4[:, 1], px4[:, 0]]
    assert np.percentile(np.abs(view.depth - d4), 99) < 1e-5


def test_relief_depth_matches_analytic_plane(bundles):
    """Where the relief is flat, the file's gt depth is the analytic ray-plane
    intersection computed from the file's own intrinsics and true pose."""
    cfg, b = bundles["relief"]
    plan = plan_bundle(cfg)
    sc = get_scene("relief", 4)
    normal, point = sc.plane
    T_scene_from_cam0 = invert_rigid(plan.T_cam_from_scene(0))
    # Check that the plan's frame 0 is the file's frame 0.
    np.testing.assert_allclose(plan.T_true[0], b.gt_T_cam_from_world[0], atol=1e-6)
    px = pixel_grid(b.image_shape).reshape(-1, 2)
    rays = unproject(px, np.ones(len(px)), b.K[0]) @ T_scene_from_cam0[:3, :3].T
    origin = T_scene_from_cam0[:3, 3]
    t = (normal @ point - origin @ normal) / (rays @ normal)
    hit = origin + t[:, None] * rays
    u, v = sc.project_scene(hit)
    flat = np.abs(sc.relief_height) < 1e-7
    flat = cv2.erode(flat.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    sel = flat[np.rint(v).astype(int), np.rint(u).astype(int)]
    assert sel.mean() > 0.3
    err = b.gt_depth.reshape(-1)[sel] - t[sel]
    assert np.max(np.abs(err)) < 5e-6
    # And the relief is really there: gt deviates from the plane by mm elsewhere.
    dev = b.gt_depth.reshape(-1) - t
    assert dev.max() > 0.004 and dev.min() < -0.008


def test_stored_images_are_photo_consistent(bundles):
    """Warping the stored (noisy, uint8) query images into frame 0 with gt depth and
    the file's poses/intrinsics matches frame 0 to within sensor noise plus
    bilinear-interpolation error; ignoring the motion, or applying it the wrong way
    round, is clearly worse."""
    _, b = bundles["relief"]
    px0 = pixel_grid(b.image_shape)[20:-20, 20:-20].reshape(-1, 2)
    z0 = b.gt_depth[20:-20, 20:-20].reshape(-1).astype(np.float64)
    I0 = b.image(0)[20:-20, 20:-20].reshape(-1, 3).astype(np.float64)

    def err(i, T_i0):
        px_i = project(transform_points(T_i0, unproject(px0, z0, b.K[0])), b.K[i])
        return np.nanmean(np.abs(_bilinear(b.image(i), px_i) - I0))

    for i in range(1, b.num_frames):
        T_i0 = b.T_qry_from_ref(i)
        e_true = err(i, T_i0)
        # Noise alone gives ~1.7 DN; sub-pixel interpolation of pixel-scale texture
        # adds about as much again.
        assert e_true < 3.5
        assert err(i, np.eye(4)) > e_true + 1.0
        assert err(i, invert_rigid(T_i0)) > e_true + 2.0


# --------------------------------------------------------------- LiDAR
def _sharpness(d: np.ndarray) -> float:
    """99.9th percentile of the gradient magnitude after a 1 px blur (which keeps
    the white LiDAR noise from counting as detail), metres per depth pixel."""
    gy, gx = np.gradient(cv2.GaussianBlur(d, (0, 0), 1.0))
    return float(np.percentile(np.hypot(gx, gy), 99.9))


def test_lidar_is_blurry_biased_and_close(bundles):
    for scene in ("relief", "tabletop"):
        _, b = bundles[scene]
        gt_small = cv2.resize(b.gt_depth, (192, 256), interpolation=cv2.INTER_AREA)
        lidar = b.depths[0]
        # Edges of the cm-scale relief and occlusion edges are smeared out...
        assert _sharpness(lidar) < 0.65 * _sharpness(gt_small)
        # ...but the coarse shape is right to within the few-mm bias.
        coarse = cv2.GaussianBlur(lidar, (0, 0), 8) - cv2.GaussianBlur(gt_small, (0, 0), 8)
        assert np.median(np.abs(coarse)) < 0.008
        # Noise differs between frames; the bias does not average away.
        assert 0.0003 < np.std(b.depths[1] - b.depths[0]) < 0.01
    # At occlusion edges foreground and background mix; confidence drops there.
    _, b = bundles["tabletop"]
    conf = b.confs[0]
    gt_small = cv2.resize(b.gt_depth, (192, 256), interpolation=cv2.INTER_AREA)
    edges = cv2.morphologyEx(gt_small, cv2.MORPH_GRADIENT, np.ones((3, 3))) > 0.05
    assert edges.sum() > 50
    assert np.mean(conf[edges] == 1) > 0.9
    assert np.mean(conf == 2) > 0.6


# ----------------------------------------------------------- hand shake
def test_shake_statistics_over_seeds():
    base, rot = [], []
    for seed in range(200):
        plan = plan_bundle(SynthConfig("relief", num_frames=120, seed=seed, scale=4))
        base.append(max_baseline_m(plan.T_true))
        T_rel = relative_pose(plan.T_true, plan.T_true[0])
        rot.append(rotation_angle_deg(T_rel[:, :3, :3]).max())
    base = np.array(base) * 1e3
    assert 5.0 < np.median(base) < 7.0
    # Some bundles have ~1 cm, some almost none.
    assert np.percentile(base, 90) > 8.0 and np.percentile(base, 10) < 4.5
    assert 0.15 < np.median(rot) < 0.5 and np.max(rot) < 2.0


def test_shake_is_in_plane_and_per_frame():
    plan = plan_bundle(SynthConfig("relief", num_frames=120, seed=11, scale=4))
    T_ref_from_cam = invert_rigid(relative_pose(plan.T_true, plan.T_true[0]))
    c = T_ref_from_cam[:, :3, 3]
    assert np.std(c[:, 2]) < 0.5 * min(np.std(c[:, 0]), np.std(c[:, 1]))
    # Frames are 1/60 s apart whatever the length: a short bundle is a prefix.
    short = plan_bundle(SynthConfig("relief", num_frames=30, seed=11, scale=4))
    np.testing.assert_array_equal(short.T_true, plan.T_true[:30])


# --------------------------------------------------- determinism, noise
def test_deterministic_given_seed(bundles, tmp_path):
    cfg, b = bundles["motorcycle"]
    again = load_bundle(render_bundle(cfg, tmp_path / "again.npz"))
    other = load_bundle(render_bundle(
        SynthConfig("motorcycle", num_frames=2, seed=SEED + 1, scale=4), tmp_path / "o.npz"))
    for i in range(b.num_frames):
        np.testing.assert_array_equal(again.image(i), b.image(i))
    np.testing.assert_array_equal(again.depths, b.depths)
    np.testing.assert_array_equal(again.confs, b.confs)
    np.testing.assert_array_equal(again.gt_depth, b.gt_depth)
    np.testing.assert_array_equal(again.T_cam_from_world, b.T_cam_from_world)
    assert not np.array_equal(other.image(0), b.image(0))
    assert not np.allclose(other.T_cam_from_world[0], b.T_cam_from_world[0])
    again.close()
    other.close()


def test_tabletop_has_depth_discontinuities(bundles):
    def jumps(d):
        return (np.abs(np.diff(d, axis=0)) > 0.03).sum() + (np.abs(np.diff(d, axis=1)) > 0.03).sum()

    assert jumps(bundles["tabletop"][1].gt_depth) > 300
    assert jumps(bundles["motorcycle"][1].gt_depth) > 100
    assert jumps(bundles["relief"][1].gt_depth) == 0


def test_pose_noise_only_on_stored_poses(bundles, tmp_path):
    cfg, clean = bundles["relief"]
    noisy_cfg = SynthConfig("relief", num_frames=3, seed=SEED, scale=4,
                            pose_noise_mm=0.5, pose_noise_deg=0.05)
    noisy = load_bundle(render_bundle(noisy_cfg, tmp_path / "noisy.npz"))
    for i in range(3):
        np.testing.assert_array_equal(noisy.image(i), clean.image(i))
        np.testing.assert_array_equal(noisy.depths[i], clean.depths[i])
    np.testing.assert_array_equal(noisy.gt_T_cam_from_world, clean.gt_T_cam_from_world[:3])
    d_T = noisy.T_cam_from_world @ invert_rigid(noisy.gt_T_cam_from_world)
    shift_mm = np.linalg.norm(d_T[:, :3, 3], axis=1) * 1e3
    angle = rotation_angle_deg(d_T[:, :3, :3])
    assert np.all(shift_mm > 0.02) and np.all(shift_mm < 3.0)  # frame 0 included
    assert np.all(angle > 0.001) and np.all(angle < 0.3)
    noisy.close()


# ---------------------------------------------------------- ARKit metadata
def test_world_pose_and_euler_angles_follow_arkit_axes(bundles):
    """Project a world point with the landscape camera (world_pose + landscape
    intrinsics) and with the portrait camera (world_to_camera + portrait
    intrinsics): the pixels must be related by the portrait rotation."""
    _, b = bundles["tabletop"]
    W = b.image_shape[1]
    info = b.infos[2]
    T_cv = opencv_from_arkit(info.world_to_camera)
    pts_cam = np.array([[0.03, -0.05, 0.4], [-0.1, 0.12, 0.55]])
    pts_world = transform_points(invert_rigid(T_cv), pts_cam)
    u, v = project(pts_cam, b.K[2]).T
    T_land_from_world = opencv_from_arkit(invert_rigid(info.world_pose))
    x_l, y_l = project(transform_points(T_land_from_world, pts_world), info.intrinsics).T
    np.testing.assert_allclose(u, (W - 1) - y_l, atol=1e-3)
    np.testing.assert_allclose(v, x_l, atol=1e-3)
    # Euler angles (pitch, yaw, roll) rebuild the world_pose rotation.
    p, y, r = euler_from_world_pose(info.world_pose)
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    np.testing.assert_allclose(Ry @ Rx @ Rz, info.world_pose[:3, :3], atol=1e-5)
    np.testing.assert_allclose(info.euler_angles, (p, y, r), atol=1e-5)
    assert np.allclose(R_LANDSCAPE_FROM_PORTRAIT @ R_LANDSCAPE_FROM_PORTRAIT.T, np.eye(3))


# ------------------------------------------------------------ errors, CLI
@pytest.mark.parametrize("kwargs", [dict(scene="nope"), dict(scene="relief", scale=3),
                                    dict(scene="relief", num_frames=0),
                                    dict(scene="relief", pose_noise_mm=-1.0)])
def test_bad_config_raises_hndr_error(kwargs):
    with pytest.raises(HndrError) as exc:
        SynthConfig(**kwargs)
    assert "\n" not in str(exc.value)


def _parser():
    from hndr_classic.synth.cli import register

    parser = argparse.ArgumentParser(prog="hndr")
    register(parser.add_subparsers(dest="command"))
    return parser


def test_cli_renders_and_summarises(tmp_path, capsys):
    out = tmp_path / "cli.npz"
    args = _parser().parse_args(["synth", "--scene", "relief", "--frames", "3", "--seed", "5",
                                 "--scale", "4", "--pose-noise-mm", "0.1", "--out", str(out)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert str(out) in text and "baseline" in text and "depth" in text
    with load_bundle(out) as b:
        assert b.num_frames == 3 and b.image_shape == (480, 360)
        assert not np.allclose(b.T_cam_from_world, b.gt_T_cam_from_world, atol=1e-7)


def test_cli_exposure_jitter_scales_each_frame_by_its_gain(tmp_path, capsys):
    from hndr_classic.synth.bundle import exposure_gains

    out = tmp_path / "ex.npz"
    args = _parser().parse_args(["synth", "--scene", "tabletop", "--frames", "3", "--seed", "2",
                                 "--scale", "4", "--exact-poses", "--exposure-jitter-pct", "5",
                                 "--out", str(out)])
    assert args.func(args) == 0
    assert "exposure: per-frame gain" in capsys.readouterr().out
    g = exposure_gains(SynthConfig("tabletop", num_frames=3, seed=2, scale=4,
                                   exposure_jitter_pct=5.0))
    assert np.std(g) > 0.01
    with load_bundle(out) as b:
        means = [float(b.image(i).astype(np.float64).mean()) for i in range(3)]
    # the frames barely move: their mean brightness ratios are the gains' (clipping aside)
    for i in (1, 2):
        assert means[i] / means[0] == pytest.approx(g[i] / g[0], rel=5e-3)


def test_cli_bad_input_raises_hndr_error(tmp_path):
    for argv in (["--scene", "nope"], ["--scene", "relief", "--scale", "3"]):
        args = _parser().parse_args(["synth", *argv, "--out", str(tmp_path / "x.npz")])
        with pytest.raises(HndrError):
            args.func(args)
    assert not (tmp_path / "x.npz").exists()
