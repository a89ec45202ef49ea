"""Ray-cast rendering of a scene from a camera pose.

Every frame is ray cast from its own true pose (nothing is warped from frame 0), so
disocclusions and occlusion edges are right in every view. Rays are processed in
batches to bound memory; at full resolution a frame is ~2.8 M rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hndr_classic.geometry.pose import invert_rigid
from hndr_classic.synth.base import Scene

#: Rays per batch (keeps temporaries in cache-friendly sizes, ~10 MB).
BATCH = 1 << 18


@dataclass
class View:
    """Noise-free render.

    Attributes
    ----------
    rgb : (..., 3) float32 array
        Radiance, 0..255.
    depth : (...) float32 array
        Camera z of the first hit, metres (``inf`` where nothing was hit).
    """

    rgb: np.ndarray
    depth: np.ndarray


def _scene_dirs(px: np.ndarray, K: np.ndarray, R_scene_from_cam: np.ndarray) -> np.ndarray:
    """Scene-frame directions of pixel rays with unit z in the viewing camera.

    Parameters
    ----------
    px : (N, 2) float64 array
    K : (3, 3) array
    R_scene_from_cam : (3, 3) array

    Returns
    -------
    dirs : (N, 3) float32 array
    """
    # float64 for the pixel offsets (exact at 1e-12 px), float32 afterwards: the
    # 3-D rays need only ~1e-7 relative precision.
    x = ((px[:, 0] - K[0, 2]) / K[0, 0]).astype(np.float32)
    y = ((px[:, 1] - K[1, 2]) / K[1, 1]).astype(np.float32)
    R = R_scene_from_cam.astype(np.float32)
    dirs = np.empty((len(px), 3), dtype=np.float32)
    for k in range(3):
        dirs[:, k] = R[k, 0] * x + R[k, 1] * y + R[k, 2]
    return dirs


def render_pixels(scene: Scene, K: np.ndarray, T_cam_from_scene: np.ndarray,
                  pixels: np.ndarray) -> View:
    """Ray cast arbitrary (sub-pixel) image positions.

    Parameters
    ----------
    scene : Scene
    K : (3, 3) array
        Portrait OpenCV intrinsics of the viewing camera.
    T_cam_from_scene : (4, 4) array
        Pose of the viewing camera relative to the scene frame.
    pixels : (..., 2) array
        ``(u, v)`` positions; integers are pixel centres.

    Returns
    -------
    view : View
        With the leading shape of ``pixels``.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    lead = pixels.shape[:-1]
    px = pixels.reshape(-1, 2)
    T_scene_from_cam = invert_rigid(T_cam_from_scene)
    R = T_scene_from_cam[:3, :3]
    origin = T_scene_from_cam[:3, 3]
    rgb = np.empty((len(px), 3), dtype=np.float32)
    depth = np.empty(len(px), dtype=np.float32)
    for s in range(0, len(px), BATCH):
        dirs = _scene_dirs(px[s:s + BATCH], K, R)
        hits = scene.intersect(origin, dirs)
        t = np.where(np.isfinite(hits.t), hits.t, 0.0).astype(np.float32)
        points = dirs * t[:, None]
        points += origin.astype(np.float32)
        rgb[s:s + BATCH] = scene.radiance(points, hits)
        depth[s:s + BATCH] = hits.t
    return View(rgb.reshape(*lead, 3), depth.reshape(lead))


def render_image(scene: Scene, K: np.ndarray, T_cam_from_scene: np.ndarray,
                 shape: tuple[int, int]) -> View:
    """Ray cast every pixel centre of an image.

    Parameters
    ----------
    scene : Scene
    K : (3, 3) array
    T_cam_from_scene : (4, 4) array
    shape : (H, W)

    Returns
    -------
    view : View
        ``rgb`` (H, W, 3), ``depth`` (H, W).
    """
    H, W = shape
    v, u = np.mgrid[0:H, 0:W]
    pixels = np.stack([u, v], axis=-1).astype(np.float64)
    return render_pixels(scene, K, T_cam_from_scene, pixels)
