"""Training of the implicit model with the paper's backward-forward projection step,
with atomic checkpoints, exact resume, a per-epoch progress bar and a CSV loss log.

One training step (paper Sec. "Backward-Forward Projection Model"), for a query
frame ``q``:

1. draw ``M`` continuous pixels ``x`` uniformly inside a ``(K-1)/2`` margin of
   ``I_q``; bilinearly sample the phone depth ``z = Z_q(x)`` and the colour ``I_q(x)``;
2. ``X_q = pi^-1(x, z; K_q)``; ``X_r = T_ref_from_qry X_q``; ``x_r = pi(K_r X_r)``;
3. sample the Gaussian-weighted ``K x K`` reference patch at ``x_r`` and ``C`` at ``x_r``;
4. ``dz = f(gamma(u_r / (W-1), v_r / (H-1), z_r), rgb)``, ``z' = max(z_r + relu(C) dz,
   z_min)``; the refined point ``X_f`` is ``z'`` along the reference ray through ``x_r``;
5. ``x_f = pi(K_q T_qry_from_ref X_f)``; sample the query patch at ``x_f``;
6. loss = weighted patch MSE(I_r(x_r), I_q(x_f)) + alpha * MSE(z_q(X_f), z).

Only step 5 depends on the parameters through coordinates, so the reference patch
is sampled without autograd.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hndr_classic.atomic import atomic_open, atomic_path
from hndr_classic.errors import ConfigError, HndrError
from hndr_classic.explicit.poses import lidar_scale, split_gauge
from hndr_classic.progress import progress_bar
from hndr_neural.config import NeuralConfig
from hndr_neural.data import FrameData
from hndr_neural.lidar_likelihood import LidarLikelihood
from hndr_neural.geometry import (
    PatchWindow,
    bilinear_sample,
    gaussian_patch_mean,
    image_to_depth_grid,
    patch_weight_tensor,
    project,
    ray_directions,
    sample_patches_window,
    sample_patches_zero_padded,
    transform_points,
    unnormalised_gaussian_tensor,
    unproject,
    window_offsets,
    zero_padded_window,
)
from hndr_neural.model import OffsetMLP, initial_confidence, median_filter, normalise_pixels
from hndr_neural.rolling import line_time, line_to_stored, project_rolling

CHECKPOINT_NAME = "checkpoint.pt"
LOSS_LOG_NAME = "losses.csv"
CHECKPOINT_VERSION = 1


class DepthModel(nn.Module):
    """The offset MLP, the explicit confidence map ``C`` (working image size) and,
    with ``train.refine_poses``, the pose corrections of the query frames.

    Parameters
    ----------
    cfg : NeuralConfig
    conf_init : (H, W) float32 array
    pose_sigmas : (N, 2) array, optional
        Prior std of every row's translation (m) and rotation (rad) correction;
        required with ``train.refine_poses``.
    """

    conf_kernel: torch.Tensor  # buffers, registered in __init__
    pose_sigmas: torch.Tensor
    path_scale: torch.Tensor

    def __init__(self, cfg: NeuralConfig, conf_init: np.ndarray,
                 pose_sigmas: np.ndarray | None = None):
        super().__init__()
        self.mlp = OffsetMLP(cfg.model)
        self.confidence = nn.Parameter(torch.from_numpy(np.ascontiguousarray(conf_init)),
                                       requires_grad=cfg.confidence.learnable)
        self.conf_sample = cfg.confidence.sample
        self.zero_pad = cfg.train.out_of_bounds == "zero"
        K = cfg.train.patch_size
        self.patch_size = K
        self.register_buffer("conf_kernel", unnormalised_gaussian_tensor(K, cfg.train.patch_sigma))
        self.pose_delta: nn.ParameterList | None = None
        if cfg.train.refine_poses:
            if pose_sigmas is None:
                raise ConfigError("train.refine_poses: needs the frames' pose prior sigmas")
            # One (6,) parameter per row, in units of the prior sigmas: a step touches
            # one frame, and Adam skips parameters without a gradient, so the other
            # frames' corrections do not drift on stale momentum.
            self.pose_delta = nn.ParameterList(
                [nn.Parameter(torch.zeros(6)) for _ in range(len(pose_sigmas))])
            self.register_buffer("pose_sigmas", torch.as_tensor(pose_sigmas, dtype=torch.float32))
            # The scale gauge's factor on every stored translation (a buffer: set
            # from the LiDAR once per epoch, never by the gradient; checkpointed).
            self.register_buffer("path_scale", torch.ones((), dtype=torch.float64))

    @property
    def conf_shape(self) -> tuple[int, int]:
        H, W = self.confidence.shape
        return int(H), int(W)

    def confidence_at(self, u: torch.Tensor, v: torch.Tensor,
                      window: PatchWindow | None = None) -> torch.Tensor:
        """``relu`` of ``C`` sampled at working-size pixels, (M,).

        ``confidence.sample = "point"``: bilinear ``C(x_r)``. ``"patch"`` (the
        public code): ``mean(g * C_patch)`` over the ``K x K`` patch around ``x_r``
        with the unnormalised Gaussian ``g`` (peak 1), zero-padded when
        ``train.out_of_bounds = "zero"``; relu after the average. ``window``: the
        :func:`hndr_neural.geometry.zero_padded_window` of ``(u, v)`` (1-D) when the
        caller has it for a map of ``C``'s shape (the reference image's patch).
        """
        flat = self.confidence.reshape(-1)
        if self.conf_sample == "point":
            c, _ = bilinear_sample(flat, self.conf_shape, u, v)
            return torch.relu(c)
        K = self.patch_size
        kernel: torch.Tensor = self.conf_kernel  # type: ignore[assignment]
        g1 = kernel.reshape(K, K)[K // 2]                # the separable 1-D factor
        if window is not None and window.shape != self.conf_shape:
            window = None
        c = gaussian_patch_mean(flat, self.conf_shape, u.reshape(-1), v.reshape(-1), g1,
                                self.zero_pad, window=window if self.zero_pad else None)
        return torch.relu(c).reshape(u.shape)

    def pose_correction(self, row: int) -> torch.Tensor | None:
        """``exp(xi)`` of row ``row``, (4, 4), or ``None`` without pose refinement.

        ``xi = (t, w)`` = the parameter times the row's sigmas; the rotation is the
        second-order small-angle Rodrigues form ``I + [w]x + [w]x^2 / 2`` (error
        ``|w|^3 / 6``: 2e-13 at 0.01 deg), the translation ``t`` directly.
        """
        if self.pose_delta is None or row == 0:
            return None
        p = self.pose_delta[row]
        sig: torch.Tensor = self.pose_sigmas  # type: ignore[assignment]
        t = p[:3] * sig[row, 0]
        w = p[3:] * sig[row, 1]
        zero = w.new_zeros(())
        wx = torch.stack([torch.stack([zero, -w[2], w[1]]),
                          torch.stack([w[2], zero, -w[0]]),
                          torch.stack([-w[1], w[0], zero])])
        R = torch.eye(3, dtype=w.dtype, device=w.device) + wx + 0.5 * (wx @ wx)
        top = torch.cat([R, t[:, None]], dim=1)
        bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=w.dtype, device=w.device)
        return torch.cat([top, bottom], dim=0)

    def pose_prior(self, row: int) -> torch.Tensor:
        """``0.5 |xi / sigma|^2`` of row ``row`` (0 without pose refinement)."""
        if self.pose_delta is None or row == 0:
            return self.confidence.new_zeros(())
        return 0.5 * self.pose_delta[row].square().sum()


def relative_poses(model: DepthModel, data: FrameData, row: int,
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(T_qry_from_ref, T_ref_from_qry)`` of a row, with its learned correction
    ``exp(xi) @ S(T_qry_from_ref)`` when poses are refined (differentiable), ``S``
    scaling the stored translation by the gauge's ``model.path_scale``."""
    corr = model.pose_correction(row)
    if corr is None:
        return data.T_qry_from_ref[row], data.T_ref_from_qry[row]
    T_st = data.T_qry_from_ref[row].clone()
    T_st[:3, 3] = T_st[:3, 3] * model.path_scale.to(T_st.dtype)
    T_qr = corr.to(T_st.dtype) @ T_st
    R, t = T_qr[:3, :3], T_qr[:3, 3]
    Rt = R.T
    T_rq = torch.cat([torch.cat([Rt, -(Rt @ t)[:, None]], dim=1), T_qr[3:]], dim=0)
    return T_qr, T_rq


def _rotation_exp(w: np.ndarray) -> np.ndarray:
    """Exact ``exp([w]x)`` (Rodrigues), float64 (3, 3)."""
    theta = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + W
    return (np.eye(3) + (np.sin(theta) / theta) * W
            + ((1.0 - np.cos(theta)) / theta**2) * (W @ W))


