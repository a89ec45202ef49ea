"""Loading and validating HNDR bundles (``frame_bundle.npz`` and ``info_bundle.npz``).

:func:`load_bundle` validates everything that is cheap up front (keys, shapes and
dtypes from the ``.npy`` headers, every pose and intrinsic matrix, every depth map)
and keeps images on disk: :meth:`Bundle.image` reads one uint8 frame at a time, so a
1 GB bundle can be inspected in a few tens of MB.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass

import numpy as np

from hndr_classic.bundle.npz import NpzReader
from hndr_classic.errors import BundleError, HndrError, fmt_path
from hndr_classic.geometry.camera import (
    depth_grid_intrinsics,
    opencv_from_arkit,
    portrait_intrinsics,
)
from hndr_classic.geometry.pose import check_rigid, invert_rigid, relative_pose

INFO_KEYS = ("timestamp", "euler_angles", "world_pose", "intrinsics", "world_to_camera")

# Physical plausibility bounds, checked at load so that absurd values (a crafted 1e30
# focal length or translation) are refused here instead of overflowing in a solver.
#: Largest camera translation from the ARKit world origin, metres.
MAX_TRANSLATION_M = 1.0e4
#: Largest focal length or principal-point coordinate, pixels.
MAX_INTRINSIC_PX = 1.0e6
#: Largest |timestamp|, seconds.
MAX_TIMESTAMP_S = 1.0e7
#: Phone depth beyond this is implausible (LiDAR reaches ~5 m) and is masked.
MAX_DEPTH_M = 1.0e3
#: Most frames, and most bytes of decoded depth + confidence held at once.
MAX_FRAMES = 10_000
MAX_DEPTH_STACK_BYTES = 1 << 30

_FRAME_KEY = re.compile(r"^(img|depth|conf|info)_(0|[1-9][0-9]{0,8})$", re.ASCII)


class DepthMaskedWarning(UserWarning):
    """Some phone-depth pixels were NaN, infinite or non-positive and were masked."""


@dataclass(frozen=True)
class FrameInfo:
    """Metadata of one frame, as stored in ``info_i``.

    Attributes
    ----------
    timestamp : float
        Seconds since frame 0.
    euler_angles : (3,) float64 array
    world_pose : (4, 4) float64 array
        ARKit camera-to-world in landscape sensor axes (not used for geometry).
    intrinsics : (3, 3) float64 array
        ARKit landscape intrinsics, scaled to the stored image size.
    world_to_camera : (4, 4) float64 array
        ARKit view matrix, portrait camera with y up and z backwards.
    """

    timestamp: float
    euler_angles: np.ndarray
    world_pose: np.ndarray
    intrinsics: np.ndarray
    world_to_camera: np.ndarray

    def to_dict(self) -> dict:
        return {
            "timestamp": float(self.timestamp),
            "euler_angles": np.asarray(self.euler_angles, dtype=np.float32),
            "world_pose": np.asarray(self.world_pose, dtype=np.float32),
            "intrinsics": np.asarray(self.intrinsics, dtype=np.float32),
            "world_to_camera": np.asarray(self.world_to_camera, dtype=np.float32),
        }


def _as_matrix(value, shape, key, field) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise BundleError(f"{key}: '{field}' is not numeric") from None
    if arr.shape != shape:
        raise BundleError(f"{key}: '{field}' has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise BundleError(f"{key}: '{field}' contains non-finite values")
    return arr


def parse_info(obj: object, key: str) -> FrameInfo:
    """Validate an unpickled ``info_i`` dict and convert it to :class:`FrameInfo`.

    Raises
    ------
    BundleError
        On missing fields, wrong shapes, non-finite values, a non-rigid or singular
        pose, or non-positive focal lengths.
    """
    if not isinstance(obj, dict):
        raise BundleError(f"{key}: expected a dict, got {type(obj).__name__}")
    missing = [k for k in INFO_KEYS if k not in obj]
    if missing:
        raise BundleError(f"{key}: missing field(s) {', '.join(missing)}")
    try:
        timestamp = float(np.asarray(obj["timestamp"], dtype=np.float64).reshape(()))
    except (TypeError, ValueError, OverflowError):
        raise BundleError(f"{key}: 'timestamp' is not a number") from None
    if not np.isfinite(timestamp):
        raise BundleError(f"{key}: 'timestamp' is not finite")
    if abs(timestamp) > MAX_TIMESTAMP_S:
        raise BundleError(f"{key}: 'timestamp' {timestamp:.3g} s is implausible")
    euler = _as_matrix(obj["euler_angles"], (3,), key, "euler_angles")
    world_pose = _as_matrix(obj["world_pose"], (4, 4), key, "world_pose")
    K = _as_matrix(obj["intrinsics"], (3, 3), key, "intrinsics")
    w2c = _as_matrix(obj["world_to_camera"], (4, 4), key, "world_to_camera")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BundleError(f"{key}: 'intrinsics' has non-positive focal length")
    if np.abs(K[:2, :3]).max() > MAX_INTRINSIC_PX:
        raise BundleError(
            f"{key}: 'intrinsics' has a focal length or principal point beyond "
            f"{MAX_INTRINSIC_PX:.0e} px"
        )
    for field, T in (("world_to_camera", w2c), ("world_pose", world_pose)):
        if np.abs(T[:3, 3]).max() > MAX_TRANSLATION_M:
            raise BundleError(
                f"{key}: '{field}' translation beyond {MAX_TRANSLATION_M:.0e} m"
            )
    try:
        check_rigid(w2c, f"{key}: 'world_to_camera'")
    except HndrError as exc:
        raise BundleError(str(exc)) from None
    return FrameInfo(timestamp, euler, world_pose, K, w2c)


class Bundle:
    """A validated hand-shake bundle with lazily loaded images.

    Use :func:`load_bundle` to create one.

    Attributes
    ----------
    path : Path
    num_frames : int
    has_images : bool
        False for pose-only ``info_bundle.npz`` files.
    image_shape : (H, W) or None
    depth_shape : (h, w) or None
    infos : list of FrameInfo
    K : (N, 3, 3) float64
        Exact portrait OpenCV intrinsics of each frame's image.
    T_cam_from_world : (N, 4, 4) float64
        OpenCV world-to-camera poses (``diag(1,-1,-1,1) @ world_to_camera``).
    depths : (N, h, w) float32 or None
        Phone depth, metres; invalid pixels are NaN.
    confs : (N, h, w) uint8 or None
    gt_depth : (H, W) float32 or None
    gt_T_cam_from_world : (N, 4, 4) float64 or None
    scene_name : str or None
    gt_readout_s : float or None
        True rolling-shutter readout time of a synthetic bundle (0 = global shutter).
    readout_axis, pose_line : str or None
        The readout direction and the line of the stored pose, where the bundle
        says (``hndr_classic.geometry.rolling_shutter``); real bundles don't.
    motion_model : str or None
        The synthetic hand-motion model (``brownian`` or ``smooth``).
    masked_depth_pixels : int
        How many depth pixels were masked on load.
    """

    def __init__(self, reader: NpzReader, num_frames: int, infos: list[FrameInfo]):
        self._reader = reader
        self.path = reader.path
        self.num_frames = num_frames
        self.infos = infos
        self.has_images = "img_0" in reader
        self.image_shape: tuple[int, int] | None = None
        self.depth_shape: tuple[int, int] | None = None
        self.depths: np.ndarray | None = None
        self.confs: np.ndarray | None = None
        self.gt_depth: np.ndarray | None = None
        self.gt_T_cam_from_world: np.ndarray | None = None
        self.scene_name: str | None = None
        self.gt_readout_s: float | None = None
        self.readout_axis: str | None = None
        self.pose_line: str | None = None
        self.motion_model: str | None = None
        self.masked_depth_pixels = 0
        self.T_cam_from_world = np.stack(
            [opencv_from_arkit(info.world_to_camera) for info in infos]
        )
        self.timestamps = np.array([info.timestamp for info in infos])
        self.K: np.ndarray | None = None

    # ------------------------------------------------------------------ access
    def image(self, i: int) -> np.ndarray:
        """RGB image of frame ``i``.

        Returns
        -------
        image : (H, W, 3) uint8 array
        """
        if not self.has_images:
            raise BundleError(f"{self.path.name}: pose-only bundle has no images")
        self._check_index(i)
        assert self.image_shape is not None  # set whenever has_images
        img = self._reader.array(f"img_{i}")
        if img.shape != (*self.image_shape, 3) or img.dtype != np.uint8:
            raise BundleError(
                f"img_{i}: expected uint8 {(*self.image_shape, 3)}, got {img.dtype} {img.shape}"
            )
        return img

    def _check_index(self, i: int) -> None:
        if not 0 <= int(i) < self.num_frames:
            raise IndexError(f"frame {i} out of range 0..{self.num_frames - 1}")

    def T_qry_from_ref(self, i: int, ref: int = 0) -> np.ndarray:
        """Relative pose mapping reference-camera points into frame ``i``.

        Returns
        -------
        T_qry_from_ref : (4, 4) float64 array
        """
        self._check_index(i)
        return relative_pose(self.T_cam_from_world[i], self.T_cam_from_world[ref])

    def K_depth(self, i: int) -> np.ndarray:
        """Portrait intrinsics of frame ``i``'s depth grid, (3, 3)."""
        if self.K is None or self.image_shape is None or self.depth_shape is None:
            raise BundleError(f"{fmt_path(self.path.name)}: pose-only bundle has no depth grid")
        return depth_grid_intrinsics(self.K[i], self.image_shape, self.depth_shape)

    def camera_centres_ref(self, ref: int = 0) -> np.ndarray:
        """Camera centres of all frames in the reference camera frame, (N, 3) metres."""
        T_ref_from_qry = invert_rigid(
            relative_pose(self.T_cam_from_world, self.T_cam_from_world[ref])
        )
        return T_ref_from_qry[:, :3, 3]

    def baselines_m(self, ref: int = 0) -> np.ndarray:
        """Distance of every camera centre from the reference one, (N,) metres."""
        return np.linalg.norm(self.camera_centres_ref(ref), axis=-1)

    def rotations_deg(self, ref: int = 0) -> np.ndarray:
        """Rotation angle of every frame relative to the reference, (N,) degrees."""
        from hndr_classic.geometry.pose import rotation_angle_deg

        T = relative_pose(self.T_cam_from_world, self.T_cam_from_world[ref])
        return rotation_angle_deg(T[:, :3, :3])

    def close(self) -> None:
        self._reader.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        kind = "frame" if self.has_images else "pose-only"
        return (
            f"Bundle({self.path.name!r}, {kind}, num_frames={self.num_frames}, "
            f"image_shape={self.image_shape}, depth_shape={self.depth_shape})"
        )


