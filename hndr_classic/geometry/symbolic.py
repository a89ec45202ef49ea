"""casadi (SX) versions of the projection chain, with their Jacobians.

These are the expressions the explicit solver differentiates. They mirror
:mod:`hndr_classic.geometry.projection` (same conventions: OpenCV camera axes, depth =
camera z, pixels ``(u, v)`` = (column, row) with integer coordinates at pixel
centres) and are tested against it and against finite differences.

casadi is column-major, so every *single-point* function below takes and returns
column vectors; the *mapped* versions (:func:`mapped`) take ``N`` points as the
columns of a matrix, e.g. pixels ``(2, N)``, points ``(3, N)``, depths ``(1, N)``.
Parameters that are shared by all points (intrinsics, poses) may be passed with
their single-point shape; ``Function.map`` broadcasts them.

Inputs used throughout
----------------------
pixel : (2, 1)
    ``(u, v)``.
depth : (1, 1)
    Camera z in metres.
k : (4, 1)
    Intrinsics ``(fx, fy, cx, cy)`` (see :func:`k_vector`).
T : (4, 4)
    ``T_b_from_a`` (rigid, or the paper's small-angle affine matrix).
r, t : (3, 1)
    The paper's small-angle pose (Eq. 1): ``points_b = (I + [r]_x) points_a + t``.
xi : (6, 1)
    A pose perturbation ``(w_x, w_y, w_z, tau_x, tau_y, tau_z)`` applied on the left
    of ``T_qry_from_ref``: ``points_qry' = (I + [w]_x) (R p + t) + tau``. At
    ``xi = 0`` this has the same first derivative as ``exp([w, tau]) @ T`` (the
    usual SE(3) left perturbation), and it is exactly the paper's small-angle
    update, so its Jacobian is what a solver refining poses needs.

Functions built here (all cached; each returns a :class:`casadi.Function`)
-------------------------------------------------------------------------
``unproject_function``           (pixel, depth, k) -> point (3, 1)
``unproject_jacobian_function``  (pixel, depth, k) -> d_point_d_depth (3, 1)
``transform_function``           (T, point) -> point (3, 1)
``small_angle_transform_function`` (r, t, point) -> point (3, 1)
``project_function``             (point, k) -> pixel (2, 1)
``project_jacobian_function``    (point, k) -> d_pixel_d_point (2, 3)
``reproject_function``           (pixel_ref, depth_ref, k_ref, T, k_qry)
                                 -> (pixel_qry (2, 1), depth_qry (1, 1))
``reproject_jacobians_function`` (pixel_ref, depth_ref, k_ref, T, k_qry)
                                 -> (pixel_qry (2, 1), d_pixel_d_depth (2, 1),
                                     d_pixel_d_xi (2, 6))
``reproject_small_angle_function`` (pixel_ref, depth_ref, k_ref, r, t, k_qry)
                                 -> (pixel_qry (2, 1), d_pixel_d_depth (2, 1),
                                     d_pixel_d_rt (2, 6))
"""

from __future__ import annotations

from functools import cache

import casadi as ca
import numpy as np

from hndr_classic.errors import HndrError

#: Order of the 6-dof pose perturbation / small-angle pose parameters.
POSE_PARAM_NAMES = ("w_x", "w_y", "w_z", "t_x", "t_y", "t_z")


def k_vector(K: np.ndarray) -> np.ndarray:
    """Intrinsics vector ``(fx, fy, cx, cy)`` of a pinhole matrix.

    Parameters
    ----------
    K : (3, 3) array

    Returns
    -------
    k : (4,) float64 array
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise HndrError(f"K: expected shape (3, 3), got {K.shape}")
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


# ----------------------------------------------------------------- expressions
# Plain functions of SX expressions, composed below; kept separate so the solver
# can build larger graphs from them without going through Function calls.


def skew_sx(w):
    """``[w]_x`` of a (3, 1) SX/MX column."""
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]),
        ca.horzcat(w[2], 0, -w[0]),
        ca.horzcat(-w[1], w[0], 0),
    )


def unproject_expr(pixel, depth, k):
    """``(z (u - cx) / fx, z (v - cy) / fy, z)`` as a (3, 1) expression."""
    return ca.vertcat(
        depth * (pixel[0] - k[2]) / k[0],
        depth * (pixel[1] - k[3]) / k[1],
        depth,
    )


def transform_expr(T, point):
    """``R point + t`` for a (4, 4) ``T``; (3, 1) expression."""
    return ca.mtimes(T[0:3, 0:3], point) + T[0:3, 3]


def small_angle_transform_expr(r, t, point):
    """The paper's Eq. 1: ``(I + [r]_x) point + t``; (3, 1) expression."""
    return point + ca.cross(r, point) + t


