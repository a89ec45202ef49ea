"""Per-frame brightness: exposure, gain and flicker changes between frames.

The photometric term compares ``I_q(x_q)`` with ``I_r(x)``, which assumes every
frame has the reference's exposure. A phone's auto-exposure, sensor gain steps
or mains-powered light flicker (100/120 Hz against a 60 Hz capture) change the
brightness of whole frames by a few percent. Such a change is not harmless noise:
over a patch, ``sum I grad(I) . (x - c)`` is not zero, so a brightness gain looks
like a zoom (a translation along the optical axis) to the pose step and, through
the inverse-depth / rotation mode, like a depth offset. Measured on relief,
480x360, 30 frames, seed 11: frames jittered by 2 % in gain took the refined depth
from 1.21 to 26.5 mm GT MAE.

Two models, per query frame ``q``, ``I_r(x) ~ a_q I_q(x_q) + b_q``, fitted to
the reference's pixels and the frame's warped samples over the pixels the warp
maps inside the frame:

* ``"affine"`` (the default): a gain and an offset (exposure plus black level or
  flare) matching the samples' means and standard deviations,
  ``a = std_r / std_q``, ``b = mean_r - a mean_q``;
* ``"gain"`` (``b_q = 0``): an exposure or sensor-gain change multiplies the
  light, and a gamma-encoded value by a power of the same factor, so a gain alone
  is the physical model; ``a = mean_r / mean_q``.

Why moments and not a least-squares fit of ``I_r`` on ``I_q``: a warp a pixel off
(the LiDAR depth before the first solve) pairs each reference pixel with a slightly
wrong query value, which attenuates a least-squares slope (errors in variables);
two sets of samples of the same content have the same moments whatever the
pairing. Why both images are blurred by :data:`BLUR_PX` first: bilinear
interpolation at sub-pixel positions attenuates fine texture (at half a pixel a
point-sampled texture loses up to half its variance), and unblurred standard
deviations read a gain of 1.5-1.9 % RMS on 480x360 frames with no brightness
change. Blurred, what is left is a bias of +0.1-0.15 % common to all frames with a
frame-to-frame scatter of 0.03 %; it is the scatter that the pose steps feel (the
common part acts like a change of the reference). Reading the query at its own
pixels instead (the pixels the warp lands on, nearest pixel, with or without a
tapered window) removed the bias but scattered 0.09-0.12 % from frame to frame
(the region's edge moves by a sub-pixel amount) and cost motorcycle bundles 1 %.

Outliers (occlusions, specular spots) are trimmed at 3.5 robust sigmas of the
residual. The reference is the anchor (``a_0 = 1, b_0 = 0``).
"""

from __future__ import annotations

import warnings

import numpy as np

from hndr_classic.geometry.sampling import gaussian_blur

#: The brightness models (``ClassicConfig.brightness`` adds ``"none"``).
MODELS = ("gain", "affine")

#: Fewer valid pixels than this and a frame keeps ``(1, 0)``.
MIN_PIXELS = 1000

#: Gaussian blur (pixels of the level) of both images before their samples are
#: compared: bilinear interpolation of a texture smoothed this much is nearly
#: exact at any sub-pixel phase.
BLUR_PX = 2.0

#: Beyond this relative gain a frame's exposure differs so much from the
#: reference's that a warning is worth it (auto-exposure was not locked).
WARN_GAIN = 0.2


def _moments(ref: np.ndarray, qry: np.ndarray, model: str) -> tuple[float, float] | None:
    """Gain and offset matching the moments of two sets of values (need not pair)."""
    if ref.size < MIN_PIXELS or qry.size < MIN_PIXELS:
        return None
    if model == "gain":
        mq = float(qry.mean())
        return (float(ref.mean()) / mq, 0.0) if mq > 1e-6 else None
    sq = float(qry.std())
    if not sq > 1e-6:
        return None
    gain = float(ref.std()) / sq
    return gain, float(ref.mean()) - gain * float(qry.mean())


def match_moments(ref: np.ndarray, qry: np.ndarray, model: str = "affine",
                  trim_sigmas: float = 3.5, iterations: int = 2) -> tuple[float, float]:
    """Gain and offset with ``ref ~ gain * qry + offset`` for paired samples, by
    matching moments.

    Parameters
    ----------
    ref, qry : (n,) arrays
        Reference and query intensities of the same scene points.
    model : str
        ``"gain"``: ``offset = 0``, ``gain = mean(ref) / mean(qry)``; ``"affine"``:
        ``gain = std(ref) / std(qry)``, ``offset = mean(ref) - gain mean(qry)``.
    trim_sigmas : float
        After each fit, samples whose residual ``gain * qry + offset - ref`` is
        beyond this many robust standard deviations (1.4826 MAD) are dropped.
    iterations : int
        Trimmed refits after the first fit.

    Returns
    -------
    gain, offset : float
        ``(1.0, 0.0)`` when the samples cannot support a fit (fewer than
        :data:`MIN_PIXELS`; no contrast for ``"affine"``, a mean near 0 for
        ``"gain"``).
    """
    if model not in MODELS:
        raise ValueError(f"model: must be one of {', '.join(MODELS)}, got {model!r}")
    ref = np.asarray(ref, np.float64).ravel()
    qry = np.asarray(qry, np.float64).ravel()
    if ref.shape != qry.shape:
        raise ValueError(f"ref and qry must have the same length, got {ref.size} and {qry.size}")
    finite = np.isfinite(ref) & np.isfinite(qry)
    keep = finite
    gain, offset = 1.0, 0.0
    for it in range(iterations + 1):
        fit = _moments(ref[keep], qry[keep], model)
        if fit is None:
            return 1.0, 0.0
        gain, offset = fit
        if it == iterations:
            break
        res = gain * qry + offset - ref
        med = float(np.median(res[keep]))
        s = 1.4826 * float(np.median(np.abs(res[keep] - med)))
        if not s > 0:
            break
        keep = finite & (np.abs(res - med) <= trim_sigmas * s)
    return gain, offset