def _check_header(reader: NpzReader, key: str, dtype, shape=None, ndim=None):
    hdr = reader.header(key)
    if hdr.dtype != np.dtype(dtype):
        raise BundleError(f"{key}: expected dtype {np.dtype(dtype)}, got {hdr.dtype}")
    if shape is not None and hdr.shape != tuple(shape):
        raise BundleError(f"{key}: expected shape {tuple(shape)}, got {hdr.shape}")
    if ndim is not None and len(hdr.shape) != ndim:
        raise BundleError(f"{key}: expected {ndim}-d array, got shape {hdr.shape}")
    return hdr


def load_bundle(path, *, warn: bool = True) -> Bundle:
    """Open and validate a frame bundle or a pose-only bundle.

    Parameters
    ----------
    path : path-like
        ``frame_bundle.npz`` (images, depth, confidence, info) or the app's pose-only
        ``info_bundle.npz`` (info only).
    warn : bool
        Emit a :class:`DepthMaskedWarning` when depth pixels are masked.

    Returns
    -------
    bundle : Bundle

    Raises
    ------
    BundleError
        With a one-line message naming the key and the problem, for: a missing,
        truncated or non-zip file; missing keys; wrong shapes or dtypes; a crafted
        pickle; a non-rigid or singular pose; a ``num_frames`` mismatch; a frame
        without any valid depth.
    """
    reader = NpzReader(path)
    try:
        return _load(reader, warn)
    except BaseException:
        reader.close()
        raise


