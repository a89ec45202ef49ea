"""Camera intrinsics and axis conventions of HNDR bundles.

The capture app stores ARKit's intrinsic matrix of the *landscape* sensor, while the
images are stored *portrait*: ``P = np.flip(L.T, axis=1)``, so portrait row ``v`` is
landscape column ``x_l`` and portrait column ``u = (W - 1) - y_l`` (``W`` is the
portrait image width). Substituting into the landscape projection
``x_l = fx_l X_l / Z + cx_l``, ``y_l = fy_l Y_l / Z + cy_l`` gives the exact portrait
OpenCV camera::

    fx = K[1, 1]    cx = (W - 1) - K[1, 2]
    fy = K[0, 0]    cy = K[0, 2]

The authors' public code uses ``cx = K[1, 2]`` (:func:`paper_code_portrait_intrinsics`),
which is off by ``(W - 1) - 2 K[1, 2]`` pixels (about 5 px on an iPhone 12 Pro).

Poses: ARKit's ``world_to_camera`` maps world points into a camera with x right,
y up, z backwards. ``T_cv_from_world = ARKIT_TO_OPENCV @ world_to_camera``.
"""

from __future__ import annotations

import numpy as np

from hndr_classic.errors import HndrError

#: Flips y and z: ARKit camera axes (x right, y up, z back) <-> OpenCV (x right,
#: y down, z forward). It is its own inverse.
ARKIT_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])

#: Landscape intrinsics of a real iPhone 12 Pro at 1920 x 1440 (bundle-format.md).
IPHONE12PRO_K_LANDSCAPE = np.array(
    [[1574.1, 0.0, 962.7], [0.0, 1574.1, 721.9], [0.0, 0.0, 1.0]]
)

#: Full-resolution portrait image size (rows, cols) of the capture app.
FULL_IMAGE_SHAPE = (1920, 1440)
#: Phone depth map size (rows, cols), portrait.
DEPTH_SHAPE = (256, 192)


