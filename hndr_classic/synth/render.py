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
        p = px[s:s + BATCH]
        rays_cam = np.stack(
            [(p[:, 0] - K[0, 2]) / K[0, 0], (p[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(p))],
            axis=1,
        )
        dirs = rays_cam @ R.T  # unit z in the viewing camera
        hits = scene.intersect(origin, dirs)
        t = np.asarray(hits.t, dtype=np.float64)
        points = origin + np.where(np.isfinite(t), t, 0.0)[:, None] * dirs
        rgb[s:s + BATCH] = scene.radiance(points, hits)
        depth[s:s + BATCH] = t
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
