"""Image sampling at continuous pixel coordinates.

Convention (identical to OpenCV ``remap`` with ``INTER_LINEAR``): integer
coordinates ``(u, v)`` are pixel *centres*; ``image[v, u]`` is the value at
``(u, v)``; the image is defined on ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` but a sample
is *valid* only where all four bilinear neighbours exist, i.e.
``0 <= u <= W - 1`` and ``0 <= v <= H - 1``.
"""

from __future__ import annotations

import cv2
import numpy as np

from hndr_classic.errors import HndrError


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise HndrError(f"image: expected (H, W) or (H, W, C), got {image.shape}")
    return image


def in_bounds(pixels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Whether bilinear samples at ``pixels`` have all four neighbours.

    Parameters
    ----------
    pixels : (..., 2) array
    shape : (H, W)

    Returns
    -------
    valid : (...) bool array
    """
    u, v = pixels[..., 0], pixels[..., 1]
    with np.errstate(invalid="ignore"):
        return (u >= 0) & (u <= shape[1] - 1) & (v >= 0) & (v <= shape[0] - 1)


def bilinear_sample(
    image: np.ndarray, pixels: np.ndarray, fill: float = np.nan
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinearly sample an image at continuous pixel coordinates.

    Weights are computed in float64 from the coordinates, for any image dtype; the
    pixel-centre convention is that of ``cv2.remap`` (which, on uint8 input, rounds
    its output to integers, and in older OpenCV builds quantises coordinates to
    1/32 px).

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        uint8 or float; kept in its dtype, only the four neighbours are converted.
    pixels : (..., 2) array
        ``(u, v)`` coordinates.
    fill : float
        Value for samples outside the valid region ``[0, W-1] x [0, H-1]``.

    Returns
    -------
    values : (...) or (..., C) float32 array
    valid : (...) bool array
    """
    image = _check_image(image)
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.shape[-1] != 2:
        raise HndrError(f"pixels: expected shape (..., 2), got {pixels.shape}")
    H, W = image.shape[:2]
    lead = pixels.shape[:-1]
    u = pixels[..., 0].ravel()
    v = pixels[..., 1].ravel()
    valid = in_bounds(pixels, (H, W)).ravel()
    uc = np.clip(np.nan_to_num(u, nan=0.0), 0.0, W - 1)
    vc = np.clip(np.nan_to_num(v, nan=0.0), 0.0, H - 1)
    u0 = np.minimum(np.floor(uc).astype(np.intp), max(W - 2, 0))
    v0 = np.minimum(np.floor(vc).astype(np.intp), max(H - 2, 0))
    fu = (uc - u0)[:, None].astype(np.float32)
    fv = (vc - v0)[:, None].astype(np.float32)
    u1 = np.minimum(u0 + 1, W - 1)
    v1 = np.minimum(v0 + 1, H - 1)
    flat = image.reshape(H * W, -1)
    i00 = v0 * W + u0
    i01 = v0 * W + u1
    i10 = v1 * W + u0
    i11 = v1 * W + u1
    top = flat[i00].astype(np.float32) * (1 - fu) + flat[i01].astype(np.float32) * fu
    bot = flat[i10].astype(np.float32) * (1 - fu) + flat[i11].astype(np.float32) * fu
    out = top * (1 - fv) + bot * fv
    out[~valid] = fill
    if image.ndim == 2:
        return out.reshape(lead), valid.reshape(lead)
    return out.reshape(*lead, image.shape[2]), valid.reshape(lead)


def _clip_coords(q: np.ndarray, n: int) -> np.ndarray:
    """Clip coordinates to ``[0, n - 1]``; NaN goes to 0 and infinities to the ends.

    ``np.clip`` keeps NaN, and NaN cast to an integer index is -2**31 (an
    out-of-bounds read): a non-finite pose or depth must not become one.
    """
    q = np.clip(q, 0.0, n - 1.0)
    bad = np.isnan(q)
    if bad.any():
        q = np.where(bad, 0.0, q).astype(q.dtype, copy=False)
    return q


def bilinear_interpolate(image: np.ndarray, uq: np.ndarray, vq: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a single-channel float image, replicate border.

    The fast 2-D kernel of :func:`bilinear_sample` without validity masks, for dense
    coordinate maps inside solvers. Its derivative is :func:`bilinear_interpolate_grad`.

    Parameters
    ----------
    image : (H, W) float32 or float64 array
    uq, vq : (...) arrays
        ``(u, v)`` coordinates; clipped to the image.

    Returns
    -------
    values : (...) array, float32 unless ``image`` is float64
    """
    H, W = image.shape
    u = _clip_coords(uq, W)
    v = _clip_coords(vq, H)
    u0 = np.minimum(u.astype(np.int32), W - 2)
    v0 = np.minimum(v.astype(np.int32), H - 2)
    fu = u - u0
    fv = v - v0
    flat = image.ravel()
    i00 = v0 * W + u0
    p00 = flat[i00]
    p01 = flat[i00 + 1]
    p10 = flat[i00 + W]
    p11 = flat[i00 + W + 1]
    top = p00 + (p01 - p00) * fu
    bot = p10 + (p11 - p10) * fu
    out = top + (bot - top) * fv
    return out if image.dtype == np.float64 else out.astype(np.float32)


def bilinear_interpolate_grad(image: np.ndarray, uq: np.ndarray, vq: np.ndarray):
    """Exact bilinear sample and its exact derivatives w.r.t. ``u`` and ``v``.

    The derivative of the bilinear interpolant inside a cell,
    ``dI/du = (1 - fv) (p01 - p00) + fv (p11 - p10)`` (and likewise for ``v``), is the
    derivative that casadi's ``linear`` interpolant and a finite difference see;
    central differences of the image would underestimate it on fine texture
    (gain ``sin(w) / w``) and differently for every epipolar direction.

    Returns
    -------
    value, d_du, d_dv : (H, W) arrays (float32 for float32 input)
    """
    H, W = image.shape
    u = _clip_coords(uq, W)
    v = _clip_coords(vq, H)
    u0 = np.minimum(u.astype(np.int32), W - 2)
    v0 = np.minimum(v.astype(np.int32), H - 2)
    fu = u - u0
    fv = v - v0
    flat = image.ravel()
    i00 = v0 * W + u0
    p00 = flat[i00]
    p01 = flat[i00 + 1]
    p10 = flat[i00 + W]
    p11 = flat[i00 + W + 1]
    dtop = p01 - p00
    dbot = p11 - p10
    top = p00 + dtop * fu
    bot = p10 + dbot * fu
    val = top + (bot - top) * fv
    gu = dtop + (dbot - dtop) * fv
    gv = bot - top
    if image.dtype != np.float64:
        return val.astype(np.float32), gu.astype(np.float32), gv.astype(np.float32)
    return val, gu, gv


def remap_image(image: np.ndarray, map_u: np.ndarray, map_v: np.ndarray) -> np.ndarray:
    """Resample a whole image at a dense coordinate map with ``cv2.remap``.

    The image is converted to float32 first: ``remap`` rounds uint8 outputs to
    integers, which would erase sub-level interpolation. With float32 input and maps,
    the OpenCV builds used here interpolate exactly (checked in the tests against
    :func:`bilinear_sample`); older builds quantise coordinates to 1/32 px.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    map_u, map_v : (h, w) float arrays
        Source ``u`` and ``v`` for each output pixel.

    Returns
    -------
    warped : (h, w) or (h, w, C) float32 array
    """
    src = np.asarray(image, dtype=np.float32)
    out = cv2.remap(
        src, map_u.astype(np.float32), map_v.astype(np.float32), cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.astype(np.float32)


def gaussian_patch_weights(patch_size: int = 11, sigma: float | None = None) -> np.ndarray:
    """Normalised Gaussian weights of a square patch (the paper's Eq. 10).

    Parameters
    ----------
    patch_size : int
        Odd side length ``K`` (paper: 11).
    sigma : float, optional
        Standard deviation in pixels; default ``K / 5`` as in the paper's code.

    Returns
    -------
    weights : (K, K) float64 array
        Sums to one; ``weights[dv + r, du + r]`` for offsets ``du, dv`` in
        ``-r..r``, ``r = (K - 1) / 2``.
    """
    if patch_size < 1 or patch_size % 2 != 1:
        raise HndrError(f"patch_size: must be a positive odd integer, got {patch_size}")
    if sigma is None:
        sigma = patch_size / 5.0
    if not sigma > 0:
        raise HndrError(f"sigma: must be positive, got {sigma}")
    r = (patch_size - 1) // 2
    d = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2.0 * sigma**2))
    return g / g.sum()


def patch_offsets(patch_size: int) -> np.ndarray:
    """Pixel offsets of a ``K x K`` patch in row-major order.

    Returns
    -------
    offsets : (K*K, 2) float64 array
        ``(du, dv)``, matching ``gaussian_patch_weights(K).ravel()``.
    """
    r = (patch_size - 1) // 2
    dv, du = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float64)
    return np.stack([du.ravel(), dv.ravel()], axis=-1)


def sample_patches(
    image: np.ndarray, pixels: np.ndarray, patch_size: int = 11
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``K x K`` patches centred at continuous pixel coordinates.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    pixels : (N, 2) array
        Patch centres ``(u, v)``.
    patch_size : int
        ``K``, odd.

    Returns
    -------
    patches : (N, K*K) or (N, K*K, C) float32 array
        Row-major within each patch, aligned with ``gaussian_patch_weights``.
    valid : (N, K*K) bool array
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise HndrError(f"pixels: expected shape (N, 2), got {pixels.shape}")
    offsets = patch_offsets(patch_size)
    coords = pixels[:, None, :] + offsets[None, :, :]
    return bilinear_sample(image, coords)


def gaussian_filter_image(image: np.ndarray, patch_size: int = 11, sigma: float | None = None):
    """Weighted patch sums as a filter: ``sum_k w_k image(x + o_k)`` for every pixel.

    This is how patch-weighted sums over every pixel are computed without sampling
    ``K*K`` points per pixel: the Gaussian patch weights are separable.

    Parameters
    ----------
    image : (H, W) or (H, W, C) float array
    patch_size, sigma : as in :func:`gaussian_patch_weights`

    Returns
    -------
    filtered : same shape, float32
    """
    if sigma is None:
        sigma = patch_size / 5.0
    g1 = gaussian_patch_weights(patch_size, sigma).sum(axis=0)
    return cv2.sepFilter2D(
        np.asarray(image, dtype=np.float32), -1, g1.astype(np.float32),
        g1.astype(np.float32), borderType=cv2.BORDER_REFLECT,
    )


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of standard deviation ``sigma_px`` pixels, mirrored border.

    Parameters
    ----------
    image : (H, W) float32 array
    sigma_px : float
        ``<= 0`` returns ``image`` itself.

    Returns
    -------
    blurred : (H, W) float32 array
    """
    if sigma_px <= 0:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def image_gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference image gradients in pixel units.

    ``d/du`` at column ``u`` is ``(I[u+1] - I[u-1]) / 2``, one-sided at the border;
    the derivative of the bilinear interpolant at pixel centres, averaged.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array

    Returns
    -------
    grad_u, grad_v : float32 arrays of the image's shape
        Derivatives along columns (u, x) and rows (v, y).
    """
    img = np.asarray(image, dtype=np.float32)
    gu = np.empty_like(img)
    gv = np.empty_like(img)
    gu[:, 1:-1] = (img[:, 2:] - img[:, :-2]) * 0.5
    gu[:, 0] = img[:, 1] - img[:, 0]
    gu[:, -1] = img[:, -1] - img[:, -2]
    gv[1:-1] = (img[2:] - img[:-2]) * 0.5
    gv[0] = img[1] - img[0]
    gv[-1] = img[-1] - img[-2]
    return gu, gv
