"""Render a synthetic bundle to disk: :func:`render_bundle`.

Frames are generated lazily and streamed into the writer, so at most one frame's
float images are in memory at any time (a full-resolution frame is ~2.8 M rays).

Frames and their random streams
-------------------------------
All randomness derives from ``config.seed`` through independent named streams
(``numpy.random.default_rng([seed, stream, ...])``), so changing e.g. the pose
noise does not change the images, and a 30-frame bundle is the prefix of the
120-frame bundle of the same seed.

World frame
-----------
Frame 0 sits at a random world pose (rotation of 0.5-2.5 rad about a random axis,
translation up to 1 m), never at the identity, so readers must get the pose
conventions right. The scene frame is offset from frame 0 by a random few mm and
~0.15 degrees, so frame 0 is ray cast like any other frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Iterator

import numpy as np

from hndr_classic.bundle.writer import Frame, write_bundle
from hndr_classic.geometry.camera import (
    IPHONE12PRO_K_LANDSCAPE,
    arkit_from_opencv,
    portrait_intrinsics,
    scale_intrinsics,
)
from hndr_classic.geometry.pose import invert_rigid
from hndr_classic.synth.config import FPS, SynthConfig
from hndr_classic.synth.lidar import bias_field, simulate_lidar
from hndr_classic.synth.motion import Trajectory, make_trajectory
from hndr_classic.synth.render import View, render_image, render_pixels
from hndr_classic.synth.scenes import get_scene
from hndr_classic.synth.tracking import apply_tracking_error
from hndr_classic.synth.shake import (
    euler_from_world_pose,
    poses_from_shake,
    random_rigid,
    world_pose_from_view,
)

# Stream identifiers of the random generators (never reorder: bundles would change).
_STREAM_WORLD, _STREAM_SHAKE, _STREAM_POSE_NOISE = 1, 2, 3
_STREAM_LIDAR_BIAS, _STREAM_IMAGE_NOISE, _STREAM_LIDAR_NOISE = 4, 5, 6
_STREAM_POSE_SCALE, _STREAM_POSE_DRIFT = 7, 8
_STREAM_EXPOSURE = 9


def _rng(seed: int, stream: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream, *map(int, extra)])


@dataclass
class BundlePlan:
    """Everything about a bundle except its pixels (cheap to compute).

    Attributes
    ----------
    config : SynthConfig
    image_shape : (H, W)
    K_landscape : (3, 3) float64 array
        ARKit landscape intrinsics scaled to the image size (stored in ``info_i``).
    K : (3, 3) float64 array
        The exact portrait OpenCV intrinsics the images are rendered with.
    T_true : (N, 4, 4) float64 array
        True OpenCV ``T_cam_from_world`` (float32-representable: exactly what
        ``gt_world_to_camera`` stores).
    T_stored : (N, 4, 4) float64 array
        Poses written to ``info_i``: the true poses under the config's tracking
        error (:mod:`hndr_classic.synth.tracking`).
    T_scene_from_world : (4, 4) float64 array
    trajectory : Trajectory
        The true camera path relative to frame 0 (continuous time).
    T_ref_from_world : (4, 4) float64 array
        Frame 0's true pose (the trajectory's origin).
    exposure_gains : (N,) float64 array
        Brightness gain of every frame (:func:`exposure_gains`; all 1 by default).
    """

    config: SynthConfig
    image_shape: tuple[int, int]
    K_landscape: np.ndarray
    K: np.ndarray
    T_true: np.ndarray
    T_stored: np.ndarray
    T_scene_from_world: np.ndarray
    trajectory: Trajectory | None = None
    T_ref_from_world: np.ndarray | None = None
    exposure_gains: np.ndarray | None = None

    def T_cam_from_scene(self, i: int) -> np.ndarray:
        """True pose of frame ``i`` relative to the scene frame, (4, 4)."""
        return self.T_true[i] @ invert_rigid(self.T_scene_from_world)

    def T_line_from_scene(self, i: int, tau: float) -> np.ndarray:
        """True pose of the line of frame ``i`` exposed ``tau`` s after its stored
        pose's time (the trajectory at ``i / FPS + tau``), (4, 4)."""
        assert self.trajectory is not None and self.T_ref_from_world is not None
        c, r = self.trajectory.at(np.array([i / FPS + tau]))
        T = poses_from_shake(self.T_ref_from_world, c, r)[0]
        return T @ invert_rigid(self.T_scene_from_world)

    @property
    def shutter(self):
        """The :class:`~hndr_classic.geometry.rolling_shutter.RollingShutter` the
        images are rendered with."""
        from hndr_classic.geometry.rolling_shutter import RollingShutter

        c = self.config
        return RollingShutter(c.readout_ms * 1e-3, self.image_shape, c.readout_axis, c.pose_line)


