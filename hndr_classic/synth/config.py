"""Configuration of a synthetic bundle.

Every knob of the renderer lives in one frozen, validated dataclass so that a bundle
is fully described by ``SynthConfig`` (plus the code version): the same config
always renders the same bytes.
"""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass, replace

from hndr_classic.errors import ConfigError
from hndr_classic.synth.tracking import TrackingError

#: Frame rate of the capture app; frame ``i`` is taken at ``i / FPS`` seconds.
FPS = 60.0

#: Image down-scaling factors a bundle may be rendered at (image 1920/k x 1440/k).
ALLOWED_SCALES = (1, 2, 4)


@dataclass(frozen=True)
class SynthConfig:
    """What to render.

    Attributes
    ----------
    scene : str
        Scene name, one of :func:`hndr_classic.synth.list_scenes`.
    num_frames : int
        Number of frames, taken at 1/60 s steps (120 frames = 2 s as in the paper).
    seed : int
        Seeds every random choice (world frame, hand shake, noise); the scene
        geometry itself is fixed so that seeds differ only in capture.
    scale : int
        Image down-scaling factor k in (1, 2, 4): images are 1920/k x 1440/k and the
        intrinsics are scaled with area alignment. Phone depth stays 256 x 192.
    pose_noise_mm : float
        Tracking error of the *stored* poses (rendering always uses the true poses),
        :class:`~hndr_classic.synth.tracking.TrackingError`: per-axis translation
        noise of every stored pose, frame 0 included (mm).
    pose_noise_deg : float
        Per-axis rotation noise of every stored pose (degrees).
    pose_scale_pct : float
        Standard deviation of the path-scale error (percent, one draw per bundle).
    pose_drift_mm : float
        Per-axis position drift (random walk) after 2 s (mm).
    pose_drift_deg : float
        Per-axis orientation drift after 2 s (degrees).
    shake_baseline_mm : float
        Median, over seeds, of the maximum baseline of a 120-frame (2 s) bundle. The
        Brownian step size is derived from it, so a shorter bundle has a smaller
        baseline (frames are always 1/60 s apart).
    tremor_deg : float
        Median, over seeds, of the maximum rotation from frame 0 over 2 s.
    image_noise_dn : float
        Standard deviation of the Gaussian sensor noise in 8-bit digital numbers.
    exposure_jitter_pct : float
        Standard deviation of a per-frame brightness gain (percent; frame 0
        included, one draw per frame), applied to the noise-free image before the
        sensor noise: auto-exposure or gain steps, or light flicker against the
        frame rate. 0 (the default) renders every frame at one exposure;
        :func:`~hndr_classic.synth.bundle.exposure_gains` gives the gains drawn.
    lidar_blur_px : float
        Gaussian blur sigma of the phone depth, in depth-map pixels.
    lidar_noise_mm : float
        Per-pixel, per-frame Gaussian noise of the phone depth (mm).
    lidar_bias_mm : float
        Amplitude of the smooth low-frequency phone-depth bias (mm).
    motion : str
        Hand-motion model, ``"brownian"`` (the default: per-frame independent steps)
        or ``"smooth"`` (drift plus 8-12 Hz tremor), :mod:`hndr_classic.synth.motion`.
    readout_ms : float
        Rolling-shutter readout time (ms, first line to last); 0 renders a global
        shutter (every pixel at the frame's pose).
    readout_axis : str
        Which way the lines run, :data:`hndr_classic.geometry.rolling_shutter.READOUT_AXES`;
        default ``"u_desc"``: portrait columns from ``u = W - 1`` to 0, as a portrait
        phone reads its landscape sensor rows.
    pose_line : str
        The line whose pose is stored (``"middle"`` or ``"first"``).
    readout_band_px : int
        Lines ray cast at one pose (a band of this many columns/rows, posed at its
        centre time): the time error is at most half a band's line time.
    """

    scene: str
    num_frames: int = 120
    seed: int = 0
    scale: int = 1
    pose_noise_mm: float = 0.05
    pose_noise_deg: float = 0.003
    pose_scale_pct: float = 1.5
    pose_drift_mm: float = 0.1
    pose_drift_deg: float = 0.005
    shake_baseline_mm: float = 6.0
    tremor_deg: float = 0.3
    image_noise_dn: float = 1.5
    exposure_jitter_pct: float = 0.0
    lidar_blur_px: float = 3.0
    lidar_noise_mm: float = 1.0
    lidar_bias_mm: float = 3.0
    motion: str = "brownian"
    readout_ms: float = 0.0
    readout_axis: str = "u_desc"
    pose_line: str = "middle"
    readout_band_px: int = 4

    def __post_init__(self) -> None:
        # Imported here: the scene registry imports heavy modules.
        from hndr_classic.synth.scenes import list_scenes

        if not isinstance(self.scene, str) or self.scene not in list_scenes():
            raise ConfigError(
                f"scene: unknown scene {self.scene!r} (choose from {', '.join(list_scenes())})"
            )
        if isinstance(self.scale, bool) or not isinstance(self.scale, numbers.Integral) \
                or self.scale not in ALLOWED_SCALES:
            raise ConfigError(f"scale: must be 1, 2 or 4, got {self.scale!r}")
        if isinstance(self.num_frames, bool) or not isinstance(self.num_frames, numbers.Integral) \
                or self.num_frames < 1:
            raise ConfigError(f"num_frames: must be a positive integer, got {self.num_frames!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) \
                or self.seed < 0:
            raise ConfigError(f"seed: must be a non-negative integer, got {self.seed!r}")
        # Normalise numpy integers so the config prints and hashes like plain ints.
        for name in ("scale", "num_frames", "seed"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in (
            "pose_noise_mm", "pose_noise_deg", "pose_scale_pct", "pose_drift_mm",
            "pose_drift_deg", "shake_baseline_mm", "tremor_deg",
            "image_noise_dn", "lidar_blur_px", "lidar_noise_mm", "lidar_bias_mm",
            "readout_ms", "exposure_jitter_pct",
        ):
            value = getattr(self, name)
            try:
                ok = float(value) >= 0.0 and float(value) < float("inf")
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ConfigError(f"{name}: must be a finite number >= 0, got {value!r}")

        from hndr_classic.geometry.rolling_shutter import POSE_LINES, READOUT_AXES
        from hndr_classic.synth.motion import MOTIONS

        if self.motion not in MOTIONS:
            raise ConfigError(f"motion: expected one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if self.readout_axis not in READOUT_AXES:
            raise ConfigError(f"readout_axis: expected one of {', '.join(READOUT_AXES)}, "
                              f"got {self.readout_axis!r}")
        if self.pose_line not in POSE_LINES:
            raise ConfigError(f"pose_line: expected one of {', '.join(POSE_LINES)}, "
                              f"got {self.pose_line!r}")
        if isinstance(self.readout_band_px, bool) \
                or not isinstance(self.readout_band_px, numbers.Integral) \
                or self.readout_band_px < 1:
            raise ConfigError(
                f"readout_band_px: must be a positive integer, got {self.readout_band_px!r}")
        object.__setattr__(self, "readout_band_px", int(self.readout_band_px))
        _ = self.tracking  # validates the tracking-error fields

    @property
    def tracking(self) -> TrackingError:
        """The stored-pose error model of this bundle."""
        return TrackingError(self.pose_noise_mm, self.pose_noise_deg, self.pose_scale_pct,
                             self.pose_drift_mm, self.pose_drift_deg)

    def with_exact_poses(self) -> SynthConfig:
        """The same bundle with stored poses equal to the true ones (special case)."""
        return replace(self, pose_noise_mm=0.0, pose_noise_deg=0.0, pose_scale_pct=0.0,
                       pose_drift_mm=0.0, pose_drift_deg=0.0)

    @property
    def image_shape(self) -> tuple[int, int]:
        """Portrait image size ``(H, W)`` at this scale."""
        return 1920 // self.scale, 1440 // self.scale

    def to_dict(self) -> dict:
        return asdict(self)
