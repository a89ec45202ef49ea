"""Differentiable torch versions of the shared projection chain and image sampling.

These are the numpy functions of :mod:`hndr_classic.geometry.projection` and
:mod:`hndr_classic.geometry.sampling` written with torch ops so that gradients flow
to depth; intrinsics and poses always come from the bundle (``bundle.K``,
``bundle.T_qry_from_ref``), never re-derived here, and ``tests/test_neural_geometry.py``
checks every function against its numpy counterpart.

Conventions (the project's): pixels ``(u, v)`` = (column, row), integer coordinates
at pixel centres, OpenCV camera axes, depth = camera z. Functions are dtype-generic
(float32 in training, float64 in the tests).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from hndr_classic.geometry.sampling import gaussian_patch_weights, patch_offsets


def unproject(u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor,
              K: torch.Tensor) -> torch.Tensor:
    """Lift pixels at known depth to camera points (paper Eq. 6).

    Parameters
    ----------
    u, v, depth : (...) tensors
    K : (3, 3) tensor

    Returns
    -------
    points_cam : (..., 3) tensor
    """
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return torch.stack([x * depth, y * depth, depth], dim=-1)


def ray_directions(u: torch.Tensor, v: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Rays with unit z through pixels: ``unproject(u, v, 1, K)``, (..., 3)."""
    return unproject(u, v, torch.ones_like(u), K)


def transform_points(T_b_from_a: torch.Tensor, points_a: torch.Tensor) -> torch.Tensor:
    """``R points_a + t`` for a (4, 4) transform and (..., 3) points."""
    return points_a @ T_b_from_a[:3, :3].T + T_b_from_a[:3, 3]