def _load(reader: NpzReader, warn: bool) -> Bundle:
    """Validate an opened bundle stage by stage and build its :class:`Bundle`.

    The stages run in a fixed order, cheapest and most basic first, so a bundle with
    several problems always reports the same first one.
    """
    name = fmt_path(reader.path.name)
    num_frames = _read_num_frames(reader, name)
    infos = _read_infos(reader, name, num_frames)
    bundle = Bundle(reader, num_frames, infos)
    if not bundle.has_images:
        # a pose-only bundle ends here: its ground-truth and capture keys are not read
        if any(k.startswith(("depth_", "conf_")) for k in reader.keys()):
            raise BundleError("img_0: missing, but the file has depth/conf keys")
        return bundle

    image_shape, depth_shape = _check_frame_headers(reader, name, num_frames)
    _check_frame_sizes(num_frames, image_shape, depth_shape)
    H, W = image_shape
    h, w = depth_shape
    bundle.image_shape = (H, W)
    bundle.depth_shape = (h, w)
    bundle.K = np.stack([portrait_intrinsics(info.intrinsics, W) for info in infos])
    depths, confs, masked, masked_frames = _read_depths(reader, num_frames, (h, w))
    bundle.depths = depths
    bundle.confs = confs
    bundle.masked_depth_pixels = masked
    if masked and warn:
        # warned from here, not from _read_depths: stacklevel 3 names load_bundle's caller
        warnings.warn(
            f"{name}: masked {masked} invalid phone-depth pixel(s) (NaN, inf, <= 0 or "
            f"> {MAX_DEPTH_M:g} m) "
            f"in {masked_frames} frame(s)",
            DepthMaskedWarning,
            stacklevel=3,
        )
    _load_ground_truth(reader, bundle, image_shape)
    _load_capture_metadata(reader, bundle)
    return bundle


