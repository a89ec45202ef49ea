"""Ground-truth depth metrics for synthetic bundles.

Evaluated over pixels whose true depth lies in ``[0.15, 0.65]`` m (the paper's
tabletop range), excluding a 16 px image border, and where the estimate is finite.
"""

from __future__ import annotations

import numpy as np

from hndr_classic.errors import HndrError

GT_MIN_DEPTH_M = 0.15
GT_MAX_DEPTH_M = 0.65
GT_BORDER_PX = 16


def evaluation_mask(
    gt_depth: np.ndarray,
    min_depth: float = GT_MIN_DEPTH_M,
    max_depth: float = GT_MAX_DEPTH_M,
    border: int = GT_BORDER_PX,
) -> np.ndarray:
    """Pixels that count in the ground-truth metrics.

    Parameters
    ----------
    gt_depth : (H, W) array
    min_depth, max_depth : float
        Metres.
    border : int
        Pixels excluded at each image edge.

    Returns
    -------
    mask : (H, W) bool array
    """
    gt = np.asarray(gt_depth)
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt) & (gt >= min_depth) & (gt <= max_depth)
    if border > 0:
        mask[:border] = False
        mask[-border:] = False
        mask[:, :border] = False
        mask[:, -border:] = False
    return mask


def depth_metrics(
    depth: np.ndarray,
    gt_depth: np.ndarray,
    mask: np.ndarray | None = None,
) -> dict[str, float]:
    """Error of a depth map against the truth.

    Parameters
    ----------
    depth : (H, W) array
        Estimate, metres.
    gt_depth : (H, W) array
        Truth, metres.
    mask : (H, W) bool array, optional
        Pixels to use; default :func:`evaluation_mask` of ``gt_depth``. Further
        restricted to finite estimates.

    Returns
    -------
    metrics : dict
        ``gt_mae_mm``, ``gt_bias_mm`` (mean signed error, estimate minus truth: what
        a pose-scale error produces), ``gt_rmse_mm``, ``gt_median_mm``, ``gt_absrel``,
        ``gt_within_1mm``, ``gt_within_2mm``, ``gt_within_5mm`` (fractions in
        [0, 1]) and ``gt_pixels`` (count).
    """
    depth = np.asarray(depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    if depth.shape != gt.shape:
        raise HndrError(f"depth: shape {depth.shape} != gt_depth shape {gt.shape}")
    if mask is None:
        mask = evaluation_mask(gt)
    mask = mask & np.isfinite(depth)
    n = int(mask.sum())
    if n == 0:
        raise HndrError("gt_depth: no pixel inside the evaluation range 0.15-0.65 m")
    err = depth[mask] - gt[mask]
    ae = np.abs(err) * 1000.0
    return {
        "gt_mae_mm": float(ae.mean()),
        "gt_bias_mm": float(err.mean() * 1000.0),
        "gt_rmse_mm": float(np.sqrt(np.mean(ae**2))),
        "gt_median_mm": float(np.median(ae)),
        "gt_absrel": float(np.mean(np.abs(err) / gt[mask])),
        "gt_within_1mm": float(np.mean(ae <= 1.0)),
        "gt_within_2mm": float(np.mean(ae <= 2.0)),
        "gt_within_5mm": float(np.mean(ae <= 5.0)),
        "gt_pixels": n,
    }
