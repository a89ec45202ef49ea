"""Refinement of the stored relative poses: the explicit solver's pose step.

Unknowns: a 6-DoF correction of every query frame's relative pose,
``T_qry_from_ref = exp(xi_q) @ T_qry_from_ref_stored`` with ``xi = (omega, v)``
(rotation vector, then translation; query-camera frame). Correcting the relative
poses rather than each frame's world pose is the gauge choice for frame 0: the
depth map lives in frame 0's camera, so frame 0's own tracking error is exactly a
common part of every ``xi_q`` (plus a rigid motion of the surface, which the depth
map in frame 0 does not see), and it is estimated with them.

Given the depth, the frames decouple: each ``xi_q`` minimises its own frame's
part of the level objective (docs/explicit-solver.md)::

    E_q(xi) = sum_x rho(P_q(x; z, xi)) / var + rho_prior(|xi|_S^2)

with ``var`` the photometric residual variance of the level (estimated from the
data: the median patch energy at the level's start), ``xi`` measured from the
stored pose with its translation scaled by the scale gauge's factor so far (the
path scale is its own unknown: without this, on a scene dominated by one plane,
where a translation scale and a rotation move the plane's image alike, the
per-frame prior pulled every translation back to the stored path's scale), and
``|xi|_S^2 = sum_k (xi_k / sigma_k)^2`` the prior's Mahalanobis norm with
``sigma = (sigma_rot x 3, sigma_t,q x 3)``, ``sigma_t,q = sqrt(sigma_abs^2 +
(sigma_rel |b_q|)^2)`` (``b_q`` the stored baseline: tracking error grows with the
path). ``rho_prior(m2) = k^2 log(1 + m2 / k^2)`` is Cauchy, so a few badly tracked
frames can move well beyond the prior's sigma when the images ask for it.
The priors are independent per frame by default; ``pose_prior_structure =
"shared_reference"`` gives them frame 0's error as a shared part
(:func:`shared_correction`).
A Gauss-Newton step solves a 6x6 system per frame::

    (N / var + w_p S^-2) delta = -(b / var + w_p S^-2 xi),   w_p = 1 / (1 + m2 / k^2)

with ``N = sum_y W J J^T`` and ``b = sum_y W J e`` over reference pixels ``y``,
``J = dI_q/dx . dx_q/dxi`` and ``W = G * (rho'(P) full)`` the patch weights
spread back onto pixels (the patch energy is a Gaussian-filtered per-pixel
product, so its gradient is the filtered weight times the per-pixel one).

Scale gauge: photometry sees only depth / baseline. :func:`fix_scale` divides the
depth and every translation by a common factor chosen from the LiDAR
(from ``z / Z_lidar`` over pixels whose depth the photometry sets,
:func:`lidar_scale`) and from the stored path (the
least-squares ratio of refined to stored translations), weighted by the inverse
variances ``lidar_scale_sigma`` and ``pose_sigma_rel``: "LiDAR fixes the
scale, photometry the shape", with the stored path as a weak second opinion.
With ``pose_gauge = "scale_gamma"`` it also moves the rotations along the
inverse-depth mode (:func:`inverse_depth_mode`), a second move the images barely
see and the LiDAR sees only summed with the scale; :func:`split_gauge` shares the
LiDAR's disagreement between the two by their priors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hndr_classic.explicit.model import (
    FrameGeometry,
    LevelProblem,
)
from hndr_classic.geometry.pose import invert_rigid, so3_exp, so3_log


# ------------------------------------------------------------------ the unknowns
def pose_correction(T_qry_from_ref: np.ndarray, T_stored: np.ndarray) -> np.ndarray:
    """``xi`` with ``exp(xi) @ T_stored = T_qry_from_ref`` (rotation first).

    ``exp`` here is ``[so3_exp(omega) | v]`` (rotation, then translation added),
    the first-order SE(3) map used by the perturbation of
    :func:`hndr_classic.geometry.projection.project_jacobian_pose`.

    Returns
    -------
    xi : (6,) float64 array
    """
    D = np.asarray(T_qry_from_ref, np.float64) @ invert_rigid(T_stored)
    return np.concatenate([so3_log(D[:3, :3]), D[:3, 3]])


def apply_correction(delta: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``[so3_exp(omega) | v] @ T`` for ``delta = (omega, v)``; (4, 4) float64."""
    E = np.eye(4)
    E[:3, :3] = so3_exp(delta[:3])
    E[:3, 3] = delta[3:]
    return E @ np.asarray(T, np.float64)


