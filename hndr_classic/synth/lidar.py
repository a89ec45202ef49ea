"""Phone-depth ("LiDAR") model.

The iPhone's depth map is computed from a sparse grid of laser dots and is smooth
far beyond its 256 x 192 sampling: it keeps the coarse shape of a scene but loses
cm-scale structure and blends foreground and background across occlusion edges.
Per frame, from that frame's true (ray-cast) depth:

1. area-downsample to 256 x 192 (the depth-grid alignment of bundle-format.md);
2. Gaussian blur of ``lidar_blur_px`` depth pixels (removes cm-scale relief, mixes
   depths at edges);
3. add a smooth low-frequency bias fixed in sensor coordinates for the whole bundle
   (a constant offset plus a few random long-wavelength cosines, few mm) and
   per-frame white noise (~1 mm).

Confidence is 2 except near depth edges (1 where the true depth varies by more than
``EDGE_RANGE_M`` in a 5 x 5 depth-pixel window).
"""

from __future__ import annotations

import cv2
import numpy as np

from hndr_classic.geometry.camera import DEPTH_SHAPE
from hndr_classic.synth.sampling import box_min_max

#: Depth variation (metres) in a 5 x 5 window above which confidence drops to 1.
EDGE_RANGE_M = 0.01


def bias_field(rng: np.random.Generator, amplitude_m: float,
               shape: tuple[int, int] = DEPTH_SHAPE, n_waves: int = 4) -> np.ndarray:
    """Smooth random depth bias.

    Parameters
    ----------
    rng : numpy Generator
    amplitude_m : float
        Scale of the bias: offset ~ N(0, a/2), spatial part with std ~a/2.
    shape : (h, w)
    n_waves : int

    Returns
    -------
    bias : (h, w) float32 array
        Metres; wavelengths of 0.7 to several frame sizes.
    """
    h, w = shape
    r, c = np.mgrid[0:h, 0:w]
    y, x = r / h, c / w
    field = np.zeros(shape)
    for _ in range(n_waves):
        fy, fx = rng.uniform(-1.4, 1.4, 2)
        field += np.cos(2 * np.pi * (fx * x + fy * y) + rng.uniform(0, 2 * np.pi))
    field *= 0.5 * amplitude_m / np.sqrt(n_waves / 2.0)
    field += 0.5 * amplitude_m * rng.standard_normal()
    return field.astype(np.float32)


def downsample_depth(depth: np.ndarray, shape: tuple[int, int] = DEPTH_SHAPE) -> np.ndarray:
    """Area downsample of an image-resolution depth map to the depth grid.

    Parameters
    ----------
    depth : (H, W) float32 array
    shape : (h, w)

    Returns
    -------
    depth_small : (h, w) float32 array
    """
    return cv2.resize(depth.astype(np.float32), (shape[1], shape[0]),
                      interpolation=cv2.INTER_AREA)


def simulate_lidar(depth: np.ndarray, bias: np.ndarray, rng: np.random.Generator,
                   blur_px: float, noise_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Phone depth and confidence of one frame.

    Parameters
    ----------
    depth : (H, W) float32 array
        True depth of the frame at image resolution (metres).
    bias : (h, w) float32 array
        From :func:`bias_field`.
    rng : numpy Generator
        This frame's noise stream.
    blur_px : float
        Gaussian sigma in depth pixels.
    noise_m : float

    Returns
    -------
    lidar : (h, w) float32 array
        Positive metres.
    conf : (h, w) uint8 array
    """
    small = downsample_depth(depth, bias.shape)
    blurred = cv2.GaussianBlur(small, (0, 0), blur_px, borderType=cv2.BORDER_REPLICATE) \
        if blur_px > 0 else small
    noise = rng.standard_normal(small.shape).astype(np.float32) * np.float32(noise_m)
    lidar = np.maximum(blurred + bias + noise, 0.05).astype(np.float32)
    lo, hi = box_min_max(small, 2)
    conf = np.where(hi - lo > EDGE_RANGE_M, 1, 2).astype(np.uint8)
    return lidar, conf
