"""Shared fixtures of the foundation tests.

``render_scene`` is an *independent renderer*: plain numpy only (no ``hndr_classic``
import), following ``bundle-format.md`` literally the way the capture app's pipeline
produces a bundle: it ray-casts an analytic scene in the *landscape* sensor with the
landscape ARKit matrix, rotates every plane to portrait with ``np.flip(X.T, 1)``,
stores ARKit view matrices (y up, z back) in a world frame that is not the
reference camera, and writes the file with ``np.savez`` (pickled ``info_i`` dicts).
Tests compare the project's reader / geometry against the quantities the renderer
knows by construction (``RenderedScene``).

Scene (in a "scene" frame where the reference camera sits at the origin looking
along +z, OpenCV axes): a tilted background plane ``Z = 0.45 + 0.1 Y`` and a front
rectangle at ``Z = 0.36`` for ``|X| < 0.05, |Y| < 0.07`` (a real occlusion step), both
with band-limited sinusoid textures evaluated continuously on the surfaces.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

# --------------------------------------------------------------------- constants
K_LANDSCAPE_FULL = np.array([[1574.1, 0.0, 962.7], [0.0, 1574.1, 721.9], [0.0, 0.0, 1.0]])
FULL_LANDSCAPE_SIZE = (1440, 1920)  # rows, cols of the landscape sensor
DEPTH_LANDSCAPE_SIZE = (192, 256)
FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])
#: landscape camera axes from portrait camera axes (OpenCV both):
#: X_l = Y_p, Y_l = -X_p, Z_l = Z_p  (portrait u = (W-1) - y_l, v = x_l).
R_L_FROM_P = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

FRONT_Z = 0.36
FRONT_HALF = (0.05, 0.07)
BACK_Z0, BACK_SLOPE = 0.45, 0.1


def rodrigues(w) -> np.ndarray:
    """Own Rodrigues formula (independent of hndr_classic.geometry.pose)."""
    w = np.asarray(w, dtype=np.float64)
    th = np.linalg.norm(w)
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def rigid(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def scale_K_area(K, s) -> np.ndarray:
    """Intrinsics of an image resized by ``s`` with pixel centres ``(x+.5)s-.5``."""
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= s
    K2[1, 1] *= s
    K2[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return K2


def to_portrait(plane: np.ndarray) -> np.ndarray:
    """``np.flip(X.T, 1)`` applied to every 2-D plane (channels last)."""
    if plane.ndim == 2:
        return np.ascontiguousarray(np.flip(plane.T, 1))
    return np.ascontiguousarray(
        np.stack([np.flip(plane[..., c].T, 1) for c in range(plane.shape[2])], -1)
    )


def texture(X, Y, which):
    """Band-limited RGB texture (0..255) on surface coordinates in metres."""
    rng = np.random.default_rng(17 + which)
    out = np.zeros(X.shape + (3,))
    for c in range(3):
        acc = np.zeros(X.shape)
        for _ in range(6):
            wl = rng.uniform(0.006, 0.03)  # wavelengths 6-30 mm (>= ~6 px at scale 4)
            ang = rng.uniform(0, np.pi)
            ph = rng.uniform(0, 2 * np.pi)
            acc += np.cos(2 * np.pi / wl * (np.cos(ang) * X + np.sin(ang) * Y) + ph)
        out[..., c] = 128 + 95 * acc / 6 * 2.0
    return np.clip(out, 0, 255)


def ray_cast(K, T_cam_from_scene, shape):
    """Ray-cast the scene for every pixel centre of an image.

    Returns camera depth (z) and RGB (float, 0..255) of each pixel.
    """
    rows, cols = shape
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float64)
    d_cam = np.stack([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], np.ones_like(x)], -1)
    R = T_cam_from_scene[:3, :3]
    t = T_cam_from_scene[:3, 3]
    o = -R.T @ t
    d = d_cam @ R  # R^T d_cam for each pixel (rows of d_cam)
    lam_f = (FRONT_Z - o[2]) / d[..., 2]
    Xf = o[0] + lam_f * d[..., 0]
    Yf = o[1] + lam_f * d[..., 1]
    front = (lam_f > 0) & (np.abs(Xf) < FRONT_HALF[0]) & (np.abs(Yf) < FRONT_HALF[1])
    lam_b = (BACK_Z0 + BACK_SLOPE * o[1] - o[2]) / (d[..., 2] - BACK_SLOPE * d[..., 1])
    Xb = o[0] + lam_b * d[..., 0]
    Yb = o[1] + lam_b * d[..., 1]
    lam = np.where(front, lam_f, lam_b)  # d_cam has unit z, so z_cam = lam
    rgb = np.where(front[..., None], texture(Xf, Yf, 0), texture(Xb, Yb, 1))
    return lam, rgb


def gaussian_blur(img, sigma):
    r = int(3 * sigma + 1)
    g = np.exp(-np.arange(-r, r + 1) ** 2 / (2 * sigma**2))
    g /= g.sum()
    pad = np.pad(img, r, mode="edge")
    tmp = np.apply_along_axis(lambda a: np.convolve(a, g, mode="valid"), 0, pad)
    return np.apply_along_axis(lambda a: np.convolve(a, g, mode="valid"), 1, tmp)


@dataclass
class RenderedScene:
    """What the independent renderer knows by construction."""

    path: Path
    num_frames: int
    image_shape: tuple  # portrait (H, W)
    depth_shape: tuple  # portrait (h, w)
    K_landscape: np.ndarray  # stored landscape K at image size
    K_portrait: np.ndarray  # exact portrait K, by hand from bundle-format.md
    T_p_from_world: np.ndarray  # (N, 4, 4) OpenCV portrait cameras
    world_to_camera: np.ndarray  # (N, 4, 4) ARKit, as stored
    baselines_mm: np.ndarray  # (N,) camera-centre distance from frame 0
    rotations_deg: np.ndarray  # (N,)
    gt_depth: np.ndarray  # (H, W) portrait, frame 0
    images: list = field(default_factory=list)  # portrait uint8
    depths: list = field(default_factory=list)  # portrait float32 phone depth
    members: dict = field(default_factory=dict)  # everything written to the npz


def render_scene(
    path,
    num_frames=6,
    scale=4,
    baseline_mm=6.0,
    rot_deg=0.25,
    lidar_noise_m=0.003,
    lidar_blur_px=1.5,
    image_noise=1.0,
    seed=0,
    gt_keys=True,
    write=True,
) -> RenderedScene:
    """Render a hand-shake bundle with the app's conventions and write it with
    ``np.savez`` (pickled info dicts), as the real conversion pipeline does."""
    rng = np.random.default_rng(seed)
    Hl, Wl = FULL_LANDSCAPE_SIZE[0] // scale, FULL_LANDSCAPE_SIZE[1] // scale
    K_l = scale_K_area(K_LANDSCAPE_FULL, 1.0 / scale)
    K_ld = scale_K_area(K_l, DEPTH_LANDSCAPE_SIZE[1] / Wl)
    W_p = Hl  # portrait width = landscape rows
    K_p = np.array(
        [[K_l[1, 1], 0, (W_p - 1) - K_l[1, 2]], [0, K_l[0, 0], K_l[0, 2]], [0, 0, 1.0]]
    )
    # Arbitrary world frame (ARKit's start): world_from_scene.
    T_world_from_scene = rigid(rodrigues([0.4, -1.1, 0.6]), [0.8, -0.3, 1.7])
    T_scene_from_world = np.linalg.inv(T_world_from_scene)
    # Hand shake: in-plane translations (frame 0 at the origin), the largest exactly
    # baseline_mm; small rotations.
    offs = np.zeros((num_frames, 3))
    rots = np.zeros((num_frames, 3))
    for i in range(1, num_frames):
        a = 2 * np.pi * i / max(num_frames - 1, 1) + 0.3
        r = baseline_mm * 1e-3 * (0.5 + 0.5 * i / (num_frames - 1))
        offs[i] = [r * np.cos(a), r * np.sin(a), 1e-4 * rng.standard_normal()]
        rots[i] = rng.standard_normal(3)
        rots[i] *= np.radians(rot_deg) * (0.4 + 0.6 * i / (num_frames - 1)) / np.linalg.norm(rots[i])
    members = {}
    T_p = []
    w2c_all = []
    images, depths = [], []
    gt_depth = None
    for i in range(num_frames):
        # camera centre C_i = offs[i] in scene; R_i = rodrigues(rots[i]) maps scene->cam
        R = rodrigues(rots[i])
        T_p_from_scene = rigid(R, -R @ offs[i])
        T_p_from_world = T_p_from_scene @ T_scene_from_world
        T_l_from_scene = rigid(R_L_FROM_P, np.zeros(3)) @ T_p_from_scene
        z_l, rgb_l = ray_cast(K_l, T_l_from_scene, (Hl, Wl))
        zd_l, _ = ray_cast(K_ld, T_l_from_scene, DEPTH_LANDSCAPE_SIZE)
        if i == 0:
            gt_depth = to_portrait(z_l).astype(np.float32)
        rgb_l = rgb_l + image_noise * rng.standard_normal(rgb_l.shape)
        img = to_portrait(np.clip(np.round(rgb_l), 0, 255).astype(np.uint8))
        zd = (gaussian_blur(zd_l, lidar_blur_px) if lidar_blur_px > 0 else zd_l) + lidar_noise_m * rng.standard_normal(zd_l.shape)
        depth = to_portrait(zd.astype(np.float32))
        conf = np.full(depth.shape, 2, np.uint8)
        w2c = FLIP_YZ @ T_p_from_world
        T_l_from_world = rigid(R_L_FROM_P, np.zeros(3)) @ T_p_from_world
        world_pose = np.linalg.inv(FLIP_YZ @ T_l_from_world)
        info = {
            "timestamp": i / 60.0,
            "euler_angles": rng.standard_normal(3).astype(np.float32),
            "world_pose": world_pose.astype(np.float32),
            "intrinsics": K_l.astype(np.float32),
            "world_to_camera": w2c.astype(np.float32),
        }
        info_arr = np.empty((), dtype=object)
        info_arr[()] = info
        members[f"img_{i}"] = img
        members[f"depth_{i}"] = depth
        members[f"conf_{i}"] = conf
        members[f"info_{i}"] = info_arr
        T_p.append(T_p_from_world)
        w2c_all.append(w2c)
        images.append(img)
        depths.append(depth)
    members["num_frames"] = np.array(num_frames)
    if gt_keys:
        members["gt_depth"] = gt_depth
        members["gt_world_to_camera"] = np.stack(w2c_all).astype(np.float32)
        members["scene_name"] = np.array("conftest_step")
    base = np.linalg.norm(offs - offs[0], axis=1) * 1000.0
    rdeg = np.degrees(np.linalg.norm(rots, axis=1))
    scene = RenderedScene(
        Path(path), num_frames, gt_depth.shape, depths[0].shape, K_l, K_p,
        np.stack(T_p), np.stack(w2c_all), base, rdeg, gt_depth, images, depths, members,
    )
    if write:
        np.savez(path, **members)
    return scene


def save_members(path, members: dict) -> Path:
    """Write a dict of arrays as an ``.npz`` the way the app's pipeline does."""
    np.savez(path, **members)
    return Path(path)