def refined_poses(model: DepthModel, data: FrameData,
                  T_stored: np.ndarray | None = None) -> np.ndarray:
    """Every row's (corrected) ``T_qry_from_ref`` as float64, (N, 4, 4).

    Parameters
    ----------
    model : DepthModel
    data : FrameData
    T_stored : (N, 4, 4) float64 array, optional
        The rows' stored ``T_qry_from_ref`` at full precision (the frame data holds
        them in its working dtype, float32 on a CPU run, whose rotations are
        orthonormal to ~1e-7 only). Given, each pose is composed in float64 with
        the exact exponential of its correction (training uses the second-order
        form, which differs by ``|w|^3 / 6``), so the written rotations are
        orthonormal to rounding.
    """
    if T_stored is None or model.pose_delta is None:
        with torch.no_grad():
            out = [relative_poses(model, data, row)[0].double().cpu().numpy()
                   for row in range(len(data.frame_ids))]
        out[0] = np.eye(4)
        return np.stack(out)
    T_stored = np.asarray(T_stored, np.float64)
    if T_stored.shape != (len(data.frame_ids), 4, 4):
        raise ValueError(f"T_stored: shape {T_stored.shape}, need ({len(data.frame_ids)}, 4, 4)")
    scale = float(model.path_scale)
    sig = model.pose_sigmas.double().cpu().numpy()
    out = [np.eye(4)]
    for row in range(1, len(data.frame_ids)):
        p = model.pose_delta[row].detach().double().cpu().numpy()
        corr = np.eye(4)
        corr[:3, :3] = _rotation_exp(p[3:] * sig[row, 1])
        corr[:3, 3] = p[:3] * sig[row, 0]
        T = T_stored[row].copy()
        T[:3, 3] *= scale
        out.append(corr @ T)
    return np.stack(out)


def pose_prior_sigmas(data: FrameData, cfg: NeuralConfig) -> np.ndarray:
    """Prior std of every row's translation (m) and rotation (rad) correction.

    Translation: ``pose_sigma_t_mm / 1000 + pose_sigma_t_frac * |t_q|`` with
    ``|t_q|`` the row's stored baseline (so a path-scale error of a few percent is
    inside the prior); rotation: ``pose_sigma_rot_deg``. Row 0 (the reference) is
    the gauge and never corrected.
    """
    t = cfg.train
    base = torch.linalg.norm(data.T_qry_from_ref[:, :3, 3].double(), dim=1).cpu().numpy()
    sig_t = t.pose_sigma_t_mm * 1e-3 + t.pose_sigma_t_frac * base
    sig_r = np.full_like(sig_t, math.radians(t.pose_sigma_rot_deg))
    return np.stack([sig_t, sig_r], axis=1)


