"""A tiny synthetic relief bundle for the explicit solver's tests.

Independent of :mod:`hndr_classic.synth` (the project's full renderer): a textured
height field in front of the reference camera, rendered by ray casting into small
query images with hand-shake poses, with phone depth that is the true depth area-
averaged to a 4x coarser grid plus a smooth error, so ``Z_avg`` misses the relief.
"""

from __future__ import annotations

import numpy as np

from hndr_classic.bundle import Frame, FrameInfo, write_bundle
from hndr_classic.geometry.camera import arkit_from_opencv, landscape_intrinsics
from hndr_classic.geometry.pose import invert_rigid, so3_exp


def _surface(u, v, shape, z0, amp, period_px):
    """True reference depth at reference pixel (u, v): plane + bump relief."""
    H, W = shape
    x = u / W
    y = v / H
    k = 2 * np.pi / period_px
    relief = amp * (np.sin(k * u) * np.cos(0.8 * k * v) + 0.5 * np.exp(
        -(((x - 0.65) ** 2 + (y - 0.4) ** 2) / 0.02)))
    return z0 + 0.02 * (y - 0.5) + relief


def _texture(X, Y, freqs, phases, amps):
    t = 0.5 + np.zeros_like(X)
    for (fx, fy), ph, a in zip(freqs, phases, amps):
        t += a * np.sin(fx * X + fy * Y + ph)
    return t


def make_toy_bundle(path, *, shape=(96, 72), frames=12, seed=0, z0=0.4, amp=0.004,
                    period_px=14.0, baseline_m=0.006, noise=1.0, textureless_band=True,
                    focal_full=1574.1):
    """Write a small synthetic bundle and return its true reference depth.

    Parameters
    ----------
    path : path-like
        Output ``.npz``.
    shape : (H, W)
        Image size (portrait); the depth grid is 4x smaller.
    frames : int
    seed : int
    z0 : float
        Mean depth, metres.
    amp : float
        Relief amplitude, metres.
    period_px : float
        Relief period in image pixels.
    baseline_m : float
        Radius of the hand-shake translations.
    noise : float
        Image noise standard deviation, 0-255 units.
    textureless_band : bool
        Make the bottom sixth of the image textureless (flat colour).
    focal_full : float
        Focal length at 1440-px width; scaled to ``shape``.

    Returns
    -------
    gt_depth : (H, W) float32 array
    """
    rng = np.random.default_rng(seed)
    H, W = shape
    f = focal_full * W / 1440.0
    K = np.array([[f, 0, (W - 1) / 2 + 0.3], [0, f, (H - 1) / 2 - 0.2], [0, 0, 1.0]])
    Kinv = np.linalg.inv(K)
    nf = 6
    freqs = [(rng.uniform(-1, 1) * f / z0 * 0.9, rng.uniform(-1, 1) * f / z0 * 0.9)
             for _ in range(nf)]
    phases = rng.uniform(0, 2 * np.pi, nf)
    amps = rng.uniform(0.05, 0.12, nf)
    T_world_from_ref = np.eye(4)
    T_world_from_ref[:3, :3] = so3_exp(rng.normal(size=3) * 0.3)
    T_world_from_ref[:3, 3] = rng.normal(size=3)

    def render(T_qry_from_ref, ss=3):
        """Image (and depth) of a query camera by ray casting, ss x ss supersampled."""
        T_ref_from_qry = invert_rigid(T_qry_from_ref)
        R, t = T_ref_from_qry[:3, :3], T_ref_from_qry[:3, 3]
        off = (np.arange(ss) + 0.5) / ss - 0.5
        vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
        acc = np.zeros((H, W, 3))
        dep = np.zeros((H, W))
        for dv in off:
            for du in off:
                pix = np.stack([uu + du, vv + dv, np.ones_like(uu)], -1)
                d_q = pix @ Kinv.T                      # ray, z = 1 in query camera
                d_r = d_q @ R.T                         # direction in ref camera
                s = np.full((H, W), z0)                 # query-camera depth
                for _ in range(12):
                    P = t + s[..., None] * d_r
                    pr = P @ K.T
                    ur, vr = pr[..., 0] / pr[..., 2], pr[..., 1] / pr[..., 2]
                    zt = _surface(ur, vr, (H, W), z0, amp, period_px)
                    s = (zt - t[2]) / d_r[..., 2]
                P = t + s[..., None] * d_r
                tex = _texture(P[..., 0], P[..., 1], freqs, phases, amps)
                if textureless_band:
                    pr = P @ K.T
                    band = pr[..., 1] / pr[..., 2] > H * 5 / 6
                    tex = np.where(band, 0.55, tex)
                col = np.stack([tex, 0.8 * tex + 0.1, 1.1 * tex - 0.05], -1)
                acc += col
                dep += s
        img = acc / ss**2 * 255.0
        return img, dep / ss**2

    T_list = []
    frames_out = []
    gt = None
    for i in range(frames):
        if i == 0:
            T = np.eye(4)
        else:
            ang = 2 * np.pi * i / max(frames - 1, 1)
            T = np.eye(4)
            T[:3, :3] = so3_exp(rng.normal(size=3) * 1e-3)
            T[:3, 3] = [baseline_m * np.cos(ang), baseline_m * np.sin(ang),
                        rng.normal() * 1e-4]
        img, dep = render(T)
        if i == 0:
            gt = dep.astype(np.float32)
        img = np.clip(img + rng.normal(scale=noise, size=img.shape), 0, 255)
        h, w = H // 4, W // 4
        low = dep.reshape(h, 4, w, 4).mean(axis=(1, 3))
        vv, uu = np.mgrid[0:h, 0:w]
        low = low + 0.002 * np.sin(uu / w * 3 + i * 0.1) + rng.normal(scale=3e-4, size=low.shape)
        T_cam_from_world = T @ invert_rigid(T_world_from_ref)
        w2c = arkit_from_opencv(T_cam_from_world)
        info = FrameInfo(
            timestamp=i / 60.0, euler_angles=np.zeros(3), world_pose=invert_rigid(w2c),
            intrinsics=landscape_intrinsics(K, W), world_to_camera=w2c,
        )
        frames_out.append(Frame(np.round(img).astype(np.uint8), low.astype(np.float32),
                                np.full((h, w), 2, np.uint8), info))
        T_list.append(w2c)
    write_bundle(path, frames_out, gt_depth=gt, gt_world_to_camera=np.stack(T_list),
                 scene_name="toy_relief")
    return gt
