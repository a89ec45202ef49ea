"""The implicit depth model: NeRF positional encoding, the offset MLP, and the
explicit learnable confidence map with its texture-based initialisation.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from hndr_classic.errors import ConfigError
from hndr_neural.config import ConfidenceConfig, ModelConfig


def positional_encoding(p: torch.Tensor, num_freqs: int, include_input: bool = True,
                        with_pi: bool = True,
                        band_weights: torch.Tensor | None = None) -> torch.Tensor:
    """NeRF encoding ``gamma(p)`` of every coordinate (paper Eq. positional_encoding).

    Parameters
    ----------
    p : (..., D) tensor
    num_freqs : int
        ``L``: frequencies ``2^0 w .. 2^(L-1) w``.
    include_input : bool
        Prepend the raw coordinates (the public code does).
    with_pi : bool
        ``w = pi`` (the paper's equation) or ``w = 1`` (the public code's
        ``PositionalEncoding``).
    band_weights : (L,) tensor, optional
        Multiplies the sin/cos pair of each frequency (coarse-to-fine schedules);
        ``None`` = all ones.

    Returns
    -------
    encoded : (..., D * (2 L + include_input)) tensor
        ``[p, sin(2^0 w p), cos(2^0 w p), ..., sin(2^(L-1) w p), cos(...)]``, the
        sin/cos of one frequency next to each other, coordinates fastest.
    """
    parts = [p] if include_input else []
    if num_freqs > 0:
        freqs = 2.0 ** torch.arange(num_freqs, dtype=p.dtype, device=p.device)
        if with_pi:
            freqs = freqs * math.pi
        x = p[..., None, :] * freqs[:, None]               # (..., L, D)
        sc = torch.stack([torch.sin(x), torch.cos(x)], dim=-2)   # (..., L, 2, D)
        if band_weights is not None:
            sc = sc * band_weights.to(sc.dtype)[:, None, None]
        parts.append(sc.reshape(*p.shape[:-1], -1))
    return torch.cat(parts, dim=-1)


def normalise_pixels(u: torch.Tensor, v: torch.Tensor, shape: tuple[int, int],
                     mode: str = "wh") -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates as the MLP sees them.

    Parameters
    ----------
    u, v : (...) tensors
        Column and row, pixels.
    shape : (H, W)
    mode : str
        ``"wh"``: ``(u / (W-1), v / (H-1))``, both in [0, 1]. ``"code"``: the
        public code's ``(u / (H-1), v / (W-1))`` (its divisor tensor is
        ``[H-1, W-1]`` against ``(x, y)`` rows).

    Returns
    -------
    un, vn : (...) tensors
    """
    H, W = shape
    if mode == "code":
        return u / (H - 1), v / (W - 1)
    return u / (W - 1), v / (H - 1)


def encoding_dim(cfg: ModelConfig) -> int:
    """Number of MLP inputs: ``3 (2L + 1)`` (+3 with RGB)."""
    return 3 * (2 * cfg.num_freqs + int(cfg.include_input)) + (3 if cfg.use_rgb else 0)


