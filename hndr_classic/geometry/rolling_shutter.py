"""Rolling-shutter camera model: every sensor line has its own exposure time and pose.

A rolling-shutter sensor reads its lines out one after another over the readout
time ``readout`` (seconds). Line ``l`` of ``L`` lines of frame ``i`` is exposed at

    t_i + tau,    tau = (l / L - s0) * readout

where ``t_i`` is the frame's timestamp, the time of its stored pose, and ``s0`` says
which line that is: ``0`` for the first line read, ``0.5`` for the middle line
(:data:`POSE_LINES`). The camera pose of that line is the stored pose moved along
the frame's velocity ``nu = (omega, v)`` (angular, rad/s, then linear, m/s, both in
the camera frame: a left perturbation, the convention of
:func:`hndr_classic.geometry.projection.project_jacobian_pose`) for the time
``tau``::

    T_cam(tau)_from_world = E(tau nu) @ T_cam_from_world,   E(xi) = [so3_exp(omega) | v]

Lines and pixels (:data:`READOUT_AXES`)
---------------------------------------
A phone sensor reads out its *landscape* rows (``y_l = 0`` first). The bundle's
images are portrait, ``u = (W - 1) - y_l`` (``/work/shared/docs/bundle-format.md``),
so a portrait image is read out along its **columns**, from ``u = W - 1`` down to
``u = 0``: ``"u_desc"``, the default for a portrait phone bundle. ``"u_asc"``,
``"v_asc"`` (rows top to bottom: an ordinary landscape camera) and ``"v_desc"`` are
the other three. The line index of a pixel is continuous (``l = (W - 1) - u`` for
``"u_desc"``, so sub-pixel positions have sub-line times) and ``L`` is the number of
lines (W for columns, H for rows).

Projection
----------
Where a 3-D point lands depends on the pose, which depends on the line it lands on:
``x = pi(K, E(tau nu) T X)`` with ``tau = g(x)`` (the line time above, affine in
``x``). :func:`project_rolling` solves this by Newton steps on the scalar ``tau``
(the motion during a readout moves a pixel by well under one line, so the map is a
strong contraction: 3 steps reach 1e-12 s for hand shake). Its Jacobians follow from
the implicit function theorem: with the partials at fixed ``tau`` ``dx/dtheta|tau``,
``a = dx/dtau`` and ``G = dg/dx``,

    dx/dtheta = dx/dtheta|tau + a (G dx/dtheta|tau + dg/dtheta) / (1 - G a)

(``dg/dtheta`` is non-zero only for the readout time: ``dg/dreadout = tau / readout``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hndr_classic.errors import HndrError
from hndr_classic.geometry.pose import invert_rigid, skew, so3_exp, so3_log
from hndr_classic.geometry.projection import (
    _check_K,
    _check_last,
    _check_pose,
    project,
    project_jacobian,
    unproject,
)

#: Readout directions: which pixel coordinate indexes the sensor lines, and which way.
READOUT_AXES = ("u_desc", "u_asc", "v_asc", "v_desc")
#: Which line the stored pose (the frame timestamp) refers to: fraction ``s0``.
POSE_LINES = {"first": 0.0, "middle": 0.5}
#: Default direction for a portrait iPhone bundle (sensor rows = portrait columns,
#: the first-read landscape row ``y_l = 0`` is portrait column ``W - 1``).
DEFAULT_READOUT_AXIS = "u_desc"
#: Default reference line of the stored pose (ARKit does not document it; we assume
#: the middle line, whose pose is the average over the readout).
DEFAULT_POSE_LINE = "middle"


@dataclass(frozen=True)
class RollingShutter:
    """Timing of a rolling-shutter image.

    Attributes
    ----------
    readout_s : float
        Time from the first line to the last (seconds, >= 0; 0 is a global shutter).
    shape : (H, W)
        Image size (the line count comes from it).
    axis : str
        One of :data:`READOUT_AXES`.
    pose_line : str
        One of :data:`POSE_LINES`: the line the stored pose refers to.
    """

    readout_s: float
    shape: tuple[int, int]
    axis: str = DEFAULT_READOUT_AXIS
    pose_line: str = DEFAULT_POSE_LINE

    def __post_init__(self) -> None:
        if self.axis not in READOUT_AXES:
            raise HndrError(f"readout_axis: expected one of {', '.join(READOUT_AXES)}, "
                            f"got {self.axis!r}")
        if self.pose_line not in POSE_LINES:
            raise HndrError(f"pose_line: expected one of {', '.join(POSE_LINES)}, "
                            f"got {self.pose_line!r}")
        r = float(self.readout_s)
        if not (np.isfinite(r) and r >= 0):
            raise HndrError(f"readout_s: must be a finite number >= 0, got {self.readout_s!r}")
        H, W = (int(x) for x in self.shape)
        if H < 1 or W < 1:
            raise HndrError(f"shape: expected positive (H, W), got {self.shape!r}")
        object.__setattr__(self, "shape", (H, W))

    @property
    def num_lines(self) -> int:
        return self.shape[1] if self.axis[0] == "u" else self.shape[0]

    def line_gradient(self) -> np.ndarray:
        """``d tau / d (u, v)`` per second of readout, i.e. ``G / readout``: (2,)."""
        sign = -1.0 if self.axis.endswith("desc") else 1.0
        g = np.zeros(2)
        g[0 if self.axis[0] == "u" else 1] = sign / self.num_lines
        return g

    def line_fraction(self, pixels: np.ndarray) -> np.ndarray:
        """``l / L`` of each pixel (continuous), (...) float64."""
        pixels = _check_last(pixels, 2, "pixels").astype(np.float64)
        H, W = self.shape
        c = pixels[..., 0] if self.axis[0] == "u" else pixels[..., 1]
        n = W if self.axis[0] == "u" else H
        line = (n - 1) - c if self.axis.endswith("desc") else c
        return line / self.num_lines

    def offset(self, pixels: np.ndarray, readout_s: float | None = None) -> np.ndarray:
        """Exposure time of each pixel relative to the stored pose, ``tau``; (...) s."""
        r = self.readout_s if readout_s is None else float(readout_s)
        return (self.line_fraction(pixels) - POSE_LINES[self.pose_line]) * r

    def offset_range(self) -> tuple[float, float]:
        """Earliest and latest ``tau`` over the image (seconds)."""
        s0 = POSE_LINES[self.pose_line]
        L = self.num_lines
        return (-s0 * self.readout_s, ((L - 1) / L - s0) * self.readout_s)


# --------------------------------------------------------------- line-time pose
def _check_velocity(nu: np.ndarray) -> np.ndarray:
    nu = np.asarray(nu, dtype=np.float64)
    if nu.shape != (6,):
        raise HndrError(f"velocity: expected shape (6,) (omega, v), got {nu.shape}")
    return nu


def motion(tau: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """``E(tau nu)``: the camera motion over ``tau`` seconds, (..., 4, 4).

    Parameters
    ----------
    tau : (...) array
        Seconds.
    velocity : (6,) array
        ``(omega, v)``: rad/s then m/s, camera frame.
    """
    nu = _check_velocity(velocity)
    tau = np.asarray(tau, dtype=np.float64)
    E = np.zeros(tau.shape + (4, 4))
    E[..., :3, :3] = so3_exp(tau[..., None] * nu[:3])
    E[..., :3, 3] = tau[..., None] * nu[3:]
    E[..., 3, 3] = 1.0
    return E


def line_pose(T_cam_from_world: np.ndarray, velocity: np.ndarray, tau: np.ndarray
              ) -> np.ndarray:
    """Pose of the line exposed ``tau`` seconds after the stored pose.

    Parameters
    ----------
    T_cam_from_world : (4, 4) array
        Stored pose.
    velocity : (6,) array
    tau : (...) array

    Returns
    -------
    T_line_from_world : (..., 4, 4) float64 array
        ``E(tau nu) @ T_cam_from_world``.
    """
    T = _check_pose(T_cam_from_world, "T_cam_from_world")
    return motion(tau, velocity) @ T


def _apply(R: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", R, p) + t


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): ``d(so3_exp(phi) q)/dphi = -[so3_exp(phi) q]_x J_l(phi)``.

    Parameters
    ----------
    phi : (..., 3) array

    Returns
    -------
    J : (..., 3, 3) float64 array
        ``I + (1 - cos t)/t^2 [phi]_x + (t - sin t)/t^3 [phi]_x^2``.
    """
    phi = np.asarray(phi, dtype=np.float64)
    t = np.linalg.norm(phi, axis=-1)[..., None, None]
    S = skew(phi)
    small = t < 1e-5
    safe = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - t**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) + a * S + b * (S @ S)