def warp_inside(problem, fg, z: np.ndarray, query_shape: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the reference pixels land in a query frame, and which land inside.

    Parameters
    ----------
    problem : :class:`~hndr_classic.explicit.model.LevelProblem`
        Its ``mask`` (H, W) and ray cache.
    fg : FrameGeometry or RollingFrameGeometry
        The query frame at its current pose.
    z : (H, W) array
        Reference depth (metres).
    query_shape : (Hq, Wq)

    Returns
    -------
    uq, vq : (H, W) float32 arrays
        Query pixel of every reference pixel.
    inside : (H, W) bool array
        In front of the camera, finite, within ``[0, Wq-1] x [0, Hq-1]``, in the mask.
    """
    from hndr_classic.explicit.model import in_query

    z = np.asarray(z, np.float32)
    if z.shape != problem.shape:
        raise ValueError(f"z must have the level's shape {problem.shape}, got {z.shape}")
    uq, vq, _, _, front = fg.warp(z, problem.rays(fg))
    return uq, vq, in_query(uq, vq, front, query_shape) & problem.mask


def frame_brightness(problem, fg, z: np.ndarray, image: np.ndarray, model: str = "affine",
                     ref_blurred: np.ndarray | None = None, stride: int = 2
                     ) -> tuple[float, float]:
    """``(a_q, b_q)`` of one query frame at depth ``z`` and its current pose: the
    trimmed moments (:func:`match_moments`) of the reference's pixels and the
    frame's warped samples, both images blurred by :data:`BLUR_PX`.

    Parameters
    ----------
    problem : LevelProblem
    fg : FrameGeometry or RollingFrameGeometry
    z : (H, W) array
        Reference depth (metres).
    image : (Hq, Wq) float32 array
        The frame's grey image at this level, without brightness correction.
    model : str
        ``"affine"`` or ``"gain"``.
    ref_blurred : (H, W) float32 array, optional
        ``I_ref`` blurred by :data:`BLUR_PX` (computed when not given).
    stride : int
        Every ``stride``-th pixel along each axis (the blurred images are smooth
        at that spacing).

    Returns
    -------
    gain, offset : float
        ``(1.0, 0.0)`` where the frame cannot support a fit.
    """
    from hndr_classic.explicit.model import sample

    uq, vq, m = warp_inside(problem, fg, z, image.shape)
    sub = (slice(None, None, stride), slice(None, None, stride))
    uq, vq, m = uq[sub], vq[sub], m[sub]
    if ref_blurred is None:
        ref_blurred = gaussian_blur(problem.I_ref, BLUR_PX)
    val = sample(gaussian_blur(image, BLUR_PX), np.where(m, uq, 0).astype(np.float32),
                 np.where(m, vq, 0).astype(np.float32), problem.exact_sampling)
    return match_moments(ref_blurred[sub][m], val[m], model)


def estimate_brightness(problem, z: np.ndarray, raw_image, model: str = "affine"
                        ) -> dict[int, tuple[float, float]]:
    """``(a_q, b_q)`` of every frame of a level problem at depth ``z``
    (:func:`frame_brightness`).

    Parameters
    ----------
    problem : LevelProblem
    z : (H, W) array
        Reference depth (metres).
    raw_image : callable
        ``raw_image(frame_index) -> (Hq, Wq) float32`` the frame's grey image at
        this level without brightness correction.
    model : str
        ``"affine"`` or ``"gain"``.

    Returns
    -------
    brightness : dict
        Frame index -> ``(gain, offset)``; warns once when a gain is more than
        :data:`WARN_GAIN` from 1.
    """
    if model not in MODELS:
        raise ValueError(f"model: must be one of {', '.join(MODELS)}, got {model!r}")
    out: dict[int, tuple[float, float]] = {}
    ref_blurred = gaussian_blur(problem.I_ref, BLUR_PX)
    for fg in problem.frames:
        out[fg.index] = frame_brightness(problem, fg, z, raw_image(fg.index), model, ref_blurred)
    worst = max((abs(a - 1.0) for a, _ in out.values()), default=0.0)
    if worst > WARN_GAIN:
        warnings.warn(f"frame brightness differs from the reference's by up to {worst:.0%} "
                      "(auto-exposure not locked?); compensated per frame", stacklevel=2)
    return out
