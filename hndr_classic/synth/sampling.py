"""Image sampling helpers used by the renderer.

Two flavours of bilinear lookup exist on purpose:

* :func:`sample_fast` uses ``cv2.remap``, whose interpolation weights are quantised to
  1/32 pixel. It is a deterministic function of ``(x, y)``, so a height field sampled
  this way is still one well-defined surface seen identically by every frame; the
  ray marcher uses it because it runs ~30 lookups per ray.
* :func:`sample_exact` computes float weights. Colours are looked up with it, once
  per ray, so that two views of the same 3-D point get the same colour to far below
  the sensor noise even on pixel-scale texture.
"""

from __future__ import annotations

import cv2
import numpy as np


def _remap(img: np.ndarray, x: np.ndarray, y: np.ndarray, interpolation: int) -> np.ndarray:
    # cv2.remap needs 2-D maps with fewer than 32767 rows and columns: lay the
    # points out in rows of 1024 (padding the last row).
    n = int(np.size(x))
    width = 1024
    rows = max(1, -(-n // width))
    pad = rows * width - n
    xm: np.ndarray = np.asarray(x, dtype=np.float32).reshape(-1)
    ym: np.ndarray = np.asarray(y, dtype=np.float32).reshape(-1)
    if pad:
        xm, ym = np.pad(xm, (0, pad)), np.pad(ym, (0, pad))
    xm, ym = xm.reshape(rows, width), ym.reshape(rows, width)
    out = cv2.remap(img, xm, ym, interpolation=interpolation, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n]


def sample_fast(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup with ``cv2.remap`` (edge values replicated outside).

    Parameters
    ----------
    img : (H, W) float32 array
    x, y : (N,) float32 arrays
        Column and row coordinates; integers are pixel centres.

    Returns
    -------
    values : (N,) float32 array
    """
    return _remap(img, x, y, cv2.INTER_LINEAR)


def sample_nearest(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nearest-pixel lookup (edge values replicated outside).

    Parameters
    ----------
    img : (H, W) float32 array
    x, y : (N,) float32 arrays

    Returns
    -------
    values : (N,) float32 array
    """
    return _remap(img, x, y, cv2.INTER_NEAREST)


def sample_exact(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup with exact (unquantised) weights, edges clamped.

    The four neighbours are fetched with nearest-pixel ``cv2.remap`` at integer
    coordinates (fast, multi-threaded) and blended with float32 weights.

    Parameters
    ----------
    img : (H, W, C) float32 array
    x, y : (N,) arrays
        Column and row coordinates; integers are pixel centres.

    Returns
    -------
    values : (N, C) float32 array
    """
    H, W, C = img.shape
    n = int(np.size(x))
    x = np.clip(np.asarray(x, dtype=np.float32).reshape(-1), 0.0, W - 1.0)
    y = np.clip(np.asarray(y, dtype=np.float32).reshape(-1), 0.0, H - 1.0)
    x0 = np.minimum(np.floor(x), np.float32(W - 2))
    y0 = np.minimum(np.floor(y), np.float32(H - 2))
    width = 1024
    rows = max(1, -(-n // width))
    pad = rows * width - n

    def grid(a):
        return (np.pad(a, (0, pad)) if pad else a).reshape(rows, width)

    X0, Y0 = grid(x0), grid(y0)
    X1, Y1 = X0 + 1.0, Y0 + 1.0
    img = np.ascontiguousarray(img, dtype=np.float32)

    def fetch(xx, yy):
        return cv2.remap(img, xx, yy, cv2.INTER_NEAREST).reshape(-1, C)[:n]

    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    a, b = fetch(X0, Y0), fetch(X1, Y0)
    top = a + (b - a) * fx
    c, d = fetch(X0, Y1), fetch(X1, Y1)
    bot = c + (d - c) * fx
    return top + (bot - top) * fy


def box_min_max(field: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Minimum and maximum of a field over ``(2 r + 1)^2`` windows.

    Parameters
    ----------
    field : (H, W) float32 array
    radius : int

    Returns
    -------
    lo, hi : (H, W) float32 arrays
    """
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * radius + 1, 2 * radius + 1))
    lo = cv2.erode(field, k, borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(field, k, borderType=cv2.BORDER_REPLICATE)
    return lo, hi