# ------------------------------------------------------------------ unprojection
def unproject_rolling(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray,
                      T_cam_from_world: np.ndarray, velocity: np.ndarray,
                      shutter: RollingShutter) -> np.ndarray:
    """Lift pixels at known depth to world points, each from its own line's pose.

    Parameters
    ----------
    pixels : (..., 2) array
    depth : (...) array
        Camera z in the pixel's *line* camera (what a rolling-shutter pixel sees).
    K : (3, 3) array
    T_cam_from_world : (4, 4) array
        Stored pose of the frame.
    velocity : (6,) array
    shutter : RollingShutter

    Returns
    -------
    points_world : (..., 3) float64 array
    """
    p = unproject(pixels, depth, K)
    T_line = line_pose(T_cam_from_world, velocity, shutter.offset(pixels))
    T_world = invert_rigid(T_line)
    return _apply(T_world[..., :3, :3], T_world[..., :3, 3], p)


# -------------------------------------------------------------------- projection
@dataclass
class RollingProjection:
    """Result of :func:`project_rolling`.

    Attributes
    ----------
    pixels : (..., 2) float64 array
    tau : (...) float64 array
        Exposure time of the pixel relative to the stored pose (seconds).
    points_cam : (..., 3) float64 array
        The point in the camera of its line.
    residual_s : (...) float64 array
        ``|tau - g(pixels)|`` after the last step (convergence check).
    """

    pixels: np.ndarray
    tau: np.ndarray
    points_cam: np.ndarray
    residual_s: np.ndarray