# ---------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def scene_bundle(tmp_path_factory) -> RenderedScene:
    """A 6-frame, 480x360 bundle with 256x192 LiDAR and ground truth."""
    path = tmp_path_factory.mktemp("scene") / "frame_bundle.npz"
    return render_scene(path)


def tiny_members(num_frames=3, H=24, W=18, h=8, w=6, seed=0) -> dict:
    """A minimal valid bundle (tiny shapes) as a dict of npz members, for the
    bad-input tests, which mutate it and save it with :func:`save_members`."""
    rng = np.random.default_rng(seed)
    K_l = np.array([[20.0, 0, 11.5], [0, 20.0, 8.5], [0, 0, 1]], np.float32)
    m = {"num_frames": np.array(num_frames)}
    for i in range(num_frames):
        T = rigid(rodrigues([0.01 * i, 0.3, -0.2]), [0.002 * i, 0.1, 0.5])
        info = np.empty((), dtype=object)
        info[()] = {
            "timestamp": i / 60.0,
            "euler_angles": np.zeros(3, np.float32),
            "world_pose": np.linalg.inv(T).astype(np.float32),
            "intrinsics": K_l,
            "world_to_camera": T.astype(np.float32),
        }
        m[f"img_{i}"] = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        m[f"depth_{i}"] = (0.4 + 0.01 * rng.random((h, w))).astype(np.float32)
        m[f"conf_{i}"] = np.full((h, w), 2, np.uint8)
        m[f"info_{i}"] = info
    return m