class OffsetMLP(nn.Module):
    """``dz = f(gamma(x), gamma(y), gamma(z), r, g, b)``: first layer, ``hidden_layers``
    hidden layers of ``hidden_width`` with ReLU, and a linear output (Xavier-normal
    weights as in the public code; biases zero or, ``bias_init = "default"``,
    PyTorch's default uniform initialisation, which the code leaves in place).

    Parameters
    ----------
    cfg : ModelConfig
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        width = cfg.hidden_width
        layers: list[nn.Module] = [nn.Linear(encoding_dim(cfg), width), nn.ReLU()]
        for _ in range(cfg.hidden_layers):
            layers += [nn.Linear(width, width), nn.ReLU()]
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)
        for m in self.net:
            if isinstance(m, nn.Linear):
                nn.init.xavier_normal_(m.weight)
                if cfg.bias_init == "zero":
                    nn.init.zeros_(m.bias)

    def forward(self, points: torch.Tensor, rgb: torch.Tensor | None = None,
                band_weights: torch.Tensor | None = None) -> torch.Tensor:
        """Depth offsets.

        Parameters
        ----------
        points : (M, 3) tensor
            Normalised reference pixel (:func:`normalise_pixels`) and depth (m).
        rgb : (M, 3) tensor in [0, 1], optional (required when ``use_rgb``)
        band_weights : (L,) tensor, optional
            Coarse-to-fine weights of the encoding's frequencies.

        Returns
        -------
        dz : (M,) tensor, metres (before the confidence weight)
        """
        x = positional_encoding(points, self.cfg.num_freqs, self.cfg.include_input,
                                self.cfg.pe_pi, band_weights)
        if self.cfg.use_rgb:
            assert rgb is not None, "model.use_rgb: forward needs rgb"
            x = torch.cat([x, rgb], dim=-1)
        return self.net(x)[..., 0]


# ----------------------------------------------------------------- confidence
def _gaussian_kernel_1d(taps: int, sigma: float) -> np.ndarray:
    r = (taps - 1) / 2.0
    x = np.arange(taps, dtype=np.float64) - r
    g = np.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def texture_confidence(image_ref: np.ndarray, cfg: ConfidenceConfig,
                       full_rows: int = 1920) -> np.ndarray:
    """The public code's initial confidence: high where the image has texture.

    Steps: grey image in [0, 1]; absolute response of the 3x3 "8 minus neighbours"
    edge filter; ``p x p`` max-pool; Gaussian blur (``blur_taps``, ``blur_sigma`` in
    pooled pixels); upsampling back; ``eps + scale * E / max(E)``. With
    ``cfg.pool_scaling`` the pool factor ``cfg.pool`` is defined at 1920 rows and
    scaled with the image (``max(1, round(pool * H / 1920))``) so a reduced-size
    bundle gets a map of the same extent in the scene.

    ``cfg.init_borders = "reflect"``: same-size filters with reflected borders, a
    ceil max-pool and bilinear upsampling. ``"valid"`` (the public code): the edge
    filter and the blur are unpadded (each map shrinks), the pool floors, and the
    smaller map is stretched back to ``H x W`` with nearest-neighbour sampling
    (``F.interpolate``'s default), which shifts it by up to ~13 pooled pixels
    towards the bottom-right at the far border.

    Parameters
    ----------
    image_ref : (H, W, 3) uint8 array
    cfg : ConfidenceConfig
    full_rows : int
        Rows at which ``cfg.pool`` is specified.

    Returns
    -------
    conf : (H, W) float32 array
    """
    H, W = image_ref.shape[:2]
    grey = image_ref.astype(np.float32).mean(axis=2) / 255.0
    kernel = -np.ones((3, 3), np.float32)
    kernel[1, 1] = 8.0
    valid = cfg.init_borders == "valid"
    pool = max(1, int(round(cfg.pool * H / full_rows))) if cfg.pool_scaling else cfg.pool
    g = _gaussian_kernel_1d(cfg.blur_taps, cfg.blur_sigma).astype(np.float32)
    if valid:
        return _texture_confidence_valid(grey, kernel, pool, g, cfg)
    edges = np.abs(cv2.filter2D(grey, -1, kernel, borderType=cv2.BORDER_REFLECT))
    if pool > 1:
        hp, wp = -(-H // pool), -(-W // pool)
        padded = np.zeros((hp * pool, wp * pool), np.float32)
        padded[:H, :W] = edges
        pooled = padded.reshape(hp, pool, wp, pool).max(axis=(1, 3))
    else:
        pooled = edges
    blurred = cv2.sepFilter2D(pooled, -1, g, g, borderType=cv2.BORDER_REFLECT)
    if blurred.shape != (H, W):
        blurred = cv2.resize(blurred, (W, H), interpolation=cv2.INTER_LINEAR)
    peak = float(blurred.max())
    if not peak > 1e-6:  # float noise of a flat image is ~1e-7 grey levels
        # No texture at all: nothing photometric to trust anywhere.
        return np.full((H, W), cfg.eps, np.float32)
    return (cfg.eps + cfg.scale * blurred / peak).astype(np.float32)


def _texture_confidence_valid(grey: np.ndarray, kernel: np.ndarray, pool: int,
                               g: np.ndarray, cfg: ConfidenceConfig) -> np.ndarray:
    """The public code's border handling (see :func:`texture_confidence`)."""
    H, W = grey.shape
    r = kernel.shape[0] // 2
    edges = np.abs(cv2.filter2D(grey, -1, kernel, borderType=cv2.BORDER_CONSTANT))
    edges = edges[r:H - r, r:W - r]                          # unpadded 3x3 filter
    hp, wp = edges.shape[0] // pool, edges.shape[1] // pool  # floor pooling
    pooled = edges[:hp * pool, :wp * pool].reshape(hp, pool, wp, pool).max(axis=(1, 3))
    t = len(g) // 2
    if hp <= 2 * t or wp <= 2 * t:
        raise ConfigError(f"confidence.init_borders: 'valid' needs a pooled map larger "
                          f"than the {len(g)}-tap blur, got {hp}x{wp} (use 'reflect')")
    blurred = cv2.sepFilter2D(pooled, -1, g, g, borderType=cv2.BORDER_CONSTANT)
    blurred = np.ascontiguousarray(blurred[t:hp - t, t:wp - t])
    # Nearest stretch as F.interpolate(mode="nearest"): source index floor(i * in / out).
    rows = (np.arange(H) * blurred.shape[0]) // H
    cols = (np.arange(W) * blurred.shape[1]) // W
    up = blurred[rows[:, None], cols[None, :]]
    peak = float(up.max())
    if not peak > 1e-6:
        return np.full((H, W), cfg.eps, np.float32)
    return (cfg.eps + cfg.scale * up / peak).astype(np.float32)


def initial_confidence(image_ref: np.ndarray, cfg: ConfidenceConfig) -> np.ndarray:
    """Initial ``C`` of the configured kind, (H, W) float32."""
    if cfg.init == "texture":
        return texture_confidence(image_ref, cfg)
    return np.full(image_ref.shape[:2], cfg.eps + cfg.scale, np.float32)


def median_filter(x: torch.Tensor, size: int, rows_per_chunk: int | None = None,
                  padding: str = "reflect") -> torch.Tensor:
    """``size x size`` median filter of a 2-D map, processed in row chunks so an
    11x11 filter of a 1920x1440 map needs ~100 MB.

    Parameters
    ----------
    x : (H, W) tensor
    size : int
        Odd; 1 or 0 returns ``x``.
    padding : str
        ``"reflect"`` (like ``scipy.ndimage.median_filter(mode="mirror")``) or
        ``"zero"`` (the public code's kornia-style filter, ``mode="constant"``):
        border windows hold zeros, so ``C`` is pulled down along the border and a
        corner pixel (``(r+1)^2`` of ``size^2`` values real, fewer than half) becomes 0.

    Returns
    -------
    filtered : (H, W) tensor
    """
    if size <= 1:
        return x
    r = size // 2
    H, W = x.shape
    if padding == "zero":
        padded = F.pad(x[None, None], (r, r, r, r), mode="constant", value=0.0)[0, 0]
    else:
        if H <= r or W <= r:
            return x  # too small to reflect; nothing meaningful to filter
        padded = F.pad(x[None, None], (r, r, r, r), mode="reflect")[0, 0]
    if rows_per_chunk is None:
        rows_per_chunk = max(1, (1 << 24) // max(1, W * size * size))
    if x.device.type == "cpu" and not (x.requires_grad and torch.is_grad_enabled()):
        return torch.from_numpy(_median_rows_numpy(padded.detach().numpy(), size,
                                                   rows_per_chunk))
    out = torch.empty_like(x)
    for r0 in range(0, H, rows_per_chunk):
        r1 = min(H, r0 + rows_per_chunk)
        block = padded[r0 : r1 + 2 * r]                     # (rows + 2r, W + 2r)
        win = block.unfold(0, size, 1).unfold(1, size, 1)  # (rows, W, size, size)
        out[r0:r1] = win.reshape(r1 - r0, W, size * size).median(dim=-1).values
    return out


def _median_rows_numpy(padded: np.ndarray, size: int, rows_per_chunk: int) -> np.ndarray:
    """The median filter's selection on a CPU: ``np.partition`` (introselect) is
    1.6x faster than ``torch.median`` over the last axis for an 11x11 window, with
    the same values (an odd window has one median).

    Parameters
    ----------
    padded : (H + 2r, W + 2r) array
    size : int
        Odd window size ``2r + 1``.
    rows_per_chunk : int

    Returns
    -------
    filtered : (H, W) array
    """
    r = size // 2
    H, W = padded.shape[0] - 2 * r, padded.shape[1] - 2 * r
    mid = (size * size) // 2
    out = np.empty((H, W), dtype=padded.dtype)
    for r0 in range(0, H, rows_per_chunk):
        r1 = min(H, r0 + rows_per_chunk)
        win = np.lib.stride_tricks.sliding_window_view(padded[r0 : r1 + 2 * r], (size, size))
        flat = win.reshape(r1 - r0, W, size * size)            # a copy, one chunk at a time
        out[r0:r1] = np.partition(flat, mid, axis=-1)[..., mid]
    return out
