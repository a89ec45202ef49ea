"""Per-frame constants of a training run, computed once and kept on the device.

Images stay uint8 (a full 120-frame bundle is ~1 GB that way, 4 GB as float) and are
converted only where sampled. Intrinsics and poses are the bundle's own
(``bundle.K``, ``bundle.T_qry_from_ref``), scaled with the shared
:func:`hndr_classic.geometry.camera.scale_intrinsics` when training at a reduced size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from hndr_classic.bundle.reader import Bundle
from hndr_classic.geometry.camera import scale_intrinsics
from hndr_classic.geometry.pose import invert_rigid
from hndr_classic.lidar import fill_holes_nearest
from hndr_neural.geometry import as_tensor64


@dataclass
class FrameData:
    """Everything the training step reads, as tensors on one device.

    Attributes
    ----------
    shape : (H, W)
        Working image size.
    depth_shape : (h, w)
    images : (N, H*W, 3) uint8 tensor
        Row 0 is the reference frame; rows ``1..`` the query frames in ``frame_ids``.
    depths : (N, h*w) float32 tensor
        Phone depth, holes filled with the nearest valid value.
    K : (N, 3, 3) tensor
        Working-size intrinsics.
    T_ref_from_qry, T_qry_from_ref : (N, 4, 4) tensors
    frame_ids : list of int
        Bundle frame index of each row (``frame_ids[0] == 0``).
    image_ref : (H, W, 3) uint8 numpy array
        The reference image at working size (confidence initialisation).
    """

    shape: tuple[int, int]
    depth_shape: tuple[int, int]
    images: torch.Tensor
    depths: torch.Tensor
    K: torch.Tensor
    T_ref_from_qry: torch.Tensor
    T_qry_from_ref: torch.Tensor
    frame_ids: list[int]
    image_ref: np.ndarray
    #: :class:`hndr_neural.rolling.RollingData` when ``train.rolling_shutter`` is on.
    rolling: Any = None

    @property
    def num_query(self) -> int:
        return len(self.frame_ids) - 1


def working_shape(image_shape: tuple[int, int], downscale: int) -> tuple[int, int]:
    """Image size after integer downscaling (rounded to whole pixels)."""
    H, W = image_shape
    return max(1, int(round(H / downscale))), max(1, int(round(W / downscale)))


def build_frame_data(bundle: Bundle, query_frames: list[int], downscale: int = 1,
                     device: str | torch.device = "cpu", dtype=torch.float32,
                     ref: int = 0) -> FrameData:
    """Load and convert the reference and query frames once.

    Parameters
    ----------
    bundle : Bundle
    query_frames : list of int
        Query frame indices (the reference excluded).
    downscale : int
        Integer image reduction (area resize; ``K`` scaled to match).
    device, dtype : where and in which float type geometry lives.
    ref : int

    Returns
    -------
    FrameData
    """
    ids = [ref] + [i for i in query_frames if i != ref]
    # a frame bundle: these are set whenever has_images
    assert bundle.image_shape is not None and bundle.depth_shape is not None
    assert bundle.depths is not None and bundle.K is not None
    H0, W0 = bundle.image_shape
    dh, dw = bundle.depth_shape
    H, W = working_shape((H0, W0), downscale)
    scale = H / H0
    n = len(ids)
    images = torch.empty((n, H * W, 3), dtype=torch.uint8)
    depths = torch.empty((n, dh * dw), dtype=torch.float32)
    Ks, T_rq, T_qr = [], [], []
    image_ref: np.ndarray | None = None
    for row, i in enumerate(ids):
        img = bundle.image(i)
        if (H, W) != (H0, W0):
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        if row == 0:
            image_ref = np.ascontiguousarray(img)
        images[row] = torch.from_numpy(np.ascontiguousarray(img).reshape(H * W, 3))
        d = bundle.depths[i]
        d = fill_holes_nearest(d, np.isfinite(d))
        depths[row] = torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32).ravel())
        K = bundle.K[i] if scale == 1.0 else scale_intrinsics(bundle.K[i], scale)
        Ks.append(K)
        T = bundle.T_qry_from_ref(i, ref)
        T_qr.append(T)
        T_rq.append(invert_rigid(T))
    assert image_ref is not None  # row 0 (the reference) always runs
    return FrameData(
        shape=(H, W),
        depth_shape=(dh, dw),
        images=images.to(device),
        depths=depths.to(device),
        K=as_tensor64(np.stack(Ks), device, dtype),
        T_ref_from_qry=as_tensor64(np.stack(T_rq), device, dtype),
        T_qry_from_ref=as_tensor64(np.stack(T_qr), device, dtype),
        frame_ids=ids,
        image_ref=image_ref,
    )