def project_expr(point, k):
    """``(fx x / z + cx, fy y / z + cy)`` as a (2, 1) expression."""
    return ca.vertcat(
        k[0] * point[0] / point[2] + k[2],
        k[1] * point[1] / point[2] + k[3],
    )


# ------------------------------------------------------------------- Functions


def _syms():
    return (
        ca.SX.sym("pixel", 2),
        ca.SX.sym("depth", 1),
        ca.SX.sym("k", 4),
    )


@cache
def unproject_function() -> ca.Function:
    """``unproject(pixel (2,1), depth (1,1), k (4,1)) -> point (3,1)``."""
    pixel, depth, k = _syms()
    return ca.Function(
        "unproject", [pixel, depth, k], [unproject_expr(pixel, depth, k)],
        ["pixel", "depth", "k"], ["point"],
    )


@cache
def unproject_jacobian_function() -> ca.Function:
    """``(pixel, depth, k) -> d_point_d_depth (3,1)``, the ray with unit z."""
    pixel, depth, k = _syms()
    J = ca.jacobian(unproject_expr(pixel, depth, k), depth)
    return ca.Function(
        "unproject_jacobian_depth", [pixel, depth, k], [J],
        ["pixel", "depth", "k"], ["d_point_d_depth"],
    )


@cache
def transform_function() -> ca.Function:
    """``transform(T (4,4), point (3,1)) -> point (3,1)``."""
    T = ca.SX.sym("T", 4, 4)
    p = ca.SX.sym("point", 3)
    return ca.Function("transform", [T, p], [transform_expr(T, p)], ["T", "point"], ["point_b"])


@cache
def transform_jacobian_function() -> ca.Function:
    """``(T (4,4), point (3,1)) -> d_point_b_d_point (3,3)`` (equals ``R``)."""
    T = ca.SX.sym("T", 4, 4)
    p = ca.SX.sym("point", 3)
    J = ca.jacobian(transform_expr(T, p), p)
    return ca.Function(
        "transform_jacobian_point", [T, p], [J], ["T", "point"], ["d_point_b_d_point"]
    )


@cache
def small_angle_transform_function() -> ca.Function:
    """``(r (3,1), t (3,1), point (3,1)) -> (I + [r]_x) point + t (3,1)``."""
    r = ca.SX.sym("r", 3)
    t = ca.SX.sym("t", 3)
    p = ca.SX.sym("point", 3)
    return ca.Function(
        "small_angle_transform", [r, t, p], [small_angle_transform_expr(r, t, p)],
        ["r", "t", "point"], ["point_b"],
    )


@cache
def project_function() -> ca.Function:
    """``project(point (3,1), k (4,1)) -> pixel (2,1)``."""
    p = ca.SX.sym("point", 3)
    k = ca.SX.sym("k", 4)
    return ca.Function("project", [p, k], [project_expr(p, k)], ["point", "k"], ["pixel"])


@cache
def project_jacobian_function() -> ca.Function:
    """``(point (3,1), k (4,1)) -> d_pixel_d_point (2,3)``."""
    p = ca.SX.sym("point", 3)
    k = ca.SX.sym("k", 4)
    J = ca.jacobian(project_expr(p, k), p)
    return ca.Function(
        "project_jacobian", [p, k], [J], ["point", "k"], ["d_pixel_d_point"]
    )


@cache
def reproject_function() -> ca.Function:
    """``reproject(pixel_ref (2,1), depth_ref (1,1), k_ref (4,1), T (4,4), k_qry (4,1))
    -> (pixel_qry (2,1), depth_qry (1,1))`` with ``T = T_qry_from_ref``."""
    pixel, depth, k_ref = _syms()
    T = ca.SX.sym("T_qry_from_ref", 4, 4)
    k_qry = ca.SX.sym("k_qry", 4)
    p_qry = transform_expr(T, unproject_expr(pixel, depth, k_ref))
    return ca.Function(
        "reproject", [pixel, depth, k_ref, T, k_qry],
        [project_expr(p_qry, k_qry), p_qry[2]],
        ["pixel_ref", "depth_ref", "k_ref", "T_qry_from_ref", "k_qry"],
        ["pixel_qry", "depth_qry"],
    )