def _float32_exact(T: np.ndarray) -> np.ndarray:
    return np.asarray(T, dtype=np.float32).astype(np.float64)


def plan_bundle(config: SynthConfig) -> BundlePlan:
    """Intrinsics, true and stored poses of a bundle.

    Parameters
    ----------
    config : SynthConfig

    Returns
    -------
    plan : BundlePlan
    """
    H, W = config.image_shape
    K_land = scale_intrinsics(IPHONE12PRO_K_LANDSCAPE, 1.0 / config.scale)
    K = portrait_intrinsics(K_land, W)

    rng_world = _rng(config.seed, _STREAM_WORLD)
    T_world_from_ref = random_rigid(rng_world, 2.5, 1.0, min_angle_rad=0.5)
    T_ref_from_world = invert_rigid(T_world_from_ref)
    T_ref_from_scene = random_rigid(rng_world, np.radians(0.15), 0.002)
    T_scene_from_world = invert_rigid(T_ref_from_scene) @ T_ref_from_world

    traj = make_trajectory(config.motion, config.num_frames, _rng(config.seed, _STREAM_SHAKE),
                           config.shake_baseline_mm, config.tremor_deg, FPS)
    centres, rotvecs = traj.at(np.arange(config.num_frames) / FPS)
    T_true = _float32_exact(poses_from_shake(T_ref_from_world, centres, rotvecs))
    T_stored = apply_tracking_error(
        T_true, config.tracking, _rng(config.seed, _STREAM_POSE_SCALE),
        _rng(config.seed, _STREAM_POSE_DRIFT), _rng(config.seed, _STREAM_POSE_NOISE))
    return BundlePlan(config, (H, W), K_land, K, T_true, T_stored, T_scene_from_world,
                      traj, T_ref_from_world, exposure_gains(config))


def frame_info(plan: BundlePlan, i: int) -> dict:
    """The ``info_i`` dict of frame ``i`` (stored pose, ARKit conventions).

    ``world_pose`` is ``inv(world_to_camera)`` turned into the landscape sensor axes
    (see :func:`hndr_classic.synth.shake.world_pose_from_view`); ``euler_angles``
    are ``(pitch, yaw, roll)`` of ``world_pose``.
    """
    w2c = arkit_from_opencv(plan.T_stored[i])
    world_pose = world_pose_from_view(w2c)
    return {
        "timestamp": float(i / FPS),
        "euler_angles": euler_from_world_pose(world_pose).astype(np.float32),
        "world_pose": world_pose.astype(np.float32),
        "intrinsics": plan.K_landscape.astype(np.float32),
        "world_to_camera": w2c.astype(np.float32),
    }


def readout_bands(plan: BundlePlan) -> list[tuple[slice, float]]:
    """The bands of lines a rolling-shutter frame is ray cast in.

    Returns
    -------
    bands : list of (slice, tau)
        ``slice`` of the pixel coordinate along the readout axis (columns for
        ``u_*``, rows for ``v_*``) and the band's centre time relative to the stored
        pose (s). Empty for a global shutter.
    """
    cfg = plan.config
    if cfg.readout_ms <= 0:
        return []
    sh = plan.shutter
    H, W = plan.image_shape
    n = W if cfg.readout_axis[0] == "u" else H
    b = cfg.readout_band_px
    out = []
    for s in range(0, n, b):
        e = min(s + b, n)
        centre = 0.5 * (s + e - 1)
        px = np.array([centre, 0.0]) if cfg.readout_axis[0] == "u" else np.array([0.0, centre])
        out.append((slice(s, e), float(sh.offset(px))))
    return out


def render_true_view(plan: BundlePlan, i: int) -> View:
    """Noise-free ray-cast colour and depth of frame ``i`` from its true pose(s).

    With a rolling shutter (``config.readout_ms > 0``) every band of
    :func:`readout_bands` is ray cast from the true pose at its own time, so
    ``depth`` is the camera z in each pixel's own line camera.

    Returns
    -------
    view : View
        ``rgb`` (H, W, 3) float32 in 0..255, ``depth`` (H, W) float32 metres.
    """
    scene = get_scene(plan.config.scene, plan.config.scale)
    bands = readout_bands(plan)
    if not bands:
        return render_image(scene, plan.K, plan.T_cam_from_scene(i), plan.image_shape)
    H, W = plan.image_shape
    rgb = np.empty((H, W, 3), np.float32)
    depth = np.empty((H, W), np.float32)
    cols = plan.config.readout_axis[0] == "u"
    for sl, tau in bands:
        if cols:
            v, u = np.mgrid[0:H, sl]
        else:
            v, u = np.mgrid[sl, 0:W]
        pixels = np.stack([u, v], axis=-1).astype(np.float64)
        view = render_pixels(scene, plan.K, plan.T_line_from_scene(i, tau), pixels)
        idx = (slice(None), sl) if cols else (sl, slice(None))
        rgb[idx] = view.rgb
        depth[idx] = view.depth
    return View(rgb, depth)


