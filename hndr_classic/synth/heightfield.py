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
sample spacing along the ray's epipolar line) would be missed; with 16 samples and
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
                 radiance: np.ndarray, n_march: int = 16, n_bisect: int = 10) -> None:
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

    def _ray_terms(self, origin, dirs):
        """Per-ray constants of the scene-camera projection of ``X(t)``.

        ``u(t) = (fx ox + t fx dx) / (oz + t dz) + cx`` and likewise for v; keeping
        contiguous per-component arrays makes each march step ~10 vector ops.
        """
        K = self.K_scene
        f32 = np.float32
        return (
            f32(K[0, 0] * origin[0]), np.ascontiguousarray(dirs[:, 0] * f32(K[0, 0])),
            f32(K[1, 1] * origin[1]), np.ascontiguousarray(dirs[:, 1] * f32(K[1, 1])),
            f32(origin[2]), np.ascontiguousarray(dirs[:, 2]),
            f32(K[0, 2]), f32(K[1, 2]),
        )

    def _f(self, terms, t):
        """Scene-z distance to the surface (negative in front) and scene pixel at ``t``."""
        fox, adx, foy, ady, oz, dz, cx, cy = terms
        z = t * dz
        z += oz
        u = t * adx
        u += fox
        u /= z
        u += cx
        v = t * ady
        v += foy
        v /= z
        v += cy
        z -= sample_fast(self.depth_field, u, v)
        return z, u, v

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> Hits:
        origin = np.asarray(origin, dtype=np.float32)
        dirs = np.asarray(dirs, dtype=np.float32)
        terms = self._ray_terms(origin, dirs)
        oz, dz = terms[4], terms[5]
        eps = np.float32(1e-4)
        zmin, zmax = self.depth_range
        t0 = (np.float32(zmin) - eps - oz) / dz
        t1 = (np.float32(zmax) + eps - oz) / dz
        _, u0, v0 = self._f(terms, t0)
        _, u1, v1 = self._f(terms, t1)
        seg = float(np.max(np.hypot(u1 - u0, v1 - v0))) if len(dirs) else 0.0
        lo_map, hi_map = self._window(int(math.ceil(seg / 2.0)) + 2)
        um, vm = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
        t_a = (sample_nearest(lo_map, um, vm) - eps - oz) / dz
        t_b = (sample_nearest(hi_map, um, vm) + eps - oz) / dz

        # March: t_a tracks the last sample in front of the surface, t_b the first
        # one behind it.
        n = self.n_march
        step = (t_b - t_a) / np.float32(n - 1)
        start = t_a.copy()
        t_end = t_b.copy()
        f_a, _, _ = self._f(terms, t_a)
        f_b = np.zeros_like(f_a)
        found = np.zeros(len(dirs), dtype=bool)
        for j in range(1, n):
            t = start + np.float32(j) * step if j < n - 1 else t_end
            f, _, _ = self._f(terms, t)
            behind = f >= 0
            new = behind & ~found
            front = ~(behind | found)
            np.copyto(t_b, t, where=new)
            np.copyto(f_b, f, where=new)
            np.copyto(t_a, t, where=front)
            np.copyto(f_a, f, where=front)
            found |= new
        # Numerically a ray can end without a sign change (f at the far end within
        # rounding of zero); its far end (f_b = 0) is then taken as the hit.
        for _ in range(self.n_bisect):
            t = 0.5 * (t_a + t_b)
            f, _, _ = self._f(terms, t)
            behind = f >= 0
            front = ~behind
            np.copyto(t_b, t, where=behind)
            np.copyto(f_b, f, where=behind)
            np.copyto(t_a, t, where=front)
            np.copyto(f_a, f, where=front)
        # Final secant step inside the bracket.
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
