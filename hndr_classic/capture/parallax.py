"""Micro-baseline parallax maths: disparity of a depth step, plane-induced
homographies, plane rectification of a query frame onto the reference, anaglyphs.

For a camera translated by ``b`` parallel to the image plane, a point at depth ``z``
moves by the disparity ``f b / z`` pixels. A depth feature of height ``d`` (a bump
whose top is at ``z - d`` in front of a background at ``z``) therefore stands out by
``f b / (z - d) - f b / z`` pixels: with the iPhone's ``f ~ 1574 px``, a 6 mm
hand-shake baseline and a 1 cm feature at 50 cm that is ~0.39 px, which is why the
paper works with sub-pixel image alignment and limits itself to ~50 cm.

Rotation produces image motion that does not depend on depth. Warping the query
frame with the homography of a plane at depth ``d0`` (``H = K_qry (R + t n^T / d0)
K_ref^-1``, ``n = (0, 0, 1)`` in the reference camera) cancels the rotation and the
disparity of that plane; what remains is the residual disparity
``f b (1/z - 1/d0)`` of everything off the plane, which is what the paper's
anaglyph figure shows.
"""

from __future__ import annotations

import cv2
import numpy as np

from hndr_classic.errors import HndrError


def disparity_px(focal_px: float, baseline_m, depth_m) -> np.ndarray:
    """Disparity of a point at depth ``z`` for an in-plane baseline ``b``: ``f b / z``.

    Parameters
    ----------
    focal_px : float
    baseline_m : float or array
    depth_m : float or array
        Positive.

    Returns
    -------
    disparity : float64 array, pixels
    """
    z = np.asarray(depth_m, dtype=np.float64)
    if np.any(~(z > 0)):
        raise HndrError("depth-m: depths must be positive")
    return float(focal_px) * np.asarray(baseline_m, dtype=np.float64) / z


def feature_disparity_px(focal_px: float, baseline_m, depth_m, feature_m) -> np.ndarray:
    """Disparity difference between the top of a depth feature and its background:
    ``f b / (z - d) - f b / z`` (the paper's disparity curve).

    Parameters
    ----------
    focal_px : float
    baseline_m : float or array
    depth_m : float or array
        Depth ``z`` of the background (the "target"), metres.
    feature_m : float
        Feature height ``d``; the feature's top is at ``z - d``.

    Returns
    -------
    delta : float64 array, pixels
    """
    z = np.asarray(depth_m, dtype=np.float64)
    d = float(feature_m)
    if d < 0:
        raise HndrError(f"feature-mm: must be non-negative, got {d * 1000:g}")
    if np.any(~(z - d > 0)):
        raise HndrError(
            f"depth-m: every depth must exceed the feature size {d:g} m "
            f"(smallest depth {float(np.min(z)):g} m)"
        )
    return disparity_px(focal_px, baseline_m, z - d) - disparity_px(focal_px, baseline_m, z)


def depth_step_for_disparity(focal_px: float, baseline_m: float, depth_m, disparity_px_: float):
    """Smallest depth step resolvable at a given sub-pixel disparity precision,
    first order: ``dz = z^2 delta / (f b)``.

    Returns
    -------
    dz_m : float64 array
    """
    z = np.asarray(depth_m, dtype=np.float64)
    return z**2 * float(disparity_px_) / (float(focal_px) * float(baseline_m))


def parse_depth_range(spec: str, default_steps: int = 61) -> np.ndarray:
    """Parse ``"0.2:0.8"``, ``"0.2:0.8:13"`` (start:stop[:count]) or ``"0.5"``.

    Returns
    -------
    depths_m : (n,) float64 array
    """
    parts = str(spec).split(":")
    try:
        nums = [float(p) for p in parts[:2]]
        count = int(parts[2]) if len(parts) == 3 else default_steps
    except ValueError:
        raise HndrError(f"depth-m: expected START:STOP[:COUNT] or a depth, got {spec!r}") from None
    if len(parts) > 3:
        raise HndrError(f"depth-m: expected START:STOP[:COUNT] or a depth, got {spec!r}")
    if len(nums) == 1:
        z = np.array(nums)
    else:
        if count < 2:
            raise HndrError(f"depth-m: COUNT must be at least 2, got {count}")
        if not nums[1] > nums[0]:
            raise HndrError(f"depth-m: STOP must exceed START, got {spec!r}")
        z = np.linspace(nums[0], nums[1], count)
    if not np.all(np.isfinite(z)) or np.any(z <= 0):
        raise HndrError(f"depth-m: depths must be positive and finite, got {spec!r}")
    return z


