"""Per-pixel posterior standard deviation of the explicit solver's depth.

``depth_std`` (metres, on the finest level) is the square root of the sum of three
variances (docs/explicit-solver.md, "Uncertainty"):

* **photometric + coupling**: the Laplace approximation of the finest level's
  objective, ``var(z) = c^2 tau diag(A^-1)``, where ``A`` is the Gauss-Newton
  system of the ``dz`` step (diagonal data and LiDAR curvature plus the weighted
  smoothness Laplacian) and ``tau = a sigma_e^2 / Q`` the temperature that turns
  the objective into a negative log-likelihood (``sigma_e^2``: the residual
  variance measured on the data, ``Q`` frames, ``a`` the pixel area). The
  diagonal of ``A^-1`` is estimated by :func:`diag_inverse_rbmc`: Gaussian
  samples drawn by solving ``A x = R^T n`` with the same conjugate-gradient
  solver (``A = R^T R``), Rao-Blackwellised per pixel;
* **global scale**: the depth scale pinned by the LiDAR is uncertain, a
  depth-proportional term ``(sigma_log_s c0 z)^2`` (:func:`scale_log_sigma`);
* **discrete search ties**: where the plane sweep's cost curve has two nearly
  equal hypotheses, the second moment of its discrete posterior about the final
  depth (:func:`hypothesis_moments`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


# ------------------------------------------------------------------ the system
def difference_operator(wx: np.ndarray, wy: np.ndarray):
    """Weighted first differences ``sqrt(w) B`` with ``B^T W B = L`` (:func:`~.solver.laplacian`).

    Parameters
    ----------
    wx : (H, W-1) array
    wy : (H-1, W) array

    Returns
    -------
    Bw : (E, H*W) scipy.sparse.csr_matrix
        One row per neighbour pair, ``sqrt(w_xy) (x_y - x_x)``.
    """
    H, W = wy.shape[0] + 1, wx.shape[1] + 1
    idx = np.arange(H * W).reshape(H, W)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1].ravel()])
    j = np.concatenate([idx[:, 1:].ravel(), idx[1:].ravel()])
    s = np.sqrt(np.concatenate([wx.ravel(), wy.ravel()]))
    e = np.arange(i.size)
    rows = np.concatenate([e, e])
    cols = np.concatenate([i, j])
    vals = np.concatenate([-s, s])
    return sp.csr_matrix((vals, (rows, cols)), shape=(i.size, H * W))


def pcg_jacobi_block(A, B: np.ndarray, tol: float, maxiter: int):
    """Conjugate gradients with a Jacobi preconditioner, many right-hand sides at once.

    The columns are independent CG runs sharing each sparse product ``A @ P``
    (one pass over ``A`` for all columns). Stops when every column has
    ``|r| <= tol |b|``.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
    B : (n, S) array

    Returns
    -------
    X : (n, S) float64 array
    iterations : int
    """
    inv_d = (1.0 / np.maximum(A.diagonal(), 1e-30))[:, None]
    X = np.zeros_like(B, dtype=np.float64)
    R = np.array(B, dtype=np.float64, copy=True)
    bnorm = np.sqrt(np.add.reduce(R * R, axis=0))
    Z = inv_d * R
    P = Z.copy()
    rz = np.add.reduce(R * Z, axis=0)
    for k in range(maxiter):
        rnorm = np.sqrt(np.add.reduce(R * R, axis=0))
        if np.all(rnorm <= tol * bnorm):
            return X, k
        AP = A @ P
        pap = np.add.reduce(P * AP, axis=0)
        alpha = np.where(pap > 0, rz / np.where(pap > 0, pap, 1.0), 0.0)
        X += alpha * P
        R -= alpha * AP
        Z = inv_d * R
        rz_new = np.add.reduce(R * Z, axis=0)
        beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
        P *= beta
        P += Z
        rz = rz_new
    return X, maxiter


def diag_inverse_rbmc(diag: np.ndarray, lam: float, wx: np.ndarray, wy: np.ndarray,
                      samples: int, tol: float, maxiter: int, seed: int = 0,
                      split: bool = False):
    """Diagonal of ``A^-1``, ``A = diag(d) + lam L``, by Rao-Blackwellised sampling.

    ``A = R^T R`` with ``R = [diag(sqrt(d)); sqrt(lam W) B]``, so ``x = A^-1 R^T n``
    with ``n ~ N(0, I)`` is a sample of ``N(0, A^-1)``, drawn with the solver's own
    CG (no factorisation: the finest level has up to 2.8 M unknowns). Instead of
    the sample variance (relative error ``sqrt(2 / S)``), each pixel uses the law
    of total variance on its Gaussian conditional, ``x_i | x_-i ~ N(m_i, 1/A_ii)``::

        [A^-1]_ii = 1 / A_ii + E[m_i^2],   m_i = x_i - (A x)_i / A_ii = x_i - (R^T n)_i / A_ii

    (the "simple RBMC" estimator of Siden et al. 2018): the local part is exact and
    only the coupling part is sampled, so weakly coupled pixels are exact and the
    error elsewhere is that of the smaller, sampled share.

    Parameters
    ----------
    diag : (H, W) array
        The diagonal part ``d`` (> 0).
    lam : float
        Smoothness weight.
    wx, wy : arrays
        Edge weights (:func:`~.solver.edge_weights`).
    samples : int
        Number of samples ``S``.
    tol, maxiter : float, int
        CG stopping rule.
    split : bool
        Return the local and the coupling part separately.

    Returns
    -------
    var : (H, W) float64 array
        Estimate of ``diag(A^-1)`` (``split``: ``(1 / A_ii, E[m^2])``).
    """
    from hndr_classic.explicit.solver import laplacian

    shape = diag.shape
    d = np.asarray(diag, np.float64).ravel()
    Bw = difference_operator(wx, wy)
    A = (lam * laplacian(wx, wy) + sp.diags(d)).tocsr()
    Aii = A.diagonal()
    rng = np.random.default_rng(seed)
    n0 = rng.standard_normal((d.size, samples))
    n1 = rng.standard_normal((Bw.shape[0], samples))
    rhs = np.sqrt(d)[:, None] * n0 + np.sqrt(lam) * (Bw.T @ n1)
    X, _ = pcg_jacobi_block(A, rhs, tol, maxiter)
    m = X - rhs / Aii[:, None]
    local = (1.0 / Aii).reshape(shape)
    coupled = np.mean(m * m, axis=1).reshape(shape)
    return (local, coupled) if split else local + coupled


def local_inverse_diag(diag: np.ndarray, lam: float, wx: np.ndarray, wy: np.ndarray):
    """``1 / A_ii`` of ``A = diag(d) + lam L`` (the local part of :func:`diag_inverse_rbmc`)."""
    deg = np.zeros(diag.shape)
    deg[:, 1:] += wx
    deg[:, :-1] += wx
    deg[1:] += wy
    deg[:-1] += wy
    return 1.0 / (np.asarray(diag, np.float64) + lam * deg)


# ------------------------------------------------------------------ the scale
def scale_log_sigma(z: np.ndarray, z_lidar: np.ndarray, share: np.ndarray, n_cells: float,
                    path_weight: float, path_sigma: float, lidar_calib_sigma: float,
                    min_weight: float = 0.5) -> float:
    """Standard deviation of the log depth scale pinned by the LiDAR.

    The gauge (:func:`~.poses.lidar_scale`) takes the median of per-pixel votes
    ``1 + (z / Z_lidar - 1) / c0``. The standard error of a median is
    ``1.2533 * 1.4826 * MAD / sqrt(n)``; votes within one LiDAR depth pixel share
    its error, so ``n`` is the number of depth-grid cells that vote (the image
    pixels voting times ``n_cells`` / image pixels). The stored path keeps weight
    ``path_weight`` in the final depth level
    (:func:`~.poses.gauge_path_share`), with its prior ``path_sigma``;
    ``lidar_calib_sigma`` is the LiDAR's own level error, which no data here can
    show. The LiDAR's share ``1 - path_weight`` of the level carries both LiDAR
    terms, so with the gauge's own sigmas the result is the level's posterior
    standard deviation, ``(sigma_L^-2 + sigma_P^-2)^-1/2`` for the scale-only gauge
    when the vote's standard error is negligible.

    Returns
    -------
    sigma : float
        Of ``log s``.
    """
    ok = np.isfinite(z) & np.isfinite(z_lidar) & (z_lidar > 0) & (share >= min_weight)
    if ok.sum() < 16:
        se = path_sigma
    else:
        votes = 1.0 + (z[ok] / z_lidar[ok] - 1.0) / share[ok]
        mad = float(np.median(np.abs(votes - np.median(votes))))
        n = max(ok.mean() * n_cells, 1.0)
        se = 1.2533 * 1.4826 * mad / np.sqrt(n)
    return float(np.sqrt((1.0 - path_weight) ** 2 * (se ** 2 + lidar_calib_sigma ** 2)
                         + (path_weight * path_sigma) ** 2))


# ------------------------------------------------------------------ search ties
def hypothesis_moments(costs: np.ndarray, hyp, temperature: float,
                       prior: tuple[np.ndarray, np.ndarray] | None = None):
    """First and second moments of the sweep's discrete depth posterior per pixel.

    ``p_k ∝ exp(-(C_k - min_k C_k) / T)`` over the hypotheses, times the LiDAR's
    likelihood ``exp(-(z_k - Z_L)^2 / (2 v_L))`` when ``prior = (Z_L, v_L)`` is
    given; where two distant hypotheses nearly tie the second moment about either
    is of the order of the gap squared, which is what ``depth_std`` must cover at
    a depth edge.

    Parameters
    ----------
    costs : (n, H, W) array
        Costs of the hypotheses (the sweep's, after its shiftable-window filter).
    hyp : sequence of n (H, W) arrays
        The hypotheses' depths (metres).
    temperature : float
        ``T`` in cost units (> 0).
    prior : ((H, W) array, (H, W) array), optional
        The phone depth and its local error variance (m^2, > 0).

    Returns
    -------
    m1, m2 : (H, W) float64 arrays
        ``E[z]`` and ``E[z^2]``.
    """
    logw = [-(costs[k].astype(np.float64)) / temperature for k in range(len(hyp))]
    if prior is not None:
        z_l, v_l = (np.asarray(a, np.float64) for a in prior)
        for k, zk in enumerate(hyp):
            logw[k] = logw[k] - (np.asarray(zk, np.float64) - z_l) ** 2 / (2.0 * v_l)
    lmax = np.max(logw, axis=0)
    wsum = np.zeros(lmax.shape)
    m1 = np.zeros(lmax.shape)
    m2 = np.zeros(lmax.shape)
    for k, zk in enumerate(hyp):
        w = np.exp(logw[k] - lmax)
        zk = np.asarray(zk, np.float64)
        wsum += w
        m1 += w * zk
        m2 += w * zk * zk
    return m1 / wsum, m2 / wsum


def lidar_local_variance(z_lidar: np.ndarray, sigma_px: float) -> np.ndarray:
    """How far the phone depth may be off at each pixel because of its blur.

    The phone depth is the true depth averaged over a footprint of standard
    deviation ``sigma_px`` (its measured edge blur), so where the depth varies
    within that footprint (at a depth edge) it can be off by about that variation:
    the Gaussian-weighted variance of the phone depth itself over its footprint,
    ``G * Z^2 - (G * Z)^2``. At the edge of a step of height ``h`` it is ``h^2 / 4``,
    the square of the blurred step's error there; it falls off over a few
    footprints; on a smooth surface it is ``slope^2 sigma^2`` (a tilted plane, which
    blurring leaves unchanged, counts: a conservative side kept on purpose, since
    the variance about the local plane is 36 % of the step's squared error at the
    edge and made the error bars there too narrow).

    Parameters
    ----------
    z_lidar : (H, W) array
        Phone depth on this level's grid (metres).
    sigma_px : float
        Footprint on this grid (pixels, > 0).

    Returns
    -------
    var : (H, W) float64 array
        m^2.
    """
    import cv2

    z = np.asarray(z_lidar, np.float64)
    mean = cv2.GaussianBlur(z, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    mean2 = cv2.GaussianBlur(z * z, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    return np.maximum(mean2 - mean * mean, 0.0)


# ------------------------------------------------------------------ result
@dataclass
class DepthUncertainty:
    """The parts of ``depth_std`` (variances in m^2 per pixel unless noted).

    Attributes
    ----------
    var_photo, var_scale, var_tie : (H, W) float64 arrays
    noise_var : float
        Measured photometric residual variance ``sigma_e^2`` (patch MSE, grey^2).
    tau : float
        Temperature ``a sigma_e^2 / Q``.
    log_scale_sigma : float
    """

    var_photo: np.ndarray
    var_scale: np.ndarray
    var_tie: np.ndarray
    noise_var: float
    tau: float
    log_scale_sigma: float

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var_photo + self.var_scale + self.var_tie)


def measured_noise_var(H: np.ndarray, raw_energy: np.ndarray, photo_mask: np.ndarray) -> float:
    """``sigma_e^2``: the median frame-averaged patch MSE where the data count
    (``photo_mask``, positive curvature ``H``, finite energy); all (h, w) arrays."""
    ok = photo_mask & (H > 0) & np.isfinite(raw_energy)
    return max(float(np.median(raw_energy[ok])) if ok.any() else 1e-6, 1e-12)


def effective_frames(n_frames: int, rho: float) -> float:
    """Kish's ``Q_eff = Q / (1 + (Q - 1) rho)`` for ``Q`` frames of mean score
    correlation ``rho`` (:func:`frame_residual_correlation`)."""
    q = max(n_frames, 1)
    return q / (1.0 + (q - 1) * rho)


def kish_correlation(score_sum: np.ndarray, score_sq_sum: np.ndarray, k: int) -> float:
    """Mean pairwise correlation of ``k`` frames' scores from their per-pixel sum and
    sum of squares: ``f = mean (sum_q b_q)^2 / mean sum_q b_q^2 = 1 + (k - 1) rho``.

    Parameters
    ----------
    score_sum, score_sq_sum : (P,) arrays
        ``sum_q b_q`` and ``sum_q b_q^2`` at the ``P`` pixels every frame sees.
    k : int
        Frames summed.

    Returns
    -------
    rho : float
        ``(f - 1) / (k - 1)`` clipped to [0, 1]; 0 with fewer than two frames, no
        pixel or no signal.
    """
    sq = np.asarray(score_sq_sum, np.float64)
    if k < 2 or sq.size == 0:
        return 0.0
    den = float(np.mean(sq))
    if not den > 0:
        return 0.0
    f = float(np.mean(np.asarray(score_sum, np.float64) ** 2)) / den
    return float(np.clip((f - 1.0) / (k - 1), 0.0, 1.0))


def likelihood_alpha(noise_var: float, n_frames: int, rho: float, lidar_var: float,
                     pixels_per_cell: float, area: float = 1.0) -> float:
    """The LiDAR weight that makes the objective's LiDAR term its likelihood.

    ``alpha`` of the objective is a regularisation weight, not a noise model:
    against patch MSEs of ~1e-4 it implies a LiDAR error of ~10 cm. With a measured
    LiDAR variance ``s_L^2`` (m^2) the LiDAR term read as a likelihood is
    ``tau^-1 a alpha' = 1 / (s_L^2 n)`` per pixel (the ``n = pixels_per_cell`` pixels
    of the phone depth's blur footprint share one LiDAR error), so
    ``alpha' = tau / (a s_L^2 n)`` with ``tau = a sigma_e^2 / Q_eff``; ``area`` (``a``)
    cancels.
    """
    tau = area * noise_var / effective_frames(n_frames, rho)
    return tau / (area * max(lidar_var, 1e-12) * max(pixels_per_cell, 1.0))


@dataclass
class LevelSystem:
    """What the Laplace approximation needs of one solved level.

    Attributes
    ----------
    H, c, raw_energy : (h, w) arrays
        Photometric curvature (1/m^2), confidence, frame-averaged patch MSE.
    photo_mask : (h, w) bool array
    alpha, area, lam : float
    wx, wy : arrays
        Edge weights.
    n_frames : int
        Query frames of the level's passes.
    rho : float
        Mean residual correlation between frames
        (:func:`frame_residual_correlation`).
    lidar_var : float or None
        Measured variance of the LiDAR depth per depth-grid cell (m^2,
        :func:`lidar_noise_var`); ``None`` keeps the objective's ``alpha``.
    pixels_per_cell : float
        Level pixels that share one LiDAR error (the phone depth's blur footprint).
    """

    H: np.ndarray
    c: np.ndarray
    raw_energy: np.ndarray
    photo_mask: np.ndarray
    alpha: float
    area: float
    lam: float
    wx: np.ndarray
    wy: np.ndarray
    n_frames: int
    rho: float = 0.0
    lidar_var: float | None = None
    pixels_per_cell: float = 1.0

    def noise_var(self) -> float:
        """``sigma_e^2`` (:func:`measured_noise_var`)."""
        return measured_noise_var(self.H, self.raw_energy, self.photo_mask)

    def tau(self) -> float:
        """``a sigma_e^2 / Q_eff`` (:func:`effective_frames`)."""
        return self.area * self.noise_var() / effective_frames(self.n_frames, self.rho)

    def alpha_post(self) -> float:
        """The LiDAR weight of the posterior: :func:`likelihood_alpha` with the
        measured LiDAR variance, the objective's ``alpha`` without one."""
        if self.lidar_var is None:
            return self.alpha
        return likelihood_alpha(self.noise_var(), self.n_frames, self.rho, self.lidar_var,
                                self.pixels_per_cell, self.area)

    def diag(self) -> np.ndarray:
        """Diagonal of the ``dz`` system (:func:`~.solver.gn_step` without damping)."""
        return self.area * (self.H + self.alpha_post()) * self.c * self.c + self.area * 1e-9


def lidar_share(system: LevelSystem, tol: float, maxiter: int) -> np.ndarray:
    """How much of a common LiDAR error ends up in the depth: ``dz/dZ_lidar`` per pixel.

    The phone depth's error is smooth (its blur, its bias over a surface): not
    independent per depth cell, so the Laplace posterior, which averages it over
    every pixel the smoothness ties together, would shrink it. Its part of the
    error is instead ``s_L sigma_L``: the response of the depth to a LiDAR error
    ``delta`` common to a neighbourhood. The depth is ``z = Z_s + c dz`` with the
    baseline ``Z_s`` the LiDAR itself away from depth edges, so ``delta`` moves
    ``z`` directly and the images pull it back: ``A d_dz = -a H c delta``, hence
    ``s_L = 1 - c A^-1 (a H c)`` (1 where the LiDAR alone sets the depth, 0 where
    the images do).
    """
    from hndr_classic.explicit.solver import laplacian, pcg_jacobi

    c = system.c
    A = (system.lam * laplacian(system.wx, system.wy) + sp.diags(system.diag().ravel())).tocsr()
    rhs = (system.area * system.H * c).ravel()
    x, _ = pcg_jacobi(A, rhs, np.zeros_like(rhs), tol, maxiter)
    return np.clip(1.0 - c * x.reshape(c.shape), 0.0, 1.0)


def photometric_variance(fine: LevelSystem, coarse: LevelSystem | None, samples: int,
                         tol: float, maxiter: int, seed: int = 0) -> np.ndarray:
    """``var(z) = c^2 tau diag(A^-1)`` of the finest level (Laplace approximation).

    ``A = a diag((H + alpha) c^2) + lam L`` is the ``dz`` system of
    :func:`~.solver.gn_step` without damping; the objective ``E`` is read as the
    negative log-likelihood ``E / (2 tau)``: its photometric part is
    ``a / Q sum_(q, x) e^2`` (patch weights sum to one), the likelihood of ``Q_eff``
    independent residuals of variance ``sigma_e^2`` is ``sum e^2 / (2 sigma_e^2)``,
    so ``tau = a sigma_e^2 / Q_eff`` and ``cov(dz) = tau A^-1``; ``c`` is held at its
    solution. The local part ``c^2 tau / A_ii`` is computed on ``fine``; the sampled
    coupling part on ``coarse`` (a level of at most ``uncertainty_max_pixels``)
    and bilinearly upsampled, or on ``fine`` when ``coarse`` is ``None``: on a
    level finer than that the samples would cost more than the solve.

    Returns
    -------
    var : (H, W) float64 array (m^2)
    """
    if coarse is None:
        local, coupled = diag_inverse_rbmc(fine.diag(), fine.lam, fine.wx, fine.wy, samples,
                                           tol, maxiter, seed, split=True)
        return fine.c ** 2 * fine.tau() * (local + coupled)
    import cv2

    local = local_inverse_diag(fine.diag(), fine.lam, fine.wx, fine.wy)
    _, coupled = diag_inverse_rbmc(coarse.diag(), coarse.lam, coarse.wx, coarse.wy, samples,
                                   tol, maxiter, seed, split=True)
    coupled_z = coarse.c ** 2 * coarse.tau() * coupled
    h, w = fine.c.shape
    up = cv2.resize(coupled_z.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return fine.c ** 2 * fine.tau() * local + up.astype(np.float64)


def tie_variance(m1: np.ndarray, m2: np.ndarray, active: np.ndarray, z: np.ndarray,
                 scale: float = 1.0) -> np.ndarray:
    """Second moment of the sweep's discrete posterior about the final depth ``z``.

    ``E[(s z_k - z)^2] = s^2 m2 - 2 s z m1 + z^2`` where the sweep ran (``active``),
    0 elsewhere; ``s`` is the scale the gauge applied after the sweep.
    """
    v = scale * scale * m2 - 2.0 * scale * z * m1 + z * z
    return np.where(active, np.maximum(v, 0.0), 0.0)


def mode_shape_variance(z: np.ndarray, share: np.ndarray, z_ref: float,
                        sigma_v: float) -> np.ndarray:
    """Depth variance left by the inverse-depth / rotation mode of the poses.

    The images barely see the pair "rotate frame ``i`` by ``gamma m_i``, add
    ``gamma`` to every inverse depth" (:func:`~.poses.inverse_depth_mode`), and the
    LiDAR sees only the depth level it shares with the path scale: the gauge
    (:func:`~.poses.split_gauge`) pins ``u + v`` (``u`` the log path scale, ``v =
    gamma z_ref``) and leaves ``v`` given the level to the priors, with standard
    deviation ``sigma_v = (path_sigma^-2 + a_sigma^-2)^-1/2``. A pixel's
    photometric share then moves by ``dz = share z (u + v z / z_ref) =
    share z v (z / z_ref - 1)``: nothing at the reference depth, a tilt of the
    depth against inverse depth elsewhere (a tabletop 0.2-0.66 m deep).

    Parameters
    ----------
    z, share : (H, W) arrays
        Depth (m) and the photometric share ``c0``.
    z_ref : float
        The gauge's reference depth (m).
    sigma_v : float
        Of ``v`` given the depth level (relative).

    Returns
    -------
    var : (H, W) float64 array (m^2)
    """
    z = np.asarray(z, np.float64)
    return (np.asarray(share, np.float64) * z * (z / z_ref - 1.0) * sigma_v) ** 2


def estimate_depth_uncertainty(*, z: np.ndarray, c0: np.ndarray | None, fine: LevelSystem,
                               coarse: LevelSystem | None, samples: int, tol: float,
                               maxiter: int, z_lidar: np.ndarray, lidar_cells: int,
                               path_weight: float, path_sigma: float,
                               lidar_calib_sigma: float, tie: tuple | None = None,
                               mode: tuple[float, float] | None = None,
                               seed: int = 0) -> DepthUncertainty:
    """All parts of ``depth_std`` on the finest level (see the module docstring).

    Parameters
    ----------
    z, c0 : (H, W) arrays
        Final depth (m) and the confidence prior (the photometric share).
    fine, coarse : LevelSystem
        The finest level, and the level the coupling is sampled on (``None``: the
        finest), :func:`photometric_variance`.
    samples, tol, maxiter
        :func:`diag_inverse_rbmc`.
    z_lidar : (H, W) array
        The phone depth the gauge votes against.
    lidar_cells : int
        Pixels of the phone's depth grid.
    path_weight, path_sigma, lidar_calib_sigma
        :func:`scale_log_sigma`.
    tie : (m1, m2, active, scale) or None
        The sweep's moments (already on this level's grid) and the gauge's scale
        since the sweep.
    mode : (z_ref, sigma_v) or None
        :func:`mode_shape_variance`'s reference depth and width (with pose
        refinement); counted in ``var_scale``, the pose part.
    """
    var_photo = photometric_variance(fine, coarse, samples, tol, maxiter, seed)
    var_lidar = np.zeros_like(z)
    if fine.lidar_var is not None:
        import cv2

        base = coarse if coarse is not None else fine
        sl = lidar_share(base, tol, maxiter)
        if base is not fine:
            sl = cv2.resize(sl.astype(np.float32), (z.shape[1], z.shape[0]),
                            interpolation=cv2.INTER_LINEAR).astype(np.float64)
        var_lidar = sl * sl * fine.lidar_var
    var_photo = var_photo + var_lidar
    share = np.ones_like(z) if c0 is None else np.asarray(c0, np.float64)
    sig = scale_log_sigma(z, z_lidar, share, lidar_cells, path_weight, path_sigma,
                          lidar_calib_sigma)
    var_scale = (sig * share * z) ** 2
    if mode is not None:
        var_scale = var_scale + mode_shape_variance(z, share, mode[0], mode[1])
    var_tie = (np.zeros_like(z) if tie is None
               else tie_variance(tie[0], tie[1], tie[2], z, tie[3]))
    return DepthUncertainty(var_photo, var_scale, var_tie, fine.noise_var(), fine.tau(), sig)


def image_trend_basis(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int],
                      degree: int) -> np.ndarray:
    """Monomials ``x^i y^j`` (``i + j <= degree``) of centred image coordinates.

    Parameters
    ----------
    rows, cols : (N,) int arrays
        Pixel positions on an image of ``shape`` (H, W).
    degree : int
        0, 1 or 2.

    Returns
    -------
    A : (N, (degree + 1)(degree + 2) / 2) float64 array
        Columns ``1, x, y, x^2, x y, y^2`` (as far as ``degree``), with
        ``x = 2 col / (W - 1) - 1`` and ``y = 2 row / (H - 1) - 1`` in [-1, 1].
    """
    if degree not in (0, 1, 2):
        raise ValueError(f"degree must be 0, 1 or 2, got {degree!r}")
    H, W = shape
    x = 2.0 * np.asarray(cols, np.float64) / max(W - 1, 1) - 1.0
    y = 2.0 * np.asarray(rows, np.float64) / max(H - 1, 1) - 1.0
    cols_ = [np.ones_like(x)]
    if degree >= 1:
        cols_ += [x, y]
    if degree >= 2:
        cols_ += [x * x, x * y, y * y]
    return np.stack(cols_, -1)


def robust_trend_residual(values: np.ndarray, A: np.ndarray, iterations: int = 8,
                          huber_k: float = 1.345) -> np.ndarray:
    """``values`` minus their robust least-squares fit on the columns of ``A``.

    Iteratively reweighted least squares with Huber weights at ``huber_k`` robust
    sigmas (``1.4826 MAD`` of the current residual), so a minority of outliers
    (depth edges, a textureless patch) does not bend the trend.

    Parameters
    ----------
    values : (N,) array
    A : (N, P) array
        The trend's basis (:func:`image_trend_basis`).

    Returns
    -------
    residual : (N,) float64 array
    """
    r = np.asarray(values, np.float64)
    A = np.asarray(A, np.float64)
    if A.ndim != 2 or A.shape[0] != r.shape[0]:
        raise ValueError(f"A must be (N, P) with N = {r.shape[0]}, got {A.shape}")
    w = np.ones_like(r)
    e = r - np.median(r)
    for _ in range(iterations):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(A * sw[:, None], r * sw, rcond=None)[0]
        e = r - A @ coef
        k = huber_k * 1.4826 * float(np.median(np.abs(e))) + 1e-300
        w = np.minimum(1.0, k / np.maximum(np.abs(e), 1e-300))
    return e


def lidar_noise_var(z: np.ndarray, z_lidar: np.ndarray, share: np.ndarray,
                    exclude: np.ndarray | None = None, min_share: float = 0.5,
                    trend_degree: int = 2) -> float | None:
    """Robust variance of ``z - Z_lidar`` where the depth is mostly photometric,
    about its low-order trend over the image.

    There (``c0 >= min_share``, away from the sweep's depth-edge windows
    ``exclude``) the refined depth is set by the images, so its difference to the
    phone depth measures the phone depth's own error, blur of fine relief
    included. What the LiDAR term models is an error of each depth cell of its
    own; a smooth field shared by the whole image is not that: the photometric
    depth's error from a pose error is one (a rotation's flow is quadratic in the
    image coordinates, and so is the inverse-depth change that absorbs it), and so
    is a low-order error of the phone depth. Taken into the spread, such a field
    made ``sigma_L`` 4.0 mm on a short-path relief whose phone depth is off by
    1.95 mm (docs/explicit-solver.md, "Final solve"). So the difference is taken
    about its robust fit on :func:`image_trend_basis` of ``trend_degree`` (0: its
    median, the previous behaviour). ``(1.4826 MAD)^2``; ``None`` with fewer than
    100 such pixels.
    """
    ok = np.isfinite(z) & np.isfinite(z_lidar) & (share >= min_share)
    if trend_degree > 0 and ok.ndim != 2:
        raise ValueError(f"a trend of degree {trend_degree} needs (H, W) maps, got shape "
                         f"{ok.shape}")
    if exclude is not None:
        ok &= ~exclude
    if ok.sum() < 100:
        return None
    r = (z - z_lidar)[ok]
    if trend_degree > 0:
        rows, cols = np.nonzero(ok)
        r = robust_trend_residual(r, image_trend_basis(rows, cols, ok.shape, trend_degree))
    return float((1.4826 * np.median(np.abs(r - np.median(r)))) ** 2)


def frame_residual_correlation(problem, z: np.ndarray, frames, max_frames: int = 6) -> float:
    """Mean correlation between query frames of what they say about the depth.

    Every residual ``I_q(x_q) - I_r(x)`` shares the reference image (its noise, its
    rendering or sensor errors), and misregistration errors are alike in frames
    with similar baselines, so the ``Q`` frames are not ``Q`` independent
    measurements. What matters for the depth is the Gauss-Newton score of each
    frame, the patch-filtered ``b_q = G * (j_q e_q)`` (``j_q = de_q/dz``): with ``k``
    frames, ``f = mean_x (sum_q b_q)^2 / mean_x sum_q b_q^2 = 1 + (k - 1) rho``
    (1 if independent, ``k`` if identical). The effective number of frames is then
    Kish's ``Q / (1 + (Q - 1) rho)``. Measured on up to ``max_frames`` evenly
    spread frames where all of them see the patch.

    Returns
    -------
    rho : float in [0, 1]
    """
    pick = frames[:: max(1, len(frames) // max_frames)][:max_frames]
    k = len(pick)
    if k < 2:
        return 0.0
    zf = np.asarray(z, np.float32)
    total = np.zeros(problem.shape)
    sq = np.zeros(problem.shape)
    valid = np.asarray(problem.mask, bool).copy()
    for fg in pick:
        e, j, mf, _ = problem.frame_residuals(fg, zf)
        b = problem._G(j * e).astype(np.float64)
        total += b
        sq += b * b
        valid &= problem._G(mf) > 0.999
    if valid.sum() < 16:
        return 0.0
    return kish_correlation(total[valid], sq[valid], k)
