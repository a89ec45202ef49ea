"""Hand-shake trajectories and the pose bookkeeping of a synthetic bundle.

Model (per 1/60 s frame step, frame 0 at the origin of the reference camera):

* camera centre: 2-D Brownian motion in the reference image plane (x, y of the
  frame-0 camera) with per-axis step ``sigma``, plus Brownian z jitter with step
  ``Z_JITTER_RATIO * sigma``;
* rotation: 3-D Brownian motion of the rotation vector with per-axis step
  ``sigma_r`` (the rotation of camera i relative to camera 0 is
  ``so3_exp(r_i)``; at a few tenths of a degree composing increments by addition is
  exact to well below a micro-radian).

The steps are calibrated by simulation (200 000 trajectories of 120 frames): the
median over seeds of the *maximum* distance of a camera centre from frame 0 is
``BASELINE_PER_STEP`` step sigmas, and the median maximum rotation angle is
``ROTATION_PER_STEP`` step sigmas. ``SynthConfig.shake_baseline_mm = 6`` therefore
gives steps of 6 / 16.84 = 0.356 mm. Since the step is per 1/60 s, a shorter
bundle simply covers a shorter stretch of the same random walk (bundles of
different lengths with one seed share their first frames).
"""

from __future__ import annotations

import numpy as np

from hndr_classic.geometry.pose import invert_rigid, so3_exp

#: Frames the calibration refers to (2 s at 60 Hz, as in the paper).
CALIBRATION_FRAMES = 120
#: z step relative to the in-plane step.
Z_JITTER_RATIO = 0.25
#: Median max baseline of 120 frames in units of the per-axis step (simulated).
BASELINE_PER_STEP = 16.84
#: Median max rotation angle of 120 frames in units of the per-axis step (simulated).
ROTATION_PER_STEP = 20.13


def shake_steps(baseline_mm: float, tremor_deg: float) -> tuple[float, float]:
    """Per-frame Brownian step sizes for target median maxima over 2 s.

    Parameters
    ----------
    baseline_mm : float
        Target median maximum baseline of a 120-frame bundle (mm).
    tremor_deg : float
        Target median maximum rotation of a 120-frame bundle (degrees).

    Returns
    -------
    step_m : float
        Per-axis in-plane translation step (metres).
    step_rad : float
        Per-axis rotation-vector step (radians).
    """
    return baseline_mm * 1e-3 / BASELINE_PER_STEP, np.radians(tremor_deg) / ROTATION_PER_STEP


def simulate_shake(num_frames: int, rng: np.random.Generator, step_m: float,
                   step_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Random hand-shake trajectory relative to frame 0.

    Parameters
    ----------
    num_frames : int
    rng : numpy Generator
        Draws ``(num_frames - 1) x 6`` normals in order, so trajectories of one
        generator state share their prefix.
    step_m, step_rad : float
        See :func:`shake_steps`.

    Returns
    -------
    centres_ref : (N, 3) float64 array
        Camera centres in the frame-0 (OpenCV) camera, metres; row 0 is zero.
    rotvecs : (N, 3) float64 array
        Rotation vectors of ``R_ref_from_cam``; row 0 is zero.
    """
    steps = rng.standard_normal((max(num_frames - 1, 0), 6))
    steps[:, :3] *= step_m * np.array([1.0, 1.0, Z_JITTER_RATIO])
    steps[:, 3:] *= step_rad
    walk = np.concatenate([np.zeros((1, 6)), np.cumsum(steps, axis=0)], axis=0)
    return walk[:, :3], walk[:, 3:]


def poses_from_shake(T_ref_from_world: np.ndarray, centres_ref: np.ndarray,
                     rotvecs: np.ndarray) -> np.ndarray:
    """World-to-camera poses of a shaken camera.

    Parameters
    ----------
    T_ref_from_world : (4, 4) array
        Pose of frame 0.
    centres_ref, rotvecs : (N, 3) arrays
        From :func:`simulate_shake`.

    Returns
    -------
    T_cam_from_world : (N, 4, 4) float64 array
        ``inv(T_ref_from_cam_i) @ T_ref_from_world`` with
        ``T_ref_from_cam_i = [so3_exp(r_i) | c_i]``.
    """
    n = len(centres_ref)
    T_ref_from_cam = np.tile(np.eye(4), (n, 1, 1))
    T_ref_from_cam[:, :3, :3] = so3_exp(rotvecs)
    T_ref_from_cam[:, :3, 3] = centres_ref
    return invert_rigid(T_ref_from_cam) @ T_ref_from_world


def random_rigid(rng: np.random.Generator, max_angle_rad: float, max_translation_m: float,
                 min_angle_rad: float = 0.0) -> np.ndarray:
    """A random rigid transform (uniform axis, uniform angle and translation box).

    Returns
    -------
    T : (4, 4) float64 array
    """
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(min_angle_rad, max_angle_rad)
    T = np.eye(4)
    T[:3, :3] = so3_exp(axis * angle)
    T[:3, 3] = rng.uniform(-max_translation_m, max_translation_m, 3)
    return T


def max_baseline_m(T_cam_from_world: np.ndarray) -> float:
    """Largest distance of a camera centre from frame 0's (metres)."""
    c = invert_rigid(T_cam_from_world)[:, :3, 3]
    return float(np.max(np.linalg.norm(c - c[0], axis=1)))


# ------------------------------------------------------- ARKit-style metadata
#: Rotation taking ARKit *portrait* camera axes to ARKit *landscape* (sensor)
#: axes: the portrait image is the landscape one turned by 90 degrees
#: (``P = np.flip(L.T, 1)``), which gives ``x_land = -y_port``, ``y_land = x_port``.
R_LANDSCAPE_FROM_PORTRAIT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def world_pose_from_view(world_to_camera: np.ndarray) -> np.ndarray:
    """ARKit camera transform (camera-to-world, landscape sensor axes).

    Parameters
    ----------
    world_to_camera : (4, 4) array
        ARKit portrait view matrix (y up, z backwards).

    Returns
    -------
    world_pose : (4, 4) float64 array
        ``inv(world_to_camera) @ T_portrait_from_landscape``.
    """
    T_port_from_land = np.eye(4)
    T_port_from_land[:3, :3] = R_LANDSCAPE_FROM_PORTRAIT.T
    return invert_rigid(world_to_camera) @ T_port_from_land


def euler_from_world_pose(world_pose: np.ndarray) -> np.ndarray:
    """ARKit-style Euler angles ``(pitch, yaw, roll)`` of a camera transform.

    Uses ``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)`` (ARKit's yaw-pitch-roll order).

    Parameters
    ----------
    world_pose : (4, 4) array

    Returns
    -------
    euler : (3,) float64 array
        Radians.
    """
    R = np.asarray(world_pose, dtype=np.float64)[:3, :3]
    pitch = np.arcsin(np.clip(-R[1, 2], -1.0, 1.0))
    yaw = np.arctan2(R[0, 2], R[2, 2])
    roll = np.arctan2(R[1, 0], R[1, 1])
    return np.array([pitch, yaw, roll])
