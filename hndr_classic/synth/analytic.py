"""Closed-form ray intersection with planes, spheres, oriented boxes and finite
cylinders, and a scene made of them.

Every primitive returns, for rays ``X(t) = origin + t * dirs``, the smallest
positive ``t`` (``inf`` on a miss) and the unit normal there; the scene keeps the
nearest hit over all primitives, so occlusion edges are exact.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hndr_classic.synth.base import Hits, Scene
from hndr_classic.synth.sampling import sample_exact
from hndr_classic.synth.textures import to_radiance

_T_MIN = 1e-6


def _nearest_positive(*ts: np.ndarray) -> np.ndarray:
    out = np.full(ts[0].shape, np.inf)
    for t in ts:
        out = np.where((t > _T_MIN) & (t < out), t, out)
    return out


@dataclass
class Plane:
    """Infinite plane ``normal . X = offset`` (scene frame)."""

    normal: np.ndarray
    offset: float
    material: int = 0

    def intersect(self, origin, dirs):
        n = np.asarray(self.normal, dtype=np.float64)
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.offset - origin @ n) / denom
        t = np.where(np.isfinite(t) & (t > _T_MIN), t, np.inf)
        return t, np.broadcast_to(n, dirs.shape)


@dataclass
class Sphere:
    """Sphere of ``radius`` around ``centre``."""

    centre: np.ndarray
    radius: float
    material: int = 0

    def intersect(self, origin, dirs):
        c = np.asarray(self.centre, dtype=np.float64)
        oc = origin - c
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = dirs @ oc
        cc = oc @ oc - self.radius ** 2
        disc = b * b - a * cc
        hit = disc >= 0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        t = np.where(hit, _nearest_positive((-b - sq) / a, (-b + sq) / a), np.inf)
        pts = origin + np.where(np.isfinite(t), t, 0.0)[:, None] * dirs
        return t, (pts - c) / self.radius

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return np.asarray(self.centre, dtype=np.float64), float(self.radius)


def _rotation(rotvec) -> np.ndarray:
    from hndr_classic.geometry.pose import so3_exp

    return so3_exp(np.asarray(rotvec, dtype=np.float64))


@dataclass
class Box:
    """Oriented box: ``centre``, half sizes, rotation vector box-to-scene."""

    centre: np.ndarray
    half: np.ndarray
    rotvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    material: int = 0

    def intersect(self, origin, dirs):
        R = _rotation(self.rotvec)
        h = np.asarray(self.half, dtype=np.float64)
        o = (origin - np.asarray(self.centre, dtype=np.float64)) @ R  # R^T (O - c)
        d = dirs @ R
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
        near = np.minimum(t1, t2)
        far = np.maximum(t1, t2)
        t_near = near.max(axis=1)
        t_far = far.min(axis=1)
        hit = (t_far >= np.maximum(t_near, 0.0)) & (t_near > _T_MIN)
        t = np.where(hit, t_near, np.inf)
        axis = near.argmax(axis=1)
        n_local = np.zeros_like(d)
        rows = np.arange(len(d))
        n_local[rows, axis] = -np.sign(d[rows, axis])
        return t, n_local @ R.T

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return np.asarray(self.centre, dtype=np.float64), float(np.linalg.norm(self.half))


@dataclass
class Cylinder:
    """Finite capped cylinder; its axis is the local y axis of ``rotvec``."""

    centre: np.ndarray
    radius: float
    half_height: float
    rotvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    material: int = 0

    def intersect(self, origin, dirs):
        R = _rotation(self.rotvec)
        o = (origin - np.asarray(self.centre, dtype=np.float64)) @ R
        d = dirs @ R
        r, hh = self.radius, self.half_height
        # Side: (ox + t dx)^2 + (oz + t dz)^2 = r^2 with |y| <= hh.
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        b = o[0] * d[:, 0] + o[2] * d[:, 2]
        c = o[0] ** 2 + o[2] ** 2 - r * r
        disc = b * b - a * c
        ok = (disc >= 0) & (a > 1e-12)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        a_safe = np.where(ok, a, 1.0)
        sides = []
        for sgn in (-1.0, 1.0):
            ts = (-b + sgn * sq) / a_safe
            y = o[1] + ts * d[:, 1]
            sides.append(np.where(ok & (np.abs(y) <= hh), ts, np.inf))
        caps = []
        with np.errstate(divide="ignore", invalid="ignore"):
            for y_cap in (-hh, hh):
                tc = (y_cap - o[1]) / d[:, 1]
                x = o[0] + tc * d[:, 0]
                z = o[2] + tc * d[:, 2]
                caps.append(np.where(np.isfinite(tc) & (x * x + z * z <= r * r), tc, np.inf))
        t = _nearest_positive(*sides, *caps)
        p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
        on_cap = np.abs(np.abs(p[:, 1]) - hh) < 1e-9 + 1e-7 * np.abs(t)
        radial = np.stack([p[:, 0], np.zeros_like(p[:, 0]), p[:, 2]], axis=1) / r
        cap = np.zeros_like(p)
        cap[:, 1] = np.sign(p[:, 1])
        n_local = np.where(on_cap[:, None], cap, radial)
        return t, n_local @ R.T

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return (np.asarray(self.centre, dtype=np.float64),
                float(np.hypot(self.radius, self.half_height)))


def rays_near_sphere(origin: np.ndarray, dirs: np.ndarray, centre: np.ndarray,
                     radius: float) -> np.ndarray:
    """Which rays pass through a sphere (a cheap bounding test).

    Parameters
    ----------
    origin : (3,) array
    dirs : (N, 3) array
    centre : (3,) array
    radius : float

    Returns
    -------
    mask : (N,) bool array
        Conservative (tangent rays count as hits; hits behind the origin too).
    """
    return _near_sphere(origin, dirs, np.einsum("ij,ij->i", dirs, dirs), centre, radius)


def _near_sphere(origin, dirs, dirs_sq, centre, radius):
    oc = origin - centre
    b = dirs @ oc
    return b * b - dirs_sq * (oc @ oc - (radius * 1.001) ** 2) >= 0


@dataclass
class Material:
    """Surface colour: an albedo map looked up in the scene camera, or a constant.

    Attributes
    ----------
    albedo : (Hs, Ws, 3) float32 array or None
        Prefiltered albedo (0..255) on the scene-camera grid.
    rgb : (3,) floats
        Constant albedo used when ``albedo`` is None (textureless surfaces).
    """

    albedo: np.ndarray | None = None
    rgb: tuple[float, float, float] = (128.0, 128.0, 128.0)


class AnalyticScene(Scene):
    """A set of primitives with Lambertian shading.

    Parameters
    ----------
    name, description : str
    primitives : list
        Objects with ``intersect(origin, dirs) -> (t, normal)`` and ``material``.
    materials : list of Material
    light : (3,) array
        Unit direction towards the light (scene frame).
    ambient : float
    depth_range : (float, float)
    """

    def __init__(self, name, description, primitives, materials, light, ambient,
                 depth_range):
        super().__init__()
        self.name = name
        self.description = description
        self.primitives = list(primitives)
        self.materials = list(materials)
        self.light = np.asarray(light, dtype=np.float64) / np.linalg.norm(light)
        self.ambient = float(ambient)
        self.depth_range = depth_range

    def intersect(self, origin, dirs):
        origin = np.asarray(origin, dtype=np.float64)
        # Culling runs in float32 (its 0.1 % radius margin dwarfs rounding); exact
        # intersections in float64.
        dirs32 = np.asarray(dirs, dtype=np.float32)
        dirs = dirs32.astype(np.float64)
        best_t = np.full(len(dirs), np.inf)
        surface = np.full(len(dirs), -1, dtype=np.int16)
        normal = np.zeros((len(dirs), 3))
        dirs_sq = np.einsum("ij,ij->i", dirs32, dirs32)
        origin32 = origin.astype(np.float32)
        for k, prim in enumerate(self.primitives):
            if hasattr(prim, "bounding_sphere"):
                # Objects cover a small part of the view: intersect only the rays
                # through their bounding sphere.
                centre, radius = prim.bounding_sphere()
                near = _near_sphere(origin32, dirs32, dirs_sq, centre.astype(np.float32),
                                    np.float32(radius))
                idx = np.flatnonzero(near)
                if not len(idx):
                    continue
                t, n = prim.intersect(origin, dirs[idx])
            else:
                idx = None
                t, n = prim.intersect(origin, dirs)
            closer = t < (best_t if idx is None else best_t[idx])
            sel = np.flatnonzero(closer) if idx is None else idx[closer]
            best_t[sel] = t[closer]
            surface[sel] = k
            normal[sel] = n[closer]
        # Face the viewer (planes and cylinder caps can be seen from either side).
        flip = np.einsum("ij,ij->i", normal, dirs) > 0
        normal[flip] *= -1.0
        return Hits(t=best_t, surface=surface, normal=normal)

    def radiance(self, points, hits):
        rgb = np.zeros((len(points), 3), dtype=np.float32)
        shade = self.ambient + (1.0 - self.ambient) * np.maximum(hits.normal @ self.light, 0.0)
        for k, prim in enumerate(self.primitives):
            sel = np.flatnonzero(hits.surface == k)
            if not len(sel):
                continue
            mat = self.materials[prim.material]
            if mat.albedo is None:
                albedo = np.broadcast_to(np.asarray(mat.rgb, dtype=np.float32), (len(sel), 3))
            else:
                u, v = self.project_scene(points[sel])
                albedo = sample_exact(mat.albedo, u, v)
            rgb[sel] = to_radiance(albedo, shade[sel])
        return rgb