def plane_homography(K_ref: np.ndarray, K_qry: np.ndarray, T_qry_from_ref: np.ndarray,
                     plane_depth_m: float, normal_ref=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Homography induced by a plane, mapping reference pixels to query pixels.

    Points ``X`` of the plane ``n^T X = d`` (reference camera) map to
    ``R X + t = (R + t n^T / d) X``, hence ``x_qry ~ K_qry (R + t n^T / d) K_ref^-1
    x_ref``.

    Parameters
    ----------
    K_ref, K_qry : (3, 3) arrays
    T_qry_from_ref : (4, 4) array
    plane_depth_m : float
        ``d``; for the default normal the plane is ``z = d`` (fronto-parallel).
    normal_ref : (3,) array
        Unit plane normal in the reference camera.

    Returns
    -------
    H : (3, 3) float64 array
        Normalised so that ``H[2, 2] = 1``.
    """
    if not plane_depth_m > 0:
        raise HndrError(f"rectify-depth-m: must be positive, got {plane_depth_m}")
    T = np.asarray(T_qry_from_ref, dtype=np.float64)
    n = np.asarray(normal_ref, dtype=np.float64).reshape(3)
    M = T[:3, :3] + np.outer(T[:3, 3], n) / float(plane_depth_m)
    H = np.asarray(K_qry, np.float64) @ M @ np.linalg.inv(np.asarray(K_ref, np.float64))
    return H / H[2, 2]


def rectify_to_reference(image_qry: np.ndarray, H_qry_from_ref: np.ndarray,
                         shape: tuple[int, int] | None = None) -> np.ndarray:
    """Warp a query image into the reference view through a homography.

    ``out(x_ref) = image_qry(H x_ref)``, bilinear, pixel centres at integer
    coordinates (OpenCV's convention, the project's). Pixels that map outside the
    query image are 0.

    Parameters
    ----------
    image_qry : (H, W) or (H, W, C) array
    H_qry_from_ref : (3, 3) array
    shape : (H, W), optional
        Output size (default: the query's).

    Returns
    -------
    warped : array like ``image_qry``
    """
    img = np.asarray(image_qry)
    h, w = shape if shape is not None else img.shape[:2]
    return cv2.warpPerspective(img, np.asarray(H_qry_from_ref, np.float64), (int(w), int(h)),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def to_gray(image: np.ndarray) -> np.ndarray:
    """BT.709 luma of an RGB image (or the image itself if gray), float32."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        return img
    return img[..., 0] * 0.2126 + img[..., 1] * 0.7152 + img[..., 2] * 0.0722


def anaglyph(image_ref: np.ndarray, image_qry: np.ndarray) -> np.ndarray:
    """Red-cyan anaglyph: reference luma in red, query luma in green and blue.

    Aligned content is gray; residual disparity shows as red/cyan fringes.

    Parameters
    ----------
    image_ref, image_qry : (H, W) or (H, W, 3) arrays, 0..255

    Returns
    -------
    rgb : (H, W, 3) uint8 array
    """
    a, b = to_gray(image_ref), to_gray(image_qry)
    if a.shape != b.shape:
        raise HndrError(f"anaglyph: image shapes differ, {a.shape} vs {b.shape}")
    out = np.stack([a, b, b], axis=-1)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def largest_baseline_frame(bundle) -> int:
    """Index of the frame whose camera centre is farthest from frame 0's."""
    b = bundle.baselines_m()
    if bundle.num_frames < 2:
        raise HndrError(f"{bundle.path.name}: needs at least 2 frames for parallax")
    return int(np.argmax(b[1:]) + 1)


def rectified_pair(bundle, rectify_depth_m: float, frame: int | None = None) -> dict:
    """Reference frame and the (default: largest-baseline) query frame, warped onto
    the reference through the homography of the plane ``z = rectify_depth_m``.

    Parameters
    ----------
    bundle : Bundle
        A frame bundle (with images).
    rectify_depth_m : float
    frame : int, optional

    Returns
    -------
    pair : dict
        ``ref`` (H, W, 3) uint8, ``warped`` (H, W, 3) uint8, ``valid`` (H, W) bool
        (inside the query image), ``frame``, ``baseline_mm``, ``rotation_deg``,
        ``H`` (3, 3), ``T_qry_from_ref`` (4, 4).
    """
    if not bundle.has_images:
        raise HndrError(f"{bundle.path.name}: pose-only bundle has no images to rectify")
    i = largest_baseline_frame(bundle) if frame is None else int(frame)
    if not 0 < i < bundle.num_frames:
        raise HndrError(f"frame: must be in 1..{bundle.num_frames - 1}, got {frame}")
    T = bundle.T_qry_from_ref(i)
    H = plane_homography(bundle.K[0], bundle.K[i], T, rectify_depth_m)
    ref = bundle.image(0)
    warped = rectify_to_reference(bundle.image(i), H, bundle.image_shape)
    ones = np.ones(bundle.image_shape, np.uint8)
    valid = rectify_to_reference(ones, H, bundle.image_shape) == 1
    return {"ref": ref, "warped": warped, "valid": valid, "frame": i,
            "baseline_mm": float(bundle.baselines_m()[i] * 1000.0),
            "rotation_deg": float(bundle.rotations_deg()[i]), "H": H, "T_qry_from_ref": T}