@dataclass
class PosePrior:
    """Prior of one frame's correction (see the module docstring).

    Attributes
    ----------
    sigma_rot_rad : float
    sigma_t_m : float
        ``sqrt(sigma_abs^2 + (sigma_rel |b_q|)^2)`` of this frame.
    robust_k : float
        Cauchy scale of the Mahalanobis norm (``inf`` = Gaussian prior).
    """

    sigma_rot_rad: float
    sigma_t_m: float
    robust_k: float = 3.0

    @property
    def precision(self) -> np.ndarray:
        """``S^-2``: (6,) inverse variances."""
        return np.array([self.sigma_rot_rad ** -2] * 3 + [self.sigma_t_m ** -2] * 3)

    def mahalanobis2(self, xi: np.ndarray) -> float:
        return float(np.sum(self.precision * xi * xi))

    def energy(self, xi: np.ndarray) -> float:
        m2 = self.mahalanobis2(xi)
        if not np.isfinite(self.robust_k):
            return m2
        k2 = self.robust_k ** 2
        return float(k2 * np.log1p(m2 / k2))

    def weight(self, xi: np.ndarray) -> float:
        if not np.isfinite(self.robust_k):
            return 1.0
        return float(1.0 / (1.0 + self.mahalanobis2(xi) / self.robust_k ** 2))


@dataclass
class FramePose:
    """Stored and current relative pose of one query frame.

    Attributes
    ----------
    index : int
    T_stored : (4, 4) float64 array
        ``T_qry_from_ref`` from the bundle.
    T : (4, 4) float64 array
        Current estimate.
    prior : PosePrior
    """

    index: int
    T_stored: np.ndarray
    T: np.ndarray
    prior: PosePrior
    steps: int = 0
    rejected: int = 0
    prior_scale: float = 1.0
    #: The correction every relative pose shares (frame 0's own error), estimated
    #: by :meth:`PoseSet.update_shared_correction`; zero with independent priors.
    prior_offset: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @property
    def T_scaled(self) -> np.ndarray:
        """The stored pose with its translation scaled by the path scale the gauge
        has applied so far (the path-scale error is a global unknown of its own;
        the per-frame prior is about the rest)."""
        T = self.T_stored.copy()
        T[:3, 3] *= self.prior_scale
        return T

    @property
    def T_prior(self) -> np.ndarray:
        """The prior's centre: :attr:`T_scaled` moved by the shared correction."""
        return apply_correction(self.prior_offset, self.T_scaled)

    @property
    def xi(self) -> np.ndarray:
        return pose_correction(self.T, self.T_prior)


