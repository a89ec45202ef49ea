"""A tiny analytic test scene with ground truth, written with ``write_bundle``.

Used by the comparison tests and as the fallback of ``hndr demo`` while (or where)
the full renderer :mod:`hndr_classic.synth` is not available. The scene is a
background plane 0.45 m away, slightly slanted, with a raised box 0.36 m away in
front of it; the left third of the background is textureless (uniform grey) and
the rest carries a smooth multi-frequency texture, so the report's textured /
textureless and depth-edge breakdowns both have something to show.

Images are ray-cast exactly (no aliasing filter; the texture is band-limited), so
the photometric error of the true depth is close to zero apart from the small
sensor noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hndr_classic.bundle import Frame, write_bundle
from hndr_classic.geometry.camera import (
    arkit_from_opencv,
    depth_grid_intrinsics,
    landscape_intrinsics,
)
from hndr_classic.geometry.pose import invert_rigid, so3_exp
from hndr_classic.geometry.projection import pixel_grid, unproject

BACKGROUND_Z_M = 0.45
BOX_Z_M = 0.36
#: Box extent in world x, y (metres).
BOX_X = (-0.01, 0.045)
BOX_Y = (-0.03, 0.035)
#: World x below which the background is textureless.
TEXTURELESS_X = -0.035


def _texture(x: np.ndarray, y: np.ndarray, on_box: np.ndarray) -> np.ndarray:
    """Band-limited RGB texture of world points, float in [0, 255]."""
    k = 2 * np.pi / 0.06  # 60 mm period: >= 4 px per period at the finest term
    base = 0.5 + 0.18 * np.sin(k * x) * np.cos(0.7 * k * y)
    base += 0.12 * np.sin(1.9 * k * (x + 0.6 * y) + 1.0)
    base += 0.08 * np.cos(3.1 * k * (0.4 * x - y))
    rgb = np.stack([base, 0.85 * base + 0.1, 1.1 * base - 0.05], axis=-1)
    box_rgb = np.stack([0.6 + 0.2 * np.sin(1.3 * k * y), 0.35 + 0.15 * np.cos(k * x),
                        0.3 + 0.1 * np.sin(2 * k * (x - y))], axis=-1)
    rgb = np.where(on_box[..., None], box_rgb, rgb)
    flat = (x < TEXTURELESS_X) & ~on_box
    rgb = np.where(flat[..., None], 0.55, rgb)
    return np.clip(rgb, 0, 1) * 255.0


def _cast(T_cam_from_world: np.ndarray, K: np.ndarray, shape: tuple[int, int]):
    """Ray-cast the scene.

    Returns
    -------
    depth : (H, W) float64
        Camera z of the first hit, metres.
    rgb : (H, W, 3) float64
        Colour in [0, 255].
    """
    T_world_from_cam = invert_rigid(T_cam_from_world)
    R, c = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    rays_cam = unproject(pixel_grid(shape), np.ones(shape), K)  # (H, W, 3), z = 1
    rays = rays_cam @ R.T
    # Background plane z_w = BACKGROUND_Z_M + 0.15 * x_w (a gentle slant).
    n = np.array([-0.15, 0.0, 1.0])
    t_bg = (BACKGROUND_Z_M - c @ n) / (rays @ n)
    t_box = (BOX_Z_M - c[2]) / rays[..., 2]
    p_box = c + t_box[..., None] * rays
    on_box = ((p_box[..., 0] >= BOX_X[0]) & (p_box[..., 0] <= BOX_X[1])
              & (p_box[..., 1] >= BOX_Y[0]) & (p_box[..., 1] <= BOX_Y[1]))
    t = np.where(on_box, t_box, t_bg)
    p = c + t[..., None] * rays
    return t, _texture(p[..., 0], p[..., 1], on_box)  # t is camera z since ray z_cam = 1


def write_tiny_bundle(path, num_frames: int = 8, image_shape=(128, 96), depth_shape=(64, 48),
                      seed: int = 0, baseline_mm: float = 4.0) -> Path:
    """Write the tiny scene as a ``frame_bundle.npz`` with ``gt_depth``.

    Parameters
    ----------
    path : path-like
    num_frames : int
    image_shape : (H, W)
        Portrait image size; must share the aspect ratio of ``depth_shape``.
    depth_shape : (h, w)
    seed : int
        Seeds the hand shake, the phone-depth noise and the image noise.
    baseline_mm : float
        Radius of the camera positions around the reference.

    Returns
    -------
    path : Path
    """
    rng = np.random.default_rng(seed)
    H, W = image_shape
    f = 1.1 * W  # a phone-like field of view (~49 degrees across)
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    K_depth = depth_grid_intrinsics(K, image_shape, depth_shape)
    def pose(rotvec, t):
        T = np.eye(4)
        T[:3, :3] = so3_exp(np.asarray(rotvec, dtype=np.float64))
        T[:3, 3] = t
        return T

    # An arbitrary world frame, so nothing assumes the reference is the identity.
    T_world_origin = pose(np.array([0.01, -0.02, 0.005]), np.array([0.1, 0.2, -0.05]))

    angles = np.linspace(0, 2 * np.pi, num_frames, endpoint=False)

    def frames():
        for i in range(num_frames):
            r = 0.0 if i == 0 else baseline_mm / 1000.0 * (0.5 + 0.5 * rng.random())
            t = np.array([r * np.cos(angles[i]), r * np.sin(angles[i]), 0.0])
            rot = np.zeros(3) if i == 0 else rng.normal(0, np.deg2rad(0.05), 3)
            T_cam_from_scene = invert_rigid(pose(rot, t))
            # Scene coordinates are the reference camera's; the stored world differs.
            T_cam_from_world = T_cam_from_scene @ invert_rigid(T_world_origin)
            _, rgb = _cast(T_cam_from_scene, K, image_shape)
            rgb = rgb + rng.normal(0, 0.5, rgb.shape)
            depth_low, _ = _cast(T_cam_from_scene, K_depth, depth_shape)
            depth_low = depth_low + rng.normal(0, 0.002, depth_low.shape)
            info = {
                "timestamp": i / 60.0,
                "euler_angles": np.zeros(3, np.float32),
                "world_pose": np.eye(4, dtype=np.float32),
                "intrinsics": landscape_intrinsics(K, W).astype(np.float32),
                "world_to_camera": arkit_from_opencv(T_cam_from_world).astype(np.float32),
            }
            yield Frame(np.clip(rgb, 0, 255).round().astype(np.uint8),
                        depth_low.astype(np.float32), np.full(depth_shape, 2, np.uint8), info)

    gt, _ = _cast(np.eye(4), K, image_shape)  # frame 0 is the scene origin
    path = Path(path)
    write_bundle(path, frames(), gt_depth=gt.astype(np.float32), scene_name="tiny-box")
    return path