@cache
def reproject_jacobians_function() -> ca.Function:
    """Reprojection and its Jacobians wrt the reference depth and a left pose
    perturbation ``xi`` (see the module docstring), evaluated at ``xi = 0``.

    ``(pixel_ref (2,1), depth_ref (1,1), k_ref (4,1), T (4,4), k_qry (4,1))
    -> (pixel_qry (2,1), d_pixel_d_depth (2,1), d_pixel_d_xi (2,6))``
    """
    pixel, depth, k_ref = _syms()
    T = ca.SX.sym("T_qry_from_ref", 4, 4)
    k_qry = ca.SX.sym("k_qry", 4)
    xi = ca.SX.sym("xi", 6)
    p_qry = transform_expr(T, unproject_expr(pixel, depth, k_ref))
    p_pert = small_angle_transform_expr(xi[0:3], xi[3:6], p_qry)
    pix = project_expr(p_pert, k_qry)
    J_depth = ca.substitute(ca.jacobian(pix, depth), xi, ca.DM.zeros(6))
    J_xi = ca.substitute(ca.jacobian(pix, xi), xi, ca.DM.zeros(6))
    pix0 = ca.substitute(pix, xi, ca.DM.zeros(6))
    return ca.Function(
        "reproject_jacobians", [pixel, depth, k_ref, T, k_qry],
        [pix0, J_depth, J_xi],
        ["pixel_ref", "depth_ref", "k_ref", "T_qry_from_ref", "k_qry"],
        ["pixel_qry", "d_pixel_d_depth", "d_pixel_d_xi"],
    )


@cache
def reproject_small_angle_function() -> ca.Function:
    """Reprojection with the paper's small-angle pose ``(r, t)`` as the relative
    pose, with Jacobians wrt depth and wrt ``(r, t)`` (ordered as
    :data:`POSE_PARAM_NAMES`).

    ``(pixel_ref (2,1), depth_ref (1,1), k_ref (4,1), r (3,1), t (3,1), k_qry (4,1))
    -> (pixel_qry (2,1), d_pixel_d_depth (2,1), d_pixel_d_rt (2,6))``
    """
    pixel, depth, k_ref = _syms()
    r = ca.SX.sym("r", 3)
    t = ca.SX.sym("t", 3)
    k_qry = ca.SX.sym("k_qry", 4)
    p_qry = small_angle_transform_expr(r, t, unproject_expr(pixel, depth, k_ref))
    pix = project_expr(p_qry, k_qry)
    return ca.Function(
        "reproject_small_angle", [pixel, depth, k_ref, r, t, k_qry],
        [pix, ca.jacobian(pix, depth), ca.jacobian(pix, ca.vertcat(r, t))],
        ["pixel_ref", "depth_ref", "k_ref", "r", "t", "k_qry"],
        ["pixel_qry", "d_pixel_d_depth", "d_pixel_d_rt"],
    )


def so3_exp_expr(w):
    """Rodrigues' rotation of a (3, 1) rotation vector (non-zero: its norm is divided by)."""
    theta = ca.sqrt(ca.dot(w, w))
    S = skew_sx(w)
    return ca.SX.eye(3) + ca.sin(theta) / theta * S + (1 - ca.cos(theta)) / theta**2 * ca.mtimes(S, S)