@pytest.fixture
def tiny_bundle_members():
    return tiny_members()


def truncate_file(src, dst, fraction=0.5) -> Path:
    data = Path(src).read_bytes()
    Path(dst).write_bytes(data[: int(len(data) * fraction)])
    return Path(dst)


def is_zip(path) -> bool:
    return zipfile.is_zipfile(path)


# ------------------------------------------- independent reference implementations
# Written from bundle-format.md / paper-notes.md with the renderer's own K and poses,
# sharing no code with hndr_classic.


def own_bilinear(img, u, v):
    """Bilinear samples of ``img`` (H, W[, C]) at float arrays ``u``, ``v``; returns
    values (float64) and the validity mask ``0 <= u <= W-1, 0 <= v <= H-1``."""
    H, W = img.shape[:2]
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    uu = np.where(ok, u, 0.0)
    vv = np.where(ok, v, 0.0)
    x0 = np.clip(np.floor(uu).astype(int), 0, max(W - 2, 0))
    y0 = np.clip(np.floor(vv).astype(int), 0, max(H - 2, 0))
    a = uu - x0
    b = vv - y0
    I = img.astype(np.float64)
    if I.ndim == 3:
        a, b = a[..., None], b[..., None]
    val = ((1 - a) * (1 - b) * I[y0, x0] + a * (1 - b) * I[y0, x0 + 1]
           + (1 - a) * b * I[y0 + 1, x0] + a * b * I[y0 + 1, x0 + 1])
    return val, ok