def _read_num_frames(reader: NpzReader, name: str) -> int:
    """Read and bound ``num_frames``, the count every other key is checked against.

    Raises
    ------
    BundleError
        If it is missing, not a 0-d (or 1-element) integer, below 1 or above
        :data:`MAX_FRAMES`.
    """
    if "num_frames" not in reader:
        raise BundleError(f"num_frames: missing from {name}")
    nf = reader.array("num_frames")
    if nf.shape not in ((), (1,)) or not np.issubdtype(nf.dtype, np.integer):
        raise BundleError(f"num_frames: expected a 0-d integer, got {nf.dtype} {nf.shape}")
    num_frames = int(nf.reshape(()))
    if num_frames < 1:
        raise BundleError(f"num_frames: must be at least 1, got {num_frames}")
    if num_frames > MAX_FRAMES:
        raise BundleError(f"num_frames: {num_frames} exceeds the limit of {MAX_FRAMES}")
    return num_frames


def _read_infos(reader: NpzReader, name: str, num_frames: int) -> list[FrameInfo]:
    """Check that ``info_0`` .. ``info_{N-1}`` and no others exist, then parse each.

    Returns
    -------
    infos : list of N FrameInfo
    """
    for i in range(num_frames):
        # name the first missing frame key rather than only the count mismatch
        if f"info_{i}" not in reader:
            raise BundleError(f"info_{i}: missing from {name} (num_frames = {num_frames})")
    n_info = sum(1 for k in reader.keys() if k.startswith("info_"))
    if n_info != num_frames:
        raise BundleError(
            f"num_frames: says {num_frames} but the file holds {n_info} info_i entries"
        )
    # every info_i is present: the first loop checked each
    return [parse_info(reader.pickled_object(f"info_{i}"), f"info_{i}")
            for i in range(num_frames)]


