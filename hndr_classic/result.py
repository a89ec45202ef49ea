"""The common output contract of every depth method, and its file format.

Every method (``zavg``, ``classic``, ``neural``) takes a :class:`~hndr_classic.bundle.Bundle`
and a :class:`RefineRequest` and returns a :class:`DepthResult`; ``hndr refine``
writes it as an ``.npz`` with the keys ``depth``, ``confidence``, ``method``,
``runtime_s`` (plus ``config`` as a JSON string).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hndr_classic.atomic import write_npz
from hndr_classic.bundle.npz import NpzReader
from hndr_classic.errors import HndrError, fmt_path


@dataclass
class RefineRequest:
    """What the caller asks of a method, independent of the method's own config.

    Attributes
    ----------
    frames : list of int, optional
        Query frames to use (frame 0 is always the reference); ``None`` = all.
    config_path : str, optional
        A JSON file with the method's config fields.
    preset : str, optional
        A named config preset of the method (e.g. ``"paper"``, ``"quick"``).
    overrides : dict
        Config fields to override (used by ablations), applied last.
    device : str, optional
        ``"cpu"``/``"cuda"`` for methods that care.
    seed : int
    resume : bool
        Continue from a checkpoint in ``work_dir`` where the method supports it.
    work_dir : str, optional
        Folder for checkpoints and logs.
    progress : bool
        Show progress bars.
    """

    frames: list[int] | None = None
    config_path: str | None = None
    preset: str | None = None
    overrides: dict = field(default_factory=dict)
    device: str | None = None
    seed: int = 0
    resume: bool = False
    work_dir: str | None = None
    progress: bool = True


@dataclass
class DepthResult:
    """A refined reference depth map and how it was made.

    Attributes
    ----------
    depth : (H, W) float32 array
        Depth of frame 0 at image resolution, metres (camera z).
    confidence : (H, W) float32 array
        In ``[0, 1]``.
    method : str
    runtime_s : float
        Wall time of the method, excluding bundle loading.
    config : dict
        JSON-serialisable config actually used.
    extras : dict
        Optional additional per-pixel maps (name -> (H, W) array) or scalars.
    T_qry_from_ref : (N, 4, 4) float64 array or None
        Relative poses used for the result (OpenCV camera axes; maps a point in
        frame 0's camera frame into frame ``i``'s; entry 0 the identity): refined
        where the method refined them, the stored ones otherwise. ``None`` lets
        the caller fill in the bundle's stored poses.
    depth_std : (H, W) float32 array or None
        Posterior standard deviation of ``depth`` per pixel, metres (finite,
        >= 0), where the method estimates one (``classic``); ``None`` otherwise.
    """

    depth: np.ndarray
    confidence: np.ndarray
    method: str
    runtime_s: float
    config: dict = field(default_factory=dict)
    extras: dict = field(default_factory=dict)
    T_qry_from_ref: np.ndarray | None = None
    depth_std: np.ndarray | None = None

    def __post_init__(self):
        self.depth = np.asarray(self.depth, dtype=np.float32)
        self.confidence = np.clip(np.asarray(self.confidence, dtype=np.float32), 0.0, 1.0)
        if self.depth.ndim != 2:
            raise HndrError(f"depth: expected (H, W), got {self.depth.shape}")
        if self.confidence.shape != self.depth.shape:
            raise HndrError(
                f"confidence: shape {self.confidence.shape} != depth shape {self.depth.shape}"
            )
        if self.T_qry_from_ref is None and isinstance(self.extras.get("T_qry_from_ref"),
                                                      np.ndarray):
            self.T_qry_from_ref = self.extras.pop("T_qry_from_ref")
        if self.T_qry_from_ref is not None:
            self.T_qry_from_ref = check_relative_poses(self.T_qry_from_ref)
        if self.depth_std is not None:
            self.depth_std = check_depth_std(self.depth_std, self.depth.shape)


def check_depth_std(depth_std, shape) -> np.ndarray:
    """Validate ``depth_std``: a finite, non-negative float (H, W) array of ``shape``.

    Returns
    -------
    depth_std : (H, W) float32 array

    Raises
    ------
    HndrError
        Naming the key and the problem.
    """
    s = np.asarray(depth_std)
    if s.dtype.kind != "f" or s.shape != tuple(shape):
        raise HndrError(f"depth_std: expected a float array of shape {tuple(shape)}, "
                        f"got {s.dtype} {s.shape}")
    if not np.isfinite(s).all():
        raise HndrError("depth_std: contains NaN or inf")
    if (s < 0).any():
        raise HndrError("depth_std: contains negative values")
    return s.astype(np.float32)


def check_relative_poses(T_qry_from_ref) -> np.ndarray:
    """Validate ``T_qry_from_ref``: finite float (N, 4, 4), rigid, entry 0 the identity.

    Returns
    -------
    T_qry_from_ref : (N, 4, 4) float64 array

    Raises
    ------
    HndrError
        Naming the key and the problem.
    """
    T = np.asarray(T_qry_from_ref)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1 or T.dtype.kind != "f":
        raise HndrError(f"T_qry_from_ref: expected a float (N, 4, 4) array, got {T.dtype} {T.shape}")
    T = T.astype(np.float64)
    if not np.isfinite(T).all():
        raise HndrError("T_qry_from_ref: contains NaN or inf")
    R = T[:, :3, :3]
    ortho = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max()
    if ortho > 1e-4 or np.abs(T[:, 3] - [0, 0, 0, 1]).max() > 1e-9:
        raise HndrError(f"T_qry_from_ref: not rigid transforms (orthonormality error {ortho:.2g})")
    if np.abs(T[0] - np.eye(4)).max() > 1e-6:
        raise HndrError("T_qry_from_ref: entry 0 (the reference) must be the identity")
    return T


def save_result(path, result: DepthResult) -> None:
    """Write a :class:`DepthResult` atomically as ``.npz``."""
    write_npz(
        path,
        depth=result.depth,
        confidence=result.confidence,
        method=np.array(result.method),
        runtime_s=np.array(float(result.runtime_s)),
        config=np.array(json.dumps(result.config, default=str)),
        **({} if result.T_qry_from_ref is None
           else {"T_qry_from_ref": np.asarray(result.T_qry_from_ref, np.float64)}),
        **({} if result.depth_std is None
           else {"depth_std": check_depth_std(result.depth_std, result.depth.shape)}),
    )


def load_depth_std(path, shape=None) -> np.ndarray | None:
    """``depth_std`` of a ``refine`` output ``.npz`` (``None`` if it has none, or for
    a ``.npy`` depth map), validated against ``shape`` (default: the file's depth).

    Returns
    -------
    depth_std : (H, W) float32 array or None
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError:
        return None
    if magic not in (b"PK\x03\x04", b"PK\x05\x06"):
        return None
    with NpzReader(path) as r:
        if "depth_std" not in r:
            return None
        s = r.array("depth_std")
        if shape is None:
            shape = r.array("depth").shape if "depth" in r else s.shape
    return check_depth_std(s, shape)


def load_result_poses(path) -> np.ndarray | None:
    """``T_qry_from_ref`` of a ``refine`` output ``.npz`` (``None`` if it has none).

    Returns
    -------
    T_qry_from_ref : (N, 4, 4) float64 array or None
    """
    path = Path(path)
    if path.suffix != ".npz":
        return None
    with NpzReader(path) as r:
        if "T_qry_from_ref" not in r:
            return None
        return check_relative_poses(r.array("T_qry_from_ref"))


def load_depth_file(path) -> np.ndarray:
    """Load a depth map from an ``.npy`` array or a ``refine`` output ``.npz``.

    Never unpickles.

    Returns
    -------
    depth : (H, W) float32 array

    Raises
    ------
    HndrError
        If the file is missing, unreadable, or holds no 2-D ``depth``.
    """
    path = Path(path)
    name = fmt_path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except FileNotFoundError:
        raise HndrError(f"{name}: file not found") from None
    except OSError as exc:
        raise HndrError(f"{name}: cannot read ({exc.strerror or exc})") from None
    # By content, not by name: a refine output renamed to depth.bin is still a zip.
    if magic[:4] == b"PK\x03\x04" or magic[:4] == b"PK\x05\x06":
        with NpzReader(path) as r:
            if "depth" not in r:
                raise HndrError(f"depth: missing from {fmt_path(path.name)}")
            depth = r.array("depth")
    elif magic == b"\x93NUMPY":
        try:
            with open(path, "rb") as f:
                depth = np.load(f, allow_pickle=False)
        except MemoryError:
            raise HndrError(f"{name}: too large to load") from None
        except ValueError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else "invalid"
            raise HndrError(f"{name}: not a plain numeric .npy array ({first})") from None
        except Exception as exc:
            raise HndrError(f"{name}: cannot read ({type(exc).__name__})") from None
    else:
        raise HndrError(f"{name}: neither a .npy array nor a refine output .npz")
    if depth.ndim != 2 or depth.dtype.kind not in "fiu":
        raise HndrError(f"depth: expected a 2-D numeric array, got {depth.dtype} {depth.shape}")
    if min(depth.shape) < 1:
        raise HndrError(f"depth: empty array of shape {depth.shape}")
    if depth.dtype.kind in "iu":
        finite = depth[depth > 0]
        if finite.size and float(np.median(finite)) > 100:
            warnings.warn(
                f"{fmt_path(path.name)}: integer depth with median {float(np.median(finite)):g}; "
                "depth is read as metres (millimetres? divide by 1000 first)",
                stacklevel=2,
            )
    return depth.astype(np.float32)
