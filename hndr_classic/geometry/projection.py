"""Pinhole projection chain of the paper (Eqs. 4, 6): unproject, rigid transform,
project, and their composition ``reproject``, each with its analytic Jacobian next
to it (tested against finite differences and casadi in ``tests/``).

Shapes: pixels ``(..., 2)`` as ``(u, v)`` = (column, row); points ``(..., 3)``;
depth ``(...)`` is the camera z coordinate (OpenCV axes, z forward).
"""

from __future__ import annotations

import numpy as np

from hndr_classic.errors import HndrError


def _check_last(a: np.ndarray, n: int, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim < 1 or a.shape[-1] != n:
        raise HndrError(f"{name}: expected shape (..., {n}), got {a.shape}")
    return a


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise HndrError(f"{name}: expected shape (..., 4, 4), got {T.shape}")
    return T


def _check_K(K: np.ndarray, name: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise HndrError(f"{name}: expected shape (3, 3), got {K.shape}")
    return K


def unproject(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Lift pixels at known depth to camera points (paper Eq. 6).

    Parameters
    ----------
    pixels : (..., 2) array
        ``(u, v)`` pixel coordinates.
    depth : (...) array
        Camera z of each pixel, metres.
    K : (3, 3) array
        Pinhole intrinsics of the camera.

    Returns
    -------
    points_cam : (..., 3) float64 array
        ``(z (u - cx) / fx, z (v - cy) / fy, z)``.
    """
    pixels = _check_last(pixels, 2, "pixels").astype(np.float64)
    K = _check_K(K, "K")
    z = np.asarray(depth, dtype=np.float64)
    if z.shape != pixels.shape[:-1]:
        raise HndrError(f"depth: expected shape {pixels.shape[:-1]}, got {z.shape}")
    x = (pixels[..., 0] - K[0, 2]) / K[0, 0]
    y = (pixels[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * z, y * z, z], axis=-1)


def unproject_jacobian_depth(pixels: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Derivative of :func:`unproject` with respect to depth.

    Parameters
    ----------
    pixels : (..., 2) array
    K : (3, 3) array

    Returns
    -------
    d_points_d_depth : (..., 3) float64 array
        ``((u - cx) / fx, (v - cy) / fy, 1)``, the ray direction with unit z.
    """
    pixels = _check_last(pixels, 2, "pixels").astype(np.float64)
    K = _check_K(K, "K")
    return np.stack(
        [
            (pixels[..., 0] - K[0, 2]) / K[0, 0],
            (pixels[..., 1] - K[1, 2]) / K[1, 1],
            np.ones(pixels.shape[:-1]),
        ],
        axis=-1,
    )


def transform_points(T_b_from_a: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """Apply a rigid (or the paper's small-angle affine) transform to points.

    Parameters
    ----------
    T_b_from_a : (4, 4) or (..., 4, 4) array
    points_a : (..., 3) array

    Returns
    -------
    points_b : (..., 3) float64 array
        ``R points_a + t``. The Jacobian with respect to ``points_a`` is ``R``.
    """
    T = _check_pose(T_b_from_a, "T_b_from_a")
    p = _check_last(points_a, 3, "points_a").astype(np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if T.ndim == 2:
        return p @ R.T + t
    return np.einsum("...ij,...j->...i", R, p) + t


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Perspective projection to pixels (paper Eq. 4).

    Parameters
    ----------
    points_cam : (..., 3) array
        Points in camera coordinates; ``z`` must be positive for a meaningful pixel.
    K : (3, 3) array

    Returns
    -------
    pixels : (..., 2) float64 array
        ``(fx x / z + cx, fy y / z + cy)``. Points with ``z <= 0`` give ``nan``.
    """
    p = _check_last(points_cam, 3, "points_cam").astype(np.float64)
    K = _check_K(K, "K")
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
    u = K[0, 0] * p[..., 0] * inv_z + K[0, 2]
    v = K[1, 1] * p[..., 1] * inv_z + K[1, 2]
    return np.stack([u, v], axis=-1)


def project_jacobian(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`project` with respect to the point.

    Parameters
    ----------
    points_cam : (..., 3) array
    K : (3, 3) array

    Returns
    -------
    J : (..., 2, 3) float64 array
        ``[[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]``.
    """
    p = _check_last(points_cam, 3, "points_cam").astype(np.float64)
    K = _check_K(K, "K")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    J = np.zeros(p.shape[:-1] + (2, 3))
    J[..., 0, 0] = K[0, 0] / z
    J[..., 0, 2] = -K[0, 0] * x / z**2
    J[..., 1, 1] = K[1, 1] / z
    J[..., 1, 2] = -K[1, 1] * y / z**2
    return J


def project_jacobian_pose(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`project` with respect to a left pose perturbation.

    For a point ``p = T_cam_from_x @ q`` and the perturbed pose
    ``exp(xi) @ T_cam_from_x`` with ``xi = (omega, v)`` (rotation vector first,
    then translation, both in the camera frame), ``p(xi) = so3_exp(omega) p + v``
    and ``dp/dxi = [-[p]_x | I]`` at ``xi = 0``, so the Jacobian is
    ``project_jacobian(p) @ [-[p]_x | I]``.

    Parameters
    ----------
    points_cam : (..., 3) array
        Points in camera coordinates (``z > 0``).
    K : (3, 3) array

    Returns
    -------
    J : (..., 2, 6) float64 array
        ``d pixel / d (omega_x, omega_y, omega_z, v_x, v_y, v_z)``.
    """
    p = _check_last(points_cam, 3, "points_cam").astype(np.float64)
    Jp = project_jacobian(p, K)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    dp = np.zeros(p.shape[:-1] + (3, 6))
    # -[p]_x
    dp[..., 0, 1], dp[..., 0, 2] = z, -y
    dp[..., 1, 0], dp[..., 1, 2] = -z, x
    dp[..., 2, 0], dp[..., 2, 1] = y, -x
    dp[..., 0, 3] = dp[..., 1, 4] = dp[..., 2, 5] = 1.0
    return Jp @ dp


def reproject(
    pixels_ref: np.ndarray,
    depth_ref: np.ndarray,
    K_ref: np.ndarray,
    T_qry_from_ref: np.ndarray,
    K_qry: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Map reference pixels at known depth into a query view.

    Parameters
    ----------
    pixels_ref : (..., 2) array
    depth_ref : (...) array
    K_ref : (3, 3) array
    T_qry_from_ref : (4, 4) array
    K_qry : (3, 3) array

    Returns
    -------
    pixels_qry : (..., 2) float64 array
    depth_qry : (...) float64 array
        z of the point in the query camera.
    """
    points_ref = unproject(pixels_ref, depth_ref, K_ref)
    points_qry = transform_points(T_qry_from_ref, points_ref)
    return project(points_qry, K_qry), points_qry[..., 2]


def reproject_jacobian_depth(
    pixels_ref: np.ndarray,
    depth_ref: np.ndarray,
    K_ref: np.ndarray,
    T_qry_from_ref: np.ndarray,
    K_qry: np.ndarray,
) -> np.ndarray:
    """Derivative of the query pixel of :func:`reproject` with respect to the
    reference depth: the local epipolar direction scaled by parallax per metre.

    Parameters
    ----------
    pixels_ref : (..., 2) array
    depth_ref : (...) array
    K_ref, T_qry_from_ref, K_qry : as in :func:`reproject`

    Returns
    -------
    d_pixels_qry_d_depth : (..., 2) float64 array
        Pixels per metre. For hand shake this is about ``f b / z^2``.
    """
    T = _check_pose(T_qry_from_ref, "T_qry_from_ref")
    points_ref = unproject(pixels_ref, depth_ref, K_ref)
    points_qry = transform_points(T, points_ref)
    ray = unproject_jacobian_depth(pixels_ref, K_ref)
    d_points_qry = ray @ T[:3, :3].T
    J = project_jacobian(points_qry, K_qry)
    return np.einsum("...ij,...j->...i", J, d_points_qry)


def pixel_grid(shape: tuple[int, int]) -> np.ndarray:
    """Integer pixel centres of an image.

    Parameters
    ----------
    shape : (H, W)

    Returns
    -------
    pixels : (H, W, 2) float64 array
        ``pixels[v, u] = (u, v)``.
    """
    H, W = int(shape[0]), int(shape[1])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([u, v], axis=-1)
