"""casadi side of the explicit solver: symbolic residuals and an IPOPT reference.

* :func:`pixel_residual_function` builds the per-pixel photometric residual of depth,
  ``e(z) = I_q(pi_q(x, z)) - I_r(x)``, symbolically: the projection chain comes from
  :mod:`hndr_classic.geometry.symbolic` and the image is a casadi ``linear``
  interpolant (exact bilinear interpolation, same pixel-centre convention as the
  numpy code). Its ``jacobian`` is what the analytic Gauss-Newton terms of
  :mod:`hndr_classic.explicit.model` are tested against.
* :func:`solve_reference` solves the *same* level objective as
  :func:`hndr_classic.explicit.solver.solve_level` (exact ``K x K`` patches, robust
  loss, LiDAR term, confidence prior, edge-aware smoothness, box ``c in [c_min, 1]``)
  with ``nlpsol`` / IPOPT on a small problem (a crop or a low-resolution level).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from hndr_classic.explicit.model import LevelProblem
from hndr_classic.explicit.solver import LevelState, LevelWeights
from hndr_classic.geometry.sampling import gaussian_patch_weights
from hndr_classic.geometry.symbolic import k_vector, reproject_function


def image_interpolant(image: np.ndarray, name: str = "I") -> ca.Function:
    """Exact bilinear interpolant of a 2-D image, evaluated at ``(v, u)``.

    casadi's grid order is ``[rows, cols]`` with values flattened column-major
    (first grid dimension fastest).
    """
    H, W = image.shape
    return ca.interpolant(name, "linear", [np.arange(H, dtype=float), np.arange(W, dtype=float)],
                          np.asarray(image, np.float64).ravel(order="F"))


def pixel_residual_function(image_qry, K_ref, T_qry_from_ref, K_qry) -> ca.Function:
    """``(pixel (2,1), depth (1,1), ref_value (1,1)) -> (e, de/dz, pixel_qry, dpix/dz)``.

    ``e = I_q(pi(K_q T pi^-1(pixel, depth; K_r))) - ref_value``.
    """
    interp = image_interpolant(image_qry)
    reproj = reproject_function()
    # the interpolant is an MX-only node: build the graph in MX
    pixel_m = ca.MX.sym("pixel", 2)
    z_m = ca.MX.sym("depth", 1)
    ref_m = ca.MX.sym("ref", 1)
    pq, _ = reproj(pixel_m, z_m, k_vector(K_ref), ca.DM(T_qry_from_ref), k_vector(K_qry))
    e = interp(ca.vertcat(pq[1], pq[0])) - ref_m
    return ca.Function(
        "pixel_residual", [pixel_m, z_m, ref_m],
        [e, ca.jacobian(e, z_m), pq, ca.jacobian(pq, z_m)],
        ["pixel", "depth", "ref"], ["e", "de_dz", "pixel_qry", "dpix_dz"],
    )


@dataclass
class ReferenceSolution:
    """Result of :func:`solve_reference`.

    Attributes
    ----------
    dz, c, z : (H, W) arrays
    objective : float
        IPOPT's final objective (the exact level objective).
    status : str
    """

    dz: np.ndarray
    c: np.ndarray
    z: np.ndarray
    objective: float
    status: str


def objective_expr(problem: LevelProblem, st: LevelState, wts: LevelWeights, cams,
                   dz, c, photo_pixels):
    """Symbolic level objective (exact patches) in the unknowns ``dz``, ``c`` (MX).

    Parameters
    ----------
    cams : list of (K_ref, T_qry_from_ref, K_qry) per frame of ``problem.frames``
    dz, c : MX (n, 1)
        Unknowns, row-major over the level grid.
    photo_pixels : (m,) int array
        Flat indices of the pixels that carry the photometric term.
    """
    H, W = problem.shape
    n = H * W
    K = problem.patch_size
    r = K // 2
    wpatch = gaussian_patch_weights(K, problem.patch_sigma)
    base = st.base.ravel()
    z = base + c * dz
    vv, uu = np.divmod(photo_pixels, W)
    m = photo_pixels.size
    zp = z[photo_pixels.tolist()]
    pix = ca.DM(np.stack([uu, vv]).astype(float))
    ref_pad = np.pad(problem.I_ref.astype(np.float64), r, mode="symmetric")
    reproj = reproject_function().map(m)
    F: Any = 0  # casadi expression once a frame is added
    s2 = problem.scale2
    for fg, (K_ref, T, K_qry) in zip(problem.frames, cams):
        interp = image_interpolant(problem.get_image(fg.index)).map(m)
        P: Any = 0
        for dv in range(-r, r + 1):
            for du in range(-r, r + 1):
                # every patch pixel reprojected at the centre's depth
                pq, _ = reproj(pix + ca.DM([[du], [dv]]), zp.T, k_vector(K_ref), ca.DM(T),
                               k_vector(K_qry))
                refv = ref_pad[r + dv + vv, r + du + uu]
                s = interp(ca.vertcat(pq[1, :], pq[0, :]))
                P = P + wpatch[dv + r, du + r] * (s - refv.reshape(1, -1)) ** 2
        rho: Any
        if problem.robust == "cauchy":
            rho = s2 * ca.log1p(P / s2)
        elif problem.robust == "huber":
            sq = ca.sqrt(P + 1e-30)
            s = np.sqrt(s2)
            rho = ca.if_else(P <= s2, P, 2 * s * sq - s2)
        else:
            rho = P
        F = F + ca.sum2(rho)
    F = F / max(len(problem.frames), 1)
    a = problem.area
    zl = problem.z_lidar.ravel()
    E = a * F + a * wts.alpha * ca.sumsqr(z - zl)
    if st.c0 is not None and wts.update_c:
        E = E + a * wts.beta * ca.sumsqr(c - st.c0.ravel())
    D = ca.reshape(dz, W, H).T  # (H, W), row-major unknowns
    assert wts.wx is not None and wts.wy is not None  # set by the level solver
    E = E + wts.lam * (ca.sum1(ca.sum2(ca.DM(wts.wx) * (D[:, 1:] - D[:, :-1]) ** 2))
                       + ca.sum1(ca.sum2(ca.DM(wts.wy) * (D[1:, :] - D[:-1, :]) ** 2)))
    return E, n


def solve_reference(problem: LevelProblem, st: LevelState, wts: LevelWeights, cams,
                    max_iter: int = 200, tol: float = 1e-10, print_level: int = 0):
    """Minimise the exact level objective with IPOPT, from ``st``.

    Parameters
    ----------
    problem : LevelProblem
        ``s2`` must be set (the fast solver's first pass sets it).
    st : LevelState
        Start (``c0`` must be set when ``wts.update_c``).
    wts : LevelWeights
    cams : list of (K_ref, T_qry_from_ref, K_qry)
        Camera of each frame of ``problem.frames``.

    Returns
    -------
    ReferenceSolution
    """
    H, W = problem.shape
    n = H * W
    photo = np.flatnonzero(problem.mask.ravel())
    dz = ca.MX.sym("dz", n)
    c: ca.MX | ca.DM
    if wts.update_c:
        c = ca.MX.sym("c", n)
        x = ca.vertcat(dz, c)
        x0 = np.concatenate([st.dz.ravel(), st.c.ravel()])
        lbx = np.concatenate([np.full(n, -np.inf), np.full(n, wts.conf_min)])
        ubx = np.concatenate([np.full(n, np.inf), np.ones(n)])
    else:
        c = ca.DM(st.c.ravel())
        x = dz
        x0 = st.dz.ravel()
        lbx = np.full(n, -np.inf)
        ubx = np.full(n, np.inf)
    E, _ = objective_expr(problem, st, wts, cams, dz, c, photo)
    # scale the objective to O(1) for IPOPT's tolerances
    scale = 1.0 / max(float(ca.Function("E0", [x], [E])(x0)), 1e-30)
    nlp = {"x": x, "f": E * scale}
    opts: dict[str, Any] = {"ipopt.print_level": print_level, "print_time": False,
            "ipopt.max_iter": max_iter, "ipopt.tol": tol,
            "ipopt.hessian_approximation": "limited-memory",
            "ipopt.sb": "yes"}
    solver = ca.nlpsol("ref", "ipopt", nlp, opts)
    sol = solver(x0=x0, lbx=lbx, ubx=ubx)
    xs = np.asarray(sol["x"]).ravel()
    dzs = xs[:n].reshape(H, W)
    cs = xs[n:].reshape(H, W) if wts.update_c else st.c.copy()
    z = st.base + cs * dzs
    return ReferenceSolution(dzs, cs, z, float(sol["f"]) / scale,
                             solver.stats().get("return_status", "?"))


def exact_objective(problem: LevelProblem, st: LevelState, wts: LevelWeights, cams) -> float:
    """The exact level objective of a state, evaluated through the same casadi graph."""
    H, W = problem.shape
    n = H * W
    photo = np.flatnonzero(problem.mask.ravel())
    dz = ca.MX.sym("dz", n)
    c = ca.MX.sym("c", n)
    E, _ = objective_expr(problem, st, wts, cams, dz, c, photo)
    f = ca.Function("E", [dz, c], [E])
    return float(f(st.dz.ravel(), st.c.ravel()))


def solve_pose_reference(problem: LevelProblem, T_stored: np.ndarray, K_ref: np.ndarray,
                         K_qry: np.ndarray, z: np.ndarray, var: float, prior) -> tuple[np.ndarray, float]:
    """IPOPT on one frame's pose subproblem at fixed depth (the pose step's optimum).

    Minimises ``sum_x e_x(xi)^2 / var + k^2 log(1 + |xi|_S^2 / k^2)`` over the pixels of
    ``problem.photo_mask`` with ``e_x(xi) = I_q(pi_q(exp(xi) T_stored X_x)) - I_r(x)``
    (``X_x`` the reference point at depth ``z``; the image a casadi bilinear
    interpolant). This is the fast pose step's objective for ``patch_size = 1`` and
    ``robust = "none"``, where a patch energy is the pixel's squared residual. The
    rotation enters to first order (``(I + [omega]_x) p + v``), which differs from the
    fast path's exact exponential by ``|omega|^2`` (~1e-8 here).

    Parameters
    ----------
    problem : LevelProblem
        ``I_ref`` (H, W) and ``get_image``; only the frame's image is used.
    T_stored : (4, 4) array
        Stored ``T_qry_from_ref``; the prior's centre and IPOPT's start.
    K_ref, K_qry : (3, 3) arrays
    z : (H, W) array
        Reference depth (metres).
    var : float
        Residual variance.
    prior : PosePrior
        From :mod:`hndr_classic.explicit.poses`.

    Returns
    -------
    xi : (6,) float64 array
        ``(omega, v)`` of the optimum, relative to ``T_stored``.
    objective : float
    """
    from hndr_classic.geometry.symbolic import project_expr, small_angle_transform_expr

    assert problem.photo_mask is not None
    vs, us = np.nonzero(problem.photo_mask)
    K_r_inv = np.linalg.inv(np.asarray(K_ref, np.float64))
    rays = K_r_inv @ np.stack([us, vs, np.ones_like(us)]).astype(np.float64)
    X = rays * np.asarray(z, np.float64)[vs, us]
    P = T_stored[:3, :3] @ X + T_stored[:3, 3:4]  # query-camera points, (3, n)
    img = problem.get_image(0 if not problem.frames else problem.frames[0].index)
    interp = image_interpolant(img)
    xi = ca.MX.sym("xi", 6)
    k_q = ca.DM(k_vector(K_qry))
    ref = problem.I_ref[vs, us].astype(np.float64)
    e2: Any = 0
    for n in range(P.shape[1]):
        p = small_angle_transform_expr(xi[0:3], xi[3:6], ca.DM(P[:, n]))
        pq = project_expr(p, k_q)
        e = interp(ca.vertcat(pq[1], pq[0])) - ref[n]
        e2 = e2 + e * e
    prec = ca.DM(prior.precision)
    m2 = ca.sum1(prec * xi * xi)
    k2 = prior.robust_k ** 2
    f = e2 / var + k2 * ca.log(1 + m2 / k2)
    opts: dict[str, Any] = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12,
                            "ipopt.max_iter": 200}
    solver = ca.nlpsol("pose_ref", "ipopt", {"x": xi, "f": f}, opts)
    sol = solver(x0=np.zeros(6))
    return np.asarray(sol["x"]).ravel(), float(sol["f"])