@cache
def rolling_project_function(iterations: int = 6) -> ca.Function:
    """Rolling-shutter projection (:mod:`hndr_classic.geometry.rolling_shutter`) with
    the implicit line solved by ``iterations`` unrolled fixed-point steps, and its
    Jacobians w.r.t. the point, a left pose correction ``xi``, the velocity and the
    readout time (casadi differentiates through the unrolled iteration, which at
    convergence is the implicit-function derivative).

    The line time is ``tau = (c + g . x) * readout`` (``g`` (2, 1), ``c`` (1, 1): the
    line fraction minus ``s0`` is affine in the pixel).

    ``(X (3,1), k (4,1), T (4,4), xi (6,1), nu (6,1), readout (1,1), g (2,1), c (1,1))
    -> (pixel (2,1), d_X (2,3), d_xi (2,6), d_nu (2,6), d_readout (2,1))``
    """
    X = ca.SX.sym("X", 3)
    k = ca.SX.sym("k", 4)
    T = ca.SX.sym("T", 4, 4)
    xi = ca.SX.sym("xi", 6)
    nu = ca.SX.sym("nu", 6)
    r = ca.SX.sym("readout", 1)
    g = ca.SX.sym("g", 2)
    c = ca.SX.sym("c", 1)
    # first-order left correction: same derivative as [so3_exp(w) | v] at xi = 0
    q0 = transform_expr(T, X)
    q = q0 + ca.cross(xi[0:3], q0) + xi[3:6]

    def at(tau):
        return project_expr(ca.mtimes(so3_exp_expr(tau * nu[0:3]), q) + tau * nu[3:6], k)

    tau = (c + ca.dot(g, project_expr(q, k))) * r
    for _ in range(int(iterations)):
        tau = (c + ca.dot(g, at(tau))) * r
    pix = at(tau)
    return ca.Function(
        "rolling_project", [X, k, T, xi, nu, r, g, c],
        [pix, ca.jacobian(pix, X), ca.jacobian(pix, xi), ca.jacobian(pix, nu),
         ca.jacobian(pix, r)],
        ["X", "k", "T", "xi", "nu", "readout", "g", "c"],
        ["pixel", "d_X", "d_xi", "d_nu", "d_readout"],
    )


def mapped(fn: ca.Function, n: int, parallelization: str = "serial") -> ca.Function:
    """``fn.map(n)``: evaluate a single-point function on ``n`` points at once.

    Point-wise inputs and outputs gain ``n`` columns side by side (a (2, 1) pixel
    input becomes (2, n); a (2, 6) Jacobian output becomes (2, 6 n), block ``i``
    being columns ``6 i .. 6 i + 5``). Shared inputs (``k``, ``T``) may be passed
    with their single-point shape and are broadcast.

    Parameters
    ----------
    fn : casadi.Function
        One of the functions of this module.
    n : int
        Number of points.
    parallelization : str
        casadi map mode (``"serial"``, ``"unroll"``, ``"openmp"``).
    """
    if int(n) < 1:
        raise HndrError(f"n: must be at least 1, got {n}")
    return fn.map(int(n), parallelization)


# ------------------------------------------------------- numpy-facing helpers


def _blocks(J: np.ndarray, rows: int, cols: int, n: int) -> np.ndarray:
    """(rows, cols * n) mapped output -> (n, rows, cols)."""
    return np.asarray(J).reshape(rows, n, cols).transpose(1, 0, 2)


def reproject_numeric(
    pixels_ref: np.ndarray,
    depth_ref: np.ndarray,
    K_ref: np.ndarray,
    T_qry_from_ref: np.ndarray,
    K_qry: np.ndarray,
):
    """Evaluate the mapped casadi reprojection and its Jacobians on numpy arrays.

    Parameters
    ----------
    pixels_ref : (N, 2) array
    depth_ref : (N,) array
    K_ref, K_qry : (3, 3) arrays
    T_qry_from_ref : (4, 4) array

    Returns
    -------
    pixels_qry : (N, 2) float64 array
    d_pixel_d_depth : (N, 2) float64 array
    d_pixel_d_xi : (N, 2, 6) float64 array
    """
    pixels_ref = np.asarray(pixels_ref, dtype=np.float64).reshape(-1, 2)
    n = pixels_ref.shape[0]
    depth_ref = np.asarray(depth_ref, dtype=np.float64).reshape(1, n)
    T = np.asarray(T_qry_from_ref, dtype=np.float64)
    if T.shape != (4, 4):
        raise HndrError(f"T_qry_from_ref: expected shape (4, 4), got {T.shape}")
    f = mapped(reproject_jacobians_function(), n)
    pix, jd, jx = f(pixels_ref.T, depth_ref, k_vector(K_ref), T, k_vector(K_qry))
    return (
        np.asarray(pix).T,
        np.asarray(jd).T,
        _blocks(jx, 2, 6, n),
    )
