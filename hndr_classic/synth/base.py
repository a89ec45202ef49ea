"""The interface every synthetic scene implements, and the shared scene camera.

A scene lives in its own frame ("scene", OpenCV axes: x right, y down, z forward)
attached to a *scene camera*: a full-resolution portrait pinhole with a margin of
``SCENE_MARGIN_PX`` pixels on every side so that shaken views stay inside it. The
scene camera doubles as the scenes' texture camera: the colour of a surface point
``X`` is a radiance map looked up at ``X``'s projection into it, which makes colour
a continuous function of the 3-D point.

Rays are given as ``X(t) = origin + t * dirs`` in the scene frame, where ``dirs``
is the viewing camera's ray with *unit z in that camera*, so the ray parameter
``t`` at a hit is directly the viewing camera's depth.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from hndr_classic.geometry.camera import (
    FULL_IMAGE_SHAPE,
    IPHONE12PRO_K_LANDSCAPE,
    portrait_intrinsics,
)

#: Extra texture/field pixels around the full-resolution view (covers about 4 degrees
#: of rotation or 2 cm of translation at 0.3 m, far beyond hand shake).
SCENE_MARGIN_PX = 128


def scene_camera() -> tuple[np.ndarray, tuple[int, int]]:
    """Intrinsics and grid size of the scene (texture) camera.

    Returns
    -------
    K_scene : (3, 3) float64 array
        Full-resolution portrait iPhone intrinsics, principal point shifted by the
        margin.
    grid_shape : (Hs, Ws)
        ``(1920 + 2 m, 1440 + 2 m)``.
    """
    K = portrait_intrinsics(IPHONE12PRO_K_LANDSCAPE, FULL_IMAGE_SHAPE[1])
    K[0, 2] += SCENE_MARGIN_PX
    K[1, 2] += SCENE_MARGIN_PX
    shape = (FULL_IMAGE_SHAPE[0] + 2 * SCENE_MARGIN_PX, FULL_IMAGE_SHAPE[1] + 2 * SCENE_MARGIN_PX)
    return K, shape


def scene_rays(K_scene: np.ndarray, grid_shape: tuple[int, int]) -> np.ndarray:
    """Unit-z rays of every scene-camera pixel.

    Returns
    -------
    rays : (Hs, Ws, 3) float64 array
        ``((u - cx) / fx, (v - cy) / fy, 1)``.
    """
    Hs, Ws = grid_shape
    v, u = np.mgrid[0:Hs, 0:Ws].astype(np.float64)
    return np.stack(
        [(u - K_scene[0, 2]) / K_scene[0, 0], (v - K_scene[1, 2]) / K_scene[1, 1], np.ones_like(u)],
        axis=-1,
    )


@dataclass
class Hits:
    """Result of intersecting rays with a scene.

    Attributes
    ----------
    t : (N,) float array
        Ray parameter of the first hit (= viewing-camera depth); ``inf`` on a miss.
    surface : (N,) int array
        Index of the surface hit (scene-specific; -1 on a miss).
    normal : (N, 3) float array or None
        Unit normal in the scene frame, facing the viewer, where the scene shades
        per hit.
    """

    t: np.ndarray
    surface: np.ndarray
    normal: np.ndarray | None = None


class Scene(ABC):
    """A renderable scene in the scene frame.

    Attributes
    ----------
    name : str
    description : str
    K_scene : (3, 3) array
        Scene (texture) camera intrinsics.
    grid_shape : (Hs, Ws)
    depth_range : (float, float)
        Approximate range of scene-camera depth of the visible surface (metres).
    """

    name: str = ""
    description: str = ""

    def __init__(self) -> None:
        self.K_scene, self.grid_shape = scene_camera()

    def project_scene(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scene-camera pixel of scene-frame points.

        Parameters
        ----------
        points : (N, 3) array

        Returns
        -------
        u, v : (N,) float32 arrays
        """
        K = self.K_scene
        inv_z = 1.0 / points[:, 2]
        u = K[0, 0] * points[:, 0] * inv_z + K[0, 2]
        v = K[1, 1] * points[:, 1] * inv_z + K[1, 2]
        return u.astype(np.float32), v.astype(np.float32)

    @abstractmethod
    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> Hits:
        """First intersection of rays with the scene.

        Parameters
        ----------
        origin : (3,) array
            Viewing-camera centre in the scene frame.
        dirs : (N, 3) array
            Ray directions in the scene frame with unit z in the viewing camera.

        Returns
        -------
        hits : Hits
        """

    @abstractmethod
    def radiance(self, points: np.ndarray, hits: Hits) -> np.ndarray:
        """Noise-free colour of hit points.

        Parameters
        ----------
        points : (N, 3) array
            Scene-frame hit points.
        hits : Hits

        Returns
        -------
        rgb : (N, 3) float32 array
            0..255.
        """
