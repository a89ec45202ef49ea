"""Writing bundles in the capture app's ``frame_bundle.npz`` format.

Frames are streamed into the zip archive one at a time (a full 120-frame bundle is
about 1 GB of uint8 images, which never needs to be in memory at once), and the file
appears under its final name only once complete. ``info_i`` is written as the app
writes it, a pickled dict in a 0-d object array, so the paper's own reader
(``np.load(path, allow_pickle=True)``) loads the result.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from collections.abc import Iterable

import numpy as np

from hndr_classic.atomic import atomic_path
from hndr_classic.bundle.reader import FrameInfo
from hndr_classic.errors import BundleError


@dataclass
class Frame:
    """One frame to write.

    Attributes
    ----------
    image : (H, W, 3) uint8 array
        Portrait RGB.
    depth : (h, w) float32 array
        Phone depth, metres.
    conf : (h, w) uint8 array
        ARKit confidence 0/1/2.
    info : FrameInfo or dict
        Metadata with the keys of ``info_i``.
    """

    image: np.ndarray
    depth: np.ndarray
    conf: np.ndarray
    info: FrameInfo | dict = field(default_factory=dict)


def _info_dict(info: FrameInfo | dict) -> dict:
    if isinstance(info, FrameInfo):
        return info.to_dict()
    return dict(info)


def _write_member(zf: zipfile.ZipFile, key: str, arr: np.ndarray) -> None:
    arr = np.asanyarray(arr)
    with zf.open(key + ".npy", "w", force_zip64=True) as f:
        np.lib.format.write_array(f, arr, allow_pickle=arr.dtype.hasobject)


def write_bundle(
    path,
    frames: Iterable[Frame],
    *,
    gt_depth: np.ndarray | None = None,
    gt_world_to_camera: np.ndarray | None = None,
    scene_name: str | None = None,
    info_only: bool = False,
    progress=None,
    extra: dict | None = None,
) -> int:
    """Write a bundle atomically, streaming frames.

    Parameters
    ----------
    path : path-like
        Output ``.npz``.
    frames : iterable of Frame
        Frames in order; frame 0 is the reference.
    gt_depth : (H, W) float32 array, optional
        True depth of frame 0 (extension key).
    gt_world_to_camera : (N, 4, 4) array, optional
        True ARKit view matrices (extension key).
    scene_name : str, optional
    info_only : bool
        Write a pose-only ``info_bundle.npz`` (``info_i`` and ``num_frames``).
    progress : callable, optional
        Called with the frame index after each frame is written.
    extra : dict str -> array, optional
        Further optional extension keys (the synthetic bundles' capture metadata:
        ``gt_readout_s``, ``readout_axis``, ``pose_line``, ``motion_model``).

    Returns
    -------
    num_frames : int
    """
    n = 0
    with atomic_path(path, suffix=".npz") as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for frame in frames:
                info = np.empty((), dtype=object)
                info[()] = _info_dict(frame.info)
                if not info_only:
                    img = np.asarray(frame.image)
                    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                        raise BundleError(
                            f"img_{n}: expected uint8 (H, W, 3), got {img.dtype} {img.shape}"
                        )
                    _write_member(zf, f"img_{n}", img)
                    _write_member(zf, f"depth_{n}", np.asarray(frame.depth, dtype=np.float32))
                    _write_member(zf, f"conf_{n}", np.asarray(frame.conf, dtype=np.uint8))
                _write_member(zf, f"info_{n}", info)
                if progress is not None:
                    progress(n)
                n += 1
            if n == 0:
                raise BundleError("num_frames: a bundle needs at least one frame")
            _write_member(zf, "num_frames", np.array(n))
            if gt_depth is not None:
                _write_member(zf, "gt_depth", np.asarray(gt_depth, dtype=np.float32))
            if gt_world_to_camera is not None:
                g = np.asarray(gt_world_to_camera, dtype=np.float32)
                if g.shape != (n, 4, 4):
                    raise BundleError(f"gt_world_to_camera: expected ({n}, 4, 4), got {g.shape}")
                _write_member(zf, "gt_world_to_camera", g)
            if scene_name is not None:
                _write_member(zf, "scene_name", np.array(str(scene_name)))
            for key, value in (extra or {}).items():
                if key in _RESERVED or key.startswith(("img_", "depth_", "conf_", "info_")):
                    raise BundleError(f"{key}: an extra key may not replace a bundle key")
                _write_member(zf, key, np.asarray(value))
    return n


_RESERVED = ("num_frames", "gt_depth", "gt_world_to_camera", "scene_name")
