"""Rolling-shutter projection for the MLP's training step (``train.rolling_shutter``).

The same camera model as the explicit solver (``hndr_classic/explicit/rolling.py``,
docs/explicit-solver.md "Rolling shutter"; geometry in
:mod:`hndr_classic.geometry.rolling_shutter`): line ``l`` of frame ``i`` is exposed
``tau = (l / L - s0) * readout`` after its stored pose, at ``E(tau nu_i) T_i``, to
first order in ``tau``. Velocities are the derivative of the stored relative-pose
path at each frame's timestamp (:func:`~hndr_classic.geometry.rolling_shutter.path_velocities`);
the readout time is fixed (``train.readout_ms``; the explicit solver estimates it).

In the training step a query pixel is lifted from its own line camera, moved to the
reference, and lands on the reference line that the implicit projection
(:func:`project_rolling`, fixed-point steps) finds; the MLP's depth is the depth in
that line camera (what the reference pixel saw), and the refined point goes back to
the query through the query's line camera the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hndr_classic.bundle.reader import Bundle
from hndr_classic.geometry.rolling_shutter import RollingShutter, path_velocities
from hndr_neural.geometry import as_tensor64, project


@dataclass
class RollingData:
    """Rolling-shutter quantities of a :class:`~hndr_neural.data.FrameData`.

    Attributes
    ----------
    velocities : (N, 6) tensor
        ``(omega, v)`` of each row's frame (rad/s, m/s, its camera frame).
    coef : (3,) tensor
        ``tau = coef[0] + coef[1] u + coef[2] v`` (seconds) for working-size pixels.
    readout_s : float
    """

    velocities: torch.Tensor
    coef: torch.Tensor
    readout_s: float


def line_coefficients(shutter: RollingShutter, working_shape: tuple[int, int]) -> np.ndarray:
    """``(c, g_u, g_v)`` of the (affine) line time of working-size pixels.

    Working pixel ``x`` sits at full-resolution ``(x + 0.5) s - 0.5`` (area alignment).
    """
    H, W = working_shape
    Hf, Wf = shutter.shape

    def tau(u, v):
        return float(shutter.offset(np.array([(u + 0.5) * Wf / W - 0.5,
                                              (v + 0.5) * Hf / H - 0.5])))

    c = tau(0.0, 0.0)
    return np.array([c, tau(1.0, 0.0) - c, tau(0.0, 1.0) - c])


def rolling_data(bundle: Bundle, frame_ids: list[int], working_shape: tuple[int, int],
                 readout_ms: float, axis: str, pose_line: str, device=None,
                 dtype=torch.float32) -> RollingData:
    """Velocities of the rows' frames and the line-time map (stored path)."""
    assert bundle.image_shape is not None
    T_rel = {i: bundle.T_qry_from_ref(i, frame_ids[0]) for i in range(bundle.num_frames)}
    vel = path_velocities(T_rel, np.asarray(bundle.timestamps, np.float64), frame_ids)
    sh = RollingShutter(readout_ms * 1e-3, bundle.image_shape, axis, pose_line)
    return RollingData(as_tensor64(np.stack([vel[i] for i in frame_ids]), device, dtype),
                       as_tensor64(line_coefficients(sh, working_shape), device, dtype),
                       readout_ms * 1e-3)


def line_time(u: torch.Tensor, v: torch.Tensor, coef: torch.Tensor) -> torch.Tensor:
    """``tau`` of pixels, (...) seconds."""
    return coef[0] + coef[1] * u + coef[2] * v


def _motion(points: torch.Tensor, tau: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
    """``tau (w x p + v)``: the first-order motion of camera points over ``tau``."""
    w = nu[:3].expand_as(points)
    return tau[..., None] * (torch.linalg.cross(w, points, dim=-1) + nu[3:])


def line_to_stored(points_line: torch.Tensor, tau: torch.Tensor, nu: torch.Tensor
                   ) -> torch.Tensor:
    """Points of a line camera in the frame's stored camera, (..., 3)."""
    return points_line - _motion(points_line, tau, nu)


def stored_to_line(points: torch.Tensor, tau: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
    """Points of the stored camera in the camera of the line exposed at ``tau``."""
    return points + _motion(points, tau, nu)


def project_rolling(points: torch.Tensor, K: torch.Tensor, nu: torch.Tensor,
                    coef: torch.Tensor, iterations: int = 3):
    """Project stored-camera points into a rolling-shutter image (implicit line).

    Returns
    -------
    u, v : (...) tensors
    points_line : (..., 3) tensor
        The points in the camera of the line they land on.
    tau : (...) tensor
    """
    u, v = project(points, K)
    p = points
    tau = line_time(u, v, coef)
    for _ in range(iterations):
        tau = line_time(u, v, coef)
        p = stored_to_line(points, tau, nu)
        u, v = project(p, K)
    return u, v, p, tau