@dataclass
class PoseSet:
    """The poses of all query frames, and the geometry of every pyramid level.

    Attributes
    ----------
    frames : dict int -> FramePose
    K_ref_levels : list of (3, 3) arrays
        Reference intrinsics per level.
    K_qry_levels : dict int -> list of (3, 3) arrays
        Query intrinsics per frame and level.
    """

    frames: dict[int, FramePose]
    K_ref_levels: list
    K_qry_levels: dict
    scale_history: list = field(default_factory=list)
    #: :class:`~hndr_classic.explicit.rolling.RollingState` when the rolling-shutter
    #: model is on (its geometries give every line its own pose), else None.
    rolling: Any = None
    #: Prior of frame 0's own correction when the frames' priors share it
    #: (``pose_prior_structure = "shared_reference"``), else None.
    ref_prior: PosePrior | None = None

    def update_shared_correction(self) -> np.ndarray:
        """Re-estimate the correction all relative poses share (:func:`shared_correction`)
        from the current poses and centre every frame's prior on it.

        Returns
        -------
        c : (6,) float64 array
            Zero when the priors are independent.
        """
        if self.ref_prior is None or not self.frames:
            return np.zeros(6)
        fps = list(self.frames.values())
        deltas = np.array([pose_correction(fp.T, fp.T_scaled) for fp in fps])
        prec = np.array([fp.prior.precision for fp in fps])
        c = shared_correction(deltas, prec, self.ref_prior.precision)
        for fp in fps:
            fp.prior_offset = c
        return c

    def geometry(self, index: int, level: int) -> FrameGeometry:
        if self.rolling is not None:
            return self.rolling.geometry(index, self.K_ref_levels[level], self.frames[index].T,
                                         self.K_qry_levels[index][level], level)
        return FrameGeometry.from_pose(index, self.K_ref_levels[level], self.frames[index].T,
                                       self.K_qry_levels[index][level])

    def geometries(self, indices, level: int) -> list[FrameGeometry]:
        if self.rolling is not None:  # velocities follow the current poses
            self.rolling.refresh_velocities({i: fp.T for i, fp in self.frames.items()})
        return [self.geometry(i, level) for i in indices]

    def scale_translations(self, factor: float, move_prior: bool = True) -> None:
        """Multiply every current translation by ``factor`` (and, for the scale
        gauge, the prior's centre with it)."""
        for fp in self.frames.values():
            fp.T = fp.T.copy()
            fp.T[:3, 3] *= factor
            if move_prior:
                fp.prior_scale *= factor

    def renormalise_path_scale(self, target: float) -> None:
        """Scale the current translations so that :meth:`path_scale` is ``target``."""
        now = self.path_scale()
        if now > 0 and target > 0:
            self.scale_translations(target / now, move_prior=False)

    def path_scale(self) -> float:
        """Least-squares ratio of the current to the stored translations."""
        num = sum(float(fp.T[:3, 3] @ fp.T_stored[:3, 3]) for fp in self.frames.values())
        den = sum(float(fp.T_stored[:3, 3] @ fp.T_stored[:3, 3]) for fp in self.frames.values())
        return num / den if den > 0 else 1.0


def make_pose_set(bundle_T_qry_from_ref: dict[int, np.ndarray], baselines_m: dict[int, float],
                  K_ref_levels, K_qry_levels, sigma_rot_deg: float, sigma_abs_mm: float,
                  sigma_rel: float, robust_k: float, shared_reference: bool = False) -> PoseSet:
    """A :class:`PoseSet` at the stored poses with the configured priors.

    Parameters
    ----------
    bundle_T_qry_from_ref : dict frame -> (4, 4) array
        Stored relative poses.
    baselines_m : dict frame -> float
        Stored baselines ``|c_q - c_ref|``.
    shared_reference : bool
        Split the per-frame rotation and ``sigma_abs`` parts of the prior, which
        hold frame ``q``'s and frame 0's errors together, into equal halves (in
        variance): one frame ``q``'s own, one frame 0's, shared by every frame
        (:func:`shared_correction`). The marginal prior of each frame is unchanged.
    """
    half = np.sqrt(0.5) if shared_reference else 1.0
    frames = {}
    for i, T in bundle_T_qry_from_ref.items():
        s_t = float(np.hypot(half * sigma_abs_mm * 1e-3, sigma_rel * baselines_m[i]))
        prior = PosePrior(float(half * np.radians(sigma_rot_deg)), s_t, robust_k)
        T = np.asarray(T, np.float64)
        frames[i] = FramePose(i, T.copy(), T.copy(), prior)
    ref_prior = (PosePrior(float(half * np.radians(sigma_rot_deg)), half * sigma_abs_mm * 1e-3,
                           robust_k) if shared_reference else None)
    return PoseSet(frames, list(K_ref_levels), dict(K_qry_levels), ref_prior=ref_prior)


