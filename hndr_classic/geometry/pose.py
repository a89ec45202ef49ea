"""Rigid poses: validation, inversion, relative poses, axis-angle maps and the paper's
small-angle pose (Eq. 1).

A pose ``T_b_from_a`` is a 4x4 matrix mapping homogeneous points in frame ``a`` to
frame ``b``: ``points_b = R @ points_a + t``.
"""

from __future__ import annotations

import numpy as np

from hndr_classic.errors import HndrError


def rigid_error(T: np.ndarray) -> tuple[float, float, float]:
    """How far ``T`` is from a rigid transform.

    Parameters
    ----------
    T : (4, 4) array

    Returns
    -------
    orthogonality : float
        ``max |R^T R - I|``.
    det : float
        ``det(R)`` (1 for a rotation).
    last_row : float
        ``max |T[3] - [0, 0, 0, 1]|``.
    """
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    orth = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    last = float(np.max(np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0]))))
    return orth, det, last


def check_rigid(T: np.ndarray, name: str, tol: float = 1e-3) -> np.ndarray:
    """Validate a 4x4 rigid transform and return it as float64.

    Parameters
    ----------
    T : (4, 4) array
    name : str
        Key named in the error message.
    tol : float
        Tolerance on orthogonality and the last row (ARKit stores float32).

    Raises
    ------
    HndrError
        If ``T`` has the wrong shape, non-finite entries, or is not rigid.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise HndrError(f"{name}: expected a 4x4 pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise HndrError(f"{name}: pose contains non-finite values")
    orth, det, last = rigid_error(T)
    if abs(det) < 1e-6:
        raise HndrError(f"{name}: pose is singular (det R = {det:.3g})")
    if orth > tol or abs(det - 1.0) > tol or last > tol:
        raise HndrError(
            f"{name}: pose is not rigid (|R^T R - I| = {orth:.3g}, det R = {det:.4f}, "
            f"last row off by {last:.3g})"
        )
    return T


def invert_rigid(T_b_from_a: np.ndarray) -> np.ndarray:
    """Invert rigid transforms exactly (``R^T``, ``-R^T t``).

    Parameters
    ----------
    T_b_from_a : (..., 4, 4) array

    Returns
    -------
    T_a_from_b : (..., 4, 4) float64 array
    """
    T = np.asarray(T_b_from_a, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_qry_from_world: np.ndarray, T_ref_from_world: np.ndarray) -> np.ndarray:
    """Pose that maps reference-camera points to query-camera points.

    ``T_qry_from_ref = T_qry_from_world @ inv(T_ref_from_world)``; both inputs must be
    in the same camera convention (OpenCV throughout this project).

    Parameters
    ----------
    T_qry_from_world : (..., 4, 4) array
    T_ref_from_world : (4, 4) array

    Returns
    -------
    T_qry_from_ref : (..., 4, 4) float64 array
    """
    return np.asarray(T_qry_from_world, dtype=np.float64) @ invert_rigid(T_ref_from_world)


def camera_centres(T_cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centres in world coordinates.

    Parameters
    ----------
    T_cam_from_world : (N, 4, 4) array

    Returns
    -------
    centres_world : (N, 3) float64 array
    """
    return invert_rigid(T_cam_from_world)[..., :3, 3]


def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[w]_x`` with ``[w]_x v = w x v``.

    Parameters
    ----------
    w : (..., 3) array

    Returns
    -------
    W : (..., 3, 3) array
    """
    w = np.asarray(w, dtype=np.float64)
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1] = -w[..., 2]
    W[..., 0, 2] = w[..., 1]
    W[..., 1, 0] = w[..., 2]
    W[..., 1, 2] = -w[..., 0]
    W[..., 2, 0] = -w[..., 1]
    W[..., 2, 1] = w[..., 0]
    return W


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues).

    Parameters
    ----------
    rotvec : (..., 3) array
        Axis times angle in radians.

    Returns
    -------
    R : (..., 3, 3) float64 array
    """
    r = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    W = skew(r)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (inverse of :func:`so3_exp` for
    angles below pi).

    Parameters
    ----------
    R : (..., 3, 3) array

    Returns
    -------
    rotvec : (..., 3) float64 array
    """
    R = np.asarray(R, dtype=np.float64)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    theta = _rotation_angle_rad(R)
    s = np.sin(theta)
    small = s < 1e-8
    scale = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, s)))
    return v * scale[..., None]


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees of rotation matrices.

    Parameters
    ----------
    R : (..., 3, 3) array

    Returns
    -------
    angle_deg : (...) float64 array
    """
    return np.degrees(_rotation_angle_rad(np.asarray(R, dtype=np.float64)))


def _rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    """Rotation angle from ``atan2(|axial part|, (tr R - 1) / 2)``.

    ``arccos((tr R - 1) / 2)`` loses all precision for the sub-0.1 degree rotations
    of hand shake (its slope is infinite at 1): with float32-stored ARKit poses it
    is off by up to ~0.02 degree. ``sin(theta) = |axial part of R| / 2`` is
    first-order accurate there.
    """
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * np.linalg.norm(v, axis=-1)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin, cos)


def small_angle_pose(rotvec: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The paper's small-angle pose (Eq. 1): ``[I + [r]_x | t]``.

    This is the first-order expansion of ``so3_exp``; it is *not* orthonormal, with
    an error of ``theta^2 / 2`` per entry (see :func:`small_angle_error_bound`).

    Parameters
    ----------
    rotvec : (..., 3) array
        Rotation ``r = (r^x, r^y, r^z)`` in radians.
    translation : (..., 3) array

    Returns
    -------
    P : (..., 4, 4) float64 array
    """
    r = np.asarray(rotvec, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    P = np.zeros(np.broadcast_shapes(r.shape, t.shape)[:-1] + (4, 4))
    P[..., :3, :3] = np.eye(3) + skew(r)
    P[..., :3, 3] = t
    P[..., 3, 3] = 1.0
    return P


def small_angle_error_bound(angle_rad: float, max_distance_m: float) -> float:
    """Upper bound on the point displacement (metres) caused by replacing
    ``so3_exp(r)`` with ``I + [r]_x`` for points within ``max_distance_m`` of the
    camera centre.

    ``R - (I + [r]_x) = (1 - cos t)/t^2 [r]_x^2 + (sin t/t - 1) [r]_x``; its spectral
    norm is at most ``(1 - cos t) + (t - sin t) <= t^2/2 + t^3/6``.

    Parameters
    ----------
    angle_rad : float
    max_distance_m : float

    Returns
    -------
    bound_m : float
    """
    t = abs(float(angle_rad))
    return (t * t / 2.0 + t**3 / 6.0) * float(max_distance_m)
