"""Hand-motion trajectories in continuous time: the Brownian shake and a smooth model.

A rolling-shutter render needs the camera pose at any instant, not only at the
frame times, so both models give a :class:`Trajectory`: camera centres and rotation
vectors relative to frame 0 (OpenCV frame-0 camera, ``R_ref_from_cam = so3_exp(r)``)
sampled on a time grid, linearly interpolated (and extrapolated) in between.

``brownian`` (:func:`brownian_trajectory`)
    The project's original model (:mod:`hndr_classic.synth.shake`): independent
    per-frame steps, samples at the frame times. Between frames the camera moves at
    a constant velocity that jumps at every frame, about 28 mm/s for a 6 mm median
    maximum baseline: rougher than a hand.

``smooth`` (:func:`smooth_trajectory`)
    Slow drift plus physiological tremor, sampled at 1 kHz:

    * drift: the velocity (translation and rotation, per axis) is an
      Ornstein-Uhlenbeck process with correlation time :data:`DRIFT_TAU_S`
      (a hand changes direction a few times a second), z at
      :data:`~hndr_classic.synth.shake.Z_JITTER_RATIO` of the in-plane size;
    * tremor: per axis one sinusoid of random frequency in 8-12 Hz and random
      phase, amplitude :data:`TREMOR_MM` (translation) and :data:`TREMOR_DEG`
      (rotation) at the default sizes.

    The drift sizes are calibrated by simulation (:func:`calibrate_smooth`,
    2000 trajectories of 120 frames, tremor included) so that the median maximum
    baseline and rotation match ``SynthConfig.shake_baseline_mm`` and
    ``tremor_deg`` like the Brownian model's; at 6 mm the median camera speed is
    about 8 mm/s. Tremor amplitudes scale with the same targets.

The smooth model draws its random numbers for ``max(num_frames, 120)`` frames and
the Brownian one frame by frame, so a shorter bundle is the prefix of the
120-frame one of the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hndr_classic.synth.shake import CALIBRATION_FRAMES, Z_JITTER_RATIO, simulate_shake

#: Motion models of :func:`make_trajectory`.
MOTIONS = ("brownian", "smooth")
#: Sample rate of the smooth model (Hz).
SMOOTH_RATE_HZ = 1000.0
#: Extra time simulated before frame 0 and after the last frame (covers the readout).
MARGIN_S = 0.1
#: Correlation time of the drift velocity (s).
DRIFT_TAU_S = 0.12
#: Tremor frequency band (Hz).
TREMOR_BAND_HZ = (8.0, 12.0)
#: Per-axis tremor amplitudes at the default targets (6 mm, 0.3 degrees).
TREMOR_MM = 0.02
TREMOR_DEG = 0.01
#: Median max baseline (mm) and rotation (deg) over 120 frames per unit drift
#: velocity sigma (mm/s, deg/s) with the default tremor: :func:`calibrate_smooth`.
SMOOTH_BASELINE_PER_SIGMA = 0.9281
SMOOTH_ROTATION_PER_SIGMA = 1.1457
_DEFAULT_BASELINE_MM, _DEFAULT_ROTATION_DEG = 6.0, 0.3


@dataclass
class Trajectory:
    """Camera path relative to frame 0, piecewise linear in time.

    Attributes
    ----------
    times : (M,) float64 array
        Increasing sample times (s); frame ``i`` is at ``i / 60``.
    centres : (M, 3) float64 array
        Camera centres in the frame-0 camera (metres); zero at ``t = 0``.
    rotvecs : (M, 3) float64 array
        Rotation vectors of ``R_ref_from_cam``; zero at ``t = 0``.
    """

    times: np.ndarray
    centres: np.ndarray
    rotvecs: np.ndarray

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centres and rotation vectors at times ``t`` ((...) s): two (..., 3) arrays.

        Linear between samples, extrapolated from the end segments outside.
        """
        t = np.asarray(t, dtype=np.float64)
        ts = self.times
        k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
        w = ((t - ts[k]) / (ts[k + 1] - ts[k]))[..., None]
        c = self.centres[k] * (1 - w) + self.centres[k + 1] * w
        r = self.rotvecs[k] * (1 - w) + self.rotvecs[k + 1] * w
        return c, r


def brownian_trajectory(num_frames: int, rng: np.random.Generator, step_m: float,
                        step_rad: float, fps: float) -> Trajectory:
    """The Brownian shake of :func:`~hndr_classic.synth.shake.simulate_shake` as a
    trajectory (samples at the frame times; draws exactly what it draws)."""
    centres, rotvecs = simulate_shake(num_frames, rng, step_m, step_rad)
    if num_frames == 1:      # no motion: two equal samples make it interpolable
        centres, rotvecs = np.zeros((2, 3)), np.zeros((2, 3))
        return Trajectory(np.array([0.0, 1.0 / fps]), centres, rotvecs)
    return Trajectory(np.arange(num_frames) / fps, centres, rotvecs)


def _ou(rng: np.random.Generator, n: int, dt: float, tau: float, dims: int) -> np.ndarray:
    """Unit-variance stationary Ornstein-Uhlenbeck samples, (n, dims)."""
    a = np.exp(-dt / tau)
    e = rng.standard_normal((n, dims))
    x = np.empty((n, dims))
    x[0] = e[0]
    b = np.sqrt(1.0 - a * a)
    for k in range(1, n):
        x[k] = a * x[k - 1] + b * e[k]
    return x