def remove_scale_component(t_corr: torch.Tensor, t_stored: torch.Tensor,
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Project the common path-scale component out of translation corrections.

    A left correction ``exp(xi) @ T`` moves a frame's translation to ``t + t_corr``
    (plus ``w x t``, orthogonal to ``t``), so the least-squares path scale
    ``sum (t + t_corr) . t / sum |t|^2`` (:meth:`hndr_classic.explicit.poses.PoseSet.path_scale`)
    changes by ``s = sum t_corr . t / sum |t|^2``. Removing ``s t`` from every
    frame leaves the path's scale to the gauge alone.

    Parameters
    ----------
    t_corr : (N, 3) tensor
        Translation corrections (metres, query-camera frame).
    t_stored : (N, 3) tensor
        The translations they correct (rows of zeros, e.g. the reference, are
        left untouched).

    Returns
    -------
    t_proj : (N, 3) tensor
        ``t_corr - s t_stored``; ``sum t_proj . t_stored = 0``.
    s : scalar tensor
        The removed relative scale.
    """
    den = (t_stored * t_stored).sum()
    if float(den) <= 0.0:
        return t_corr, t_corr.new_zeros(())
    s = (t_corr * t_stored).sum() / den
    return t_corr - s * t_stored, s


@torch.no_grad()
def project_out_path_scale(model: DepthModel, data: FrameData) -> float:
    """Apply :func:`remove_scale_component` to the model's corrections in place
    (in their sigma units); returns the removed scale (0 without refinement)."""
    if model.pose_delta is None or len(model.pose_delta) < 2:
        return 0.0
    sig_t = model.pose_sigmas[1:, 0].to(torch.float64)
    p = torch.stack([q[:3] for q in list(model.pose_delta)[1:]]).to(torch.float64)
    t_st = data.T_qry_from_ref[1:, :3, 3].to(torch.float64) * model.path_scale
    t_proj, s = remove_scale_component(p * sig_t[:, None], t_st)
    new = t_proj / sig_t[:, None]
    for k, q in enumerate(list(model.pose_delta)[1:]):
        q[:3] = new[k].to(q.dtype)
    return float(s)


def _mode_directions(model: DepthModel, data: FrameData) -> np.ndarray:
    """``m_i = (t_y, -t_x, 0)`` of every query row, (N - 1, 3), rad m: the rotation
    per unit inverse-depth offset that keeps row ``i``'s image in place
    (:func:`hndr_classic.explicit.poses.inverse_depth_mode`), from the stored
    translation under the current path scale. The corrections' own translation is
    left out: it is within a few prior sigmas (0.1 mm + 3 % of the baseline), so it
    changes ``gamma`` by a few percent of itself, a second-order effect on the split."""
    t = data.T_qry_from_ref[1:, :3, 3].double().cpu().numpy() * float(model.path_scale)
    return np.stack([t[:, 1], -t[:, 0], np.zeros(len(t))], axis=1)


def rotation_mode_state(model: DepthModel, data: FrameData) -> tuple[float, float]:
    """Where the rotation corrections sit along the inverse-depth mode, and the
    rotation priors' width along it.

    The neural twin of :func:`hndr_classic.explicit.poses.gamma_state`: with
    ``m_i = (t_y, -t_x, 0)`` of row ``i``'s translation
    (:func:`~hndr_classic.explicit.poses.inverse_depth_mode`), ``gamma`` is the
    precision-weighted least-squares coefficient of the rotation corrections
    ``w_i`` along ``m_i``, ``sigma_gamma = (sum |m_i|^2 / sigma_rot_i^2)^-1/2``.

    Parameters
    ----------
    model : DepthModel
        With ``pose_delta`` (rows in prior-sigma units) and ``path_scale``.
    data : FrameData
        Its ``T_qry_from_ref`` (N, 4, 4) are the stored relative poses.

    Returns
    -------
    gamma, sigma_gamma : float
        1/m; ``(0, inf)`` without pose refinement or baselines.
    """
    if model.pose_delta is None or len(model.pose_delta) < 2:
        return 0.0, math.inf
    sig_r = model.pose_sigmas[1:, 1].double().cpu().numpy()
    w = np.stack([p[3:].detach().double().cpu().numpy() for p in list(model.pose_delta)[1:]])
    w = w * sig_r[:, None]
    m = _mode_directions(model, data)
    prec = sig_r ** -2
    den = float((prec * (m * m).sum(axis=1)).sum())
    if den <= 0:
        return 0.0, math.inf
    return float((prec * (w * m).sum(axis=1)).sum()) / den, den ** -0.5


def apply_rotation_mode(model: DepthModel, data: FrameData, dgamma: float) -> None:
    """Add ``dgamma m_i`` (rad) to every query row's rotation correction, in place
    (:func:`rotation_mode_state`'s mode; the correction is a left rotation of the
    stored pose, as :func:`hndr_classic.explicit.poses.apply_gamma`'s).

    Parameters
    ----------
    model : DepthModel
    data : FrameData
    dgamma : float
        Inverse-depth offset (1/m). ``m_i`` uses the current ``path_scale``, so a
        gauge that also rescales the path calls this after the rescale.
    """
    if model.pose_delta is None or not dgamma:
        return
    sig_r = model.pose_sigmas[1:, 1].double().cpu().numpy()
    with torch.no_grad():
        dw = dgamma * _mode_directions(model, data) / sig_r[:, None]
        for p, d in zip(list(model.pose_delta)[1:], dw, strict=True):
            p[3:] += torch.as_tensor(d, dtype=p.dtype, device=p.device)


#: Config fields added after checkpoints were first written, with the value that
#: reproduces the older code: a checkpoint without the key was trained with it.
_ADDED_FIELD_DEFAULTS = {("train", "pose_gauge"): "scale"}


def _same_config(saved, current: dict) -> bool:
    """A checkpoint's config equals the current one, fields it predates taken at
    :data:`_ADDED_FIELD_DEFAULTS`."""
    if not isinstance(saved, dict):
        return False
    saved = {k: dict(v) if isinstance(v, dict) else v for k, v in saved.items()}
    for (sec, name), value in _ADDED_FIELD_DEFAULTS.items():
        if isinstance(saved.get(sec), dict) and name not in saved[sec]:
            saved[sec][name] = value
    return saved == current


def band_weights(cfg: NeuralConfig, epoch: float, device=None) -> torch.Tensor | None:
    """Coarse-to-fine weights of the encoding's frequencies at ``epoch`` (BARF:
    ``(1 - cos(pi clamp(a - k, 0, 1))) / 2`` with ``a = L epoch / warmup``), or
    ``None`` when the schedule is off or finished."""
    warm = cfg.train.pose_warmup_epochs
    L = cfg.model.num_freqs
    if warm <= 0 or L == 0 or epoch >= warm:
        return None
    a = L * float(epoch) / warm
    k = torch.arange(L, dtype=torch.float64)
    w = (1.0 - torch.cos(math.pi * (a - k).clamp(0.0, 1.0))) / 2.0
    return w.to(device=device, dtype=torch.float32)


@dataclass
class StepResult:
    loss: torch.Tensor
    photometric: torch.Tensor   # detached scalars: no host sync per step on a GPU
    lidar: torch.Tensor
    n_valid: int


def resolve_device(name: str | None) -> torch.device:
    """``auto``/``None`` -> CUDA if available else CPU; ``cuda`` without a GPU is an error."""
    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError("device: 'cuda' requested but no CUDA GPU is available to torch")
        return torch.device(name)
    if name == "cpu":
        return torch.device("cpu")
    raise ConfigError(f"device: {name!r} is not one of auto, cpu, cuda")


def sample_centres(gen: torch.Generator, num: int, shape: tuple[int, int], margin: float,
                   region: str = "inside", jitter_px: float = 0.0,
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random query pixels of one step and the MLP-input jitter, float64 on the CPU.

    ``region = "inside"``: ``u ~ m + U(0,1) (W-1-2m)``, i.e. ``[m, W-1-m]``;
    ``"code"``: ``m + U(0,1) (W-2m)`` (the public code's ``get_random_coords``, up
    to ``W - m``). Likewise ``v`` with ``H``.

    Returns
    -------
    u, v : (num,) tensors
    jitter : (2, num) tensor
        ``N(0, jitter_px^2)`` for the MLP's ``(u, v)`` inputs.
    """
    H, W = shape
    draws = torch.rand((2, num), generator=gen, dtype=torch.float64)
    jitter = torch.randn((2, num), generator=gen, dtype=torch.float64) * jitter_px
    span = 0.0 if region == "code" else 1.0
    u = margin + draws[0] * max(W - span - 2 * margin, 0.0)
    v = margin + draws[1] * max(H - span - 2 * margin, 0.0)
    return u, v, jitter


class _WeightedSSD(torch.autograd.Function):
    """:func:`weighted_patch_ssd` with its backward written out: ``2 w_k g d``,
    one temporary instead of autograd's four (1.5x faster on a CPU)."""

    @staticmethod
    def forward(ctx, patch_a, patch_b, weights):
        diff = patch_a - patch_b
        ctx.save_for_backward(diff, weights)
        if weights.dim() == 1:
            return (diff * diff).sum(dim=-1) @ weights
        return ((diff * diff).sum(dim=-1) * weights).sum(dim=-1)

    @staticmethod
    def backward(ctx, grad_out):
        diff, weights = ctx.saved_tensors
        w = weights[None, :, None] if weights.dim() == 1 else weights[:, :, None]
        grad_a = diff * (2.0 * grad_out[:, None, None] * w)
        return grad_a, (-grad_a if ctx.needs_input_grad[1] else None), None


def weighted_patch_ssd(patch_a: torch.Tensor, patch_b: torch.Tensor,
                       weights: torch.Tensor) -> torch.Tensor:
    """``sum_k w_k |a_k - b_k|^2`` of every patch pair, summed over channels.

    Parameters
    ----------
    patch_a, patch_b : (M, K*K, C) tensors
    weights : (K*K,) or (M, K*K) tensor
        Constant (no gradient): one set for every patch, or one per patch.

    Returns
    -------
    ssd : (M,) tensor
    """
    if weights.requires_grad:
        raise ValueError("weights: must be a constant (requires_grad is set)")
    out: torch.Tensor = _WeightedSSD.apply(patch_a, patch_b, weights)
    return out


def adaptive_support_weights(patch_ref: torch.Tensor, weights: torch.Tensor,
                             colour_scale: float | None = None) -> torch.Tensor:
    """Per-patch weights that follow the reference patch's colour (adaptive support).

    ``w_mk = weights_k exp(-d_mk / gamma)``, renormalised to sum to one per patch,
    with ``d_mk`` the mean absolute RGB difference (0-255) of pixel ``k`` of patch
    ``m`` to its centre. The pixels of a patch that do not look like its centre
    (the other side of an edge) count less, so a background pixel beside a textured
    foreground is matched on the background.

    Parameters
    ----------
    patch_ref : (M, K*K, C) tensor
        Reference patches, 0-255; the centre is sample ``(K*K) // 2``.
    weights : (K*K,) tensor
        The fixed weights (summing to one).
    colour_scale : float, optional
        ``gamma``; default the median of ``d`` over all patches (a scale the
        image's own contrast sets, so the weights do not depend on its units).

    Returns
    -------
    weights : (M, K*K) tensor
        No gradient; each row sums to one.
    """
    with torch.no_grad():
        centre = patch_ref[:, patch_ref.shape[1] // 2: patch_ref.shape[1] // 2 + 1]
        d = (patch_ref - centre).abs().mean(dim=-1)
        gamma = float(colour_scale) if colour_scale is not None else float(d.median())
        w = weights[None, :] * torch.exp(-d / max(gamma, 1e-6))
        return w / w.sum(dim=-1, keepdim=True).clamp_min(1e-30)


def shiftable_window_masks(patch_size: int) -> torch.Tensor:
    """The support masks of :func:`shiftable_window_weights` for a ``K x K`` patch.

    Returns
    -------
    masks : (5, K*K) tensor
        The whole patch, then its left, right, upper and lower halves; each half
        keeps the centre row or column, so every window contains the centre pixel.
    """
    K = int(patch_size)
    c = K // 2
    col = torch.arange(K).repeat(K)
    row = torch.arange(K).repeat_interleave(K)
    full = torch.ones(K * K, dtype=torch.bool)
    return torch.stack([full, col <= c, col >= c, row <= c, row >= c]).to(torch.float64)


def shiftable_window_weights(patch_a: torch.Tensor, patch_b: torch.Tensor,
                             weights: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Per-sample weights of the window, among ``masks``, whose patch cost is lowest.

    Shiftable windows (as in the explicit solver's plane sweep): a patch centred on
    the background beside a depth edge also holds foreground pixels, which match
    only at the foreground's depth and pull the centre there ("foreground
    fattening"); a half window on the background's side holds none, so the minimum
    over the windows is the cost of the side the centre belongs to. The gradient of
    the minimum is the chosen window's, so the caller weighs the patch with these
    weights and differentiates as usual.

    Parameters
    ----------
    patch_a, patch_b : (M, K*K, C) tensors
    weights : (K*K,) or (M, K*K) tensor
        The patch weights without windows (fixed or adaptive).
    masks : (S, K*K) tensor
        :func:`shiftable_window_masks`.

    Returns
    -------
    weights : (M, K*K) tensor
        No gradient; each row sums to one.
    """
    with torch.no_grad():
        e = (patch_a - patch_b).square().sum(dim=-1)                       # (M, K*K)
        w = weights if weights.dim() == 2 else weights[None, :].expand(e.shape[0], -1)
        m = masks.to(w.dtype)                                              # (S, K*K)
        mass = (w @ m.T).clamp_min(1e-30)                                  # (M, S)
        best = ((w * e.to(w.dtype)) @ m.T / mass).argmin(dim=-1)           # (M,)
        return w * m[best] / mass.gather(1, best[:, None])


@dataclass
class _StepLines:
    """The rolling-shutter model of one step: the line-time coefficients (3,) and
    the query's and the reference's velocities (6,)
    (:class:`hndr_neural.rolling.RollingData`)."""

    coef: torch.Tensor
    nu_q: torch.Tensor
    nu_r: torch.Tensor


@dataclass
class _StepCameras:
    """The two cameras of one step: intrinsics, relative poses, line velocities.

    ``K_up`` unprojects the refined reference point and ``K_down`` projects it into
    the query (``train.refined_intrinsics``); ``lines`` is ``None`` without the
    rolling model.
    """

    K_q: torch.Tensor
    K_r: torch.Tensor
    K_up: torch.Tensor
    K_down: torch.Tensor
    T_qry_from_ref: torch.Tensor
    T_ref_from_qry: torch.Tensor
    lines: _StepLines | None


@dataclass
class _ReferenceSamples:
    """A step's samples carried from the query pixel to the reference camera.

    All (M,) or (M, ...) tensors: the query pixel's phone depth ``z_q``; the point in
    the reference camera ``points_r`` (M, 3), its pixel ``u_r, v_r``, depth ``z_r``
    and line time ``tau_r`` (rolling model only); the
    reference patch (M, K*K, 3) with its validity; the zero-padded window shared
    with the confidence patch (``train.out_of_bounds = "zero"`` only); the rays of
    ``train.offset_direction = "ray"``; and the MLP's inputs (M, 3) and colour (M, 3).
    """

    z_q: torch.Tensor
    points_r: torch.Tensor
    u_r: torch.Tensor
    v_r: torch.Tensor
    tau_r: torch.Tensor | None
    patch_r: torch.Tensor
    valid_r: torch.Tensor
    window_r: PatchWindow | None
    rays: torch.Tensor | None
    inputs: torch.Tensor
    rgb: torch.Tensor

    @property
    def z_r(self) -> torch.Tensor:
        """(M,) depth of ``points_r`` in the reference camera."""
        return self.points_r[:, 2]


def _step_cameras(model: DepthModel, data: FrameData, row: int,
                  cfg: NeuralConfig) -> _StepCameras:
    """:class:`_StepCameras` of query row ``row`` and the reference."""
    t = cfg.train
    K_q, K_r = data.K[row], data.K[0]
    # The refined point's round trip: the code unprojects the reference pixel with
    # the query's K and projects into the query with the reference's K.
    K_up, K_down = (K_q, K_r) if t.refined_intrinsics == "code" else (K_r, K_q)
    T_qr, T_rq = relative_poses(model, data, row)
    lines = None
    if t.rolling_shutter:
        rs = data.rolling
        if rs is None:
            raise ConfigError("train.rolling_shutter: the frame data has no rolling-shutter "
                              "velocities (hndr_neural.rolling.rolling_data)")
        lines = _StepLines(rs.coef, rs.velocities[row], rs.velocities[0])
    return _StepCameras(K_q, K_r, K_up, K_down, T_qr, T_rq, lines)


def _reference_samples(data: FrameData, row: int, cfg: NeuralConfig, cams: _StepCameras,
                       u: torch.Tensor, v: torch.Tensor, jitter: torch.Tensor,
                       win_offsets: torch.Tensor) -> _ReferenceSamples:
    """The backward projection: query pixels at their phone depth into the reference.

    ``u, v``: (M,) query pixels; ``jitter``: (2, M) offsets added to the MLP's
    reference coordinates (``train.jitter_px``).
    """
    t = cfg.train
    K = t.patch_size
    lines = cams.lines
    img_q, img_r = data.images[row], data.images[0]
    ud, vd = image_to_depth_grid(u, v, data.shape, data.depth_shape)
    z_q, _ = bilinear_sample(data.depths[row], data.depth_shape, ud, vd)
    if t.lidar_init == "constant_1m":   # the paper's no-LiDAR ablation
        z_q = torch.ones_like(z_q)
    points_q = unproject(u, v, z_q, cams.K_q)
    tau_r = None
    if lines is not None:   # from the query pixel's line camera to the stored one
        points_q = line_to_stored(points_q, line_time(u, v, lines.coef), lines.nu_q)
    points_r = transform_points(cams.T_ref_from_qry, points_q)
    if lines is not None:   # onto the reference line it lands on (implicit)
        u_r, v_r, points_r, tau_r = project_rolling(points_r, cams.K_r, lines.nu_r,
                                                    lines.coef)
    else:
        u_r, v_r = project(points_r, cams.K_r)
    window_r = None
    if t.out_of_bounds == "zero":   # shared by the reference patch and the confidence patch
        window_r = zero_padded_window(u_r, v_r, data.shape, K, win_offsets)
        patch_r, valid_r = sample_patches_zero_padded(img_r, data.shape, u_r, v_r, K,
                                                      window=window_r)
    else:
        patch_r, valid_r = sample_patches_window(img_r, data.shape, u_r, v_r, K, win_offsets)
    rays = ray_directions(u_r, v_r, cams.K_up) if t.offset_direction == "ray" else None
    if cfg.model.rgb_source == "query":
        rgb, _ = bilinear_sample(img_q, data.shape, u, v)
    else:
        rgb = patch_r[:, (K * K) // 2]
    un, vn = normalise_pixels(u_r + jitter[0], v_r + jitter[1], data.shape,
                              cfg.model.coord_norm)
    inputs = torch.stack([un, vn, points_r[:, 2]], dim=-1)
    return _ReferenceSamples(z_q, points_r, u_r, v_r, tau_r, patch_r, valid_r, window_r,
                             rays, inputs, rgb / 255.0)


def _refined_points_in_query(model: DepthModel, cfg: NeuralConfig, cams: _StepCameras,
                             ref: _ReferenceSamples, bands: torch.Tensor | None,
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The forward projection: the MLP's depth at the reference pixel into the query.

    Returns
    -------
    u_f, v_f : (M,) tensors
        Query pixels.
    points_fq : (M, 3) tensor
        The refined points in the query camera.
    """
    t = cfg.train
    dz = model.mlp(ref.inputs, ref.rgb if cfg.model.use_rgb else None, bands)
    if cfg.model.use_offsets:
        conf = model.confidence_at(ref.u_r, ref.v_r, ref.window_r)
        z_new = torch.clamp(ref.z_r + conf * dz, min=t.min_depth)
    else:   # the paper's "direct depth" ablation
        z_new = torch.clamp(dz, min=t.min_depth)
    if ref.rays is not None:
        points_f = ref.rays * z_new[:, None]
    else:
        points_f = torch.cat([ref.points_r[:, :2], z_new[:, None]], dim=-1)
    lines = cams.lines
    if lines is not None:
        assert ref.tau_r is not None   # the rolling backward projection sets it
        points_f = line_to_stored(points_f, ref.tau_r, lines.nu_r)
    points_fq = transform_points(cams.T_qry_from_ref, points_f)
    if lines is not None:
        u_f, v_f, points_fq, _ = project_rolling(points_fq, cams.K_down, lines.nu_q,
                                                 lines.coef)
    else:
        u_f, v_f = project(points_fq, cams.K_down)
    return u_f, v_f, points_fq


def _valid_samples(cfg: NeuralConfig, ref: _ReferenceSamples, valid_f: torch.Tensor,
                   points_fq: torch.Tensor) -> torch.Tensor:
    """(M,) bool: the samples that count in the step's loss."""
    t = cfg.train
    if t.out_of_bounds == "zero":
        # The code keeps every sample; only non-finite ones (a point at z = 0) are
        # left out, which the code would turn into NaN.
        return (ref.valid_r & valid_f & torch.isfinite(ref.z_q)
                & torch.isfinite(ref.z_r))
    return (ref.valid_r & valid_f & (ref.z_r > t.min_depth)
            & (points_fq[:, 2] > 0) & torch.isfinite(ref.z_q))


def _step_loss(model: DepthModel, data: FrameData, row: int, cfg: NeuralConfig,
               ref: _ReferenceSamples, patch_f: torch.Tensor, points_fq: torch.Tensor,
               valid: torch.Tensor, n_valid: int, weights: torch.Tensor,
               alpha_map: torch.Tensor | None) -> StepResult:
    """Photometric + LiDAR (+ pose prior) loss of a step's ``valid`` samples
    (``n_valid`` of them)."""
    t = cfg.train
    if t.support == "adaptive":
        weights = adaptive_support_weights(ref.patch_r, weights, t.support_colour_scale)
    if t.windows == "shiftable":
        weights = shiftable_window_weights(patch_f.detach(), ref.patch_r, weights,
                                           shiftable_window_masks(t.patch_size).to(valid.device))
    # Weighted squared colour difference, mean over RGB, in [0, 1] units.
    photo_each = weighted_patch_ssd(patch_f, ref.patch_r, weights) * (1.0 / (3 * 255.0**2))
    # torch.where (not a 0/1 product): dropped samples pass no gradient at all, so a
    # degenerate one (a point behind the camera) cannot put NaN into the weights.
    zero = photo_each.new_zeros(())
    photo = torch.where(valid, photo_each, zero).sum() / n_valid
    photo_loss = (robust_patch_mean(photo_each, valid, t.robust_scale, n_valid)
                  if t.robust == "cauchy" else photo)
    sq = (points_fq[:, 2] - ref.z_q).square()
    lidar = torch.where(valid, sq, zero).sum() / n_valid
    if alpha_map is None:
        loss = photo_loss + t.alpha * lidar
    else:
        a_s, _ = bilinear_sample(alpha_map, data.shape, ref.u_r.detach(), ref.v_r.detach())
        loss = photo_loss + torch.where(valid, a_s * sq, zero).sum() / n_valid
    if model.pose_delta is not None:
        s_pix = t.pose_noise_px / 255.0
        loss = loss + model.pose_prior(row) * (2.0 * s_pix**2 / (3.0 * t.num_samples))
    return StepResult(loss, photo.detach(), lidar.detach(), n_valid)


def training_step(model: DepthModel, data: FrameData, row: int, cfg: NeuralConfig,
                  gen: torch.Generator, weights: torch.Tensor,
                  win_offsets: torch.Tensor, bands: torch.Tensor | None = None,
                  alpha_map: torch.Tensor | None = None) -> StepResult | None:
    """Loss of one backward-forward projection step on query row ``row``.

    Parameters
    ----------
    model : DepthModel
    data : FrameData
    row : int
        Query row of ``data`` (1..N-1).
    cfg : NeuralConfig
    gen : torch.Generator
        CPU generator: draws are identical on every device.
    weights : (K*K,) tensor
        Per-sample patch weights summing to 1 (normalised Gaussian, or uniform
        ``1 / K^2`` for ``train.loss_weights = "uniform"``).
    win_offsets : tensor
        :func:`hndr_neural.geometry.window_offsets` for the working width.
    bands : (L,) tensor, optional
        Coarse-to-fine weights of the encoding (:func:`band_weights`).
    alpha_map : (H*W,) tensor, optional
        Per-pixel LiDAR weight on the working grid (``train.lidar_weight =
        "measured"``, :func:`hndr_neural.lidar_likelihood.alpha_map`), sampled at
        each sample's reference pixel; ``None``: ``train.alpha`` everywhere.

    Returns
    -------
    StepResult or None
        ``None`` if no sample stayed inside both images. Its ``lidar`` is the
        unweighted mean squared depth difference (the loss log's column).
    """
    t = cfg.train
    dev, dtype = data.images.device, data.K.dtype
    u, v, jitter = sample_centres(gen, t.num_samples, data.shape, cfg.patch_margin,
                                  t.sample_region, t.jitter_px)
    u, v, jitter = u.to(dev, dtype), v.to(dev, dtype), jitter.to(dev, dtype)
    cams = _step_cameras(model, data, row, cfg)
    # Without pose refinement nothing before the MLP depends on a parameter.
    with (nullcontext() if model.pose_delta is not None else torch.no_grad()):
        ref = _reference_samples(data, row, cfg, cams, u, v, jitter, win_offsets)
    u_f, v_f, points_fq = _refined_points_in_query(model, cfg, cams, ref, bands)
    sampler = (sample_patches_zero_padded if t.out_of_bounds == "zero"
               else sample_patches_window)
    patch_f, valid_f = sampler(data.images[row], data.shape, u_f, v_f, t.patch_size,
                               win_offsets)
    valid = _valid_samples(cfg, ref, valid_f, points_fq)
    n_valid = int(valid.sum())
    if n_valid == 0:
        return None
    return _step_loss(model, data, row, cfg, ref, patch_f, points_fq, valid, n_valid,
                      weights, alpha_map)


def robust_patch_mean(photo_each: torch.Tensor, valid: torch.Tensor,
                      scale: float, n_valid: int | None = None) -> torch.Tensor:
    """Mean Cauchy loss ``s^2 log(1 + e / s^2)`` of the valid samples' patch MSEs.

    Parameters
    ----------
    photo_each : (M,) tensor
        Each sample's patch MSE ``e``.
    valid : (M,) bool tensor
        At least one ``True``.
    scale : float
        ``s^2 = scale * median(e over the valid samples)`` (no gradient through it).
    n_valid : int, optional
        ``valid.sum()`` if the caller has it (saves a device sync).

    Returns
    -------
    loss : () tensor
        Equal to the plain mean where every ``e << s^2``; a sample far above the
        median adds only logarithmically (``train.robust = "cauchy"``).
    """
    s2 = (scale * photo_each.detach()[valid].median()).clamp_min(1e-12)
    zero = photo_each.new_zeros(())
    n = int(valid.sum()) if n_valid is None else n_valid
    return torch.where(valid, s2 * torch.log1p(photo_each / s2), zero).sum() / n


def cpu_threads(requested: int) -> int:
    """Threads for a CPU run: ``requested`` if positive, else 1 on a busy machine
    (load average >= 1) and torch's default otherwise."""
    if requested > 0:
        return requested
    try:
        busy = os.getloadavg()[0] >= 1.0
    except OSError:
        busy = False
    return 1 if busy else torch.get_num_threads()


def _check_checkpoint_structure(state, path) -> None:
    """Refuse a checkpoint that is not the dict :meth:`Trainer.state` writes, in one
    line, before any of it is used (a list, no "model", a non-integer epoch, NaN
    weights that would silently produce an all-NaN depth map)."""
    if not isinstance(state, dict):
        raise HndrError(f"{path}: checkpoint is a {type(state).__name__}, expected a dict")
    missing = [k for k in ("version", "epoch", "model", "optimizer", "scheduler", "history")
               if k not in state]
    if missing:
        raise HndrError(f"{path}: checkpoint lacks {', '.join(missing)}")
    epoch = state["epoch"]
    if type(epoch) is not int or not 0 <= epoch <= 10_000_000:
        raise HndrError(f"{path}: checkpoint epoch {epoch!r} is not a non-negative integer")
    for key in ("model", "optimizer", "scheduler"):
        if not isinstance(state[key], dict):
            raise HndrError(f"{path}: checkpoint '{key}' is not a state dict")
    if not isinstance(state["history"], list):
        raise HndrError(f"{path}: checkpoint 'history' is not a list")
    for name, t in state["model"].items():
        if not isinstance(t, torch.Tensor):
            raise HndrError(f"{path}: checkpoint weight {name!r} is not a tensor")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise HndrError(f"{path}: checkpoint weight {name!r} has NaN or infinite values")


def epoch_generator(seed: int, epoch: int) -> torch.Generator:
    """A CPU generator determined by (seed, epoch) alone, so a resumed run draws
    exactly what the uninterrupted one would."""
    g = torch.Generator()
    g.manual_seed((int(seed) * 1_000_003 + int(epoch) * 7919 + 12345) % (2**63 - 1))
    return g


class Trainer:
    """Owns the model, optimiser, schedule and checkpoints of one run.

    Parameters
    ----------
    data : FrameData
    cfg : NeuralConfig
    seed : int
    work_dir : path-like, optional
        Checkpoints (``checkpoint.pt``) and ``losses.csv`` go here.
    resume : bool
        Continue from ``work_dir/checkpoint.pt`` if it exists.
    progress : bool
    fingerprint : dict, optional
        Identifies the bundle and frames; a checkpoint of another must not be resumed.
    z_lidar : (H0, W0) array, optional
        ``Z_avg`` at the bundle's image size: the scale gauge's LiDAR depth (with
        ``train.refine_poses`` and ``train.pose_scale_gauge``). Without it the
        gauge reads the reference frame's own phone depth.
    """

    def __init__(self, data: FrameData, cfg: NeuralConfig, seed: int = 0,
                 work_dir=None, resume: bool = False, progress: bool = True,
                 fingerprint: dict | None = None, z_lidar: np.ndarray | None = None):
        if resume and work_dir is None:
            raise ConfigError("resume: needs a work directory (--work-dir) holding the checkpoint")
        if data.num_query < 1:
            raise HndrError("frames: no query frame selected")
        self.data = data
        self.cfg = cfg
        self.seed = int(seed)
        self.work_dir = Path(work_dir) if work_dir is not None else None
        self.progress = progress
        self.fingerprint = dict(fingerprint or {})
        self.device = data.images.device
        need = cfg.train.patch_size + 1 + 2 * int(math.ceil(cfg.patch_margin))
        if min(data.shape) < need:
            raise ConfigError(f"train.patch_size: {cfg.train.patch_size} needs images of at "
                              f"least {need} px, the working size is {data.shape}")
        dtype = data.K.dtype
        conf0 = initial_confidence(data.image_ref, cfg.confidence)
        sig = pose_prior_sigmas(data, cfg) if cfg.train.refine_poses else None
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.model = DepthModel(cfg, conf0, sig).to(self.device, dtype)
        pose_ids = ({id(p) for p in self.model.pose_delta}
                    if self.model.pose_delta is not None else set())
        params = [p for p in self.model.parameters() if p.requires_grad and id(p) not in pose_ids]
        groups: list[dict] = [{"params": params, "lr": cfg.train.lr}]
        if self.model.pose_delta is not None:
            groups.append({"params": list(self.model.pose_delta)[1:], "lr": cfg.train.pose_lr})
        self.optimizer = torch.optim.Adam(groups, lr=cfg.train.lr)
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer,
                                                                gamma=cfg.train.lr_decay)
        self.win_offsets = window_offsets(cfg.train.patch_size, data.shape[1], self.device)
        K = cfg.train.patch_size
        if cfg.train.loss_weights == "uniform":   # nn.MSELoss over the whole patch
            self.weights = torch.full((K * K,), 1.0 / (K * K), dtype=dtype, device=self.device)
        else:
            self.weights = patch_weight_tensor(K, cfg.train.patch_sigma, self.device, dtype)
        # no gauge in the no-LiDAR ablation: it would bring the LiDAR back in
        self.gauge = (cfg.train.refine_poses and cfg.train.pose_scale_gauge
                      and cfg.train.lidar_init == "lidar")
        self.z_lidar = z_lidar
        if self.gauge:
            self.gauge_u, self.gauge_v, self.gauge_z = gauge_pixels(data, cfg, conf0, z_lidar)
        #: ``train.lidar_weight = "measured"``: the measurement (``None`` before it,
        #: or where it found too few pixels) and its per-pixel weight map.
        self.lidar_likelihood: LidarLikelihood | None = None
        self.lidar_measured = False
        self.alpha_map: torch.Tensor | None = None
        self.epoch = 0
        self.history: list[dict] = []
        if resume:
            self._try_resume()
        elif self.checkpoint_path is not None and self.checkpoint_path.exists():
            warnings.warn(f"work_dir: {self.checkpoint_path} exists and will be replaced "
                          "(pass --resume to continue it)", stacklevel=2)

    # ------------------------------------------------------------ checkpoints
    @property
    def checkpoint_path(self) -> Path | None:
        return self.work_dir / CHECKPOINT_NAME if self.work_dir is not None else None

    def state(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "epoch": self.epoch,
            "seed": self.seed,
            "config": self.cfg.model_dict(),
            "fingerprint": self.fingerprint,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "history": self.history,
            "lidar_measured": self.lidar_measured,
            "lidar_likelihood": (self.lidar_likelihood.state()
                                 if self.lidar_likelihood is not None else None),
        }

    def save_checkpoint(self) -> None:
        """Write ``checkpoint.pt`` atomically (temp file, then ``os.replace``)."""
        if self.checkpoint_path is None:
            return
        with atomic_path(self.checkpoint_path, suffix=".pt") as tmp:
            torch.save(self.state(), tmp)

    def _try_resume(self) -> None:
        path = self.checkpoint_path
        assert path is not None  # __init__ refuses resume without a work_dir
        if not path.exists():
            warnings.warn(f"resume: no checkpoint in {self.work_dir}; starting from scratch", stacklevel=2)
            return
        try:
            state = torch.load(path, map_location=self.device, weights_only=True)
        except Exception as exc:  # corrupt or foreign file: say so in one line
            raise HndrError(f"{path}: cannot read checkpoint ({exc.__class__.__name__})") from None
        _check_checkpoint_structure(state, path)
        if state.get("version") != CHECKPOINT_VERSION:
            raise HndrError(f"{path}: checkpoint version {state.get('version')} is not supported")
        if not _same_config(state.get("config"), self.cfg.model_dict()):
            raise ConfigError(f"{path}: checkpoint was trained with a different config; "
                              "use the same preset/config or another --work-dir")
        if state.get("fingerprint") != self.fingerprint:
            raise ConfigError(f"{path}: checkpoint belongs to another bundle or frame selection")
        if state.get("seed") != self.seed:
            raise ConfigError(f"{path}: checkpoint used seed {state.get('seed')}, not {self.seed}")
        try:
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
        except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
            raise HndrError(f"{path}: checkpoint does not fit this model ({first})") from None
        self.epoch = state["epoch"]
        self.history = list(state["history"])
        measured = state.get("lidar_measured", False)
        if not isinstance(measured, bool):
            raise HndrError(f"{path}: checkpoint 'lidar_measured' is not true or false")
        self.lidar_measured = measured
        lik = state.get("lidar_likelihood")
        if lik is not None:
            self.lidar_likelihood = LidarLikelihood.from_state(lik)
            self.alpha_map = self._alpha_map(self.lidar_likelihood)

    def write_loss_log(self) -> None:
        if self.work_dir is None or not self.cfg.runtime.log_csv or not self.history:
            return
        buf = io.StringIO()
        keys = list(self.history[0].keys())
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(self.history)
        with atomic_open(self.work_dir / LOSS_LOG_NAME, "w") as f:
            f.write(buf.getvalue())

    # --------------------------------------------------------------- training
    @torch.no_grad()
    def apply_scale_gauge(self) -> dict:
        """Set the path scale from the LiDAR and, with ``train.pose_gauge =
        "scale_gamma"``, take the rotations back along the inverse-depth mode (the
        explicit solver's gauge, :func:`hndr_classic.explicit.poses.split_gauge`).

        The model's depth on the textured gauge pixels (photometry sets it: the
        LiDAR term is ~100x weaker there) against the LiDAR gives ``s_lidar``
        (:func:`~hndr_classic.explicit.poses.lidar_scale`, share 1); the current
        path scale relative to the stored one is ``s_path`` (the corrections
        carry none of it, :func:`project_out_path_scale`). The LiDAR sees only
        the sum of two moves that leave the images unchanged: the path scale and
        the rotations' position along the inverse-depth mode
        (:func:`rotation_mode_state`). The scale-only gauge (``"scale"``) divides
        the path by the inverse-variance log mean of ``s_lidar`` and ``s_path``;
        the two-mode one splits the LiDAR's disagreement between the two moves by
        their priors, so rotations that have slid along the mode to follow the
        LiDAR (the per-step corrections cannot change the path scale, the
        rotations can) are moved back and the path scale takes it up. The depth
        is not changed here: the MLP follows the new poses in the next steps (at
        the median depth the photometric depth changes by about ``u + v``, which
        is the LiDAR's disagreement, as with the scale-only gauge).

        Returns
        -------
        row : dict
            ``lidar_scale``, ``path_scale`` (after the update) and, with the
            two-mode gauge, ``mode_before`` (the rotations' position along the
            mode in relative depth, ``a = gamma z_med``) and ``mode_after``
            (``a + v``, the same after the update) for the loss log.
        """
        t = self.cfg.train
        bands = band_weights(self.cfg, self.epoch, self.device)
        was_training = self.model.training
        self.model.eval()
        z, _ = query_depth(self.model, self.data, self.cfg, self.gauge_u, self.gauge_v,
                           self.gauge_z, bands=bands)
        self.model.train(was_training)
        z_np = z.double().cpu().numpy()
        zl_np = self.gauge_z.double().cpu().numpy()
        s_l = lidar_scale(z_np, zl_np, np.ones_like(z_np))
        s_p = float(self.model.path_scale)
        two_mode = t.pose_gauge == "scale_gamma"
        gamma, sigma_gamma = (rotation_mode_state(self.model, self.data) if two_mode
                              else (0.0, math.inf))
        ok = np.isfinite(z_np)
        z_med = float(np.median(z_np[ok])) if ok.any() else 1.0
        u, v = split_gauge(math.log(s_l), math.log(s_p), gamma * z_med, t.lidar_scale_sigma,
                           t.pose_sigma_t_frac, sigma_gamma * z_med)
        g = math.exp(u)
        self.model.path_scale.div_(g)
        row = {"lidar_scale": s_l, "path_scale": float(self.model.path_scale)}
        if two_mode:
            # the mode's rotation per unit gamma follows the translations just rescaled
            apply_rotation_mode(self.model, self.data, v / (z_med / g))
            row["mode_before"] = gamma * z_med
            row["mode_after"] = rotation_mode_state(self.model, self.data)[0] * z_med / g
        return row

    # ---------------------------------------------------- the LiDAR's likelihood
    def _phone_depth_maps(self) -> tuple[np.ndarray, float, np.ndarray]:
        """``Z_avg`` on the working grid, the phone depth's edge blur there (pixels,
        measured on the reference's phone depth, 2 depth cells where it has no edge)
        and its variance over that footprint (m^2, (H, W))."""
        import cv2

        from hndr_classic.explicit.uncertainty import lidar_local_variance
        from hndr_classic.lidar import edge_blur_sigma_px

        H, W = self.data.shape
        h, w = self.data.depth_shape
        z: np.ndarray
        if self.z_lidar is not None:
            z = np.asarray(self.z_lidar, np.float32)
            if z.shape != (H, W):
                z = np.asarray(cv2.resize(z, (W, H), interpolation=cv2.INTER_AREA))
        else:
            z = np.asarray(cv2.resize(self.data.depths[0].reshape(h, w).cpu().numpy(), (W, H),
                                      interpolation=cv2.INTER_LINEAR))
        blur = edge_blur_sigma_px(self.data.depths[0].reshape(h, w).cpu().numpy())
        blur_px = (2.0 if blur is None else blur) * W / w
        return z.astype(np.float64), blur_px, lidar_local_variance(z, blur_px)

    def _alpha_map(self, lik: LidarLikelihood, blur_var: np.ndarray | None = None
                   ) -> torch.Tensor:
        """The per-pixel weight of ``lik`` as a flat working-grid tensor (``blur_var``
        from :meth:`_phone_depth_maps` where the caller has it)."""
        from hndr_neural.lidar_likelihood import alpha_map

        if blur_var is None:
            _, _, blur_var = self._phone_depth_maps()
        a = alpha_map(lik, blur_var, self.cfg.train.alpha, self.cfg.train.lidar_floor)
        return torch.from_numpy(a.reshape(-1)).to(self.device, self.data.K.dtype)

    def _frame_scores(self, u, v, z, row: int):
        """Patch MSE ``e_q`` (loss units) of reference pixels ``u, v`` at depth ``z``
        in query row ``row`` and its derivative ``b_q = d e_q / dz`` along the
        reference ray (global-shutter geometry), with the validity mask."""
        data, K = self.data, self.cfg.train.patch_size
        with torch.no_grad():
            T_qr, _ = relative_poses(self.model, data, row)
            patch_r, valid_r = sample_patches_window(data.images[0], data.shape, u, v, K,
                                                     self.win_offsets)
        dz = torch.zeros_like(z, requires_grad=True)
        with torch.enable_grad():
            points_q = transform_points(T_qr.detach(), unproject(u, v, z + dz, data.K[0]))
            uq, vq = project(points_q, data.K[row])
            patch_q, valid_q = sample_patches_window(data.images[row], data.shape, uq, vq, K,
                                                     self.win_offsets)
            e = weighted_patch_ssd(patch_q, patch_r, self.weights) * (1.0 / (3 * 255.0**2))
            (b,) = torch.autograd.grad(e.sum(), dz)
        return e.detach(), b.detach(), valid_r & valid_q & (points_q[:, 2].detach() > 0)

    def _measurement_pixels(self, z_work: np.ndarray, blur_px: float):
        """The scale gauge's textured reference pixels (:func:`gauge_pixels`) away
        from depth edges (:func:`~hndr_neural.lidar_likelihood.edge_pixels`):
        ``u, v`` and ``Z_avg`` there, (P,) tensors."""
        from hndr_neural.lidar_likelihood import edge_pixels

        conf0 = initial_confidence(self.data.image_ref, self.cfg.confidence)
        u, v, zl = gauge_pixels(self.data, self.cfg, conf0, self.z_lidar)
        far = ~edge_pixels(z_work, blur_px)[v.long().cpu().numpy(), u.long().cpu().numpy()]
        keep = torch.from_numpy(far).to(u.device)
        return u[keep], v[keep], zl[keep]

    def measure_lidar_likelihood(self, max_frames: int = 6) -> LidarLikelihood | None:
        """Measure what ``train.lidar_weight = "measured"`` needs and set the weight
        map (:mod:`hndr_neural.lidar_likelihood`).

        On the textured reference pixels away from depth edges
        (:meth:`_measurement_pixels`): the phone depth's error against the model's
        depth; on up to ``max_frames`` evenly spread query frames, the median
        frame-averaged patch MSE and the frames' score correlation. ``None`` (and
        ``alpha`` stays) where fewer than 100 pixels qualify.
        """
        from hndr_neural.lidar_likelihood import (
            MIN_PIXELS, effective_frames, frame_score_correlation, phone_depth_sigma)

        self.lidar_measured = True
        data, cfg = self.data, self.cfg
        z_work, blur_px, blur_var = self._phone_depth_maps()
        u, v, zl = self._measurement_pixels(z_work, blur_px)
        if u.numel() < MIN_PIXELS:
            return None
        was_training = self.model.training
        self.model.eval()
        with torch.no_grad():
            z, _ = query_depth(self.model, data, cfg, u, v, zl,
                               bands=band_weights(cfg, self.epoch, self.device))
        self.model.train(was_training)
        sigma_l = phone_depth_sigma(
            z.double().cpu().numpy(), zl.double().cpu().numpy(),
            pixels=(v.long().cpu().numpy(), u.long().cpu().numpy(), data.shape),
            trend_degree=cfg.train.lidar_noise_trend_degree)
        nq = data.num_query
        rows = sorted({1 + round(i * (nq - 1) / max(max_frames - 1, 1))
                       for i in range(min(max_frames, nq))})
        es, bs, oks = zip(*(self._frame_scores(u, v, z, r) for r in rows))
        ok = torch.stack(oks).all(dim=0)
        if sigma_l is None or not sigma_l > 0 or int(ok.sum()) < MIN_PIXELS:
            return None
        (h, w), (H, W) = data.depth_shape, data.shape
        # the blur footprint's depth cells, in working pixels
        footprint = 2.0 * math.pi * (blur_px * w / W) ** 2 * (H * W) / (h * w)
        sigma_e2 = float(torch.stack(es)[:, ok].mean(dim=0).median())
        rho = frame_score_correlation(list(bs), list(oks))
        q_eff = effective_frames(nq, rho)
        alpha_flat = sigma_e2 / (q_eff * footprint * sigma_l ** 2)
        lik = LidarLikelihood(sigma_e2=sigma_e2, sigma_l_m=sigma_l, rho=rho, q_eff=q_eff,
                              footprint_px=footprint, blur_px=blur_px,
                              alpha_flat=max(alpha_flat, cfg.train.alpha), pixels=int(ok.sum()))
        self.lidar_likelihood = lik
        self.alpha_map = self._alpha_map(lik, blur_var)
        return lik

    def optimisation_step(self, row: int, gen: torch.Generator,
                          bands: torch.Tensor | None = None) -> StepResult | None:
        """One step on query row ``row``: the loss (:func:`training_step`), its
        gradient, the optimiser's update and, with the scale gauge, the path scale
        projected out of the pose corrections. ``None`` (nothing updated) when no
        sample stayed inside both images."""
        res = training_step(self.model, self.data, row, self.cfg, gen, self.weights,
                            self.win_offsets, bands, self.alpha_map)
        if res is None:
            return None
        self.optimizer.zero_grad(set_to_none=True)
        res.loss.backward()
        self.optimizer.step()
        if self.gauge:
            project_out_path_scale(self.model, self.data)
        return res

    def train_epoch(self) -> dict:
        """One pass over the query frames (batch 1), then the median filter of ``C``
        and the learning-rate decay."""
        cfg = self.cfg
        t0 = time.perf_counter()
        if (cfg.train.lidar_weight == "measured" and cfg.train.lidar_init == "lidar"
                and not self.lidar_measured
                and self.epoch >= round(cfg.train.lidar_weight_start * cfg.train.epochs)):
            self.measure_lidar_likelihood()
        gen = epoch_generator(self.seed, self.epoch)
        nq = self.data.num_query
        order = (torch.randperm(nq, generator=gen) if cfg.train.shuffle
                 else torch.arange(nq)) + 1
        lr = self.optimizer.param_groups[0]["lr"]
        zero = torch.zeros((), dtype=self.data.K.dtype, device=self.device)
        photo_sum, lidar_sum, loss_sum, steps = zero.clone(), zero.clone(), zero.clone(), 0
        self.model.train()
        bands = band_weights(cfg, self.epoch, self.device)
        for row in order.tolist():
            res = self.optimisation_step(row, gen, bands)
            if res is None:
                continue
            photo_sum += res.photometric
            lidar_sum += res.lidar
            loss_sum += res.loss.detach()
            steps += 1
        if cfg.confidence.median_size > 1 and cfg.confidence.learnable:
            with torch.no_grad():
                self.model.confidence.copy_(
                    median_filter(self.model.confidence, cfg.confidence.median_size,
                                  padding=cfg.confidence.median_padding))
        gauge_row = self.apply_scale_gauge() if self.gauge else {}
        self.scheduler.step()
        n = max(steps, 1)
        photometric = float(photo_sum)
        lidar = float(lidar_sum)
        self.epoch += 1
        row = {
            "epoch": self.epoch,
            "photometric": photometric / n,
            "lidar": lidar / n,
            # what the steps minimised: the (robust) photometric term, the (measured)
            # LiDAR term and, with refine_poses, the pose prior
            "total": float(loss_sum) / n,
            "lr": lr,
            "steps": steps,
            "seconds": time.perf_counter() - t0,
            **gauge_row,
        }
        if cfg.train.lidar_weight == "measured":   # the same columns in every row
            lik = self.lidar_likelihood
            row.update(lik.as_row() if lik is not None else
                       {"lidar_sigma_mm": math.nan, "alpha_measured": math.nan,
                        "frame_rho": math.nan})
        self.history.append(row)
        return row

    def train(self, epochs: int | None = None,
              on_epoch_end: Callable[[Trainer], None] | None = None) -> list[dict]:
        """Train until ``epochs`` (default ``cfg.train.epochs``) epochs are complete.

        Parameters
        ----------
        epochs : int, optional
        on_epoch_end : callable, optional
            Called with the trainer after each epoch's checkpoint (tests use it to
            interrupt a run).

        Returns
        -------
        history : list of dict
            One row per completed epoch (photometric, lidar, total, lr, seconds).
        """
        total = self.cfg.train.epochs if epochs is None else int(epochs)
        det_prev = torch.are_deterministic_algorithms_enabled()
        use_det = self.cfg.runtime.deterministic and self.device.type == "cpu"
        if use_det:
            torch.use_deterministic_algorithms(True)
        threads_prev = torch.get_num_threads()
        if self.device.type == "cpu":
            torch.set_num_threads(cpu_threads(self.cfg.runtime.num_threads))
        try:
            bar = progress_bar(range(self.epoch, total), desc="neural", unit="epoch",
                               enable=self.progress, total=max(total - self.epoch, 0),
                               initial=0)
            for _ in bar:
                row = self.train_epoch()
                if hasattr(bar, "set_postfix"):
                    bar.set_postfix(photo=f"{row['photometric']:.3e}",
                                    lidar=f"{row['lidar']:.2e}", lr=f"{row['lr']:.1e}")
                last = self.epoch == total
                if last or self.epoch % self.cfg.runtime.checkpoint_every == 0:
                    self.save_checkpoint()
                    self.write_loss_log()
                if on_epoch_end is not None:
                    on_epoch_end(self)
        finally:
            if use_det and not det_prev:
                torch.use_deterministic_algorithms(False)
            torch.set_num_threads(threads_prev)
        return self.history

    # ---------------------------------------------------------- reconstruction
    @torch.no_grad()
    def reconstruct(self, z_init: np.ndarray, chunk: int | None = None,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Query the model on the reference grid (paper "Final reconstruction"):
        inputs are the pixel, ``Z_avg`` and ``I_r``.

        ``recon.grid = "pixels"``: every pixel of ``z_init``'s grid; ``"notebook"``:
        the public notebook's ``recon.rows x recon.cols`` corner-aligned grid over
        the working image, resized (bilinear, corner-aligned) to ``z_init``'s size.
        ``recon.jitter`` adds the training jitter to the MLP's pixel inputs, as the
        code's every forward pass does (seeded by the run's seed).

        Parameters
        ----------
        z_init : (H0, W0) array
            ``Z_avg`` at the bundle's image size (any size works; pixels are mapped
            to the working grid with the area alignment).
        chunk : int, optional
            Pixels per MLP call (default ``cfg.runtime.recon_chunk``).

        Returns
        -------
        depth : (H0, W0) float32 array
            ``max(Z_avg + relu(C) dz, z_min)``.
        confidence : (H0, W0) float32 array
            ``relu(C) / max(relu(C))`` in [0, 1].
        offset : (H0, W0) float32 array
            ``depth - z_init`` (``relu(C) dz`` unless clamped), metres.
        """
        return reconstruct_depth(self.model, self.data, z_init, self.cfg, chunk,
                                 seed=self.seed,
                                 bands=band_weights(self.cfg, self.epoch, self.device))


def gauge_pixels(data: FrameData, cfg: NeuralConfig, texture: np.ndarray,
                 z_lidar: np.ndarray | None = None,
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The scale gauge's reference pixels and their LiDAR depth.

    Pixels (working grid, inside the patch margin) whose texture (the confidence
    initialisation, from the image alone) is at least half its maximum: there
    the photometry sets the depth. At most ``train.gauge_pixels`` of them, evenly
    strided in raster order.

    Parameters
    ----------
    data : FrameData
    cfg : NeuralConfig
    texture : (H, W) array
        The confidence initialisation at the working size.
    z_lidar : (H0, W0) array, optional
        ``Z_avg`` at the bundle's image size (sampled area-aligned); default the
        reference frame's phone depth.

    Returns
    -------
    u, v : (P,) tensors
        Working-grid pixel centres.
    z : (P,) tensor
        LiDAR depth there, metres.
    """
    H, W = data.shape
    tex = np.asarray(texture, np.float64)
    tex = tex - tex.min()
    m = int(math.ceil(cfg.patch_margin))
    inner = np.zeros((H, W), bool)
    inner[m:H - m, m:W - m] = True
    ok = inner & (tex >= 0.5 * tex.max()) if tex.max() > 0 else inner
    idx = np.flatnonzero(ok)
    n = cfg.train.gauge_pixels
    if idx.size > n:
        idx = idx[np.linspace(0, idx.size - 1, n).round().astype(np.int64)]
    dev, dtype = data.images.device, data.K.dtype
    u = torch.from_numpy((idx % W).astype(np.float64)).to(dev, dtype)
    v = torch.from_numpy((idx // W).astype(np.float64)).to(dev, dtype)
    if z_lidar is None:
        ud, vd = image_to_depth_grid(u, v, data.shape, data.depth_shape)
        z, _ = bilinear_sample(data.depths[0], data.depth_shape, ud, vd)
    else:
        zl = np.asarray(z_lidar, np.float32)
        H0, W0 = zl.shape
        s = H / H0
        flat = torch.from_numpy(np.ascontiguousarray(zl)).reshape(-1).to(dev, dtype)
        z, _ = bilinear_sample(flat, (H0, W0), (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5)
    return u, v, z


def query_depth(model: DepthModel, data: FrameData, cfg: NeuralConfig, uw: torch.Tensor,
                vw: torch.Tensor, z: torch.Tensor, jitter: torch.Tensor | None = None,
                bands: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's depth at reference pixels (the reconstruction's query).

    Parameters
    ----------
    uw, vw : (P,) tensors
        Working-grid reference pixels.
    z : (P,) tensor
        Input depth (``Z_avg``) there.
    jitter : (2, P) tensor, optional
        Added to the MLP's pixel inputs (``recon.jitter``).

    Returns
    -------
    depth : (P,) tensor
        ``max(z + relu(C) dz, z_min)``.
    confidence : (P,) tensor
        ``relu(C)`` there.
    """
    if cfg.train.out_of_bounds == "zero":
        rgb = sample_patches_zero_padded(data.images[0], data.shape, uw, vw, 1)[0][:, 0]
    else:
        rgb, _ = bilinear_sample(data.images[0], data.shape, uw, vw)
    un, vn = uw, vw
    if jitter is not None:
        un, vn = uw + jitter[0], vw + jitter[1]
    un, vn = normalise_pixels(un, vn, data.shape, cfg.model.coord_norm)
    inputs = torch.stack([un, vn, z], dim=-1)
    c = model.confidence_at(uw, vw)
    dz = model.mlp(inputs, rgb / 255.0 if cfg.model.use_rgb else None, bands)
    if cfg.model.use_offsets:
        zn = torch.clamp(z + c * dz, min=cfg.train.min_depth)
    else:
        zn = torch.clamp(dz, min=cfg.train.min_depth)
    return zn, c


@torch.no_grad()
def reconstruct_depth(model: DepthModel, data: FrameData, z_init: np.ndarray,
                      cfg: NeuralConfig, chunk: int | None = None, seed: int = 0,
                      bands: torch.Tensor | None = None):
    """See :meth:`Trainer.reconstruct`."""
    model.eval()
    dev = data.images.device
    dtype = data.K.dtype
    H0, W0 = z_init.shape
    H, W = data.shape
    s = H / H0
    rc = cfg.recon
    notebook = rc.grid == "notebook"
    R_out, C_out = (rc.rows, rc.cols) if notebook else (H0, W0)
    chunk = int(chunk or cfg.runtime.recon_chunk)
    rows_per_chunk = max(1, chunk // C_out)
    z_all = torch.from_numpy(np.ascontiguousarray(z_init, dtype=np.float32))
    z_flat = z_all.reshape(-1).to(dev, dtype)
    if model.conf_sample == "point":
        cmax = float(torch.relu(model.confidence).max())
    else:   # the patch average's own maximum is what scales the output map
        cmax = -1.0
    depth = np.empty((R_out, C_out), np.float32)
    conf = np.empty((R_out, C_out), np.float32)
    if notebook:   # torch.linspace(0, W-1, cols): the code's get_visualization grid
        cols = torch.linspace(0, W - 1, C_out, dtype=torch.float64).to(dev, dtype)
        all_rows = torch.linspace(0, H - 1, R_out, dtype=torch.float64).to(dev, dtype)
    else:
        cols = ((torch.arange(W0, dtype=torch.float64) + 0.5) * s - 0.5).to(dev, dtype)
        all_rows = ((torch.arange(H0, dtype=torch.float64) + 0.5) * s - 0.5).to(dev, dtype)
    gen = epoch_generator(seed, -1) if rc.jitter else None
    for r0 in range(0, R_out, rows_per_chunk):
        r1 = min(R_out, r0 + rows_per_chunk)
        vw, uw = torch.meshgrid(all_rows[r0:r1], cols, indexing="ij")
        uw = uw.reshape(-1)
        vw = vw.reshape(-1)
        if notebook:   # Z_avg sampled at the grid points (its pixels are area-aligned)
            z, _ = bilinear_sample(z_flat, (H0, W0), (uw + 0.5) / s - 0.5, (vw + 0.5) / s - 0.5)
        else:
            z = z_flat[r0 * W0:r1 * W0]
        jit = None
        if gen is not None:
            jit = (torch.randn((2, uw.numel()), generator=gen, dtype=torch.float64)
                   * cfg.train.jitter_px).to(dev, dtype)
        zn, c = query_depth(model, data, cfg, uw, vw, z, jit, bands)
        depth[r0:r1] = zn.reshape(r1 - r0, C_out).float().cpu().numpy()
        conf[r0:r1] = c.reshape(r1 - r0, C_out).float().cpu().numpy()
    if cmax < 0:
        cmax = float(conf.max())
    conf = conf / cmax if cmax > 0 else conf
    if (R_out, C_out) != (H0, W0):
        depth = _resize_corner_aligned(depth, (H0, W0))
        conf = _resize_corner_aligned(conf, (H0, W0))
    offset = (depth - np.asarray(z_init, np.float32)).astype(np.float32)
    return depth, np.clip(conf, 0.0, 1.0), offset


def _resize_corner_aligned(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize with ``align_corners=True`` (the grid's first and last samples
    sit on the first and last pixel centres), (H, W) float32."""
    t = torch.from_numpy(np.ascontiguousarray(a, np.float32))[None, None]
    out = torch.nn.functional.interpolate(t, size=shape, mode="bilinear", align_corners=True)
    return out[0, 0].numpy()


def finite_or_nan(x: float) -> float:
    return x if math.isfinite(x) else float("nan")