def _check_K(K: np.ndarray, name: str = "K") -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise HndrError(f"{name}: expected shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise HndrError(f"{name}: contains non-finite values")
    return K


def portrait_intrinsics(K_landscape: np.ndarray, image_width: int) -> np.ndarray:
    """Exact OpenCV-style portrait intrinsics from ARKit's landscape matrix.

    Parameters
    ----------
    K_landscape : (3, 3) array
        ARKit intrinsics of the landscape sensor, already scaled to the stored image
        size.
    image_width : int
        Width ``W`` of the *portrait* image in pixels (1440 at full resolution).

    Returns
    -------
    K_portrait : (3, 3) float64 array
        ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx = K[1,1]``,
        ``fy = K[0,0]``, ``cx = (W - 1) - K[1,2]``, ``cy = K[0,2]``.
    """
    K = _check_K(K_landscape, "intrinsics")
    return np.array(
        [
            [K[1, 1], 0.0, (image_width - 1) - K[1, 2]],
            [0.0, K[0, 0], K[0, 2]],
            [0.0, 0.0, 1.0],
        ]
    )


def paper_code_portrait_intrinsics(K_landscape: np.ndarray) -> np.ndarray:
    """Portrait intrinsics as the paper's public code builds them (``cx = K[1,2]``).

    Provided only to quantify the difference to :func:`portrait_intrinsics`; the
    project never uses it for geometry.

    Parameters
    ----------
    K_landscape : (3, 3) array

    Returns
    -------
    K_portrait : (3, 3) float64 array
    """
    K = _check_K(K_landscape, "intrinsics")
    return np.array(
        [[K[1, 1], 0.0, K[1, 2]], [0.0, K[0, 0], K[0, 2]], [0.0, 0.0, 1.0]]
    )


def landscape_intrinsics(K_portrait: np.ndarray, image_width: int) -> np.ndarray:
    """Inverse of :func:`portrait_intrinsics`: the landscape matrix ARKit would store.

    Parameters
    ----------
    K_portrait : (3, 3) array
        OpenCV portrait intrinsics.
    image_width : int
        Portrait image width ``W``.

    Returns
    -------
    K_landscape : (3, 3) float64 array
    """
    K = _check_K(K_portrait, "K_portrait")
    return np.array(
        [
            [K[1, 1], 0.0, K[1, 2]],
            [0.0, K[0, 0], (image_width - 1) - K[0, 2]],
            [0.0, 0.0, 1.0],
        ]
    )


def scale_intrinsics(K: np.ndarray, scale: float, scale_rows: float | None = None) -> np.ndarray:
    """Intrinsics of an image resized by ``scale`` with area alignment.

    Pixel centres map as ``u' = (u + 0.5) * scale - 0.5`` (the alignment of
    ``cv2.resize`` and of the depth-map grid), so ``f' = f * scale`` and
    ``c' = (c + 0.5) * scale - 0.5``. Valid for portrait or landscape matrices.

    Parameters
    ----------
    K : (3, 3) array
    scale : float
        New size / old size along columns (``u``, x), e.g. ``0.25`` for a 4x smaller
        image.
    scale_rows : float, optional
        New size / old size along rows (``v``, y), for a resize whose two integer
        sizes were rounded separately; default ``scale``.

    Returns
    -------
    K_scaled : (3, 3) float64 array
    """
    K = _check_K(K)
    sy = scale if scale_rows is None else scale_rows
    if not (scale > 0 and sy > 0):
        raise HndrError(f"scale: must be positive, got {scale}, {sy}")
    out = K.copy()
    out[0, 0] *= scale
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def depth_grid_intrinsics(
    K_image: np.ndarray, image_shape: tuple[int, int], depth_shape: tuple[int, int]
) -> np.ndarray:
    """Portrait intrinsics of the phone-depth grid.

    Depth pixel ``(r, c)`` has its centre at image pixel
    ``((r + 0.5) * s - 0.5, (c + 0.5) * s - 0.5)`` with ``s = image_rows / depth_rows``
    (bundle-format.md), i.e. the depth grid is the image resized by ``1 / s``.

    Parameters
    ----------
    K_image : (3, 3) array
        Portrait intrinsics of the image.
    image_shape : (H, W)
    depth_shape : (h, w)

    Returns
    -------
    K_depth : (3, 3) float64 array
    """
    s_rows = image_shape[0] / depth_shape[0]
    s_cols = image_shape[1] / depth_shape[1]
    if abs(s_rows - s_cols) > 1e-9:
        raise HndrError(
            f"depth shape {depth_shape} and image shape {image_shape} "
            "do not share one field of view (aspect ratios differ)"
        )
    return scale_intrinsics(K_image, 1.0 / s_rows)


def opencv_from_arkit(world_to_camera_arkit: np.ndarray) -> np.ndarray:
    """Convert ARKit view matrices (y up, z back) to OpenCV ``T_cam_from_world``.

    Parameters
    ----------
    world_to_camera_arkit : (..., 4, 4) array

    Returns
    -------
    T_cam_from_world : (..., 4, 4) float64 array
        ``diag(1, -1, -1, 1) @ world_to_camera``.
    """
    return ARKIT_TO_OPENCV @ np.asarray(world_to_camera_arkit, dtype=np.float64)


def arkit_from_opencv(T_cam_from_world: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opencv_from_arkit` (the same flip, applied again).

    Parameters
    ----------
    T_cam_from_world : (..., 4, 4) array

    Returns
    -------
    world_to_camera_arkit : (..., 4, 4) float64 array
    """
    return ARKIT_TO_OPENCV @ np.asarray(T_cam_from_world, dtype=np.float64)


def intrinsics_params(K: np.ndarray) -> tuple[float, float, float, float]:
    """Return ``(fx, fy, cx, cy)`` of a pinhole matrix.

    Parameters
    ----------
    K : (3, 3) array
    """
    K = _check_K(K)
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
