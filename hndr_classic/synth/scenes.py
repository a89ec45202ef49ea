"""The scene registry: ``relief``, ``tabletop`` and ``motorcycle``.

Scene geometry is fixed (independent of the seed) so that bundles of different
seeds differ only in how the scene was captured. Positions of relief features are
given in full-resolution *image* pixels of the scene camera (portrait, 1920 x 1440)
and shifted by the margin onto the scene grid.
"""

from __future__ import annotations

from functools import lru_cache
from collections.abc import Callable

import cv2
import numpy as np
from scipy import ndimage
from skimage import data

from hndr_classic.errors import ConfigError
from hndr_classic.synth.analytic import AnalyticScene, Box, Cylinder, Material, Plane, Sphere
from hndr_classic.synth.base import SCENE_MARGIN_PX, Scene, scene_camera, scene_rays
from hndr_classic.synth.heightfield import HeightFieldScene, shading_from_depth
from hndr_classic.synth.textures import albedo_map, cover_resize, detail_layer, prefilter, \
    to_radiance

M = SCENE_MARGIN_PX

#: Direction towards the light in the scene frame: upper left, in front.
LIGHT = np.array([-0.45, -0.55, -0.70]) / np.linalg.norm([-0.45, -0.55, -0.70])


# --------------------------------------------------------------------- relief
def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def bevel(mask: np.ndarray, width_px: float) -> np.ndarray:
    """Smooth 0..1 profile of a binary mask with a bevel of ``width_px``.

    The profile is a smoothstep of the signed distance to the mask boundary,
    centred on it, so a carved shape has sloped (not vertical) walls.

    Parameters
    ----------
    mask : (H, W) bool array
    width_px : float

    Returns
    -------
    profile : (H, W) float32 array
        0 far outside, 1 far inside.
    """
    out = np.zeros(mask.shape, dtype=np.float32)
    rows, cols = np.nonzero(mask)
    if not len(rows):
        return out
    # Only a box around the mask can be non-zero: work on that crop.
    pad = int(np.ceil(width_px)) + 2
    r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, mask.shape[0])
    c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, mask.shape[1])
    m = np.ascontiguousarray(mask[r0:r1, c0:c1]).astype(np.uint8)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    sd = np.where(m > 0, inside - 0.5, 0.5 - outside)
    out[r0:r1, c0:c1] = _smoothstep(sd / width_px + 0.5)
    return out


def _paste(canvas_shape, src: np.ndarray, top: int, left: int) -> np.ndarray:
    out = np.zeros(canvas_shape, dtype=bool)
    out[top:top + src.shape[0], left:left + src.shape[1]] = src
    return out


