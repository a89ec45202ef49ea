"""Visual-inertial tracking error of the stored poses of a synthetic bundle.

A phone's tracker reports every pose with an error, and over a 2-second,
few-millimetre hand-shake path that error is not only independent per-frame noise
(docs/synthetic-bundles.md, ``../shared/docs/pose-refinement-notes.md``):

* **path scale**: the whole path is too long or too short by a few percent (the
  metric scale of monocular-inertial odometry comes from the accelerometer and is
  weakly observed over millimetres);
* **drift**: position and orientation wander slowly, a random walk over the two
  seconds (zero at frame 0);
* **noise**: every stored pose, frame 0 included, carries its own small jitter.

The model acts on the camera path expressed in the true frame-0 camera (OpenCV
axes): stored centres ``c'_i = (1 + s) c_i + d_i + n_i`` and stored orientations
``R'_ref_from_cam_i = exp(dr_i + nr_i) R_ref_from_cam_i``, with ``c_i`` and
``R_ref_from_cam_i`` the true ones (``c_0 = 0``, ``R_0 = I``), ``s`` the path-scale
error, ``d_i, dr_i`` the drifts and ``n_i, nr_i`` the per-frame noise. Frame 0's
own noise enters every relative pose, so it does not average out over frames.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from hndr_classic.errors import ConfigError
from hndr_classic.geometry.pose import invert_rigid, so3_exp

#: Frame rate the drift's per-frame steps refer to (Hz).
_FPS = 60.0


@dataclass(frozen=True)
class TrackingError:
    """Parameters of the stored-pose error model (all standard deviations).

    Defaults are of the size reported for phone visual-inertial tracking over
    hand-held bursts of a few millimetres, and are what ``hndr synth`` uses unless
    ``--exact-poses`` is given:

    Attributes
    ----------
    noise_mm : float
        Per-axis translation noise of every stored pose, frame 0 included (mm).
    noise_deg : float
        Per-axis rotation noise of every stored pose (degrees).
    scale_pct : float
        Path-scale error: one draw per bundle, ``s ~ N(0, scale_pct / 100)``.
    drift_mm : float
        Per-axis position random walk, standard deviation reached after 2 s (mm).
    drift_deg : float
        Per-axis orientation random walk after 2 s (degrees).
    """

    noise_mm: float = 0.05
    noise_deg: float = 0.003
    scale_pct: float = 1.5
    drift_mm: float = 0.1
    drift_deg: float = 0.005

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            try:
                ok = 0.0 <= float(value) < float("inf")
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ConfigError(f"tracking_{name}: must be a finite number >= 0, got {value!r}")
        if self.scale_pct >= 50:
            raise ConfigError(f"tracking_scale_pct: must be below 50 %, got {self.scale_pct}")

    @classmethod
    def exact(cls) -> TrackingError:
        """No tracking error: the stored poses are the true ones."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def is_exact(self) -> bool:
        return all(v == 0.0 for v in asdict(self).values())


def stored_path(centres_ref: np.ndarray, R_ref_from_cam: np.ndarray, model: TrackingError,
                rng_scale: np.random.Generator, rng_drift: np.random.Generator,
                rng_noise: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The camera path a tracker with error ``model`` would report.

    Parameters
    ----------
    centres_ref : (N, 3) array
        True camera centres in the true frame-0 camera (OpenCV), metres; row 0 zero.
    R_ref_from_cam : (N, 3, 3) array
        True orientations (camera ``i`` to frame-0 camera); entry 0 the identity.
    model : TrackingError
    rng_scale, rng_drift, rng_noise : numpy Generators
        Independent streams, so e.g. changing the noise leaves the drift as it was.

    Returns
    -------
    centres_stored : (N, 3) float64 array
    R_stored : (N, 3, 3) float64 array
        Both still in the true frame-0 camera's coordinates (frame 0's stored pose
        is off by its own noise).
    """
    c = np.asarray(centres_ref, dtype=np.float64)
    R = np.asarray(R_ref_from_cam, dtype=np.float64)
    n = len(c)
    scale = 1.0 + rng_scale.standard_normal() * model.scale_pct / 100.0
    # random walks whose per-axis std after 2 s (120 steps) is drift_mm / drift_deg
    step = np.sqrt(1.0 / (2.0 * _FPS))
    walk = np.cumsum(rng_drift.standard_normal((n, 6)) * step, axis=0)
    walk -= walk[0]
    noise = rng_noise.standard_normal((n, 6))
    centres = (scale * c + walk[:, :3] * model.drift_mm * 1e-3
               + noise[:, :3] * model.noise_mm * 1e-3)
    rot_err = np.radians(walk[:, 3:] * model.drift_deg + noise[:, 3:] * model.noise_deg)
    return centres, so3_exp(rot_err) @ R


def apply_tracking_error(T_cam_from_world: np.ndarray, model: TrackingError,
                         rng_scale: np.random.Generator, rng_drift: np.random.Generator,
                         rng_noise: np.random.Generator) -> np.ndarray:
    """Stored world-to-camera poses of a true trajectory under a tracking error.

    Parameters
    ----------
    T_cam_from_world : (N, 4, 4) array
        True OpenCV poses; frame 0 is the reference.
    model, rng_scale, rng_drift, rng_noise
        See :func:`stored_path`.

    Returns
    -------
    T_stored : (N, 4, 4) float64 array
        ``T_cam_from_world`` as the tracker reports them (exactly the input when
        ``model.is_exact``).
    """
    T = np.asarray(T_cam_from_world, dtype=np.float64)
    if model.is_exact:
        return T.copy()
    T_ref_from_world = T[0]
    T_ref_from_cam = T_ref_from_world @ invert_rigid(T)
    centres, R = stored_path(T_ref_from_cam[:, :3, 3], T_ref_from_cam[:, :3, :3], model,
                             rng_scale, rng_drift, rng_noise)
    T_ref_from_cam_stored = np.tile(np.eye(4), (len(T), 1, 1))
    T_ref_from_cam_stored[:, :3, :3] = R
    T_ref_from_cam_stored[:, :3, 3] = centres
    return invert_rigid(T_ref_from_cam_stored) @ T_ref_from_world