def smooth_trajectory(num_frames: int, rng: np.random.Generator, baseline_mm: float,
                      rotation_deg: float, fps: float) -> Trajectory:
    """Smooth hand motion: OU drift velocity plus 8-12 Hz tremor (module docstring).

    Parameters
    ----------
    num_frames : int
    rng : numpy Generator
    baseline_mm, rotation_deg : float
        Target median maximum baseline and rotation of a 120-frame bundle.
    fps : float

    Returns
    -------
    Trajectory
        Sampled at :data:`SMOOTH_RATE_HZ` from ``-MARGIN_S`` to the last frame
        plus ``MARGIN_S`` (of the 120-frame bundle if shorter).
    """
    frames = max(int(num_frames), CALIBRATION_FRAMES)
    n0 = int(round(MARGIN_S * SMOOTH_RATE_HZ))
    n = int(np.ceil(((frames - 1) / fps + MARGIN_S) * SMOOTH_RATE_HZ)) + n0 + 1
    dt = 1.0 / SMOOTH_RATE_HZ
    times = (np.arange(n) - n0) * dt
    # tremor parameters first (a fixed count), then the drift normals
    freq = rng.uniform(*TREMOR_BAND_HZ, size=6)
    phase = rng.uniform(0.0, 2 * np.pi, size=6)
    vel = _ou(rng, n, dt, DRIFT_TAU_S, 6)
    sig_t = baseline_mm / SMOOTH_BASELINE_PER_SIGMA * 1e-3          # m/s
    sig_r = np.radians(rotation_deg / SMOOTH_ROTATION_PER_SIGMA)    # rad/s
    vel[:, :3] *= sig_t * np.array([1.0, 1.0, Z_JITTER_RATIO])
    vel[:, 3:] *= sig_r
    # trapezoidal integration of the velocity
    pos = np.concatenate([np.zeros((1, 6)), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)])
    amp = np.concatenate([
        np.full(3, TREMOR_MM * 1e-3 * baseline_mm / _DEFAULT_BASELINE_MM),
        np.full(3, np.radians(TREMOR_DEG) * rotation_deg / _DEFAULT_ROTATION_DEG)])
    amp[2] *= Z_JITTER_RATIO
    pos += amp * np.sin(2 * np.pi * freq * times[:, None] + phase)
    pos -= pos[n0]                                  # frame 0 at the origin
    return Trajectory(times, pos[:, :3], pos[:, 3:])


def make_trajectory(motion: str, num_frames: int, rng: np.random.Generator,
                    baseline_mm: float, rotation_deg: float, fps: float) -> Trajectory:
    """The trajectory of a motion model (:data:`MOTIONS`) for the config's targets."""
    if motion == "smooth":
        return smooth_trajectory(num_frames, rng, baseline_mm, rotation_deg, fps)
    from hndr_classic.synth.shake import shake_steps

    step_m, step_rad = shake_steps(baseline_mm, rotation_deg)
    return brownian_trajectory(num_frames, rng, step_m, step_rad, fps)


def trajectory_stats(traj: Trajectory, num_frames: int, fps: float) -> dict:
    """Maximum baseline (mm) and rotation (deg) at the frame times, and the median
    camera speed (mm/s) and angular speed (deg/s) between frame 0 and the last."""
    t = np.arange(num_frames) / fps
    c, r = traj.at(t)
    fine = np.arange(0.0, max(t[-1], 1e-3), 1e-3)
    cf, rf = traj.at(fine)
    v = np.linalg.norm(np.diff(cf, axis=0), axis=1) / 1e-3
    w = np.linalg.norm(np.diff(rf, axis=0), axis=1) / 1e-3
    return {
        "max_baseline_mm": float(np.max(np.linalg.norm(c, axis=1)) * 1e3),
        "max_rotation_deg": float(np.degrees(np.max(np.linalg.norm(r, axis=1)))),
        "median_speed_mm_s": float(np.median(v) * 1e3) if v.size else 0.0,
        "median_angular_speed_deg_s": float(np.degrees(np.median(w))) if w.size else 0.0,
    }


def calibrate_smooth(samples: int = 2000, seed: int = 0, fps: float = 60.0) -> dict:
    """Re-derive :data:`SMOOTH_BASELINE_PER_SIGMA` and :data:`SMOOTH_ROTATION_PER_SIGMA`.

    Simulates ``samples`` 120-frame trajectories at the default targets and returns
    the constants that would make the medians hit them, plus the median speeds.
    (Tremor is part of the simulation, so the ratio is only approximately linear;
    one fixed-point pass from the stored constants is what is returned.)
    """
    rng = np.random.default_rng(seed)
    stats = [trajectory_stats(smooth_trajectory(CALIBRATION_FRAMES, rng, _DEFAULT_BASELINE_MM,
                                                _DEFAULT_ROTATION_DEG, fps),
                              CALIBRATION_FRAMES, fps) for _ in range(samples)]
    mb = float(np.median([s["max_baseline_mm"] for s in stats]))
    mr = float(np.median([s["max_rotation_deg"] for s in stats]))
    return {
        "median_max_baseline_mm": mb,
        "median_max_rotation_deg": mr,
        "baseline_per_sigma": SMOOTH_BASELINE_PER_SIGMA * mb / _DEFAULT_BASELINE_MM,
        "rotation_per_sigma": SMOOTH_ROTATION_PER_SIGMA * mr / _DEFAULT_ROTATION_DEG,
        "median_speed_mm_s": float(np.median([s["median_speed_mm_s"] for s in stats])),
        "median_angular_speed_deg_s": float(np.median([s["median_angular_speed_deg_s"]
                                                       for s in stats])),
    }