def shared_correction(deltas: np.ndarray, precisions: np.ndarray,
                      ref_precision: np.ndarray) -> np.ndarray:
    """MAP of the part of every relative-pose correction that frame 0's error explains.

    Every stored relative pose ``T_q T_0^-1`` carries frame 0's own tracking error
    as well as frame ``q``'s, so the relative poses' errors are correlated: with
    ``delta_q = c + d_q`` (``c`` frame 0's, common; ``d_q`` frame ``q``'s own, to
    first order and up to the adjoint of ``T_q``, which at millimetre baselines
    is the identity), independent priors on every ``delta_q`` charge a common
    correction ``Q`` times (``Q`` frames) where it costs one frame's prior. Given
    the frames' current corrections, the MAP of ``c`` under
    ``sum_q |delta_q - c|^2_{P_q} + |c|^2_{P_0}`` is, per component,

        c = sum_q P_q delta_q / (sum_q P_q + P_0).

    Parameters
    ----------
    deltas : (Q, 6) array
        Each frame's correction ``(omega, v)`` from its (path-scaled) stored pose.
    precisions : (Q, 6) array
        Each frame's own prior precision ``P_q`` (1 / sigma^2).
    ref_precision : (6,) array
        Frame 0's prior precision ``P_0``.

    Returns
    -------
    c : (6,) float64 array
    """
    deltas = np.asarray(deltas, np.float64)
    precisions = np.asarray(precisions, np.float64)
    ref_precision = np.asarray(ref_precision, np.float64)
    if deltas.ndim != 2 or deltas.shape[1] != 6 or precisions.shape != deltas.shape:
        raise ValueError(f"deltas and precisions must be (Q, 6), got {deltas.shape} and "
                         f"{precisions.shape}")
    if ref_precision.shape != (6,):
        raise ValueError(f"ref_precision must be (6,), got {ref_precision.shape}")
    return (precisions * deltas).sum(0) / (precisions.sum(0) + ref_precision)


# ------------------------------------------------------------------ data pass
@dataclass
class PoseNormalEquations:
    """Gauss-Newton terms of one frame's photometric energy w.r.t. ``xi``.

    Attributes
    ----------
    N : (6, 6) float64 array
        ``sum W J J^T``.
    b : (6,) float64 array
        ``sum W J e``.
    energy : float
        ``sum_x rho(P_q(x)) full(x)`` at the current pose.
    disp : (2, 6, M) float32 array
        ``dx_q/dxi`` on a subsample of valid pixels (for the step limit).
    """

    N: np.ndarray
    b: np.ndarray
    energy: float
    disp: np.ndarray


def flow_jacobian_pose(h0: np.ndarray, h1: np.ndarray, h2: np.ndarray, K_qry: np.ndarray):
    """``d(u_q, v_q)/dxi`` per pixel from the homogeneous query pixel ``h = K_q p``.

    The float32 per-pixel form of
    :func:`hndr_classic.geometry.projection.project_jacobian_pose` (same ``xi``
    order and left perturbation), for maps over the reference grid.

    Parameters
    ----------
    h0, h1, h2 : (H, W) float32 arrays
        ``h = z M x~ + k`` (``h2 > 0``).
    K_qry : (3, 3) array
        Upper-triangular query intrinsics.

    Returns
    -------
    du, dv : lists of six (H, W) float32 arrays
    """
    K = np.asarray(K_qry, np.float64)
    fx, sk, cx, fy, cy = (np.float32(v) for v in (K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]))
    inv = (1.0 / h2).astype(np.float32)
    uq, vq = h0 * inv, h1 * inv
    # query-camera point p = K_q^-1 h and d(u, v)/dp
    pz = h2
    py = (h1 - cy * h2) / fy
    px = (h0 - sk * py - cx * h2) / fx
    ux, uy, uz = fx * inv, sk * inv, -(uq - cx) * inv
    vy, vz = fy * inv, -(vq - cy) * inv
    # d(u, v)/d(omega, v) = d(u, v)/dp @ [-[p]_x | I]
    du = [-uy * pz + uz * py, ux * pz - uz * px, -ux * py + uy * px, ux, uy, uz]
    dv = [-vy * pz + vz * py, -vz * px, vy * px, np.zeros_like(vy), vy, vz]
    return du, dv