def project(points_cam: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective projection (paper Eq. 4).

    Parameters
    ----------
    points_cam : (..., 3) tensor
    K : (3, 3) tensor

    Returns
    -------
    u, v : (...) tensors
        Non-finite where ``z <= 0`` (the caller masks those).
    """
    z = points_cam[..., 2]
    u = K[0, 0] * points_cam[..., 0] / z + K[0, 2]
    v = K[1, 1] * points_cam[..., 1] / z + K[1, 2]
    return u, v


def in_bounds(u: torch.Tensor, v: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples have all four neighbours: ``0 <= u <= W-1``, ``0 <= v <= H-1``."""
    H, W = shape
    return (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)


def bilinear_sample(image_flat: torch.Tensor, shape: tuple[int, int], u: torch.Tensor,
                    v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear sampling at continuous coordinates, differentiable in ``u, v`` and,
    for a float image, in the image.

    The same arithmetic as :func:`hndr_classic.geometry.sampling.bilinear_sample`
    (coordinates clamped to the valid region, ``u0 = min(floor(u), W - 2)``), so the
    two agree to rounding. Gathering from a uint8 image and converting only the
    gathered values keeps full-resolution frames in memory as uint8.

    Parameters
    ----------
    image_flat : (H*W, C) or (H*W,) tensor
        Row-major pixels (``image.reshape(H*W, C)``), any dtype.
    shape : (H, W)
    u, v : (...) float tensors

    Returns
    -------
    values : (..., C) or (...) tensor of ``u``'s dtype
        Out-of-bounds samples hold the clamped (border) value; mask them with
        ``valid``.
    valid : (...) bool tensor
    """
    H, W = shape
    valid = in_bounds(u, v, shape)
    uc = torch.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0).clamp(0.0, W - 1)
    vc = torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0).clamp(0.0, H - 1)
    with torch.no_grad():
        u0 = torch.floor(uc).clamp_(max=max(W - 2, 0))
        v0 = torch.floor(vc).clamp_(max=max(H - 2, 0))
        iu0 = u0.long()
        iv0 = v0.long()
        iu1 = (iu0 + 1).clamp_(max=W - 1)
        iv1 = (iv0 + 1).clamp_(max=H - 1)
        i00 = (iv0 * W + iu0).reshape(-1)
        i01 = (iv0 * W + iu1).reshape(-1)
        i10 = (iv1 * W + iu0).reshape(-1)
        i11 = (iv1 * W + iu1).reshape(-1)
    fu = uc - u0
    fv = vc - v0
    dtype = u.dtype

    def take(idx):
        return image_flat.index_select(0, idx).to(dtype)

    lead = u.shape
    if image_flat.ndim == 2:
        C = image_flat.shape[1]
        fu_ = fu.reshape(-1, 1)
        fv_ = fv.reshape(-1, 1)
        out_shape = (*lead, C)
    else:
        fu_ = fu.reshape(-1)
        fv_ = fv.reshape(-1)
        out_shape = lead
    top = take(i00) * (1 - fu_) + take(i01) * fu_
    bot = take(i10) * (1 - fu_) + take(i11) * fu_
    out = top * (1 - fv_) + bot * fv_
    return out.reshape(out_shape), valid


def sample_patches(image_flat: torch.Tensor, shape: tuple[int, int], u: torch.Tensor,
                   v: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``K x K`` patches around continuous centres, one batched gather.

    Parameters
    ----------
    image_flat : (H*W, C) tensor
    shape : (H, W)
    u, v : (M,) tensors
        Patch centres.
    offsets : (K*K, 2) tensor
        ``(du, dv)`` from :func:`patch_offset_tensor` (row-major, aligned with the
        Gaussian weights).

    Returns
    -------
    patches : (M, K*K, C) tensor
    valid : (M, K*K) bool tensor
    """
    uu = u[:, None] + offsets[None, :, 0]
    vv = v[:, None] + offsets[None, :, 1]
    return bilinear_sample(image_flat, shape, uu, vv)


def window_offsets(patch_size: int, width: int, device=None) -> torch.Tensor:
    """Flat-index offsets of the ``(K+1) x (K+1)`` pixel window that holds every
    bilinear neighbour of a ``K x K`` patch, row-major, (``(K+1)**2``,) int64."""
    d = torch.arange(patch_size + 1, device=device)
    return (d[:, None] * width + d[None, :]).reshape(-1)


def _clamped_window(u: torch.Tensor, v: torch.Tensor, shape: tuple[int, int], patch_size: int,
                    win_offsets: torch.Tensor | None = None):
    """The ``(K+1)^2`` pixel window of each patch, its centre clamped inside.

    Returns
    -------
    valid : (M,) bool tensor
        The whole ``K x K`` patch lies inside ``[0, W-1] x [0, H-1]``.
    uc, vc : (M,) tensors
        Centres (non-finite -> 0) clamped so that the patch is inside.
    u0, v0 : (M,) tensors
        Integer part of the clamped centres (no gradient).
    idx : (M * (K+1)^2,) int64 tensor
        Flat indices of every patch's window, row-major.
    """
    H, W = shape
    r = (patch_size - 1) // 2
    valid = (u >= r) & (u <= W - 1 - r) & (v >= r) & (v <= H - 1 - r)
    uc = torch.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0).clamp(r, W - 1 - r)
    vc = torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0).clamp(r, H - 1 - r)
    with torch.no_grad():
        u0 = torch.floor(uc).clamp_(max=W - 2 - r)
        v0 = torch.floor(vc).clamp_(max=H - 2 - r)
        base = (v0.long() - r) * W + (u0.long() - r)
        if win_offsets is None:
            win_offsets = window_offsets(patch_size, W, u.device)
        idx = (base[:, None] + win_offsets[None, :]).reshape(-1)
    return valid, uc, vc, u0, v0, idx


