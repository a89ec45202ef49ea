"""Scenes whose surface is a depth map over the scene camera, and their ray marcher.

The surface is ``{ Z(u, v) * K_scene^-1 [u, v, 1] }`` with ``Z`` bilinearly
interpolated from a grid. A viewing ray crosses it where
``f(t) = z_scene(t) - Z(u_scene(t), v_scene(t))`` changes sign from negative (in
front of the surface) to positive.

Marching (per ray, vectorised over all rays):

1. The ray's projection into the scene camera for the whole global depth range is
   a short epipolar segment (hand-shake baselines are millimetres); the minimum and
   maximum of ``Z`` over a window that covers that segment bracket the crossing in
   depth. The window half-size is chosen per batch from the longest segment.
2. ``n_march`` evenly spaced samples inside that local bracket find the first
   sign change (local brackets are narrow on smooth surfaces, so the samples are
   dense; at occlusion edges they still step ~1 scene pixel or less).
3. ``n_bisect`` bisection steps and a final secant step locate it precisely.

A crossing hidden between two march samples (a surface feature thinner than the
sample spacing along the ray's epipolar line) would be missed; with 20 samples and
hand-shake segments of at most a few tens of pixels this is well below one pixel.
"""

from __future__ import annotations

import math

import numpy as np

from hndr_classic.synth.base import Hits, Scene
from hndr_classic.synth.sampling import box_min_max, sample_exact, sample_fast, sample_nearest


class HeightFieldScene(Scene):
    """A depth field over the scene camera with a baked radiance map.

    Parameters
    ----------
    name, description : str
    depth_field : (Hs, Ws) float32 array
        Scene-camera depth of the surface (metres) on the scene-camera grid.
    radiance : (Hs, Ws, 3) float32 array
        Colour (0..255) of the surface point seen at each scene pixel, already
        shaded and prefiltered for the render scale.
    n_march, n_bisect : int
    """

    def __init__(self, name: str, description: str, depth_field: np.ndarray,
                 radiance: np.ndarray, n_march: int = 20, n_bisect: int = 12) -> None:
        super().__init__()
        if depth_field.shape != self.grid_shape or radiance.shape[:2] != self.grid_shape:
            raise ValueError("depth_field and radiance must have the scene grid shape")
        self.name = name
        self.description = description
        self.depth_field = np.ascontiguousarray(depth_field, dtype=np.float32)
        self.radiance_map = np.ascontiguousarray(radiance, dtype=np.float32)
        self.depth_range = (float(self.depth_field.min()), float(self.depth_field.max()))
        self.n_march = int(n_march)
        self.n_bisect = int(n_bisect)
        self._minmax: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------ marching
    def _window(self, radius: int) -> tuple[np.ndarray, np.ndarray]:
        # Radii are rounded up to powers of two so a bundle needs only a few maps.
        r = 1 << max(1, math.ceil(math.log2(max(radius, 2))))
        if r not in self._minmax:
            self._minmax[r] = box_min_max(self.depth_field, r)
        return self._minmax[r]

    def _f(self, origin, dirs, t):
        """Signed distance along scene z to the surface and scene pixel at ``t``."""
        K = self.K_scene
        x = origin[0] + t * dirs[:, 0]
        y = origin[1] + t * dirs[:, 1]
        z = origin[2] + t * dirs[:, 2]
        inv = 1.0 / z
        u = (K[0, 0] * x) * inv + K[0, 2]
        v = (K[1, 1] * y) * inv + K[1, 2]
        return z - sample_fast(self.depth_field, u, v), u, v

    def _t_at_scene_depth(self, origin, dirs, z):
        return (z - origin[2]) / dirs[:, 2]

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> Hits:
        origin = np.asarray(origin, dtype=np.float32)
        dirs = np.asarray(dirs, dtype=np.float32)
        eps = np.float32(1e-4)
        zmin, zmax = self.depth_range
        t0 = self._t_at_scene_depth(origin, dirs, np.float32(zmin) - eps)
        t1 = self._t_at_scene_depth(origin, dirs, np.float32(zmax) + eps)
        _, u0, v0 = self._f(origin, dirs, t0)
        _, u1, v1 = self._f(origin, dirs, t1)
        seg = float(np.max(np.hypot(u1 - u0, v1 - v0))) if len(dirs) else 0.0
        lo_map, hi_map = self._window(int(math.ceil(seg / 2.0)) + 2)
        um, vm = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
        t_a = self._t_at_scene_depth(origin, dirs, sample_nearest(lo_map, um, vm) - eps)
        t_b = self._t_at_scene_depth(origin, dirs, sample_nearest(hi_map, um, vm) + eps)

        # March: t_a tracks the last sample in front of the surface, t_b the first
        # one behind it.
        n = self.n_march
        step = (t_b - t_a) / np.float32(n - 1)
        start = t_a.copy()
        f_a, _, _ = self._f(origin, dirs, t_a)
        f_b = np.full_like(f_a, np.nan)
        t_hi = t_b.copy()
        found = np.zeros(len(dirs), dtype=bool)
        for j in range(1, n):
            t = start + np.float32(j) * step if j < n - 1 else t_hi
            f, _, _ = self._f(origin, dirs, t)
            behind = (f >= 0) & ~found
            front = (f < 0) & ~found
            t_b = np.where(behind, t, t_b)
            f_b = np.where(behind, f, f_b)
            t_a = np.where(front, t, t_a)
            f_a = np.where(front, f, f_a)
            found |= behind
        # Numerically a ray can end without a sign change (f at the far end within
        # rounding of zero); treat its far end as the hit.
        f_b = np.where(found, f_b, np.float32(0.0))
        for _ in range(self.n_bisect):
            t = 0.5 * (t_a + t_b)
            f, _, _ = self._f(origin, dirs, t)
            behind = f >= 0
            t_b = np.where(behind, t, t_b)
            f_b = np.where(behind, f, f_b)
            t_a = np.where(behind, t_a, t)
            f_a = np.where(behind, f_a, f)
        denom = f_b - f_a
        w = np.where(denom > 0, -f_a / np.where(denom > 0, denom, 1.0), 0.5)
        t = t_a + np.clip(w, 0.0, 1.0) * (t_b - t_a)
        return Hits(t=t.astype(np.float32), surface=np.zeros(len(dirs), dtype=np.int16))

    def radiance(self, points: np.ndarray, hits: Hits) -> np.ndarray:
        u, v = self.project_scene(points)
        return sample_exact(self.radiance_map, u, v)


def shading_from_depth(depth_field: np.ndarray, rays: np.ndarray, light: np.ndarray,
                       ambient: float = 0.55) -> np.ndarray:
    """Lambertian shading of a depth field, normalised to 1 on average.

    Parameters
    ----------
    depth_field : (Hs, Ws) array
        Scene-camera depth (metres).
    rays : (Hs, Ws, 3) array
        Unit-z scene-camera rays (:func:`hndr_classic.synth.base.scene_rays`).
    light : (3,) array
        Unit direction towards the light, scene frame.
    ambient : float
        Fraction of light that does not depend on the normal.

    Returns
    -------
    shading : (Hs, Ws) float32 array
    """
    X = depth_field[:, :, None] * rays
    Xu = np.gradient(X, axis=1)
    Xv = np.gradient(X, axis=0)
    n = np.cross(Xv, Xu)  # faces the camera (-z) for a fronto-parallel surface
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    lam = np.maximum(n @ np.asarray(light, dtype=np.float64), 0.0)
    s = ambient + (1.0 - ambient) * lam
    return (s / np.median(s)).astype(np.float32)
