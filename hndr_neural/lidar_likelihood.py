"""The MLP's LiDAR weight from the bundle's own noise levels (``train.lidar_weight``).

The paper's ``alpha = 0.01`` is a regularisation weight, not a noise model. Read as
a negative log-likelihood, the loss ``mean(patch MSE) + alpha mean((z - Z_q)^2)``
(the explicit solver's objective has the same form: a frame-averaged patch MSE plus
a LiDAR term) asks for

    alpha'(x) = sigma_e^2 / (Q_eff n (sigma_L^2 + v_b(x)))

* ``sigma_e^2``: the photometric residual variance, the median frame-averaged patch
  MSE at the current depth, in the loss's units;
* ``Q_eff = Q / (1 + (Q - 1) rho)``: the query frames are not independent (they share
  the reference image), Kish's effective count from the correlation ``rho`` of the
  frames' scores ``b_q = d e_q / dz`` (:func:`frame_score_correlation`);
* ``sigma_L^2``: the phone depth's error, ``(1.4826 MAD)^2`` of ``z - Z_avg`` on
  textured pixels away from depth edges, where the photometry sets the depth;
* ``n``: the pixels of the phone depth's blur footprint, ``2 pi sigma_b^2`` depth
  cells, which share one phone-depth error;
* ``v_b(x)``: what the blur itself can leave the phone depth off by, the variance of
  ``Z_avg`` over its footprint (:func:`hndr_classic.explicit.uncertainty.lidar_local_variance`:
  ``h^2 / 4`` on a step of height ``h``, ~0 on a smooth surface), so that a depth edge
  stays with the photometry.

The explicit solver reads its LiDAR term the same way (``lidar_weight_final =
"measured"``, ``docs/explicit-solver.md``); nothing here is a constant of a
synthetic generator. ``alpha`` stays a floor: the measurement may only strengthen
the paper's pull.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from hndr_classic.errors import HndrError
from hndr_classic.explicit.uncertainty import effective_frames, kish_correlation, lidar_noise_var

#: Pixels whose phone-depth window (radius 3 blur sigmas) spans more than this
#: fraction of its nearest depth are near a depth edge and do not measure
#: ``sigma_L`` (the explicit solver's ``search_min_range_rel``).
EDGE_RANGE_REL = 0.05
#: Fewest textured pixels away from edges for a measurement (``lidar_noise_var``'s
#: own minimum for ``sigma_L``).
MIN_PIXELS = 100


@dataclass
class LidarLikelihood:
    """What the measurement found (kept in the checkpoint and the loss log).

    Attributes
    ----------
    sigma_e2 : float
        Photometric residual variance (loss units: RGB in [0, 1], mean over channels).
    sigma_l_m : float
        Phone-depth error (metres).
    rho : float
        Mean correlation of the query frames' scores, in [0, 1].
    q_eff : float
        Effective number of query frames.
    footprint_px : float
        Working-grid pixels sharing one phone-depth error.
    blur_px : float
        The phone depth's edge blur on the working grid (pixels).
    alpha_flat : float
        ``alpha'`` where ``v_b = 0`` (a smooth surface).
    pixels : int
        Pixels that measured ``sigma_L``.
    """

    sigma_e2: float
    sigma_l_m: float
    rho: float
    q_eff: float
    footprint_px: float
    blur_px: float
    alpha_flat: float
    pixels: int

    def as_row(self) -> dict:
        """Loss-log columns."""
        return {"lidar_sigma_mm": 1e3 * self.sigma_l_m, "alpha_measured": self.alpha_flat,
                "frame_rho": self.rho}

    @classmethod
    def from_state(cls, state: dict) -> LidarLikelihood:
        """From a checkpoint's ``asdict`` (every field a finite number)."""
        names = [f for f in cls.__dataclass_fields__]
        if not isinstance(state, dict) or sorted(state) != sorted(names):
            raise HndrError("checkpoint: lidar_likelihood must have the fields " + ", ".join(names))
        vals: dict[str, float] = {}
        for k in names:
            v = state[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise HndrError(f"checkpoint: lidar_likelihood.{k} is not a finite number")
            vals[k] = float(v)
        return cls(vals["sigma_e2"], vals["sigma_l_m"], vals["rho"], vals["q_eff"],
                   vals["footprint_px"], vals["blur_px"], vals["alpha_flat"], int(vals["pixels"]))

    def state(self) -> dict:
        return asdict(self)


def kish_rho(scores: np.ndarray) -> float:
    """Mean correlation of ``k`` frames' scores from ``f = mean (sum_q b)^2 / mean sum_q b^2``.

    Parameters
    ----------
    scores : (k, P) array
        Each frame's score ``b_q`` at ``P`` pixels (all valid).

    Returns
    -------
    rho : float
        ``(f - 1) / (k - 1)`` clipped to [0, 1]: 0 for independent frames, 1 for
        identical ones; 0 with fewer than two frames or no signal.
    """
    b = np.asarray(scores, np.float64)
    if b.ndim != 2:
        raise ValueError(f"scores: expected (k, P), got shape {b.shape}")
    return kish_correlation(b.sum(axis=0), (b * b).sum(axis=0), b.shape[0])


def edge_pixels(z_avg_work: np.ndarray, blur_px: float) -> np.ndarray:
    """Pixels near a depth edge: the phone depth spans more than
    :data:`EDGE_RANGE_REL` of its nearest depth within ``3 blur_px``.

    Parameters
    ----------
    z_avg_work : (H, W) array
        ``Z_avg`` on the working grid, metres.
    blur_px : float
        Its edge blur on that grid.

    Returns
    -------
    near : (H, W) bool array
    """
    from scipy import ndimage

    z = np.asarray(z_avg_work, np.float64)
    size = 2 * max(1, int(round(3 * blur_px))) + 1
    lo = ndimage.minimum_filter(z, size=size, mode="nearest")
    hi = ndimage.maximum_filter(z, size=size, mode="nearest")
    return (hi - lo) > EDGE_RANGE_REL * lo


def phone_depth_sigma(z_model: np.ndarray, z_avg: np.ndarray,
                      pixels: tuple[np.ndarray, np.ndarray, tuple[int, int]] | None = None,
                      trend_degree: int = 0) -> float | None:
    """``(1.4826 MAD)`` of ``z_model - z_avg`` (metres), ``None`` under :data:`MIN_PIXELS`.

    The explicit solver's :func:`~hndr_classic.explicit.uncertainty.lidar_noise_var`,
    every pixel counted as photometric: about the median (``trend_degree = 0``) or
    about the difference's robust low-order trend over the image (1 or 2, which
    needs ``pixels``), so that a smooth field shared by the whole image, the imprint
    of a pose error or a low-order error of the phone depth, is not read as the
    phone depth's error of each cell (``train.lidar_noise_trend_degree``).

    Parameters
    ----------
    z_model, z_avg : (P,) arrays
        The model's and the phone's depth at the same pixels (metres).
    pixels : (rows, cols, shape), optional
        The pixels' integer positions, (P,) each, on an image of ``shape`` (H, W);
        distinct pixels.
    trend_degree : int
        0, 1 or 2.
    """
    z = np.asarray(z_model, np.float64).ravel()
    zl = np.asarray(z_avg, np.float64).ravel()
    if z.shape != zl.shape:
        raise ValueError(f"z_model and z_avg must have the same size, got {z.shape} and {zl.shape}")
    if trend_degree == 0:
        var = lidar_noise_var(z, zl, np.ones_like(z), trend_degree=0)
    else:
        if pixels is None:
            raise ValueError(f"a trend of degree {trend_degree} needs the pixels' positions")
        rows, cols, shape = pixels
        # lidar_noise_var fits the trend over the finite pixels of two maps
        z_map = np.full(shape, np.nan)
        zl_map = np.full(shape, np.nan)
        z_map[rows, cols] = z
        zl_map[rows, cols] = zl
        var = lidar_noise_var(z_map, zl_map, np.ones(shape), trend_degree=trend_degree)
    return None if var is None else float(np.sqrt(var))


def alpha_map(lik: LidarLikelihood, blur_var: np.ndarray, alpha_floor: float,
              floor: str = "alpha") -> np.ndarray:
    """Per-pixel LiDAR weight ``max(f(x), sigma_e^2 / (Q_eff n (sigma_L^2 + v_b)))``.

    Parameters
    ----------
    lik : LidarLikelihood
    blur_var : (H, W) array
        ``v_b`` on the working grid (m^2).
    alpha_floor : float
        The configured ``train.alpha``.
    floor : str
        ``"alpha"``: ``f = alpha`` everywhere. ``"blur_scaled"``: ``f = alpha
        sigma_L^2 / (sigma_L^2 + v_b)``, the paper's weight read as the likelihood of
        a phone depth accurate to ``sigma_L`` and scaled like the measured weight
        where the phone depth's own blur variance adds to its error (``alpha`` on
        smooth surfaces, ~0 at a depth edge, whose phone depth is off by up to half
        the step).

    Returns
    -------
    alpha : (H, W) float64 array
    """
    v = np.maximum(np.asarray(blur_var, np.float64), 0.0)
    kappa = lik.sigma_e2 / (lik.q_eff * max(lik.footprint_px, 1.0))
    total = np.maximum(lik.sigma_l_m ** 2 + v, 1e-12)
    if floor == "blur_scaled":
        f = alpha_floor * (lik.sigma_l_m ** 2 / total)
    elif floor == "alpha":
        f = np.full(v.shape, float(alpha_floor))
    else:
        raise ValueError(f"floor: must be 'alpha' or 'blur_scaled', got {floor!r}")
    return np.maximum(kappa / total, f)


def frame_score_correlation(scores: list[torch.Tensor], valid: list[torch.Tensor]) -> float:
    """:func:`kish_rho` over the pixels valid in every frame (``scores``: per-frame (P,))."""
    if len(scores) < 2:
        return 0.0
    ok = torch.stack(valid).all(dim=0)
    if int(ok.sum()) < MIN_PIXELS:
        return 0.0
    b = torch.stack([s[ok] for s in scores]).double().cpu().numpy()
    return kish_rho(b)


__all__ = ["EDGE_RANGE_REL", "MIN_PIXELS", "LidarLikelihood", "kish_rho", "effective_frames",
           "edge_pixels", "phone_depth_sigma", "alpha_map", "frame_score_correlation"]
