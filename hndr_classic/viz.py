"""Pictures of depth maps: colourised depth, surface normals, confidence.

Normals are what the paper shows to make cm-scale structure visible; they are
computed from the depth map's 3-D points, so they depend on the intrinsics.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hndr_classic.atomic import atomic_path  # noqa: E402
from hndr_classic.geometry.projection import pixel_grid, unproject  # noqa: E402

DEPTH_CMAP = "turbo"
CONF_CMAP = "magma"
ERROR_CMAP = "inferno"


def depth_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit surface normals of a depth map, in the camera frame.

    Parameters
    ----------
    depth : (H, W) array
        Metres.
    K : (3, 3) array
        Intrinsics of the depth map's pixel grid.

    Returns
    -------
    normals : (H, W, 3) float32 array
        Oriented towards the camera (negative z); NaN where undefined.
    """
    pts = unproject(pixel_grid(depth.shape), np.asarray(depth, np.float64), K)
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    flip = n[..., 2] > 0
    n[flip] *= -1
    return n.astype(np.float32)


def normals_to_rgb(normals: np.ndarray) -> np.ndarray:
    """Map normals to RGB in [0, 1] (x right -> red, y up -> green, towards camera -> blue).

    Parameters
    ----------
    normals : (H, W, 3) array

    Returns
    -------
    rgb : (H, W, 3) float32 array
    """
    rgb = np.stack([normals[..., 0], -normals[..., 1], -normals[..., 2]], axis=-1) * 0.5 + 0.5
    return np.nan_to_num(np.clip(rgb, 0, 1)).astype(np.float32)


def save_png(path, image: np.ndarray, cmap: str | None = None, vmin=None, vmax=None) -> Path:
    """Write an image (gray with a colour map, or RGB in [0, 1] / uint8) atomically."""
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        plt.imsave(tmp, image, cmap=cmap, vmin=vmin, vmax=vmax)
    return path


def save_depth_pngs(out_dir, depth: np.ndarray, confidence: np.ndarray, K: np.ndarray,
                    prefix: str = "", depth_range: tuple[float, float] | None = None) -> list[Path]:
    """Save colourised depth, surface normals and confidence PNGs.

    Parameters
    ----------
    out_dir : path-like
    depth : (H, W) array
    confidence : (H, W) array in [0, 1]
    K : (3, 3) array
    prefix : str
        File name prefix, e.g. ``"classic_"``.
    depth_range : (min, max), optional
        Shared colour scale in metres; default the 1st-99th percentile.

    Returns
    -------
    paths : list of Path
        ``{prefix}depth.png``, ``{prefix}normals.png``, ``{prefix}confidence.png``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if depth_range is None:
        finite = depth[np.isfinite(depth)]
        depth_range = (float(np.percentile(finite, 1)), float(np.percentile(finite, 99)))
    return [
        save_png(out_dir / f"{prefix}depth.png", depth, DEPTH_CMAP, *depth_range),
        save_png(out_dir / f"{prefix}normals.png", normals_to_rgb(depth_normals(depth, K))),
        save_png(out_dir / f"{prefix}confidence.png", confidence, CONF_CMAP, 0.0, 1.0),
    ]
