"""The explicit solver's per-level problem: images, geometry and the data term.

A :class:`LevelProblem` holds everything of one pyramid level that the objective
needs (docs/explicit-solver.md): the reference grey image, the LiDAR depth, the
per-frame geometry, and a callable that hands out query images one at a time.

The data pass (:meth:`LevelProblem.data_terms`) streams the query frames. For each
frame ``q`` it warps ``I_q`` onto the reference grid at the current depth, forms the
per-pixel residual ``e = I_q(x_q(z)) - I_r`` and its depth derivative
``j = grad I_q(x_q) . dx_q/dz``, and aggregates the Gaussian patch sums as filtered
per-pixel products::

    C = G * e^2      (patch energy P_q at the current depth)
    B = G * (j e)    (half its depth gradient)
    A = G * j^2      (its Gauss-Newton curvature)

instead of sampling ``K*K`` points per pixel per frame. This is exact for a patch
whose pixels share the centre's depth when depth is locally constant over the patch
(the fronto-parallel patch of the paper), and a first-order approximation otherwise;
:func:`exact_patch_energy` evaluates the exact patch energy for tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Callable

import cv2
import numpy as np

from hndr_classic.geometry.sampling import bilinear_interpolate as bilinear_exact
from hndr_classic.geometry.sampling import bilinear_interpolate_grad as bilinear_exact_grad

from hndr_classic.geometry.sampling import gaussian_filter_image, gaussian_patch_weights


# --------------------------------------------------------------------- geometry
@dataclass
class FrameGeometry:
    """Homogeneous reprojection of reference pixels into one query frame.

    For a reference pixel ``x~ = (u, v, 1)`` at depth ``z``, the query pixel is
    ``h = z * M x~ + k`` (``M = K_q R K_r^-1``, ``k = K_q t``), ``u_q = h0 / h2``,
    ``v_q = h1 / h2``; the derivative is
    ``du_q/dz = (a0 k2 - a2 k0) / h2^2`` with ``a = M x~`` (same for v).

    Attributes
    ----------
    index : int
        Frame index in the bundle.
    M : (3, 3) float64 array
    k : (3,) float64 array
    """

    index: int
    M: np.ndarray
    k: np.ndarray

    @classmethod
    def from_pose(cls, index: int, K_ref, T_qry_from_ref, K_qry) -> FrameGeometry:
        K_ref = np.asarray(K_ref, np.float64)
        K_qry = np.asarray(K_qry, np.float64)
        T = np.asarray(T_qry_from_ref, np.float64)
        M = K_qry @ T[:3, :3] @ np.linalg.inv(K_ref)
        k = K_qry @ T[:3, 3]
        return cls(index, M, k)

    def rays(self, shape):
        """``a = M x~`` for every pixel: three (H, W) float32 arrays."""
        H, W = shape
        u = np.arange(W, dtype=np.float64)
        v = np.arange(H, dtype=np.float64)
        M = self.M
        out = []
        for r in range(3):
            a = (M[r, 0] * u)[None, :] + (M[r, 1] * v)[:, None] + M[r, 2]
            out.append(a.astype(np.float32))
        return out

    def maps(self, rays):
        """``(a0, a1, a2, k0, k1, k2)`` from :meth:`rays`: per-pixel ``k`` maps where the
        rays carry them (a rolling-shutter geometry), else this frame's constant ``k``."""
        if len(rays) == 6:
            return tuple(rays)
        return tuple(rays) + tuple(np.float32(x) for x in self.k)

    def warp(self, z: np.ndarray, rays=None):
        """Query pixel and its depth derivative for every reference pixel.

        Parameters
        ----------
        z : (H, W) float32 array
            Reference depth, metres.
        rays : optional precomputed :meth:`rays`.

        Returns
        -------
        uq, vq : (H, W) float32 arrays
            Query pixel coordinates (NaN-free; invalid where ``h2 <= 0``).
        duq, dvq : (H, W) float32 arrays
            Pixels per metre.
        front : (H, W) bool array
            ``h2 > 0`` (in front of the query camera).
        """
        a0, a1, a2, k0, k1, k2 = self.maps(rays if rays is not None else self.rays(z.shape))
        h2 = z * a2 + k2
        front = h2 > 1e-6
        inv = 1.0 / np.where(front, h2, np.float32(1.0))
        uq = (z * a0 + k0) * inv
        vq = (z * a1 + k1) * inv
        inv2 = inv * inv
        duq = (a0 * k2 - a2 * k0) * inv2
        dvq = (a1 * k2 - a2 * k1) * inv2
        return uq, vq, duq, dvq, front