def sample_patches_window(image_flat: torch.Tensor, shape: tuple[int, int], u: torch.Tensor,
                          v: torch.Tensor, patch_size: int,
                          win_offsets: torch.Tensor | None = None,
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Fast ``K x K`` patch sampling: one ``(K+1)^2`` window gather per patch.

    All samples of a patch share their fractional position (the offsets are whole
    pixels), so the four bilinear neighbours of every patch sample lie in one
    ``(K+1) x (K+1)`` window and the weights are computed once per patch: 3.4x fewer
    gathers and ``K^2`` fewer weight computations than :func:`sample_patches`, with
    the same values wherever the whole patch is valid (tested).

    Parameters
    ----------
    image_flat : (H*W, C) tensor
    shape : (H, W)
        Must be at least ``K + 1`` in both directions.
    u, v : (M,) tensors
        Patch centres.
    patch_size : int
        ``K``, odd.
    win_offsets : (``(K+1)**2``,) int64 tensor, optional
        :func:`window_offsets` for this image width (cached by callers).

    Returns
    -------
    patches : (M, K*K, C) tensor
        Row-major, aligned with :func:`patch_weight_tensor`. Patches that are not
        entirely inside the image hold values of a shifted window: mask them.
    valid : (M,) bool tensor
        The whole patch lies inside ``[0, W-1] x [0, H-1]``.
    """
    K = patch_size
    valid, uc, vc, u0, v0, idx = _clamped_window(u, v, shape, K, win_offsets)
    M = u.shape[0]
    C = image_flat.shape[1]
    win = image_flat.index_select(0, idx).to(u.dtype).view(M, K + 1, K + 1, C)
    out = interpolate_window(win, (uc - u0).view(M, 1, 1, 1), (vc - v0).view(M, 1, 1, 1))
    return out.reshape(M, K * K, C), valid


class _WindowBilinear(torch.autograd.Function):
    """:func:`interpolate_window` with its derivatives in ``fu, fv`` written out
    (the window is data without a gradient): autograd's two lerp backwards
    allocate four window-sized temporaries, these two; 1.4x faster forward and
    backward on a CPU (4096 patches of 11 x 11 x 3)."""

    @staticmethod
    def forward(ctx, win, fu, fv):
        rows = torch.lerp(win[:, :, :-1], win[:, :, 1:], fu)         # (M, K+1, K, C)
        out = torch.lerp(rows[:, :-1], rows[:, 1:], fv)              # (M, K, K, C)
        ctx.save_for_backward(win, rows, fv)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        win, rows, fv = ctx.saved_tensors
        grad_fu = grad_fv = None
        if ctx.needs_input_grad[2]:      # d out / d fv = rows[i+1] - rows[i]
            grad_fv = (grad_out * (rows[:, 1:] - rows[:, :-1])).sum(dim=(1, 2, 3))
            grad_fv = grad_fv.view_as(fv)
        if ctx.needs_input_grad[1]:      # d out / d fu = lerp_v of the u-differences
            du = win[:, :, 1:] - win[:, :, :-1]                      # (M, K+1, K, C)
            grad_fu = (grad_out * torch.lerp(du[:, :-1], du[:, 1:], fv)).sum(dim=(1, 2, 3))
            grad_fu = grad_fu.view_as(fv)
        return None, grad_fu, grad_fv


def interpolate_window(win: torch.Tensor, fu: torch.Tensor, fv: torch.Tensor) -> torch.Tensor:
    """Bilinear ``K x K`` patches from their ``(K+1) x (K+1)`` pixel windows.

    Separable: along ``u`` on all ``K+1`` rows, then along ``v`` (two lerps, not
    three).

    Parameters
    ----------
    win : (M, K+1, K+1, C) tensor
        Pixel windows; differentiable only through the plain lerp path.
    fu, fv : (M, 1, 1, 1) tensors
        Fractional position of every patch (shared by its samples).

    Returns
    -------
    patches : (M, K, K, C) tensor
    """
    if torch.is_grad_enabled() and not win.requires_grad and (fu.requires_grad
                                                              or fv.requires_grad):
        out: torch.Tensor = _WindowBilinear.apply(win, fu, fv)
        return out
    rows = torch.lerp(win[:, :, :-1], win[:, :, 1:], fu)
    return torch.lerp(rows[:, :-1], rows[:, 1:], fv)


def _unclamped_centres(u: torch.Tensor, v: torch.Tensor, shape: tuple[int, int],
                       patch_size: int):
    """Patch centres for zero padding: ``(finite, uc, vc, u0, v0)``, non-finite
    centres moved far outside (their windows read zeros), ``u0, v0`` the integer
    parts (no gradient)."""
    H, W = shape
    finite = torch.isfinite(u) & torch.isfinite(v)
    # Far-away centres only need to land outside the image; clamping keeps the
    # integer arithmetic bounded without changing which neighbours are inside.
    far = float(2 * (H + W + patch_size))
    uc = torch.nan_to_num(u, nan=-far, posinf=far, neginf=-far).clamp(-far, far)
    vc = torch.nan_to_num(v, nan=-far, posinf=far, neginf=-far).clamp(-far, far)
    with torch.no_grad():
        u0 = torch.floor(uc)
        v0 = torch.floor(vc)
    return finite, uc, vc, u0, v0


def sample_patches_window_zero(image_flat: torch.Tensor, shape: tuple[int, int],
                               u: torch.Tensor, v: torch.Tensor, patch_size: int,
                               win_offsets: torch.Tensor | None = None,
                               ) -> tuple[torch.Tensor, torch.Tensor]:
    """``K x K`` patches with zero padding: bilinear samples whose neighbours lie
    outside the image read 0 for those neighbours, as ``F.grid_sample(...,
    padding_mode="zeros", align_corners=True)`` (the public code's sampler).

    Same window gather as :func:`sample_patches_window`, without clamping the
    centre; a neighbour outside ``[0, W-1] x [0, H-1]`` is masked to 0.

    Parameters
    ----------
    image_flat : (H*W, C) tensor
    shape : (H, W)
    u, v : (M,) tensors
        Patch centres; non-finite centres give all-zero patches.
    patch_size : int
    win_offsets : ignored (kept for a call signature like :func:`sample_patches_window`)

    Returns
    -------
    patches : (M, K*K, C) tensor
        Row-major, differentiable in ``u, v`` and a float ``image_flat``.
    finite : (M,) bool tensor
        The centre was finite.
    """
    H, W = shape
    K = patch_size
    r = (K - 1) // 2
    finite, uc, vc, u0, v0 = _unclamped_centres(u, v, shape, K)
    with torch.no_grad():
        d = torch.arange(K + 1, device=u.device)
        cols = u0.long()[:, None] - r + d[None, :]                 # (M, K+1)
        rows = v0.long()[:, None] - r + d[None, :]
        inside = (((rows >= 0) & (rows < H))[:, :, None]
                  & ((cols >= 0) & (cols < W))[:, None, :])        # (M, K+1, K+1)
        idx = (rows.clamp(0, H - 1)[:, :, None] * W
               + cols.clamp(0, W - 1)[:, None, :]).reshape(-1)
    M = u.shape[0]
    C = image_flat.shape[1]
    win = image_flat.index_select(0, idx).to(u.dtype).view(M, K + 1, K + 1, C)
    win = win * inside[..., None].to(u.dtype)
    fu = (uc - u0).view(M, 1, 1, 1)
    fv = (vc - v0).view(M, 1, 1, 1)
    rows_i = torch.lerp(win[:, :, :-1], win[:, :, 1:], fu)
    out = torch.lerp(rows_i[:, :-1], rows_i[:, 1:], fv)
    out = out.reshape(M, K * K, C)
    out = torch.where(finite[:, None, None], out, out.new_zeros(()))
    return out, finite


class PatchWindow(NamedTuple):
    """The ``(K+1)^2`` pixel windows of ``M`` patches for zero padding
    (:func:`zero_padded_window`); one can serve every map of the same shape.

    Attributes
    ----------
    shape : (H, W)
        The maps' shape.
    patch_size : int
        ``K``.
    finite : (M,) bool tensor
        The centre was finite.
    uc, vc : (M,) tensors
        Centres, differentiable; non-finite ones moved far outside (their windows
        read zeros).
    u0, v0 : (M,) tensors
        Integer parts of ``uc, vc`` (no gradient).
    idx : (M * (K+1)^2,) int64 tensor
        Flat indices of every window, row-major, all inside the map.
    edge : (E,) int64 tensor
        Rows whose window is not entirely inside.
    inside : (E, (K+1)^2) bool tensor or None
        For those rows, which window pixels lie inside; ``None`` when ``E = 0``.
    """

    shape: tuple[int, int]
    patch_size: int
    finite: torch.Tensor
    uc: torch.Tensor
    vc: torch.Tensor
    u0: torch.Tensor
    v0: torch.Tensor
    idx: torch.Tensor
    edge: torch.Tensor
    inside: torch.Tensor | None


def zero_padded_window(u: torch.Tensor, v: torch.Tensor, shape: tuple[int, int],
                       patch_size: int, win_offsets: torch.Tensor | None = None,
                       ) -> PatchWindow:
    """The ``(K+1)^2`` pixel window of each patch centred at ``(u, v)``, unclamped,
    for zero padding.

    Windows entirely inside the map take one base index plus ``win_offsets``
    (nearly all of them); only the others get per-pixel clipped indices and a mask
    of the pixels that lie inside.

    Parameters
    ----------
    u, v : (M,) tensors
        Patch centres in pixels of a map of ``shape``.
    shape : (H, W)
    patch_size : int
        ``K``, odd.
    win_offsets : (``(K+1)**2``,) int64 tensor, optional
        :func:`window_offsets` for width ``W``.

    Returns
    -------
    PatchWindow
    """
    H, W = shape
    K = patch_size
    r = (K - 1) // 2
    finite, uc, vc, u0, v0 = _unclamped_centres(u, v, shape, K)
    with torch.no_grad():
        c0 = u0.long() - r                      # first window column and row
        r0 = v0.long() - r
        whole = (c0 >= 0) & (c0 <= W - 1 - K) & (r0 >= 0) & (r0 <= H - 1 - K)
        base = r0.clamp(0, max(H - 1 - K, 0)) * W + c0.clamp(0, max(W - 1 - K, 0))
        if win_offsets is None:
            win_offsets = window_offsets(K, W, u.device)
        idx = base[:, None] + win_offsets[None, :]                   # (M, (K+1)^2)
        edge = (~whole).nonzero()[:, 0]
        inside = None
        if edge.numel():
            d = torch.arange(K + 1, device=u.device)
            cols = c0[edge, None] + d[None, :]                        # (E, K+1)
            rows = r0[edge, None] + d[None, :]
            inside = (((rows >= 0) & (rows < H))[:, :, None]
                      & ((cols >= 0) & (cols < W))[:, None, :]).reshape(len(edge), -1)
            idx[edge] = (rows.clamp(0, H - 1)[:, :, None] * W
                         + cols.clamp(0, W - 1)[:, None, :]).reshape(len(edge), -1)
    return PatchWindow((H, W), K, finite, uc, vc, u0, v0, idx.reshape(-1), edge, inside)


def sample_patches_zero_padded(image_flat: torch.Tensor, shape: tuple[int, int],
                               u: torch.Tensor, v: torch.Tensor, patch_size: int,
                               win_offsets: torch.Tensor | None = None,
                               window: PatchWindow | None = None,
                               ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`sample_patches_window_zero`, fast: one window gather for all
    patches; only the windows that cross the border are masked (in the gathered
    pixels, which carry no gradient to ``u, v``), so nothing is written into the
    differentiable output.

    Parameters
    ----------
    image_flat : (H*W, C) tensor
    shape : (H, W)
    u, v : (M,) tensors
        Patch centres; non-finite centres give all-zero patches.
    patch_size : int
    win_offsets : (``(K+1)**2``,) int64 tensor, optional
        :func:`window_offsets` for this image width.
    window : PatchWindow, optional
        :func:`zero_padded_window` of these centres, already computed for another
        map of this shape (``u, v``, ``win_offsets`` are then not read).

    Returns
    -------
    patches : (M, K*K, C) tensor
        Row-major, differentiable in ``u, v`` and a float ``image_flat``.
    finite : (M,) bool tensor
    """
    K = patch_size
    if window is None:
        window = zero_padded_window(u, v, shape, K, win_offsets)
    _check_window(window, shape, K)
    finite, uc, vc, u0, v0, idx, edge, inside = window[2:]
    M = uc.shape[0]
    C = image_flat.shape[1]
    win = image_flat.index_select(0, idx).to(uc.dtype).view(M, K + 1, K + 1, C)
    if inside is not None:
        win[edge] = win[edge] * inside.view(-1, K + 1, K + 1, 1).to(uc.dtype)
    out = interpolate_window(win, (uc - u0).view(M, 1, 1, 1), (vc - v0).view(M, 1, 1, 1))
    return out.reshape(M, K * K, C), finite


def gaussian_patch_mean(map_flat: torch.Tensor, shape: tuple[int, int], u: torch.Tensor,
                        v: torch.Tensor, g1: torch.Tensor, zero_pad: bool = True,
                        window: PatchWindow | None = None) -> torch.Tensor:
    """``mean_k(g_k * M(x + o_k))`` over the ``K x K`` bilinear patch of a 1-channel
    map with the separable weights ``g_k = g1[dy] g1[dx]`` (the public code's
    confidence sample).

    All samples of a patch share their sub-pixel phase, so the weighted sum of the
    patch's bilinear samples is ``sum_ij a_i b_j W_ij`` over the ``(K+1)^2`` pixel
    window ``W`` with ``a_i = g1[i] (1 - fv) + g1[i-1] fv`` (likewise ``b`` with
    ``fu``): one window gather and no per-sample interpolation. Written as an
    elementwise product and sum: ``einsum`` runs it as batched 12 x 12 matrix
    products, 1.5x slower on a CPU.

    Parameters
    ----------
    map_flat : (H*W,) tensor
    shape : (H, W)
    u, v : (M,) tensors
    g1 : (K,) tensor
        1-D weights.
    zero_pad : bool
        Patches not entirely inside read zeros outside (``grid_sample`` zero padding);
        otherwise they are computed from a clamped window (callers drop them).
    window : PatchWindow, optional
        With ``zero_pad``: :func:`zero_padded_window` of these centres for a map of
        this shape, e.g. the one an image patch sampler already used.

    Returns
    -------
    mean : (M,) tensor
    """
    K = g1.shape[0]
    edge, inside = None, None
    if zero_pad:
        if window is None:
            window = zero_padded_window(u, v, shape, K)
        _check_window(window, shape, K)
        _, uc, vc, u0, v0, idx, edge, inside = window[2:]
    else:
        _, uc, vc, u0, v0, idx = _clamped_window(u, v, shape, K)
    M = uc.shape[0]
    win = map_flat.index_select(0, idx).view(M, (K + 1) ** 2).to(uc.dtype)
    g = g1.to(uc.dtype)
    g_lo = torch.cat([g, g.new_zeros(1)])          # g1[i], 0 past the end
    g_hi = torch.cat([g.new_zeros(1), g])          # g1[i-1]
    fu = (uc - u0)[:, None]
    fv = (vc - v0)[:, None]
    b = g_lo * (1 - fu) + g_hi * fu                # (M, K+1)
    a = g_lo * (1 - fv) + g_hi * fv
    w = (a[:, :, None] * b[:, None, :]).reshape(M, (K + 1) ** 2)
    if inside is not None:
        w[edge] = w[edge] * inside.to(w.dtype)   # in place: the product's backward keeps a, b
    return (win * w).sum(dim=-1) / (K * K)


def _check_window(window: PatchWindow, shape: tuple[int, int], patch_size: int) -> None:
    if tuple(window.shape) != tuple(shape) or window.patch_size != patch_size:
        raise ValueError(f"window: computed for a {window.shape} map and K = "
                         f"{window.patch_size}, used for {tuple(shape)} and K = {patch_size}")


def unnormalised_gaussian_tensor(patch_size: int, sigma: float | None = None, device=None,
                                 dtype=torch.float32) -> torch.Tensor:
    """The public code's ``gkern``: ``exp(-d^2 / (2 sigma^2))`` with peak 1 (not
    normalised), sigma ``K / 5`` by default, flattened row-major to (K*K,)."""
    sigma = patch_size / 5.0 if sigma is None else float(sigma)
    r = (patch_size - 1) // 2
    d = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2.0 * sigma**2))
    return torch.as_tensor(g.ravel(), dtype=dtype, device=device)


