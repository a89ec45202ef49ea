"""Small ray-cast bundles for the neural solver's tests and benchmark.

A textured background plane with a textured rectangular foreground plane in front
of it (depth edges, clear parallax), rendered exactly by ray casting in every frame.
Poses and intrinsics are written in the capture app's conventions (landscape ARKit
intrinsics, ARKit view matrices) and read back through the shared bundle reader, so
everything the solver sees goes through the project's one set of conventions.

This is deliberately simple; the project's full scene generator is
``hndr_classic.synth`` (``hndr synth``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hndr_classic.bundle.writer import Frame, write_bundle
from hndr_classic.geometry.camera import (
    arkit_from_opencv,
    depth_grid_intrinsics,
    landscape_intrinsics,
)
from hndr_classic.geometry.pose import so3_exp


@dataclass
class PlanesScene:
    """Two textured planes in reference-camera coordinates (metres).

    Attributes
    ----------
    z_bg : float
        Background depth at the optical axis.
    slope : (2,) tuple
        Background ``dz/dx, dz/dy``.
    z_fg : float or None
        Foreground plane depth (``None``: no foreground).
    fg_half : (2,) tuple
        Half extent of the foreground rectangle in x, y.
    texture_period_px : float
        Shortest texture period at the reference image (pixels).
    textured : bool
        ``False`` renders a uniform grey scene.
    """

    z_bg: float = 0.45
    slope: tuple[float, float] = (0.1, 0.05)
    z_fg: float | None = 0.32
    fg_half: tuple[float, float] = (0.05, 0.07)
    texture_period_px: float = 6.0
    textured: bool = True


def _texture(x, y, rng_seed, freq_scale, textured):
    if not textured:
        return np.full(x.shape + (3,), 128.0)
    rng = np.random.default_rng(rng_seed)
    out = np.full(x.shape + (3,), 128.0)
    for _ in range(12):
        ang = rng.uniform(0, np.pi)
        f = freq_scale * rng.uniform(0.15, 1.0)
        phase = rng.uniform(0, 2 * np.pi)
        amp = rng.uniform(10, 25, size=3)
        s = np.sin(f * (np.cos(ang) * x + np.sin(ang) * y) + phase)
        out += s[..., None] * amp
    return out


def _cast(scene: PlanesScene, origin, dirs, freq_scale, seed):
    """Hit depth (along dirs, which have camera z = 1) and colour of each ray."""
    ox, oy, oz = origin
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    a, b = scene.slope
    # Background z = z_bg + a x + b y.
    denom = dz - a * dx - b * dy
    t_bg = (scene.z_bg + a * ox + b * oy - oz) / denom
    px, py = ox + t_bg * dx, oy + t_bg * dy
    col = _texture(px, py, seed, freq_scale, scene.textured)
    t = t_bg
    if scene.z_fg is not None:
        t_fg = (scene.z_fg - oz) / dz
        fx, fy = ox + t_fg * dx, oy + t_fg * dy
        hit = (np.abs(fx) <= scene.fg_half[0]) & (np.abs(fy) <= scene.fg_half[1]) & (t_fg > 0)
        hit &= t_fg < t_bg
        col_fg = _texture(fx, fy, seed + 1, freq_scale, scene.textured)
        col = np.where(hit[..., None], col_fg, col)
        t = np.where(hit, t_fg, t_bg)
    return t, col


def _render(scene, K, R_world_from_cam, centre, shape, freq_scale, seed):
    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_world = d_cam @ R_world_from_cam.T
    return _cast(scene, centre, d_world, freq_scale, seed)


def make_planes_bundle(path, num_frames: int = 8, image_shape=(96, 72), depth_shape=(64, 48),
                       baseline_mm: float = 6.0, rotation_deg: float = 0.05,
                       scene: PlanesScene | None = None, seed: int = 0,
                       lidar_blur_px: float = 1.5, lidar_noise_m: float = 0.001,
                       identity: bool = False, f_full: float = 1574.1) -> dict:
    """Render and write a two-plane bundle.

    Parameters
    ----------
    path : path-like
        Output ``.npz``.
    num_frames : int
    image_shape, depth_shape : (rows, cols)
        Must share the aspect ratio.
    baseline_mm : float
        Camera centres lie on a random walk scaled so the widest is this far from
        the reference (in-plane x, y with a little z).
    rotation_deg : float
        Largest rotation relative to the reference.
    scene : PlanesScene, optional
    seed : int
    lidar_blur_px, lidar_noise_m : float
        Phone depth = true depth of each frame on the depth grid, Gaussian-blurred
        (depth pixels) plus noise.
    identity : bool
        Every frame is the reference (identity poses, identical images).
    f_full : float
        Focal length at 1920 rows; scaled with the image.

    Returns
    -------
    info : dict
        ``gt_depth`` (H, W) and ``K`` (3, 3) portrait intrinsics of the reference.
    """
    scene = scene or PlanesScene()
    rng = np.random.default_rng(seed)
    H, W = image_shape
    s = H / 1920.0
    K = np.array([[f_full * s, 0, (W - 1) / 2.0 + 0.3], [0, f_full * s, (H - 1) / 2.0 - 0.2],
                  [0, 0, 1.0]])
    K_land = landscape_intrinsics(K, W)
    K_d = depth_grid_intrinsics(K, image_shape, depth_shape)
    freq_scale = 2 * np.pi / (scene.texture_period_px * scene.z_bg / K[0, 0])
    # A world frame that is not the reference camera (the reader must not assume it).
    R_w = so3_exp(np.array([0.02, -0.01, 0.03]))
    t_w = np.array([0.1, -0.05, 0.02])
    steps = rng.normal(size=(num_frames, 3)) * np.array([1.0, 1.0, 0.2])
    centres = np.cumsum(steps, axis=0)
    centres -= centres[0]
    far = np.max(np.linalg.norm(centres, axis=1))
    centres *= (baseline_mm / 1000.0) / far if far > 0 else 0.0
    rots = np.cumsum(rng.normal(size=(num_frames, 3)), axis=0)
    rots -= rots[0]
    rfar = np.max(np.linalg.norm(rots, axis=1))
    rots *= np.radians(rotation_deg) / rfar if rfar > 0 else 0.0
    if identity:
        centres[:] = 0.0
        rots[:] = 0.0
    frames = []
    gt0 = None
    for i in range(num_frames):
        R_ref_from_cam = so3_exp(rots[i])
        depth, col = _render(scene, K, R_ref_from_cam, centres[i], image_shape, freq_scale, seed)
        d_lo, _ = _render(scene, K_d, R_ref_from_cam, centres[i], depth_shape, freq_scale, seed)
        if i == 0:
            gt0 = depth.astype(np.float32)
        if lidar_blur_px > 0:
            d_lo = cv2.GaussianBlur(d_lo, (0, 0), lidar_blur_px)
        d_lo = d_lo + rng.normal(scale=lidar_noise_m, size=d_lo.shape) if lidar_noise_m else d_lo
        # T_cam_from_ref, then through the (non-trivial) world frame.
        T_ref_from_cam = np.eye(4)
        T_ref_from_cam[:3, :3] = R_ref_from_cam
        T_ref_from_cam[:3, 3] = centres[i]
        T_world_from_ref = np.eye(4)
        T_world_from_ref[:3, :3] = R_w
        T_world_from_ref[:3, 3] = t_w
        T_cam_from_world = np.linalg.inv(T_world_from_ref @ T_ref_from_cam)
        info = {
            "timestamp": i / 60.0,
            "euler_angles": np.zeros(3),
            "world_pose": np.eye(4),
            "intrinsics": K_land,
            "world_to_camera": arkit_from_opencv(T_cam_from_world),
        }
        img = np.clip(np.round(col), 0, 255).astype(np.uint8)
        frames.append(Frame(img, d_lo.astype(np.float32),
                            np.full(depth_shape, 2, np.uint8), info))
    write_bundle(path, frames, gt_depth=gt0, scene_name="planes")
    return {"gt_depth": gt0, "K": K}