def relief_height(grid_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Relief of the ``relief`` scene: height above/below the base plane.

    Positive values are carved (further from the camera), negative ones raised.

    Parameters
    ----------
    grid_shape : (Hs, Ws)

    Returns
    -------
    height_m : (Hs, Ws) float32 array
        Offset of the surface along the scene camera's z, metres.
    textureless : (Hs, Ws) bool array
        The uniform-colour region.
    """
    Hs, Ws = grid_shape
    h = np.zeros(grid_shape, dtype=np.float32)
    v, u = np.mgrid[0:Hs, 0:Ws].astype(np.float32)
    v -= M
    u -= M

    # A horse carved 5 mm deep with a 14 px (~3.5 mm) bevel.
    horse = ~data.horse()
    horse = cv2.resize(horse.astype(np.uint8), (700, 574), interpolation=cv2.INTER_NEAREST) > 0
    h += 0.005 * bevel(_paste(grid_shape, horse, M + 180, M + 80), 14.0)

    # Text carved 2 mm deep (Hershey font stroke), bevel 5 px.
    text = np.zeros(grid_shape, dtype=np.uint8)
    cv2.putText(text, "HNDR", (M + 110, M + 1060), cv2.FONT_HERSHEY_SIMPLEX, 7.0, 255, 40,
                cv2.LINE_AA)
    h += 0.002 * bevel(text > 127, 5.0)

    # A staircase of raised squares: 1, 2, 4 and 8 mm.
    for k, mm in enumerate((1.0, 2.0, 4.0, 8.0)):
        sq = np.zeros(grid_shape, dtype=bool)
        r0, c0 = M + 1180, M + 110 + 320 * k
        sq[r0:r0 + 180, c0:c0 + 180] = True
        h -= 0.001 * mm * bevel(sq, 8.0)

    # Smooth bumps and dimples (Gaussian), cm-scale to mm-scale.
    for (row, col, sigma, mm) in ((260, 1130, 90.0, -12.0), (700, 1180, 40.0, -4.0),
                                  (1480, 260, 60.0, 6.0), (1500, 1150, 25.0, -2.0)):
        h += 0.001 * mm * np.exp(-((v - row) ** 2 + (u - col) ** 2) / (2 * sigma ** 2))

    # Textureless rectangle with a 6 mm dome inside (only the phone depth sees it).
    textureless = (v >= 1600) & (v < 1860) & (u >= 620) & (u < 1380)
    h -= 0.006 * np.exp(-((v - 1730) ** 2 + (u - 1000) ** 2) / (2 * 70.0 ** 2))
    return h.astype(np.float32), textureless


#: Base plane of ``relief``: unit normal (scene frame, facing the camera) and a
#: point on it. Tilted ~13 degrees; depth 0.33-0.44 m over the view.
RELIEF_PLANE_NORMAL = np.array([0.12, 0.18, -1.0]) / np.linalg.norm([0.12, 0.18, -1.0])
RELIEF_PLANE_POINT = np.array([0.0, 0.0, 0.38])


def plane_depth(rays: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Depth along unit-z rays of the plane through ``point`` with ``normal``.

    Parameters
    ----------
    rays : (..., 3) array
        Unit-z rays from the camera centre (origin of the frame).
    normal, point : (3,) arrays

    Returns
    -------
    depth : (...) float64 array
    """
    return (normal @ point) / (rays @ normal)


class ReliefScene(HeightFieldScene):
    """The ``relief`` height field, with its ground truth relief kept for tests and plots."""

    relief_height: np.ndarray
    textureless: np.ndarray
    plane: tuple[np.ndarray, np.ndarray]


def build_relief(scale: int) -> ReliefScene:
    """The ``relief`` scene: a tilted textured plane with carved and raised relief."""
    K_s, shape = scene_camera()
    rays = scene_rays(K_s, shape)
    height, textureless = relief_height(shape)
    depth = plane_depth(rays, RELIEF_PLANE_NORMAL, RELIEF_PLANE_POINT) + height
    albedo = albedo_map("astronaut", "gravel", shape, contrast=0.35)
    albedo = 0.6 * albedo + 0.4 * albedo_map("coffee", "brick", shape, contrast=0.3,
                                             detail_offset=(97, 211))
    shading = shading_from_depth(depth, rays, LIGHT)
    # The textureless region is a uniform matte colour without shading: nothing in
    # the images tells where its dome is.
    albedo[textureless] = (150.0, 140.0, 120.0)
    shading[textureless] = 1.0
    radiance = prefilter(to_radiance(albedo, shading), scale)
    scene = ReliefScene(
        "relief",
        "tilted textured plane at 0.33-0.44 m with a carved horse (5 mm), carved text "
        "(2 mm), raised steps (1-8 mm), bumps and dimples (2-12 mm) and a textureless "
        "rectangle holding a 6 mm dome",
        depth.astype(np.float32),
        radiance,
    )
    scene.relief_height = height
    scene.textureless = textureless
    scene.plane = (RELIEF_PLANE_NORMAL.copy(), RELIEF_PLANE_POINT.copy())
    return scene


# ------------------------------------------------------------------- tabletop
def build_tabletop(scale: int) -> AnalyticScene:
    """The ``tabletop`` scene: primitives in front of a wall and a table."""
    K_s, shape = scene_camera()

    def mat(base, detail, tint=(1.0, 1.0, 1.0), offset=(0, 0), contrast=0.3):
        return Material(prefilter(albedo_map(base, detail, shape, tint=tint,
                                             detail_offset=offset, contrast=contrast), scale))

    wall_albedo = albedo_map("brick", "gravel", shape, tint=(1.05, 0.85, 0.7), contrast=0.3)
    # Textureless patch on the wall (upper right of the view).
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    patch = (v >= M + 60) & (v < M + 420) & (u >= M + 980) & (u < M + 1400)
    wall_albedo[patch] = (170.0, 165.0, 150.0)
    materials = [
        Material(prefilter(wall_albedo, scale)),                          # 0 wall
        mat("coffee", "grass", offset=(50, 80), contrast=0.35),           # 1 table
        mat("astronaut", "gravel", offset=(300, 10)),                     # 2 sphere
        mat("rocket", "brick", offset=(20, 400)),                         # 3 box
        mat("chelsea", "grass", offset=(210, 330)),                       # 4 cylinder
        Material(None, (90.0, 150.0, 200.0)),                             # 5 uniform sphere
        mat("camera", "gravel", tint=(0.8, 1.0, 0.9), offset=(7, 7)),     # 6 small box
    ]
    wall_n = np.array([np.sin(np.radians(8.0)), 0.0, -np.cos(np.radians(8.0))])
    table_n = np.array([0.0, -1.0, -0.6]) / np.linalg.norm([0.0, -1.0, -0.6])
    primitives = [
        Plane(wall_n, float(wall_n @ np.array([0.0, 0.0, 0.62])), material=0),
        Plane(table_n, float(table_n @ np.array([0.0, 0.30, 0.50])), material=1),
        Sphere(np.array([-0.055, -0.075, 0.36]), 0.055, material=2),
        Box(np.array([0.035, -0.04, 0.43]), np.array([0.055, 0.045, 0.035]),
            rotvec=np.array([0.15, 0.45, 0.05]), material=3),
        Cylinder(np.array([-0.045, 0.12, 0.44]), 0.035, 0.07,
                 rotvec=np.array([0.0, 0.0, 0.18]), material=4),
        Sphere(np.array([0.085, 0.10, 0.27]), 0.03, material=5),
        Box(np.array([0.02, 0.055, 0.22]), np.array([0.02, 0.02, 0.02]),
            rotvec=np.array([0.3, 0.6, 0.2]), material=6),
    ]
    return AnalyticScene(
        "tabletop",
        "spheres, boxes and a cylinder at 0.2-0.48 m in front of a wall (0.58-0.66 m) "
        "and a table (0.5-0.62 m); exact occlusion edges; a textureless wall patch and "
        "a uniformly coloured sphere",
        primitives, materials, LIGHT, 0.5, (0.2, 0.66),
    )


# ----------------------------------------------------------------- motorcycle
#: Depth range the Middlebury disparities are mapped into (metres).
MOTORCYCLE_RANGE = (0.25, 0.60)


def fill_invalid(disp: np.ndarray) -> np.ndarray:
    """Fill non-finite disparities with the nearest valid one, then median-smooth
    the filled pixels (holes in Middlebury ground truth are mostly occlusions).

    Parameters
    ----------
    disp : (h, w) float array

    Returns
    -------
    filled : (h, w) float32 array
    """
    bad = ~np.isfinite(disp)
    _, (ri, ci) = ndimage.distance_transform_edt(bad, return_indices=True)
    filled = disp[ri, ci].astype(np.float32)
    med = ndimage.median_filter(filled, size=5)
    return np.where(bad, med, filled).astype(np.float32)


def disparity_to_depth(disp: np.ndarray, near: float, far: float) -> np.ndarray:
    """Inverse-disparity affine map: ``1/z`` is affine in disparity.

    The 0.5th / 99.5th disparity percentiles map to ``far`` / ``near``; values
    beyond are clipped.

    Parameters
    ----------
    disp : (h, w) array
    near, far : float
        Metres.

    Returns
    -------
    depth : (h, w) float32 array
    """
    d0, d1 = np.percentile(disp, [0.5, 99.5])
    a = np.clip((disp - d0) / (d1 - d0), 0.0, 1.0)
    return (1.0 / (1.0 / far + a * (1.0 / near - 1.0 / far))).astype(np.float32)


def build_motorcycle(scale: int) -> HeightFieldScene:
    """The ``motorcycle`` scene: Middlebury 2014 depth as a height field."""
    _, shape = scene_camera()
    left, _, disp = data.stereo_motorcycle()
    depth_src = disparity_to_depth(fill_invalid(disp), *MOTORCYCLE_RANGE)
    # Linear (not cubic) resize keeps depth inside the mapped range at edges.
    depth = cover_resize(depth_src, shape, interpolation=cv2.INTER_LINEAR)
    albedo = cover_resize(left.astype(np.float32), shape)
    albedo *= detail_layer("gravel", shape, (31, 57), contrast=0.15)[:, :, None]
    radiance = prefilter(to_radiance(np.clip(albedo, 0, 255)), scale)
    return HeightFieldScene(
        "motorcycle",
        "Middlebury 2014 'Motorcycle' ground-truth disparity (scikit-image) mapped to "
        "0.25-0.60 m by an inverse-disparity affine map, textured with the left image",
        depth.astype(np.float32),
        radiance,
    )


_BUILDERS: dict[str, Callable[[int], Scene]] = {
    "relief": build_relief,
    "tabletop": build_tabletop,
    "motorcycle": build_motorcycle,
}


def list_scenes() -> list[str]:
    """Names of the available scenes."""
    return list(_BUILDERS)


@lru_cache(maxsize=4)
def get_scene(name: str, scale: int) -> Scene:
    """Build (or reuse) a scene with textures prefiltered for image scale ``scale``.

    Raises
    ------
    ConfigError
        For an unknown scene name.
    """
    if name not in _BUILDERS:
        raise ConfigError(f"scene: unknown scene {name!r} (choose from {', '.join(_BUILDERS)})")
    return _BUILDERS[name](int(scale))