def _check_frame_headers(
    reader: NpzReader, name: str, num_frames: int
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Check every frame's ``img_i``, ``depth_i`` and ``conf_i`` from the headers only.

    Only the ``.npy`` headers are read, no array data: frame 0 fixes the shapes,
    every frame must match them, and no ``img_i`` may lie beyond ``num_frames``.

    Returns
    -------
    image_shape : (H, W)
        Of the (H, W, 3) uint8 images.
    depth_shape : (h, w)
        Of the (h, w) float32 depth and uint8 confidence maps.
    """
    hdr0 = _check_header(reader, "img_0", np.uint8, ndim=3)
    if hdr0.shape[2] != 3:
        raise BundleError(f"img_0: expected 3 colour channels, got shape {hdr0.shape}")
    image_shape = hdr0.shape[:2]
    dhdr0 = _check_header(reader, "depth_0", np.float32, ndim=2)
    depth_shape = dhdr0.shape
    for i in range(num_frames):
        for key in (f"img_{i}", f"depth_{i}", f"conf_{i}"):
            if key not in reader:
                raise BundleError(f"{key}: missing from {name}")
        _check_header(reader, f"img_{i}", np.uint8, shape=(*image_shape, 3))
        _check_header(reader, f"depth_{i}", np.float32, shape=depth_shape)
        _check_header(reader, f"conf_{i}", np.uint8, shape=depth_shape)
    # ASCII digits only: str.isdigit() accepts '²', which int() then rejects
    extra_img = [k for k in reader.keys() if (m := _FRAME_KEY.match(k))
                 and m.group(1) == "img" and int(m.group(2)) >= num_frames]
    if extra_img:
        raise BundleError(
            f"num_frames: says {num_frames} but the file also holds {extra_img[0]}"
        )
    return image_shape, depth_shape


def _check_frame_sizes(num_frames: int, image_shape, depth_shape) -> None:
    """Refuse (H, W) images and (h, w) depth maps the solvers cannot use.

    Raises
    ------
    BundleError
        If either is smaller than 2x2, the N decoded (h, w) depth + confidence maps
        would exceed :data:`MAX_DEPTH_STACK_BYTES`, or the aspect ratios differ.
    """
    H, W = image_shape
    h, w = depth_shape
    if min(H, W) < 2 or min(h, w) < 2:
        raise BundleError(
            f"img_0/depth_0: image {image_shape} and depth {depth_shape} must be at "
            "least 2x2"
        )
    # 5 bytes a pixel: float32 depth plus uint8 confidence, all held at once
    if num_frames * h * w * 5 > MAX_DEPTH_STACK_BYTES:
        raise BundleError(
            f"depth_0: {num_frames} depth maps of {depth_shape} exceed the limit of "
            f"{MAX_DEPTH_STACK_BYTES >> 20} MiB"
        )
    if abs(H / h - W / w) > 1e-9:
        raise BundleError(
            f"depth_0: shape {depth_shape} does not share the image's aspect ratio {image_shape}"
        )


def _read_depths(
    reader: NpzReader, num_frames: int, depth_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Decode every depth and confidence map, one frame at a time, masking bad depth.

    Returns
    -------
    depths : (N, h, w) float32 array
        Metres; NaN, infinite, non-positive and implausibly far pixels set to NaN.
    confs : (N, h, w) uint8 array
    masked : int
        How many depth pixels were set to NaN.
    masked_frames : int
        In how many frames.

    Raises
    ------
    BundleError
        If a frame has no valid depth pixel at all.
    """
    h, w = depth_shape
    depths = np.empty((num_frames, h, w), dtype=np.float32)
    confs = np.empty((num_frames, h, w), dtype=np.uint8)
    masked = 0
    masked_frames = 0
    for i in range(num_frames):
        d = reader.array(f"depth_{i}").astype(np.float32, copy=True)
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(d) | (d <= 0) | (d > MAX_DEPTH_M)
        nbad = int(bad.sum())
        if nbad == d.size:
            raise BundleError(
                f"depth_{i}: no valid depth value (all NaN, inf, <= 0 or > {MAX_DEPTH_M:g} m)"
            )
        if nbad:
            d[bad] = np.nan
            masked += nbad
            masked_frames += 1
        depths[i] = d
        confs[i] = reader.array(f"conf_{i}")
    return depths, confs, masked, masked_frames


def _load_ground_truth(reader: NpzReader, bundle: Bundle, image_shape) -> None:
    """Optional ground-truth extension keys: ``gt_depth``, ``gt_world_to_camera``, ``scene_name``."""
    if "gt_depth" in reader:
        bundle.gt_depth = _read_gt_depth(reader, image_shape)
    if "gt_world_to_camera" in reader:
        bundle.gt_T_cam_from_world = _read_gt_poses(reader, bundle.num_frames)
    if "scene_name" in reader:
        sn = reader.array("scene_name")
        if sn.dtype.kind not in "US" or sn.shape != ():
            raise BundleError(f"scene_name: expected a 0-d string, got {sn.dtype} {sn.shape}")
        bundle.scene_name = str(sn.item() if sn.dtype.kind == "U" else sn.item().decode())


def _read_gt_depth(reader: NpzReader, image_shape) -> np.ndarray:
    """Ground-truth depth, an (H, W) float32 array in metres, invalid pixels NaN."""
    _check_header(reader, "gt_depth", np.float32, shape=image_shape)
    gt = reader.array("gt_depth").copy()
    with np.errstate(invalid="ignore"):
        gt[~np.isfinite(gt) | (gt <= 0) | (gt > MAX_DEPTH_M)] = np.nan
    return gt


def _read_gt_poses(reader: NpzReader, num_frames: int) -> np.ndarray:
    """Ground-truth poses as OpenCV world-to-camera, an (N, 4, 4) float64 array.

    Raises
    ------
    BundleError
        If the stored (N, 4, 4) ARKit view matrices have the wrong shape or dtype,
        or one is not rigid.
    """
    hdr = reader.header("gt_world_to_camera")
    if hdr.shape != (num_frames, 4, 4) or hdr.dtype.kind != "f":
        raise BundleError(
            f"gt_world_to_camera: expected float (N={num_frames}, 4, 4), "
            f"got {hdr.dtype} {hdr.shape}"
        )
    gt_w2c = reader.array("gt_world_to_camera").astype(np.float64)
    for i in range(num_frames):
        try:
            check_rigid(gt_w2c[i], f"gt_world_to_camera[{i}]")
        except HndrError as exc:
            raise BundleError(str(exc)) from None
    return opencv_from_arkit(gt_w2c)


def _string_key(reader: NpzReader, key: str, allowed) -> str:
    sn = reader.array(key)
    if sn.dtype.kind not in "US" or sn.shape != ():
        raise BundleError(f"{key}: expected a 0-d string, got {sn.dtype} {sn.shape}")
    value = str(sn.item() if sn.dtype.kind == "U" else sn.item().decode())
    if value not in allowed:
        raise BundleError(f"{key}: expected one of {', '.join(allowed)}, got {value!r}")
    return value


def _load_capture_metadata(reader: NpzReader, bundle: Bundle) -> None:
    """Optional synthetic-capture keys (docs/synthetic-bundles.md); absent in real bundles."""
    from hndr_classic.geometry.rolling_shutter import POSE_LINES, READOUT_AXES

    if "gt_readout_s" in reader:
        r = reader.array("gt_readout_s")
        if r.dtype.kind != "f" or r.shape != () or not np.isfinite(r) or float(r) < 0:
            raise BundleError(f"gt_readout_s: expected a finite 0-d float >= 0, got {r!r}")
        bundle.gt_readout_s = float(r)
    if "readout_axis" in reader:
        bundle.readout_axis = _string_key(reader, "readout_axis", READOUT_AXES)
    if "pose_line" in reader:
        bundle.pose_line = _string_key(reader, "pose_line", tuple(POSE_LINES))
    if "motion_model" in reader:
        bundle.motion_model = _string_key(reader, "motion_model", ("brownian", "smooth"))


def require_parallax(bundle: Bundle, frames=None, min_baseline_mm: float = 0.05) -> float:
    """Refuse bundles whose query frames have (almost) no baseline.

    Photometric refinement needs parallax: with all camera centres within
    ``min_baseline_mm`` of the reference, depth is unobservable from the images.

    Returns
    -------
    max_baseline_mm : float

    Raises
    ------
    BundleError
    """
    b = bundle.baselines_m() * 1000.0
    if frames is not None:
        b = b[[i for i in frames if i != 0]] if len(frames) else b[:0]
    best = float(b.max()) if b.size else 0.0
    if best < min_baseline_mm:
        raise BundleError(
            f"world_to_camera: zero baseline (largest camera move {best:.4f} mm < "
            f"{min_baseline_mm} mm): no parallax to refine depth from"
        )
    return best