def normal_equations(J: list, W: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``N = sum W J J^T`` and ``b = sum W J e`` over pixels, float64.

    Parameters
    ----------
    J : list of n (H, W) float32 arrays
        Per-pixel derivatives of the residual, one map per unknown.
    W, e : (H, W) float32 arrays
        Weights and residual.

    Returns
    -------
    N : (n, n) array
    b : (n,) array
    """
    n = len(J)
    N = np.empty((n, n))
    b = np.empty(n)
    for r in range(n):
        WJr = W * J[r]
        b[r] = float(np.sum(WJr * e, dtype=np.float64))
        for c in range(r, n):
            N[r, c] = N[c, r] = float(np.sum(WJr * J[c], dtype=np.float64))
    return N, b


def warp_pose_jacobian(problem: LevelProblem, fg: FrameGeometry, K_qry: np.ndarray,
                       z: np.ndarray, image: np.ndarray | None = None):
    """Warp one query frame at depth ``z``, with the flow's pose Jacobian.

    Returns
    -------
    e, gu, gv, mf : (H, W) float32 arrays
        :meth:`~.model.LevelProblem.sampled_residual` at the warped pixels.
    uq, vq : (H, W) float32 arrays
        The query pixels.
    du, dv : lists of six (H, W) float32 arrays
        :func:`flow_jacobian_pose` there.
    """
    img = problem.get_image(fg.index) if image is None else image
    z = np.asarray(z, np.float32)
    # fresh rays, not the problem's cache: they change with every rotation step
    a0, a1, a2, k0, k1, k2 = fg.maps(fg.rays(problem.shape))
    h0, h1, h2 = z * a0 + k0, z * a1 + k1, z * a2 + k2
    front = h2 > 1e-6
    inv = (1.0 / np.where(front, h2, np.float32(1.0))).astype(np.float32)
    uq, vq = h0 * inv, h1 * inv
    e, gu, gv, mf = problem.sampled_residual(img, uq, vq, front)
    du, dv = flow_jacobian_pose(h0, h1, h2, K_qry)
    return e, gu, gv, mf, uq, vq, du, dv


def pose_normal_equations(problem: LevelProblem, fg: FrameGeometry, K_qry: np.ndarray,
                          z: np.ndarray, image: np.ndarray | None = None,
                          jac_scale: np.ndarray | None = None) -> PoseNormalEquations:
    """Warp one query frame at depth ``z`` and accumulate its pose normal equations.

    Parameters
    ----------
    problem : LevelProblem
        The level (its ``s2`` must be set).
    fg : FrameGeometry
        The frame at its current pose.
    K_qry : (3, 3) array
        The frame's intrinsics at this level.
    z : (H, W) float32 array
        Reference depth, metres.
    jac_scale : (H, W) float32 array, optional
        Per-pixel factor of the Jacobian: the query line time ``tau_q`` turns the
        pose Jacobian into the velocity Jacobian of a rolling-shutter frame
        (``hndr_classic/explicit/rolling.py``).

    Returns
    -------
    PoseNormalEquations
    """
    e, gu, gv, mf, _, _, du, dv = warp_pose_jacobian(problem, fg, K_qry, z, image)
    if jac_scale is not None:
        du = [d * jac_scale for d in du]
        dv = [d * jac_scale for d in dv]
    J = [(gu * du[k] + gv * dv[k]) * mf for k in range(6)]
    W, energy = problem.patch_weights(e, mf)
    N, b = normal_equations(J, W, e)
    sub = (slice(None, None, 4), slice(None, None, 4))
    sel = (W[sub] > 0)
    disp = np.stack([np.stack([d[sub][sel] for d in du]),
                     np.stack([d[sub][sel] for d in dv])]).astype(np.float32)
    return PoseNormalEquations(N, b, energy, disp)


def pose_step(fp: FramePose, ne: PoseNormalEquations, var: float, max_step_px: float
              ) -> np.ndarray:
    """The damped, step-limited Gauss-Newton increment ``delta`` of one frame."""
    P = fp.prior.precision
    xi = fp.xi
    wp = fp.prior.weight(xi)
    A = ne.N / var + np.diag(wp * P)
    g = ne.b / var + wp * P * xi
    try:
        delta = -np.linalg.solve(A, g)
    except np.linalg.LinAlgError:
        return np.zeros(6)
    if ne.disp.shape[-1]:
        move = np.abs(np.einsum("dkm,k->dm", ne.disp, delta)).max()
        if move > max_step_px:
            delta *= max_step_px / move
    return delta


def frame_objective(fp: FramePose, ne: PoseNormalEquations, var: float) -> float:
    return ne.energy / var + fp.prior.energy(fp.xi)


def refine_frame_pose(problem: LevelProblem, poses: PoseSet, index: int, level: int,
                      z: np.ndarray, var: float, iterations: int, max_step_px: float) -> float:
    """Gauss-Newton iterations on one frame's pose at fixed depth.

    Each iteration costs one warp of the frame; a step that raises the frame's
    objective is halved once, then abandoned. Updates ``poses.frames[index].T``.

    Returns
    -------
    objective : float
        The frame's objective at the returned pose.
    """
    fp = poses.frames[index]
    K_q = poses.K_qry_levels[index][level]
    img = problem.get_image(index)
    ne = pose_normal_equations(problem, poses.geometry(index, level), K_q, z, img)
    E = frame_objective(fp, ne, var)
    tries = 0
    it = 0
    delta = pose_step(fp, ne, var, max_step_px)
    while it < iterations:
        T_old = fp.T
        fp.T = apply_correction(delta, T_old)
        ne_new = pose_normal_equations(problem, poses.geometry(index, level), K_q, z, img)
        E_new = frame_objective(fp, ne_new, var)
        if E_new <= E:
            ne, E = ne_new, E_new
            fp.steps += 1
            it += 1
            tries = 0
            if it < iterations:
                delta = pose_step(fp, ne, var, max_step_px)
        else:
            fp.T = T_old
            fp.rejected += 1
            tries += 1
            if tries > 1:
                break
            delta = 0.5 * delta
            it += 1
    return E


def residual_variance(problem: LevelProblem) -> float:
    """Photometric residual variance of a level (median patch energy, from the data)."""
    return max(problem.scale2 / problem.robust_scale, 1e-12)


def lidar_scale(z: np.ndarray, z_lidar: np.ndarray, weight: np.ndarray,
                min_weight: float = 0.5) -> float:
    """How much deeper than the LiDAR the photometric depth is (a ratio near 1).

    A pixel's depth is a blend: the fraction ``w = c0 = H / (H + kappa)`` of it is
    set by the photometry (under the current poses' scale ``s``), the rest follows
    the LiDAR term, so ``z / Z_lidar - 1 ~ w (s - 1)``. Each pixel with
    ``w >= min_weight`` therefore votes ``1 + (z / Z_lidar - 1) / w``, and the
    median of the votes is returned (robust to depth edges, where ``Z_lidar`` is
    blurred). A plain weighted median of ``z / Z_lidar`` was measured to
    under-correct a -3.3 % path scale by half on a tabletop scene whose large
    low-texture table follows the LiDAR whatever the scale.

    Parameters
    ----------
    z, z_lidar : (H, W) arrays
        Current depth and the LiDAR depth (metres).
    weight : (H, W) array
        The photometric share ``c0`` of each pixel's depth, in [0, 1].
    min_weight : float
        Pixels whose depth is less photometric than this do not vote.
    """
    ok = np.isfinite(z) & np.isfinite(z_lidar) & (z_lidar > 0) & (weight >= min_weight)
    if ok.sum() < 16:
        return 1.0
    votes = 1.0 + (z[ok] / z_lidar[ok] - 1.0) / weight[ok]
    return float(np.median(votes))


def combined_scale(s_lidar: float, s_path: float, lidar_sigma: float, path_sigma: float) -> float:
    """Inverse-variance mean of two log-scale estimates (the factor to divide by):
    :func:`split_gauge` without the rotation mode."""
    u, _ = split_gauge(float(np.log(s_lidar)), float(np.log(s_path)), 0.0, lidar_sigma,
                       path_sigma, float("inf"))
    return float(np.exp(u))


def inverse_depth_mode(T_qry_from_ref: np.ndarray) -> np.ndarray:
    """Rotation per unit inverse-depth offset that keeps a frame's image in place.

    Adding ``gamma`` (1/m) to every pixel's inverse depth moves the image of frame
    ``i`` by ``f gamma (t_x, t_y)`` (at the image centre; ``t`` the translation of
    ``T_qry_from_ref``); the left rotation ``omega = gamma (t_y, -t_x, 0)`` moves it
    back. The pair is invisible to photometry up to the ``t_z`` divergence and the
    field-of-view terms, so a rotation error along it reads as a depth offset.

    Parameters
    ----------
    T_qry_from_ref : (4, 4) array

    Returns
    -------
    m : (3,) float64 array
        ``omega`` per unit ``gamma`` (rad m).
    """
    t = np.asarray(T_qry_from_ref, np.float64)[:3, 3]
    return np.array([t[1], -t[0], 0.0])


def gamma_state(poses: PoseSet) -> tuple[float, float]:
    """Where the rotations sit along the inverse-depth mode, and its prior width.

    Returns
    -------
    gamma : float
        Least-squares coefficient (1/m) of the current rotation corrections (from
        the stored rotations) along :func:`inverse_depth_mode`, weighted by the
        frames' rotation precisions.
    sigma_gamma : float
        Its standard deviation under the per-frame rotation priors (1/m),
        independent per frame as in the pose step. Frame 0's own error, which
        every relative pose shares, is left out on purpose: a common rotation
        error projects onto the mode through the mean baseline, so counting it
        widens this prior several times, and the gauge then leaves the stored
        path scale in place and moves the rotations instead (measured, relief
        480x360 seed 57: 1.11 -> 1.31 mm, the path left at +5.2 %).
    """
    num = den = 0.0
    for fp in poses.frames.values():
        m = inverse_depth_mode(fp.T)
        w = fp.prior.sigma_rot_rad ** -2
        num += w * float(fp.xi[:3] @ m)
        den += w * float(m @ m)
    if den <= 0:
        return 0.0, float("inf")
    return num / den, den ** -0.5


def apply_gamma(poses: PoseSet, dgamma: float) -> None:
    """Rotate every frame along :func:`inverse_depth_mode` by ``dgamma`` (1/m)."""
    for fp in poses.frames.values():
        fp.T = apply_correction(np.concatenate([dgamma * inverse_depth_mode(fp.T),
                                                np.zeros(3)]), fp.T)


def split_gauge(log_s_lidar: float, log_s_path: float, a_now: float, lidar_sigma: float,
                path_sigma: float, a_sigma: float) -> tuple[float, float]:
    """MAP split of the LiDAR's depth disagreement between path scale and rotation mode.

    Two moves leave the images (nearly) unchanged and change the depth level: the
    path scale (depth times ``exp(-u)``) and the inverse-depth mode (depth times
    ``1 - v`` at the median depth). The LiDAR sees only their sum; each has a prior
    about the stored poses. Minimises
    ``(log_s_path - u)^2 / path_sigma^2 + (a_now + v)^2 / a_sigma^2
    + (log_s_lidar - u - v)^2 / lidar_sigma^2``.

    Parameters
    ----------
    log_s_lidar : float
        Log of the LiDAR vote (how much deeper than the LiDAR the depth is).
    log_s_path : float
        Log of the current path scale against the stored one.
    a_now : float
        Current rotation-mode offset in relative depth (``gamma z_med``).
    lidar_sigma, path_sigma, a_sigma : float
        Relative standard deviations; ``a_sigma = inf`` gives the scale-only gauge.

    Returns
    -------
    u, v : float
        Log scale to divide the translations by, and relative depth to remove by
        the rotation mode.
    """
    wl, wp = lidar_sigma ** -2, path_sigma ** -2
    wa = 0.0 if not np.isfinite(a_sigma) else a_sigma ** -2
    if wa == 0.0:  # the scale-only gauge: an inverse-variance mean of the two logs
        return (wl * log_s_lidar + wp * log_s_path) / (wl + wp), 0.0
    A = np.array([[wp + wl, wl], [wl, wa + wl]])
    rhs = np.array([wp * log_s_path + wl * log_s_lidar, -wa * a_now + wl * log_s_lidar])
    u, v = np.linalg.solve(A, rhs)
    return float(u), float(v)


def gauge_path_share(lidar_sigma: float, path_sigma: float, a_sigma: float) -> float:
    """How much of the stored path's scale error the gauge leaves in the depth level.

    :func:`split_gauge` is linear in its inputs; the depth level it sets moves by
    ``u + v``, and ``d(u + v) / d log_s_path`` is the stored path's share of it:
    ``w_p w_a / (w_p w_a + w_p w_l + w_a w_l)`` (``w = sigma^-2``), which is
    ``w_p / (w_p + w_l)`` for the scale-only gauge (``a_sigma = inf``). The gauge's
    path prior is centred on the stored path at every application, so applying it
    again at the same state moves nothing (``u = v = 0``): the share is this, however
    often the gauge runs, not a power of it.

    Parameters
    ----------
    lidar_sigma, path_sigma, a_sigma : float
        As for :func:`split_gauge`.

    Returns
    -------
    share : float
        In [0, 1].
    """
    # split_gauge is linear, so its response to a unit path log-scale is the share
    u, v = split_gauge(0.0, 1.0, 0.0, lidar_sigma, path_sigma, a_sigma)
    return u + v


def mode_reference_depth(z: np.ndarray, weight: np.ndarray) -> float:
    """The depth (metres) at which the gauge states the inverse-depth mode as a
    relative depth: the median over pixels whose depth the photometry sets
    (``weight >= 0.5``; all finite pixels if fewer than 16 are)."""
    ok = np.isfinite(z) & (weight >= 0.5)
    return float(np.median(z[ok])) if ok.sum() >= 16 else float(np.nanmedian(z))


def fix_scale(poses: PoseSet, z: np.ndarray, z_lidar: np.ndarray, weight: np.ndarray,
              lidar_sigma: float, path_sigma: float, gamma_mode: bool = False
              ) -> tuple[float, float]:
    """The gauge: divide every translation by the combined scale ``g`` and, with
    ``gamma_mode``, rotate along the inverse-depth mode by ``dgamma``.

    The caller divides the photometric share of the depth by the same ``g``
    (images are unchanged: a pinhole camera sees ``(g z, g t)`` exactly as
    ``(z, t)``; the LiDAR-following pixels stay where the LiDAR term holds them)
    and adds ``dgamma`` to its inverse depth.

    Returns
    -------
    g : float
    dgamma : float
        1/m (0 without ``gamma_mode``).
    """
    s_l = lidar_scale(z, z_lidar, weight)
    s_p = poses.path_scale()
    z_med = mode_reference_depth(z, weight)
    gamma, sigma_gamma = gamma_state(poses) if gamma_mode else (0.0, float("inf"))
    u, v = split_gauge(float(np.log(s_l)), float(np.log(s_p)), gamma * z_med,
                       lidar_sigma, path_sigma, sigma_gamma * z_med)
    g = float(np.exp(u))
    poses.scale_translations(1.0 / g)
    # the mode's rotation per unit gamma follows the translations just rescaled
    dgamma = v / (z_med / g) if gamma_mode else 0.0
    if dgamma:
        apply_gamma(poses, dgamma)
    poses.scale_history.append({"lidar": s_l, "path": s_p, "applied": g,
                                "gamma_before": gamma, "dgamma": dgamma,
                                "path_share": gauge_path_share(lidar_sigma, path_sigma,
                                                               sigma_gamma * z_med)})
    return g, dgamma