def own_zavg_lowres(scene: RenderedScene, frames=None):
    """Every frame's phone depth pixel reprojected into the reference depth grid,
    bilinearly splatted and averaged. Returns (mean (h, w) with NaN holes, weight)."""
    h, w = scene.depth_shape
    Kd = scale_K_area(scene.K_portrait, w / scene.image_shape[1])
    acc = np.zeros((h, w))
    wgt = np.zeros((h, w))
    T_ref = scene.T_p_from_world[0]
    for i in range(scene.num_frames) if frames is None else frames:
        T_ref_from_i = T_ref @ np.linalg.inv(scene.T_p_from_world[i])
        z = scene.depths[i].astype(np.float64)
        r, c = np.mgrid[0:h, 0:w]
        good = np.isfinite(z) & (z > 0)
        z, r, c = z[good], r[good], c[good]
        P = np.stack([(c - Kd[0, 2]) / Kd[0, 0] * z, (r - Kd[1, 2]) / Kd[1, 1] * z, z, np.ones_like(z)])
        Q = T_ref_from_i @ P
        u = Kd[0, 0] * Q[0] / Q[2] + Kd[0, 2]
        v = Kd[1, 1] * Q[1] / Q[2] + Kd[1, 2]
        u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
        for du in (0, 1):
            for dv in (0, 1):
                wt = (1 - np.abs(u - (u0 + du))) * (1 - np.abs(v - (v0 + dv)))
                uu, vv = u0 + du, v0 + dv
                inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
                np.add.at(acc, (vv[inside], uu[inside]), wt[inside] * Q[2][inside])
                np.add.at(wgt, (vv[inside], uu[inside]), wt[inside])
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(wgt > 0, acc / wgt, np.nan)
    return mean, wgt


def own_upsample(low, shape):
    """Bilinear upsampling with depth-pixel centres at ((r+.5)s-.5, (c+.5)s-.5),
    border values replicated."""
    h, w = low.shape
    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    r = np.clip((v + 0.5) * h / H - 0.5, 0, h - 1)
    c = np.clip((u + 0.5) * w / W - 0.5, 0, w - 1)
    val, _ = own_bilinear(low, c, r)
    return val


def own_photometric_error(scene: RenderedScene, depth, frames=None):
    """Paper PE with the renderer's K and poses: mean |I_q(x_q) - I_r(x)| and mean
    squared difference over RGB (0-255) of every in-bounds (pixel, frame, channel)."""
    H, W = scene.image_shape
    K = scene.K_portrait
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = np.asarray(depth, np.float64)
    good = np.isfinite(z) & (z > 0)
    P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)], -1)
    ref = scene.images[0].astype(np.float64)
    s_abs = s_sq = 0.0
    n = 0
    for i in range(1, scene.num_frames) if frames is None else frames:
        T = scene.T_p_from_world[i] @ np.linalg.inv(scene.T_p_from_world[0])
        Q = P @ T.T
        with np.errstate(invalid="ignore", divide="ignore"):
            uq = K[0, 0] * Q[..., 0] / Q[..., 2] + K[0, 2]
            vq = K[1, 1] * Q[..., 1] / Q[..., 2] + K[1, 2]
        val, ok = own_bilinear(scene.images[i], uq, vq)
        ok &= good & (Q[..., 2] > 0)
        d = np.abs(val[ok] - ref[ok])
        s_abs += d.sum()
        s_sq += (d**2).sum()
        n += d.size
    return s_abs / n, s_sq / n, n