def patch_offset_tensor(patch_size: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Offsets of :func:`hndr_classic.geometry.sampling.patch_offsets` as a tensor."""
    return torch.as_tensor(patch_offsets(patch_size), dtype=dtype, device=device)


def patch_weight_tensor(patch_size: int, sigma: float | None = None, device=None,
                        dtype=torch.float32) -> torch.Tensor:
    """Normalised Gaussian patch weights (sum 1), flattened to (K*K,)."""
    w = gaussian_patch_weights(patch_size, sigma).ravel()
    return torch.as_tensor(w, dtype=dtype, device=device)


def image_to_depth_grid(u: torch.Tensor, v: torch.Tensor, image_shape: tuple[int, int],
                        depth_shape: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Image pixel -> phone-depth grid coordinates (bundle-format.md alignment).

    Depth pixel ``(r, c)`` has its centre at image pixel ``((r + 0.5) s - 0.5,
    (c + 0.5) s - 0.5)``, so image ``u`` maps to ``(u + 0.5) / s - 0.5``.
    """
    s = image_shape[0] / depth_shape[0]
    return (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5


def as_tensor64(a: np.ndarray, device=None, dtype=torch.float32) -> torch.Tensor:
    """A float64 numpy matrix (intrinsics, poses) as a tensor of ``dtype``."""
    return torch.as_tensor(np.asarray(a, dtype=np.float64), device=device).to(dtype)