def exposure_gains(config: SynthConfig) -> np.ndarray:
    """The brightness gain of every frame, (num_frames,) float64; all 1 without
    ``exposure_jitter_pct``. Frame 0 has its own draw, as every frame."""
    n = config.num_frames
    if config.exposure_jitter_pct <= 0:
        return np.ones(n)
    g = 1.0 + 0.01 * config.exposure_jitter_pct * _rng(config.seed, _STREAM_EXPOSURE).standard_normal(n)
    return np.clip(g, 0.05, None)


def _to_uint8(rgb: np.ndarray, rng: np.random.Generator, sigma_dn: float) -> np.ndarray:
    noisy = rgb + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(sigma_dn)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def make_frame(plan: BundlePlan, i: int, view: View, bias: np.ndarray) -> Frame:
    """Turn a noise-free view into a stored frame (sensor noise, phone depth).

    Parameters
    ----------
    plan : BundlePlan
    i : int
    view : View
        From :func:`render_true_view`.
    bias : (256, 192) float32 array
        The bundle's phone-depth bias.

    Returns
    -------
    frame : Frame
    """
    cfg = plan.config
    rgb = view.rgb
    if plan.exposure_gains is not None and plan.exposure_gains[i] != 1.0:
        rgb = rgb * np.float32(plan.exposure_gains[i])
    image = _to_uint8(rgb, _rng(cfg.seed, _STREAM_IMAGE_NOISE, i), cfg.image_noise_dn)
    lidar, conf = simulate_lidar(view.depth, bias, _rng(cfg.seed, _STREAM_LIDAR_NOISE, i),
                                 cfg.lidar_blur_px, cfg.lidar_noise_mm * 1e-3)
    return Frame(image=image, depth=lidar, conf=conf, info=frame_info(plan, i))


def default_path(config: SynthConfig) -> Path:
    """``out/synth/<scene>_seed<S>_k<k>_n<N>.npz``."""
    return Path("out") / "synth" / (
        f"{config.scene}_seed{config.seed}_k{config.scale}_n{config.num_frames}.npz"
    )


def render_bundle(config: SynthConfig, path=None, *,
                  progress: Callable[[int], None] | None = None) -> Path:
    """Render a synthetic bundle in the on-disk ``frame_bundle.npz`` format.

    Parameters
    ----------
    config : SynthConfig
    path : path-like, optional
        Output ``.npz``; default :func:`default_path`. Written atomically.
    progress : callable, optional
        Called with the frame index after each frame is written.

    Returns
    -------
    path : Path
        The bundle, with extension keys ``gt_depth`` (true frame-0 depth at image
        resolution), ``gt_world_to_camera`` (true ARKit view matrices),
        ``scene_name``, ``gt_readout_s`` (true readout time, 0 for a global
        shutter), ``readout_axis``, ``pose_line`` and ``motion_model``.
    """
    path = Path(path) if path is not None else default_path(config)
    plan = plan_bundle(config)
    bias = bias_field(_rng(config.seed, _STREAM_LIDAR_BIAS), config.lidar_bias_mm * 1e-3)
    view0 = render_true_view(plan, 0)
    gt_depth = view0.depth.astype(np.float32)

    def frames() -> Iterator[Frame]:
        yield make_frame(plan, 0, view0, bias)
        for i in range(1, config.num_frames):
            yield make_frame(plan, i, render_true_view(plan, i), bias)

    write_bundle(
        path,
        frames(),
        gt_depth=gt_depth,
        gt_world_to_camera=arkit_from_opencv(plan.T_true).astype(np.float32),
        scene_name=config.scene,
        progress=progress,
        extra={"gt_readout_s": np.array(config.readout_ms * 1e-3),
               "readout_axis": np.array(config.readout_axis),
               "pose_line": np.array(config.pose_line),
               "motion_model": np.array(config.motion)},
    )
    return path


__all__ = ["BundlePlan", "plan_bundle", "readout_bands", "render_bundle", "render_true_view", "frame_info",
           "make_frame", "default_path"]
