"""Errors of relative camera poses against the truth (synthetic bundles).

Relative poses ``T_qry_from_ref`` (OpenCV axes, frame 0 the reference) are
compared over the query frames, as ``../shared/docs/pose-refinement-notes.md``
prescribes:

* translation error: RMS over frames of ``|t_est - t_true|`` (mm);
* rotation error: RMS of the angle of ``R_est R_true^T``, taken from its skew part
  (``arccos`` of the trace loses the 0.001-degree range in float32);
* baseline scale error: the least-squares scale ``s`` of the estimated translations
  against the true ones, reported as ``100 (s - 1)`` percent.
"""

from __future__ import annotations

import numpy as np

from hndr_classic.errors import HndrError
from hndr_classic.geometry.pose import invert_rigid


def relative_poses(T_cam_from_world: np.ndarray, ref: int = 0) -> np.ndarray:
    """``T_qry_from_ref`` of every frame.

    Parameters
    ----------
    T_cam_from_world : (N, 4, 4) array
        OpenCV world-to-camera poses.
    ref : int

    Returns
    -------
    T_qry_from_ref : (N, 4, 4) float64 array
        Entry ``ref`` the identity.
    """
    T = np.asarray(T_cam_from_world, dtype=np.float64)
    rel = T @ invert_rigid(T[ref])
    # exact, not the ~1e-8 residual of float32-stored rotations' orthonormality
    rel[ref] = np.eye(4)
    return rel


def _rotation_error_rad(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    D = R_est @ np.swapaxes(R_true, -1, -2)
    v = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0],
                  D[..., 1, 0] - D[..., 0, 1]], axis=-1)
    return np.arcsin(np.clip(0.5 * np.linalg.norm(v, axis=-1), 0.0, 1.0))


def relative_pose_errors(T_qry_from_ref_est: np.ndarray, T_qry_from_ref_true: np.ndarray,
                         frames=None) -> dict:
    """Errors of estimated relative poses.

    Parameters
    ----------
    T_qry_from_ref_est, T_qry_from_ref_true : (N, 4, 4) arrays
        Relative poses (reference camera to frame ``i``, OpenCV axes).
    frames : sequence of int, optional
        Query frames to compare (default every frame with a non-zero true
        translation, i.e. all but the reference).

    Returns
    -------
    dict
        ``translation_rms_mm``, ``rotation_rms_deg``, ``baseline_scale_pct``,
        ``frames`` (how many were compared).
    """
    est = np.asarray(T_qry_from_ref_est, dtype=np.float64)
    true = np.asarray(T_qry_from_ref_true, dtype=np.float64)
    if est.shape != true.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise HndrError(f"T_qry_from_ref: expected matching (N, 4, 4) arrays, "
                        f"got {est.shape} and {true.shape}")
    if frames is None:
        frames = [i for i in range(len(true)) if np.linalg.norm(true[i, :3, 3]) > 0]
    idx = np.asarray(list(frames), dtype=int)
    if idx.size == 0:
        raise HndrError("T_qry_from_ref: no query frame to compare")
    t_est, t_true = est[idx, :3, 3], true[idx, :3, 3]
    dt = np.linalg.norm(t_est - t_true, axis=1)
    ang = _rotation_error_rad(est[idx, :3, :3], true[idx, :3, :3])
    denom = float(np.sum(t_true * t_true))
    scale = float(np.sum(t_est * t_true) / denom) if denom > 0 else float("nan")
    return {
        "translation_rms_mm": float(np.sqrt(np.mean(dt**2)) * 1e3),
        "rotation_rms_deg": float(np.degrees(np.sqrt(np.mean(ang**2)))),
        "baseline_scale_pct": 100.0 * (scale - 1.0),
        "frames": int(idx.size),
    }