# --------------------------------------------------------------------- sampling
def remap_grad(image: np.ndarray, uq: np.ndarray, vq: np.ndarray):
    """:func:`bilinear_exact_grad` with ``cv2.remap`` (fast; exact on float32 in current OpenCV, 1/32 px quantised in older builds).

    ``dI/du`` is the forward difference along rows interpolated only along ``v``
    (sampled at ``floor(u)``), and likewise for ``v``.
    """
    H, W = image.shape
    val = cv2.remap(image, uq, vq, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dx = np.ascontiguousarray(image[:, 1:] - image[:, :-1])
    dy = np.ascontiguousarray(image[1:] - image[:-1])
    uf = np.minimum(np.floor(np.clip(uq, 0, W - 1)), W - 2).astype(np.float32)
    vf = np.minimum(np.floor(np.clip(vq, 0, H - 1)), H - 2).astype(np.float32)
    gu = cv2.remap(dx, uf, vq, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    gv = cv2.remap(dy, uq, vf, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return val, gu, gv


def in_query(uq: np.ndarray, vq: np.ndarray, front: np.ndarray,
             query_shape: tuple[int, int]) -> np.ndarray:
    """Reference pixels whose warp lands inside the query image, (H, W) bool: in
    front of the camera, finite, within ``[0, Wq-1] x [0, Hq-1]``."""
    Hq, Wq = query_shape
    m = front & np.isfinite(uq) & np.isfinite(vq)
    m &= (uq >= 0) & (uq <= Wq - 1) & (vq >= 0) & (vq <= Hq - 1)
    return m


def sample(image: np.ndarray, uq: np.ndarray, vq: np.ndarray, exact: bool) -> np.ndarray:
    """Bilinear sample: exact, or ``cv2.remap`` (fast; see :func:`remap_grad`)."""
    if exact:
        return bilinear_exact(image, uq, vq)
    return cv2.remap(image, uq, vq, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# ------------------------------------------------------------------ robust loss
def robust_rho(P: np.ndarray, s2: float, kind: str) -> np.ndarray:
    """Robust loss of a patch energy ``P >= 0`` (a squared quantity).

    ``cauchy``: ``s^2 log(1 + P / s^2)``; ``huber`` (on the patch RMS ``sqrt(P)``
    with threshold ``s``): ``P`` if ``P <= s^2`` else ``2 s sqrt(P) - s^2``;
    ``none``: ``P``.
    """
    if kind == "cauchy":
        return s2 * np.log1p(P / s2)
    if kind == "huber":
        s = np.sqrt(s2)
        return np.where(P <= s2, P, 2.0 * s * np.sqrt(np.maximum(P, 1e-30)) - s2)
    return P


def robust_weight(P: np.ndarray, s2: float, kind: str) -> np.ndarray:
    """IRLS weight ``rho'(P)`` of :func:`robust_rho`."""
    if kind == "cauchy":
        return 1.0 / (1.0 + P / s2)
    if kind == "huber":
        s = np.sqrt(s2)
        return np.where(P <= s2, 1.0, s / np.sqrt(np.maximum(P, 1e-30)))
    return np.ones_like(P)


# ----------------------------------------------------------------- the problem
@dataclass
class DataTerms:
    """Per-pixel data term of one pass, averaged over the query frames.

    Attributes
    ----------
    F : (H, W) float64 array
        ``(1/|Q|) sum_q rho(P_q)``: robust photometric energy at the current depth.
    g : (H, W) float64 array
        ``(1/|Q|) sum_q w_q B_q``: half the gradient w.r.t. depth (1/m).
    H : (H, W) float64 array
        ``(1/|Q|) sum_q w_q A_q``: half the Gauss-Newton curvature (1/m^2).
    dmax : (H, W) float32 array
        Largest ``|dx_q/dz|`` over frames (pixels per metre), for the trust region.
    raw_energy : (H, W) float64 array
        ``(1/|Q|) sum_q P_q`` (non-robust patch MSE, for reporting).
    """

    F: np.ndarray
    g: np.ndarray
    H: np.ndarray
    dmax: np.ndarray
    raw_energy: np.ndarray


@dataclass
class LevelProblem:
    """One pyramid level of the objective.

    Attributes
    ----------
    I_ref : (H, W) float32 array
        Reference grey image, [0, 1].
    z_lidar : (H, W) float32 array
        The LiDAR depth the alpha term pulls toward (``Z_avg`` or 1 m).
    frames : list of FrameGeometry
    get_image : callable
        ``get_image(frame_index) -> (H, W) float32`` query grey image at this level.
    patch_size : int
    patch_sigma : float
    area : float
        Area of one pixel of this level in full-resolution (1440-wide) pixels: data
        terms are weighted by it, so the objective approximates one continuous
        functional at every level.
    photo_mask : (H, W) bool array
        Pixels that carry a photometric term.
    robust : str
    s2 : float or None
        Robust scale (set on the first pass when ``None``).
    robust_scale : float
    """

    I_ref: np.ndarray
    z_lidar: np.ndarray
    frames: list
    get_image: Callable[[int], np.ndarray]
    patch_size: int = 11
    patch_sigma: float | None = None
    area: float = 1.0
    photo_mask: np.ndarray | None = None
    robust: str = "cauchy"
    s2: float | None = None
    robust_scale: float = 4.0
    exact_sampling: bool = True

    def __post_init__(self):
        if self.patch_sigma is None:
            self.patch_sigma = self.patch_size / 5.0
        if self.photo_mask is None:
            self.photo_mask = np.ones(self.I_ref.shape, bool)
        self._rays = {}

    @property
    def shape(self):
        return self.I_ref.shape

    @property
    def mask(self) -> np.ndarray:
        """``photo_mask`` (always set by ``__post_init__``)."""
        assert self.photo_mask is not None
        return self.photo_mask

    @property
    def scale2(self) -> float:
        """The robust scale ``s2``; :meth:`calibrate_scale` must have run."""
        if self.s2 is None:
            raise RuntimeError("LevelProblem.s2 is not calibrated (call calibrate_scale)")
        return self.s2

    def _G(self, x):
        return gaussian_filter_image(x, self.patch_size, self.patch_sigma)

    def rays(self, fg: FrameGeometry):
        # cached only while all frames' rays stay small (3 float32 maps per frame)
        r = self._rays.get(fg.index)
        if r is None:
            r = fg.rays(self.shape)
            if self.I_ref.size * 12 * len(self.frames) < 150e6:
                self._rays[fg.index] = r
        return r

    def patch_weights(self, e: np.ndarray, mf: np.ndarray) -> tuple[np.ndarray, float]:
        """IRLS weights of one frame's residual spread back onto pixels, and the
        frame's robust energy.

        Parameters
        ----------
        e, mf : (H, W) float32 arrays
            Residual and in-bounds mask (:meth:`sampled_residual`).

        Returns
        -------
        W : (H, W) float32 array
            ``G * (rho'(G * e^2) full) * mf``: the patch energy is a Gaussian-filtered
            per-pixel product, so its gradient is the filtered weight times the
            per-pixel one (``full``: the whole patch in bounds and in the mask).
        energy : float
            ``sum rho(G * e^2) full``.
        """
        C = self._G(e * e)
        full = (self._G(mf) > 0.999).astype(np.float32) * self.mask.astype(np.float32)
        w = robust_weight(C, self.scale2, self.robust).astype(np.float32) * full
        energy = float(np.sum(robust_rho(C, self.scale2, self.robust) * full, dtype=np.float64))
        return self._G(w) * mf, energy

    def frame_residuals(self, fg: FrameGeometry, z: np.ndarray, image=None):
        """Per-pixel residual, depth derivative and validity for one frame.

        Returns
        -------
        e : (H, W) float32   ``I_q(x_q(z)) - I_r`` (0 where invalid)
        j : (H, W) float32   ``d e / d z`` (1/m; 0 where invalid)
        m : (H, W) float32   1 where ``x_q`` is inside the query image
        dnorm : (H, W) float32  ``|dx_q/dz|``
        """
        img = self.get_image(fg.index) if image is None else image
        uq, vq, du, dv, front = fg.warp(z, self.rays(fg))
        e, gu, gv, mf = self.sampled_residual(img, uq, vq, front)
        j = (gu * du + gv * dv) * mf
        dnorm = np.sqrt(du * du + dv * dv)
        return e, j, mf, dnorm

    def sampled_residual(self, img: np.ndarray, uq: np.ndarray, vq: np.ndarray,
                         front: np.ndarray):
        """Sample a query image at warped coordinates; residual against ``I_ref``.

        Parameters
        ----------
        img : (Hq, Wq) float32 array
        uq, vq : (H, W) float32 arrays
            Query pixel of every reference pixel.
        front : (H, W) bool array
            In front of the query camera.

        Returns
        -------
        e : (H, W) float32   ``I_q(x_q) - I_r`` (0 where invalid)
        gu, gv : (H, W) float32   ``dI_q/du``, ``dI_q/dv`` of the interpolant at ``x_q``
        mf : (H, W) float32   1 where ``x_q`` is finite and inside the query image
        """
        m = in_query(uq, vq, front, img.shape)
        if self.exact_sampling:
            val, gu, gv = bilinear_exact_grad(img, uq, vq)
        else:
            val, gu, gv = remap_grad(img, uq, vq)
        mf = m.astype(np.float32)
        return (val - self.I_ref) * mf, gu, gv, mf

    def data_terms(self, z: np.ndarray, frames=None, progress=None) -> DataTerms:
        """Stream the query frames once and aggregate the data term at depth ``z``.

        Parameters
        ----------
        z : (H, W) array
            Current depth, metres.
        frames : list of FrameGeometry, optional
            Default all of :attr:`frames`.
        progress : callable, optional
            Called after each frame.
        """
        z = np.asarray(z, np.float32)
        frames = self.frames if frames is None else frames
        if self.s2 is None:
            self.calibrate_scale(z, frames)
        shape = self.shape
        F = np.zeros(shape)
        g = np.zeros(shape)
        Hs = np.zeros(shape)
        raw = np.zeros(shape)
        dmax = np.zeros(shape, np.float32)
        pm = self.mask.astype(np.float32)
        for fg in frames:
            e, j, mf, dn = self.frame_residuals(fg, z)
            A = self._G(j * j)
            B = self._G(j * e)
            C = self._G(e * e)
            full = (self._G(mf) > 0.999).astype(np.float32) * pm
            np.maximum(dmax, dn * full, out=dmax)
            w = robust_weight(C, self.scale2, self.robust) * full
            F += robust_rho(C, self.scale2, self.robust) * full
            g += w * B
            Hs += w * A
            raw += C * full
            if progress is not None:
                progress()
        n = max(len(frames), 1)
        return DataTerms(F / n, g / n, Hs / n, dmax, raw / n)

    def calibrate_scale(self, z: np.ndarray, frames=None, max_frames: int = 8) -> float:
        """Fix the robust scale ``s^2 = robust_scale * median(P)`` for this level.

        The median runs over the patch energies at depth ``z`` of (at most
        ``max_frames``, evenly spread) query frames, on every 4th pixel. It is set
        once per level so that the objective is one fixed function within a level.
        """
        frames = self.frames if frames is None else frames
        pick = frames[:: max(1, len(frames) // max_frames)][:max_frames]
        pm = self.photo_mask
        vals = []
        for fg in pick:
            e, _, mf, _ = self.frame_residuals(fg, np.asarray(z, np.float32))
            C = self._G(e * e)
            full = (self._G(mf) > 0.999) & pm
            vals.append(C[::4, ::4][full[::4, ::4]])
        v = np.concatenate(vals) if vals else np.zeros(0)
        med = float(np.median(v)) if v.size else 1e-4
        self.s2 = max(self.robust_scale * med, 1e-8)
        return self.s2

    def patch_cost(self, z: np.ndarray, frames=None) -> np.ndarray:
        """Robust photometric energy per pixel at depth ``z`` (no derivatives).

        Used by the discrete search. Requires :attr:`s2` to be set.
        """
        z = np.asarray(z, np.float32)
        frames = self.frames if frames is None else frames
        F = np.zeros(self.shape)
        pm = self.mask.astype(np.float32)
        for fg in frames:
            img = self.get_image(fg.index)
            Hq, Wq = img.shape
            uq, vq, _, _, front = fg.warp(z, self.rays(fg))
            m = front & (uq >= 0) & (uq <= Wq - 1) & (vq >= 0) & (vq <= Hq - 1)
            Wimg = sample(img, uq, vq, self.exact_sampling)
            mf = m.astype(np.float32)
            e = (Wimg - self.I_ref) * mf
            C = self._G(e * e)
            full = (self._G(mf) > 0.999).astype(np.float32) * pm
            F += robust_rho(C, self.scale2, self.robust) * full
        return F / max(len(frames), 1)


def exact_patch_energy(problem: LevelProblem, z: np.ndarray, frames=None) -> np.ndarray:
    """The patch energy of the objective evaluated exactly, ``K*K`` samples per pixel.

    ``P_q(x) = sum_k w_k (I_q(pi_q(x + o_k, z_x)) - I_r(x + o_k))^2``: every pixel of
    the patch is reprojected with the exact geometry at the *centre's* depth (a
    fronto-parallel patch). The paper's code instead shifts a square patch in the
    query image (``I_q(pi_q(x, z_x) + o_k)``), which ignores the in-plane rotation
    and scale of the hand-shake warp: about 5e-3 px at the patch edge for a 1 mrad
    roll, as much as the parallax of ~1 mm of depth at 480x360. Reference patches
    use reflected borders as the filters do. Slow: for tests on small images.

    Returns
    -------
    P : (Q, H, W) float64 array
        Per frame; NaN where part of the query patch leaves the image.
    """
    frames = problem.frames if frames is None else frames
    K = problem.patch_size
    r = K // 2
    w = gaussian_patch_weights(K, problem.patch_sigma)
    H, W = problem.shape
    ref_pad = np.pad(problem.I_ref.astype(np.float64), r, mode="symmetric")
    out = np.empty((len(frames), H, W))
    z = np.asarray(z, np.float64)
    for qi, fg in enumerate(frames):
        img = problem.get_image(fg.index).astype(np.float64)
        Hq, Wq = img.shape
        a0, a1, a2 = (x.astype(np.float64) for x in fg.rays((H, W)))
        M = fg.M
        P = np.zeros((H, W))
        ok = np.ones((H, W), bool)
        for dv in range(-r, r + 1):
            for du in range(-r, r + 1):
                h2 = z * (a2 + M[2, 0] * du + M[2, 1] * dv) + fg.k[2]
                uu = (z * (a0 + M[0, 0] * du + M[0, 1] * dv) + fg.k[0]) / h2
                vv = (z * (a1 + M[1, 0] * du + M[1, 1] * dv) + fg.k[1]) / h2
                ok &= (uu >= 0) & (uu <= Wq - 1) & (vv >= 0) & (vv <= Hq - 1)
                s = bilinear_exact(img, uu, vv)
                ref = ref_pad[r + dv: r + dv + H, r + du: r + du + W]
                P += w[dv + r, du + r] * (s - ref) ** 2
        P[~ok] = np.nan
        out[qi] = P
    return out