def project_rolling(points_world: np.ndarray, K: np.ndarray, T_cam_from_world: np.ndarray,
                    velocity: np.ndarray, shutter: RollingShutter, iterations: int = 4
                    ) -> RollingProjection:
    """Project world points into a rolling-shutter image (implicit line, Newton steps).

    Parameters
    ----------
    points_world : (..., 3) array
    K : (3, 3) array
    T_cam_from_world : (4, 4) array
        Stored pose (that of line ``s0``).
    velocity : (6,) array
        ``(omega, v)`` in the camera frame.
    shutter : RollingShutter
    iterations : int
        Newton steps on ``tau``, starting at the global-shutter pixel's line.

    Returns
    -------
    RollingProjection
        Points behind the camera give NaN pixels.
    """
    X = _check_last(points_world, 3, "points_world").astype(np.float64)
    K = _check_K(K, "K")
    T = _check_pose(T_cam_from_world, "T_cam_from_world")
    nu = _check_velocity(velocity)
    q = _apply(T[:3, :3], T[:3, 3], X)
    G = shutter.line_gradient() * shutter.readout_s
    tau = shutter.offset(project(q, K))
    tau = np.where(np.isfinite(tau), tau, 0.0)
    for _ in range(max(int(iterations), 1)):
        p = _moved(q, nu, tau)
        x = project(p, K)
        a = _dx_dtau(p, q, nu, tau, K)
        f = tau - shutter.offset(x)
        fp = 1.0 - a @ G
        tau = tau - f / fp
    p = _moved(q, nu, tau)
    x = project(p, K)
    return RollingProjection(x, tau, p, np.abs(tau - shutter.offset(x)))


