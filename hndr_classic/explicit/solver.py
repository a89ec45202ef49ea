"""Gauss-Newton / Levenberg-Marquardt solver of the explicit objective on one level,
and the discrete depth search that precedes it.

Objective of a level (docs/explicit-solver.md), unknowns ``dz``, ``c`` per pixel,
``z = base + c dz`` (``base = Z_s``, the search-corrected LiDAR depth, with offsets;
a constant without; ``Z_lidar`` is the LiDAR term's target, ``Z_s`` by default)::

    E = a sum_x [ F(x; z) + alpha (z - Z_lidar)^2 + beta (c - c0)^2 ]
        + lambda_s sum_(x,y) w_xy (dz_x - dz_y)^2

``F`` is the frame-averaged robust patch energy (:class:`~.model.LevelProblem`).
The discrete search that precedes it is :func:`plane_sweep`. Each iteration
streams the frames once (IRLS weights and Gauss-Newton terms at the
current depth), solves the sparse ``dz`` system (diagonal + weighted Laplacian),
then updates ``c`` in closed form per pixel. A step that raises ``E`` is rejected
at the next pass and retried with more damping.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage

from hndr_classic.explicit.model import LevelProblem, robust_rho, sample


# ------------------------------------------------------------------ smoothness
def edge_weights(I_ref: np.ndarray, tau: float, w_min: float):
    """Edge-aware weights of horizontal and vertical neighbour pairs.

    ``w = max(exp(-|I_x - I_y| / tau), w_min)``: depth may jump where the image
    does (depth edges are almost always image edges), while the floor keeps every
    pixel connected so textureless regions are interpolated.

    Returns
    -------
    wx : (H, W-1) float64 array
    wy : (H-1, W) float64 array
    """
    I = I_ref.astype(np.float64)
    wx = np.maximum(np.exp(-np.abs(I[:, 1:] - I[:, :-1]) / tau), w_min)
    wy = np.maximum(np.exp(-np.abs(I[1:] - I[:-1]) / tau), w_min)
    return wx, wy


def laplacian(wx: np.ndarray, wy: np.ndarray) -> sp.csr_matrix:
    """Weighted graph Laplacian ``L`` with ``x^T L x = sum w (x_i - x_j)^2``."""
    H, W = wy.shape[0] + 1, wx.shape[1] + 1
    idx = np.arange(H * W).reshape(H, W)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1].ravel()])
    j = np.concatenate([idx[:, 1:].ravel(), idx[1:].ravel()])
    w = np.concatenate([wx.ravel(), wy.ravel()])
    n = H * W
    A = sp.coo_matrix((w, (i, j)), shape=(n, n))
    A = A + A.T
    d = np.asarray(A.sum(axis=1)).ravel()
    return (sp.diags(d) - A).tocsr()


def smooth_energy(dz: np.ndarray, wx, wy) -> float:
    return float((wx * (dz[:, 1:] - dz[:, :-1]) ** 2).sum()
                 + (wy * (dz[1:] - dz[:-1]) ** 2).sum())


def solve_sparse(L, diag, rhs, x0, method: str, tol: float, maxiter: int):
    """Solve ``(diag(d) + L) x = rhs``.

    ``cg``: conjugate gradients with a Jacobi preconditioner, warm-started;
    ``amg``: pyamg smoothed aggregation as preconditioner; ``direct``: SuperLU.
    """
    A = (L + sp.diags(diag)).tocsr()
    if method == "direct":
        return spla.spsolve(A.tocsc(), rhs), 0
    if method == "amg":
        import pyamg

        ml = pyamg.smoothed_aggregation_solver(A, symmetry="symmetric", max_coarse=500)
        x = ml.solve(rhs, x0=x0, tol=tol, maxiter=maxiter, accel="cg")
        return x, 0
    return pcg_jacobi(A, rhs, x0, tol, maxiter)


def _dot(a, b) -> float:
    # elementwise product + sum instead of BLAS ``dot``: a multi-threaded OpenBLAS
    # level-1 call on a loaded 2-core machine was measured 4000x slower
    return float(np.add.reduce(a * b))


def pcg_jacobi(A, b, x0, tol: float, maxiter: int):
    """Conjugate gradients with a Jacobi preconditioner on a SPD sparse matrix.

    Returns ``(x, iterations)``; stops at ``|r| <= tol |b|``.
    """
    inv_d = 1.0 / np.maximum(A.diagonal(), 1e-30)
    x = np.array(x0, dtype=np.float64, copy=True)
    r = b - A @ x
    bnorm = np.sqrt(_dot(b, b))
    if bnorm == 0:
        return x, 0
    z = inv_d * r
    p = z.copy()
    rz = _dot(r, z)
    for k in range(maxiter):
        if np.sqrt(_dot(r, r)) <= tol * bnorm:
            return x, k
        Ap = A @ p
        alpha = rz / _dot(p, Ap)
        x += alpha * p
        r -= alpha * Ap
        z = inv_d * r
        rz_new = _dot(r, z)
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x, maxiter


# ------------------------------------------------------------------ state
@dataclass
class LevelState:
    """Unknowns and fixed fields of one level.

    Attributes
    ----------
    dz, c : (H, W) float64 arrays
    base : (H, W) float64 array
        ``z = base + c dz``.
    c0 : (H, W) float64 array or None
        Confidence prior (texture-derived, set on the first pass of the level).
    """

    dz: np.ndarray
    c: np.ndarray
    base: np.ndarray
    c0: np.ndarray | None = None

    def depth(self) -> np.ndarray:
        return self.base + self.c * self.dz


@dataclass
class LevelWeights:
    """Weights of the level objective (copied from :class:`ClassicConfig`)."""

    alpha: float
    beta: float
    lam: float
    kappa: float
    conf_min: float
    update_c: bool
    max_step_px: float
    lm_damping: float
    linear_solver: str = "cg"
    cg_tol: float = 1e-3
    cg_maxiter: int = 200
    depth_min: float = 0.05
    wx: np.ndarray | None = None
    wy: np.ndarray | None = None


def objective(problem: LevelProblem, st: LevelState, wts: LevelWeights, F: np.ndarray):
    """Value of the level objective given the per-pixel data energy ``F``."""
    z = st.depth()
    a = problem.area
    lid = wts.alpha * (z - problem.z_lidar) ** 2
    pri = wts.beta * (st.c - st.c0) ** 2 if st.c0 is not None else 0.0
    return float(a * (F + lid + pri).sum() + wts.lam * smooth_energy(st.dz, wts.wx, wts.wy))


def conf_prior(H: np.ndarray, kappa: float, conf_min: float) -> np.ndarray:
    """Texture-derived confidence ``c0 = H / (H + kappa)`` (clipped to [c_min, 1]).

    ``H`` is the frame-averaged Gauss-Newton curvature of the photometric term
    w.r.t. depth: how strongly the images pin depth at the pixel.
    """
    return np.clip(H / (H + kappa), conf_min, 1.0)


def gn_step(problem, st: LevelState, d, wts: LevelWeights, L, mu: float):
    """One damped Gauss-Newton step for ``dz`` then the closed-form ``c`` update.

    Returns the new state (the input is not modified).
    """
    a = problem.area
    c = st.c
    z_old = st.depth()
    b0 = st.base - problem.z_lidar
    lid = wts.alpha
    # d E / d dz = 2 a [g c + alpha c (c dz + b0)] + 2 lam L dz   (halved below)
    Dd = a * (d.H * c * c + lid * c * c)
    diag = Dd * (1.0 + mu) + a * 1e-9
    rhs = -(a * (d.g * c + lid * c * (c * st.dz + b0))).ravel() - wts.lam * (L @ st.dz.ravel())
    delta, _ = solve_sparse(wts.lam * L, diag.ravel(), rhs, np.zeros(rhs.size),
                            wts.linear_solver, wts.cg_tol, wts.cg_maxiter)
    delta = delta.reshape(st.dz.shape)
    # trust region: no pixel moves by more than max_step_px in any query image
    step_z = c * delta
    lim = wts.max_step_px / np.maximum(d.dmax, 1e-6)
    scale = np.minimum(1.0, lim / np.maximum(np.abs(step_z), 1e-30))
    dz_new = st.dz + delta * scale
    c_new = c
    if wts.update_c and st.c0 is not None:
        # minimise over c (per pixel, linearised data term around z_old):
        # H (base + c dz - z_old)^2 + 2 g (base + c dz - z_old)
        #   + alpha (c dz + b0)^2 + beta (c - c0)^2
        o = z_old - st.base
        num = d.H * dz_new * o - d.g * dz_new - lid * dz_new * b0 + wts.beta * st.c0
        den = (d.H + lid) * dz_new**2 + wts.beta
        c_new = np.clip(num / np.maximum(den, 1e-30), wts.conf_min, 1.0)
        # keep the depth step within the trust region too
        dzs = (c_new * dz_new + st.base) - z_old
        ok = np.abs(dzs) * d.dmax <= wts.max_step_px * 1.0001
        c_new = np.where(ok, c_new, c)
    new = LevelState(dz_new, c_new, st.base, st.c0)
    zn = new.depth()
    too_near = zn < wts.depth_min
    if too_near.any():
        new.dz = np.where(too_near, (wts.depth_min - st.base) / np.maximum(new.c, 1e-6), new.dz)
    return new


@dataclass
class LevelLog:
    level: int
    shape: tuple
    iterations: int = 0
    objective: list = field(default_factory=list)
    seconds: float = 0.0
    accepted: int = 0
    rejected: int = 0


def solve_level(problem: LevelProblem, st: LevelState, wts: LevelWeights, iterations: int,
                level: int = 0, frames=None, bar=None, log: LevelLog | None = None,
                init_c=None):
    """Levenberg-Marquardt iterations with IRLS on one level.

    Parameters
    ----------
    problem : LevelProblem
    st : LevelState
        Initial state; ``st.c0`` is set from the first pass when ``None``.
    wts : LevelWeights
    iterations : int
        Number of data passes (each is one Gauss-Newton linearisation).
    frames : list of FrameGeometry, optional
        Frames per pass (default all).
    bar : tqdm or None
        Progress bar, updated once per frame with level / iteration / objective.
    init_c : (H, W) bool array, optional
        Initialise ``c`` from its prior ``c0`` (1 where ``init_c``) on the first
        pass, keeping the depth (coarsest level).

    Returns
    -------
    st : LevelState
    d : DataTerms
        Data terms at the returned state.
    log : LevelLog
    """
    t0 = time.perf_counter()
    log = log or LevelLog(level, problem.shape)
    if wts.wx is None:
        raise ValueError("LevelWeights.wx/wy must be set")
    assert wts.wy is not None
    L = laplacian(wts.wx, wts.wy)
    mu = wts.lm_damping

    def tick():
        if bar is not None:
            bar.update(1)

    d = problem.data_terms(st.depth(), frames, progress=tick)
    if st.c0 is None:
        st.c0 = conf_prior(d.H, wts.kappa, wts.conf_min)
        if wts.update_c and init_c is not None:
            # keep z, move the confidence to its prior (1 where the search moved z)
            z = st.depth()
            st.c = np.where(init_c, 1.0, st.c0)
            st.dz = (z - st.base) / st.c
    E = objective(problem, st, wts, d.F)
    log.objective.append(E)
    for it in range(iterations):
        if bar is not None:
            bar.set_postfix_str(f"level {level} it {it} E/px {E / st.dz.size:.4g}")
        cand = gn_step(problem, st, d, wts, L, mu)
        dn = problem.data_terms(cand.depth(), frames, progress=tick)
        En = objective(problem, cand, wts, dn.F)
        log.iterations += 1
        if En <= E:
            st, d, E = cand, dn, En
            mu = max(mu / 3.0, 1e-6)
            log.accepted += 1
        else:
            mu = mu * 10.0 if mu > 0 else 1e-2
            log.rejected += 1
        log.objective.append(E)
    log.seconds += time.perf_counter() - t0
    return st, d, log


def _hypothesis_cost(problem: LevelProblem, fg, img: np.ndarray, rays, zk: np.ndarray,
                     inside: bool = False):
    """Robust patch cost of one per-pixel depth hypothesis in one frame.

    Returns
    -------
    cost : (H, W) float32 array
        ``rho(G * e^2)`` inside the photometric mask, 0 outside it.
    inside : (H, W) bool array or None
        With ``inside``: every pixel of the ``K x K`` patch samples the query image
        (in front of it, inside its bounds).
    """
    Hq, Wq = img.shape
    uq, vq, _, _, front = fg.warp(zk, rays)
    m = front & (uq >= 0) & (uq <= Wq - 1) & (vq >= 0) & (vq <= Hq - 1)
    e = (sample(img, uq, vq, False) - problem.I_ref) * m
    C = problem._G(e * e)
    cost = (robust_rho(C, problem.scale2, problem.robust) * problem.mask).astype(np.float32)
    if not inside:
        return cost, None
    K = problem.patch_size
    return cost, cv2.erode(m.view(np.uint8), np.ones((K, K), np.uint8),
                           borderType=cv2.BORDER_CONSTANT, borderValue=1) > 0


def _mean_frame_costs(problem: LevelProblem, frames, hyp, progress) -> np.ndarray:
    """``(n, H, W)`` frame-averaged hypothesis costs, one frame at a time (streamed).

    A patch partly outside a frame counts with its inside part only."""
    costs = np.zeros((len(hyp),) + problem.shape, np.float32)
    for fg in frames:
        img = problem.get_image(fg.index)
        rays = problem.rays(fg)
        for k, zk in enumerate(hyp):
            costs[k] += _hypothesis_cost(problem, fg, img, rays, zk)[0]
        if progress is not None:
            progress()
    costs /= max(len(frames), 1)
    return costs


def _selected_frame_costs(problem: LevelProblem, frames, hyp, fraction: float,
                          progress) -> np.ndarray:
    """``(n, H, W)`` hypothesis costs averaged over each pixel's best
    ``ceil(fraction F)`` frames (:func:`plane_sweep`, ``best_frames``).

    One hypothesis at a time, all frames against it: the working set is ``F``
    cost maps plus the frames' rays (kept for the sweep), never ``F n`` maps.
    Frames whose patch leaves the image are skipped; a pixel with fewer valid
    frames than the selection averages those it has (cost 0 with none).
    """
    F = len(frames)
    keep = max(1, int(np.ceil(fraction * F)))
    images = [problem.get_image(fg.index) for fg in frames]
    rays = [problem.rays(fg) for fg in frames]
    costs = np.zeros((len(hyp),) + problem.shape, np.float32)
    per = np.empty((F,) + problem.shape, np.float32)
    for k, zk in enumerate(hyp):
        for f, fg in enumerate(frames):
            cost, ok = _hypothesis_cost(problem, fg, images[f], rays[f], zk, inside=True)
            per[f] = np.where(ok, cost, np.inf)
        best = np.partition(per, keep - 1, axis=0)[:keep] if keep < F else per
        finite = np.isfinite(best)
        n_ok = finite.sum(axis=0)
        total = np.where(finite, best, 0.0).sum(axis=0)
        costs[k] = np.where(n_ok > 0, total / np.maximum(n_ok, 1), 0.0)
        if progress is not None:  # F calls in all, as the frame-streamed sweep makes
            for _ in range((k + 1) * F // len(hyp) - k * F // len(hyp)):
                progress()
    return costs


# ------------------------------------------------------------------ search
def plane_sweep(problem: LevelProblem, z_lidar: np.ndarray, frames, candidates: int,
                radius_px: float, margin_m: float, shift_px: int, accept: float,
                min_range_m: float, alpha: float, lo=None, hi=None, progress=None,
                stats: dict | None = None, min_range_rel: float = 0.0,
                best_frames: float = 1.0):
    """Per-pixel plane sweep between the local minimum and maximum of the LiDAR depth.

    Near a depth edge the blurred phone depth ``Z_l`` mixes foreground and
    background over about three blur sigmas, so the true depth of a pixel there is
    found in ``Z_l`` a blur radius away, on its own side of the edge. Each pixel
    therefore gets ``candidates`` fronto-parallel hypotheses spread uniformly over
    ``[lo, hi]``, ``lo/hi = min/max of Z_l`` over a ``(2 r + 1)^2`` window
    (``r = radius_px``) widened by ``margin_m + 2 %``; hypothesis ``k`` is the
    per-pixel depth map ``lo + k (hi - lo) / (n - 1)``, which is warped densely into
    every search frame (``problem.frame_residuals``' geometry, per-pixel depth, not
    a constant shift). Its cost is the frame-averaged robust Gaussian-patch energy
    (``problem.patch_size``), plus the LiDAR term, then a minimum filter of size
    ``shift_px`` ("shiftable windows": a pixel may use a patch centred up to
    ``shift_px // 2`` away; without it a background pixel next to a textured
    foreground object takes the object's depth, its patch being dominated by the
    object's texture: "foreground fattening").

    With ``best_frames < 1`` the frame average is taken, per pixel and hypothesis,
    over only the ``ceil(best_frames F)`` frames (of ``F``) whose patch costs are
    lowest ("temporal selection"): a background pixel beside a foreground edge is
    hidden by the foreground in the frames whose baseline moves the edge over it,
    and for a straight edge and baselines spread around the reference that is at
    most half of them; those frames' costs penalise the true depth and not the
    foreground's, which pushed the winner to the foreground. Frames whose patch
    leaves the image do not take part.

    A pixel takes the winning hypothesis (refined by a parabola through its
    neighbours) only where

    * ``Z_l`` varies in its window by more than ``min_range_rel`` of the window's
      nearest depth (``z_max - z_min > min_range_rel z_min``) and by more than
      ``min_range_m`` metres: a depth edge is near. Elsewhere ``Z_l`` is within
      the continuous refinement's reach and a discrete winner on weak texture is
      more likely noise than signal. The relative test does not depend on the
      scene's scale, which the images cannot see (a metric range alone let a
      relief at three times the distance, with three times the baselines and
      identical images, run the sweep on 45 % of its pixels: GT MAE 43.8 mm
      instead of 3.3 mm, ``docs/explicit-solver.md``), and
    * the winner's cost is lower than that of ``Z_l`` itself by more than
      ``accept * s^2`` (texture-dependent: on flat texture all hypotheses cost the
      same and ``Z_l`` is kept).

    Parameters
    ----------
    problem : LevelProblem
        Level of the search (``s2`` must be set).
    z_lidar : (H, W) array
        The LiDAR depth ``Z_l`` (metres).
    frames : list of FrameGeometry
        Search frames.
    progress : callable, optional
        Called once per frame.
    best_frames : float
        In ``(0, 1]``: the fraction of the frames averaged per pixel (1: all).
    stats : dict, optional
        If given, receives what ``depth_std`` needs of the sweep: ``costs`` (n, H,
        W) float32, the hypotheses' range ``lo``, ``hi`` (H, W), ``z_lidar``,
        ``temperature`` (``accept * s^2``, for
        :func:`~.uncertainty.hypothesis_moments`) and ``active`` (the pixels whose
        window spans a depth edge).

    Returns
    -------
    z : (H, W) float64 array
        ``Z_l`` with the accepted hypotheses.
    accepted : (H, W) bool array
    """
    z_lidar = np.asarray(z_lidar, np.float64)
    r = max(1, int(round(radius_px)))
    zmin = ndimage.minimum_filter(z_lidar, size=2 * r + 1, mode="nearest")
    zmax = ndimage.maximum_filter(z_lidar, size=2 * r + 1, mode="nearest")
    if lo is None or hi is None:
        lo = zmin * 0.98 - margin_m
        hi = zmax * 1.02 + margin_m
        lo = np.maximum(lo, 1e-3)
    lo = np.broadcast_to(np.asarray(lo, np.float64), z_lidar.shape)
    hi = np.broadcast_to(np.asarray(hi, np.float64), z_lidar.shape)
    n = candidates
    hyp = [(lo + (hi - lo) * (k / (n - 1))).astype(np.float32) for k in range(n)]
    hyp.append(z_lidar.astype(np.float32))  # the LiDAR depth itself, last
    if not 0.0 < best_frames <= 1.0:
        raise ValueError(f"best_frames: must be in (0, 1], got {best_frames}")
    s2 = problem.scale2
    if best_frames < 1.0 and len(frames) > 1:
        costs = _selected_frame_costs(problem, frames, hyp, best_frames, progress)
    else:
        costs = _mean_frame_costs(problem, frames, hyp, progress)
    for k, zk in enumerate(hyp):
        costs[k] += np.float32(alpha) * (zk - z_lidar.astype(np.float32)) ** 2
        if shift_px > 1:
            costs[k] = ndimage.minimum_filter(costs[k], size=shift_px, mode="nearest")
    base_cost = costs[n]
    cs = costs[:n]
    k = np.argmin(cs, axis=0)
    best = np.take_along_axis(cs, k[None], 0)[0]
    kk = np.clip(k, 1, n - 2)
    c_m = np.take_along_axis(cs, (kk - 1)[None], 0)[0].astype(np.float64)
    c_0 = np.take_along_axis(cs, kk[None], 0)[0].astype(np.float64)
    c_p = np.take_along_axis(cs, (kk + 1)[None], 0)[0].astype(np.float64)
    den = c_m - 2 * c_0 + c_p
    off = np.where(den > 1e-30, 0.5 * (c_m - c_p) / np.where(den > 1e-30, den, 1), 0.0)
    interior = (k >= 1) & (k <= n - 2)
    off = np.where(interior, np.clip(off, -0.5, 0.5), 0.0)
    step = (hi - lo) / (n - 1)
    z_best = lo + (np.where(interior, kk, k) + off) * step
    edge = ((zmax - zmin) > min_range_m) & ((zmax - zmin) > min_range_rel * zmin)
    accepted = ((base_cost - best) > accept * s2) & edge
    z = np.where(accepted, z_best, z_lidar)
    if stats is not None:
        t_stats = time.perf_counter()
        # cost differences below the acceptance margin are what the sweep itself
        # treats as indistinguishable: that margin is the posterior's temperature.
        # The moments are taken at the end of the run, when the LiDAR's own error
        # (measured against the final depth) is known.
        stats.update(costs=cs, lo=lo, hi=hi, z_lidar=z_lidar,
                     temperature=max(accept * s2, 1e-12), active=edge,
                     seconds=time.perf_counter() - t_stats)
    return z, accepted
