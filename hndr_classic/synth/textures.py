"""Surface colour ("radiance") maps built from photographs shipped with scikit-image.

A scene colours a surface point ``X`` by projecting it into the scene's fixed
texture camera and looking up a radiance map there (see ``scenes``), so the colour
is a continuous function of the 3-D point and every frame sees the same colour.

Photos are at most 741 px wide and get upsampled ~3-4x to the texture grid, so on
their own they are blurry at image-pixel scale; a high-pass "detail" layer from a
second, greyscale photo (gravel, brick, grass...) at its native resolution
multiplies them to put real texture at the scale of one image pixel, which is what
sub-pixel parallax needs.
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
from skimage import data

_PHOTOS = {
    "astronaut": data.astronaut,
    "coffee": data.coffee,
    "chelsea": data.chelsea,
    "rocket": data.rocket,
    "brick": data.brick,
    "gravel": data.gravel,
    "grass": data.grass,
    "camera": data.camera,
}

#: Offset and gain that map albedo x shading (0..255) to stored radiance: keeps the
#: rendered values away from 0 and 255 so sensor noise is not clipped.
RADIANCE_OFFSET = 12.0
RADIANCE_GAIN = 0.88


@cache
def photo(name: str) -> np.ndarray:
    """A scikit-image photo as float32 RGB in 0..255.

    Parameters
    ----------
    name : str
        One of astronaut, coffee, chelsea, rocket, brick, gravel, grass, camera.

    Returns
    -------
    rgb : (h, w, 3) float32 array
        Greyscale photos are replicated to three channels.
    """
    img = np.asarray(_PHOTOS[name](), dtype=np.float32)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3]
    img.setflags(write=False)
    return img


def cover_resize(img: np.ndarray, shape: tuple[int, int],
                 interpolation: int = cv2.INTER_CUBIC) -> np.ndarray:
    """Crop the centre of ``img`` to the aspect ratio of ``shape`` and resize to it.

    Parameters
    ----------
    img : (h, w, ...) array
    shape : (H, W)
    interpolation : int
        OpenCV interpolation flag (bicubic by default; linear for depth, which
        must not overshoot at edges).

    Returns
    -------
    out : (H, W, ...) float32 array
    """
    h, w = img.shape[:2]
    H, W = shape
    if h * W > w * H:  # too tall: crop rows
        ch = int(round(w * H / W))
        r0 = (h - ch) // 2
        crop = img[r0:r0 + ch]
    else:
        cw = int(round(h * W / H))
        c0 = (w - cw) // 2
        crop = img[:, c0:c0 + cw]
    out = cv2.resize(np.ascontiguousarray(crop, dtype=np.float32), (W, H),
                     interpolation=interpolation)
    return out


def detail_layer(name: str, shape: tuple[int, int], offset: tuple[int, int] = (0, 0),
                 contrast: float = 0.3) -> np.ndarray:
    """Multiplicative high-frequency texture with mean ~1 at native photo resolution.

    The greyscale photo is high-passed (so it adds detail, not a second picture),
    normalised to unit standard deviation and mirror-tiled (no seams) over
    ``shape``.

    Parameters
    ----------
    name : str
        Photo name (see :func:`photo`).
    shape : (H, W)
    offset : (int, int)
        Tile offset in pixels, so different surfaces get different detail.
    contrast : float
        Standard deviation of the multiplicative factor.

    Returns
    -------
    factor : (H, W) float32 array
        ``1 + contrast * d`` clipped to [0.35, 1.65].
    """
    g = photo(name).mean(axis=2)
    hp = g - cv2.GaussianBlur(g, (0, 0), 6.0)
    hp /= max(float(hp.std()), 1e-6)
    # A 2x2 mirrored block tiles seamlessly.
    block = np.block([[hp, hp[:, ::-1]], [hp[::-1], hp[::-1, ::-1]]])
    H, W = shape
    reps = (int(np.ceil((H + offset[0]) / block.shape[0])),
            int(np.ceil((W + offset[1]) / block.shape[1])))
    tiled = np.tile(block, reps)[offset[0]:offset[0] + H, offset[1]:offset[1] + W]
    return np.clip(1.0 + contrast * tiled, 0.35, 1.65).astype(np.float32)


def albedo_map(base: str, detail: str, shape: tuple[int, int], *,
               tint: tuple[float, float, float] = (1.0, 1.0, 1.0),
               detail_offset: tuple[int, int] = (0, 0),
               contrast: float = 0.3) -> np.ndarray:
    """Base photo times detail layer, in 0..255.

    Parameters
    ----------
    base, detail : str
        Photo names.
    shape : (H, W)
        Texture grid size.
    tint : (3,) floats
        Per-channel gain (colours greyscale bases).
    detail_offset : (int, int)
    contrast : float

    Returns
    -------
    albedo : (H, W, 3) float32 array
    """
    rgb = cover_resize(photo(base), shape) * np.asarray(tint, dtype=np.float32)
    rgb *= detail_layer(detail, shape, detail_offset, contrast)[:, :, None]
    return np.clip(rgb, 0.0, 255.0)


def to_radiance(albedo: np.ndarray, shading: np.ndarray | float = 1.0) -> np.ndarray:
    """Map albedo (0..255) times Lambertian shading to stored radiance.

    Parameters
    ----------
    albedo : (..., 3) float32 array
    shading : (...) array or float

    Returns
    -------
    radiance : (..., 3) float32 array
        ``RADIANCE_OFFSET + RADIANCE_GAIN * albedo * shading``, clipped to 0..255.
    """
    s = np.asarray(shading, dtype=np.float32)
    if s.ndim:
        s = s[..., None]
    return np.clip(RADIANCE_OFFSET + RADIANCE_GAIN * albedo * s, 0.0, 255.0).astype(np.float32)


def prefilter(radiance: np.ndarray, scale: int) -> np.ndarray:
    """Anti-alias a radiance map for rendering at image scale ``k``.

    One texture pixel is about one full-resolution image pixel, so an image pixel
    at scale ``k`` covers ``k`` texture pixels; a Gaussian of ``0.5 k`` pixels
    approximates the pixel footprint and removes what the point-sampled render
    could not represent.

    Parameters
    ----------
    radiance : (H, W, 3) float32 array
    scale : int

    Returns
    -------
    filtered : (H, W, 3) float32 array
    """
    return cv2.GaussianBlur(radiance, (0, 0), 0.5 * float(scale),
                            borderType=cv2.BORDER_REFLECT)