def _moved(q: np.ndarray, nu: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``E(tau nu) q`` for camera points ``q`` (stored pose) and times ``tau``."""
    R = so3_exp(tau[..., None] * nu[:3])
    return _apply(R, tau[..., None] * nu[3:], q)


def _dx_dtau(p: np.ndarray, q: np.ndarray, nu: np.ndarray, tau: np.ndarray, K: np.ndarray
             ) -> np.ndarray:
    """``d pixel / d tau`` at fixed point: ``J_pi (omega x R q + v)``, (..., 2)."""
    dp = np.cross(nu[:3], p - tau[..., None] * nu[3:]) + nu[3:]
    return np.einsum("...ij,...j->...i", project_jacobian(p, K), dp)


@dataclass
class RollingJacobians:
    """Jacobians of :func:`project_rolling`'s pixel (total, through the implicit line).

    Attributes
    ----------
    d_point : (..., 2, 3)
        W.r.t. the world point.
    d_pose : (..., 2, 6)
        W.r.t. a left correction ``xi = (omega, v)`` of the stored pose,
        ``T -> [so3_exp(omega) | v] @ T``, at ``xi = 0``.
    d_velocity : (..., 2, 6)
        W.r.t. the velocity ``(omega, v)``.
    d_readout : (..., 2)
        W.r.t. the readout time (pixels per second).
    """

    d_point: np.ndarray
    d_pose: np.ndarray
    d_velocity: np.ndarray
    d_readout: np.ndarray


def project_rolling_jacobians(points_world: np.ndarray, K: np.ndarray,
                              T_cam_from_world: np.ndarray, velocity: np.ndarray,
                              shutter: RollingShutter, iterations: int = 4
                              ) -> tuple[RollingProjection, RollingJacobians]:
    """:func:`project_rolling` and its analytic Jacobians (implicit function theorem).

    Returns
    -------
    projection : RollingProjection
    jacobians : RollingJacobians
    """
    proj = project_rolling(points_world, K, T_cam_from_world, velocity, shutter, iterations)
    X = np.asarray(points_world, np.float64)
    T = _check_pose(T_cam_from_world, "T_cam_from_world")
    nu = _check_velocity(velocity)
    K = _check_K(K, "K")
    tau = proj.tau
    p = proj.points_cam
    q = _apply(T[:3, :3], T[:3, 3], X)
    Rt = so3_exp(tau[..., None] * nu[:3])
    Jpi = project_jacobian(p, K)
    JR = Jpi @ Rt                                   # d x / d q at fixed tau
    a = _dx_dtau(p, q, nu, tau, K)
    G = shutter.line_gradient() * shutter.readout_s
    denom = (1.0 - a @ G)[..., None]

    def total(partial: np.ndarray, dg: np.ndarray | None = None) -> np.ndarray:
        # dx/dtheta = partial + a (G partial + dg) / (1 - G a)
        num = np.einsum("i,...ij->...j", G, partial)
        if dg is not None:
            num = num + dg
        return partial + a[..., :, None] * (num / denom)[..., None, :]

    d_point = total(JR @ T[:3, :3])
    dq = np.zeros(q.shape + (6,))
    dq[..., :, :3] = -skew(q)
    dq[..., 0, 3] = dq[..., 1, 4] = dq[..., 2, 5] = 1.0
    d_pose = total(JR @ dq)
    # velocity at fixed tau: p = so3_exp(tau w) q + tau v
    Jl = so3_left_jacobian(tau[..., None] * nu[:3])
    Rq = _apply(Rt, np.zeros(3), q)
    dvel = np.concatenate([-tau[..., None, None] * (skew(Rq) @ Jl),
                           tau[..., None, None] * np.eye(3)], axis=-1)
    d_velocity = total(Jpi @ dvel)
    # readout: g = (l/L - s0) r, so dg/dr = tau / r (the line fraction of the pixel)
    frac = shutter.line_fraction(proj.pixels) - POSE_LINES[shutter.pose_line]
    d_readout = total(np.zeros(q.shape[:-1] + (2, 1)), frac[..., None])[..., 0]
    return proj, RollingJacobians(d_point, d_pose, d_velocity, d_readout)


# -------------------------------------------------------------- path velocities
def _log_motion(D: np.ndarray) -> np.ndarray:
    """``(omega, v)`` of ``D = [R | v]`` in the first-order map ``E`` of the model."""
    return np.concatenate([so3_log(D[:3, :3]), D[:3, 3]])


def path_velocities(T_rel: dict[int, np.ndarray], timestamps: np.ndarray,
                    frames=None, half_window: int = 2) -> dict[int, np.ndarray]:
    """Velocity ``(omega, v)`` of each frame in its own camera frame.

    Parameters
    ----------
    T_rel : dict frame -> (4, 4) array
        ``T_i_from_ref`` of every frame of the path (frame 0: identity).
    timestamps : (N,) array
        Seconds.
    frames : iterable of int, optional
        Frames to return (default all of ``T_rel``).
    half_window : int
        Neighbours used on each side (more average out pose noise, fewer follow
        faster motion).

    Returns
    -------
    velocities : dict frame -> (6,) float64 array
        rad/s then m/s. From a least-squares polynomial ``xi_j = nu dt + ...`` through
        the motions ``xi_j = log(T_j T_i^-1)`` to up to two neighbours on each side
        (degree ``min(3, count)``: a 4th-order central difference inside). Frames
        with no neighbour get zero.
    """
    idx = sorted(T_rel)
    out = {}
    for i in (idx if frames is None else frames):
        pos = idx.index(i)
        hw = max(int(half_window), 1)
        nb = [j for j in idx[max(0, pos - hw): pos + hw + 1] if j != i]
        if len(nb) < hw + 1 and len(idx) > hw + 1:   # an end frame: more on the one side
            lo = max(0, pos - hw - 1)
            nb = [j for j in idx[lo: pos + hw + 2] if j != i][:hw + 1]
        if not nb:
            out[i] = np.zeros(6)
            continue
        Ti_inv = invert_rigid(T_rel[i])
        dt = np.array([timestamps[j] - timestamps[i] for j in nb])
        xi = np.stack([_log_motion(T_rel[j] @ Ti_inv) for j in nb])
        deg = min(3, len(nb))
        A = np.stack([dt ** (p + 1) for p in range(deg)], axis=1)
        coef, *_ = np.linalg.lstsq(A, xi, rcond=None)
        out[i] = coef[0]
    return out


__all__ = ["READOUT_AXES", "POSE_LINES", "DEFAULT_READOUT_AXIS", "DEFAULT_POSE_LINE",
           "RollingShutter", "RollingProjection", "RollingJacobians", "motion", "line_pose",
           "so3_left_jacobian", "unproject_rolling", "project_rolling",
           "project_rolling_jacobians", "path_velocities"]
