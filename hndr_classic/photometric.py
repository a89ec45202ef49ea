"""The paper's photometric error (PE) of a reference depth map.

For every reference pixel ``x``: unproject with ``Z*(x)``, move the point into each
query frame, project, bilinearly sample the query image, and compare with
``I_r(x)`` over RGB in 0-255 units. Points landing outside a query image (or behind
it) are dropped. ``pe_mae`` is the mean absolute difference over all remaining
(pixel, frame, channel) samples, ``pe_mse`` the mean squared difference.

Frames are streamed: one query image (as float32) is in memory at a time.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hndr_classic.bundle.reader import Bundle
from hndr_classic.errors import HndrError
from hndr_classic.geometry.projection import pixel_grid, unproject
from hndr_classic.lidar import select_frames
from hndr_classic.progress import progress_bar


@dataclass
class PhotometricError:
    """Photometric error of a depth map.

    Attributes
    ----------
    mae : float
        Mean absolute error, 0-255 units.
    mse : float
        Mean squared error, 0-255 units squared.
    n_samples : int
        Number of (pixel, frame, channel) samples averaged.
    frames : list of int
        Query frames used.
    per_pixel_mae : (H, W) float32 array or None
        Mean absolute error of each reference pixel over frames and channels
        (NaN where no frame saw it).
    """

    mae: float
    mse: float
    n_samples: int
    frames: list[int]
    per_pixel_mae: np.ndarray | None = None


def _check_depth(bundle: Bundle, depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != bundle.image_shape:
        raise HndrError(
            f"depth: shape {depth.shape} does not match the image shape {bundle.image_shape}"
        )
    return depth


def resize_depth(depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinearly resize a depth map to ``shape`` (area-aligned pixel centres).

    Parameters
    ----------
    depth : (h, w) array
    shape : (H, W)

    Returns
    -------
    depth : (H, W) float32 array
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape == tuple(shape):
        return depth
    return cv2.resize(depth, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def warp_query_to_ref(
    image_qry: np.ndarray,
    points_ref: np.ndarray,
    T_qry_from_ref: np.ndarray,
    K_qry: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample a query image at the projections of reference points.

    Parameters
    ----------
    image_qry : (H, W, 3) uint8 or float array
    points_ref : (h, w, 3) float32 array
        Reference-camera points (NaN where undefined).
    T_qry_from_ref : (4, 4) array
    K_qry : (3, 3) array

    Returns
    -------
    warped : (h, w, 3) float32 array
        ``I_q(pi(K_q T p))``; ``cv2.remap`` on float32 input, which in the OpenCV
        versions used here is exact bilinear interpolation (checked in the tests
        against :func:`hndr_classic.geometry.sampling.bilinear_sample`).
    valid : (h, w) bool array
        In front of the query camera and inside its image.
    """
    R = T_qry_from_ref[:3, :3].astype(np.float32)
    t = T_qry_from_ref[:3, 3].astype(np.float32)
    p = points_ref @ R.T + t
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K_qry[0, 0] * p[..., 0] / z + K_qry[0, 2]
        v = K_qry[1, 1] * p[..., 1] / z + K_qry[1, 2]
    H, W = image_qry.shape[:2]
    with np.errstate(invalid="ignore"):
        valid = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    mu = np.where(valid, u, -1).astype(np.float32)
    mv = np.where(valid, v, -1).astype(np.float32)
    warped = cv2.remap(
        np.asarray(image_qry, dtype=np.float32), mu, mv, cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return warped, valid


def photometric_error(
    bundle: Bundle,
    depth: np.ndarray,
    frames=None,
    per_pixel: bool = False,
    progress: bool = False,
    ref: int = 0,
) -> PhotometricError:
    """Photometric error (paper Eq. photometric_error) of a reference depth map.

    Parameters
    ----------
    bundle : Bundle
    depth : (H, W) array
        Reference depth at image resolution, metres. Non-finite or non-positive
        pixels are excluded.
    frames : sequence of int, optional
        Query frames; default all frames except the reference.
    per_pixel : bool
        Also return the per-pixel mean absolute error map.
    progress : bool
        Show a progress bar.
    ref : int

    Returns
    -------
    PhotometricError
    """
    depth = _check_depth(bundle, depth)
    qry = [i for i in select_frames(bundle, frames, include_ref=True) if i != ref]
    if not qry:
        raise HndrError("frames: no query frame selected")
    # _check_depth matched depth.shape against image_shape: a frame bundle
    assert bundle.image_shape is not None and bundle.K is not None
    ok = np.isfinite(depth) & (depth > 0)
    pix = pixel_grid(bundle.image_shape)
    points_ref = unproject(pix, np.where(ok, depth, np.nan), bundle.K[ref]).astype(np.float32)
    img_ref = bundle.image(ref).astype(np.float32)
    abs_sum = 0.0
    sq_sum = 0.0
    count = 0
    pp_sum = np.zeros(bundle.image_shape, np.float64) if per_pixel else None
    pp_cnt = np.zeros(bundle.image_shape, np.int64) if per_pixel else None
    for i in progress_bar(qry, desc="photometric error", unit="frame", enable=progress):
        warped, valid = warp_query_to_ref(
            bundle.image(i), points_ref, bundle.T_qry_from_ref(i, ref), bundle.K[i]
        )
        valid &= ok
        diff = np.abs(warped - img_ref)
        dv = diff[valid]
        abs_sum += float(dv.sum(dtype=np.float64))
        sq_sum += float(np.square(dv, dtype=np.float64).sum())
        count += dv.size
        if pp_sum is not None and pp_cnt is not None:  # per_pixel
            pp_sum += np.where(valid, diff.mean(axis=-1), 0.0)
            pp_cnt += valid
    if count == 0:
        raise HndrError("depth: no reference pixel projects into any query frame")
    pp = None
    if pp_sum is not None and pp_cnt is not None:  # per_pixel
        with np.errstate(invalid="ignore", divide="ignore"):
            pp = np.where(pp_cnt > 0, pp_sum / pp_cnt, np.nan).astype(np.float32)
    return PhotometricError(abs_sum / count, sq_sum / count, count, qry, pp)
