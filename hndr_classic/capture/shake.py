"""Natural hand-tremor analysis of bundles (the paper's hand-shake figure).

Everything is measured relative to frame 0, in the reference camera's OpenCV axes
(x right, y down, z forward): the camera-centre path ``c_i`` (mm), its in-plane part
``(x, y)`` that produces parallax, the rotation angle of every frame, and the
disparity ``f b / z`` a point at a chosen depth would show for each baseline.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hndr_classic.geometry.camera import FULL_IMAGE_SHAPE, portrait_intrinsics
from hndr_classic.capture.parallax import disparity_px


@dataclass
class ShakeStats:
    """Hand-shake statistics of one bundle.

    Attributes
    ----------
    name : str
    num_frames : int
    timestamps : (N,) float64, seconds since frame 0
    centres_mm : (N, 3) float64
        Camera centres in the reference camera frame (frame 0 at the origin), mm.
    displacement_mm : (N,) float64
        ``|c_i|``: distance of each camera centre from frame 0's (the baseline).
    inplane_mm : (N,) float64
        ``|(c_i.x, c_i.y)|``: the in-plane part of the baseline.
    rotation_deg : (N,) float64
        Rotation angle of each frame relative to frame 0.
    focal_px : float
        Mean of fx and fy of frame 0 (portrait, at the bundle's image size; for
        pose-only bundles at full resolution).
    """

    name: str
    num_frames: int
    timestamps: np.ndarray
    centres_mm: np.ndarray
    displacement_mm: np.ndarray
    inplane_mm: np.ndarray
    rotation_deg: np.ndarray
    focal_px: float

    @property
    def max_baseline_mm(self) -> float:
        return float(self.displacement_mm.max())

    @property
    def median_displacement_mm(self) -> float:
        """Median over frames 1..N-1 of the distance from frame 0 (frame 0's zero
        is left out; a one-frame bundle gives 0)."""
        d = self.displacement_mm[1:]
        return float(np.median(d)) if d.size else 0.0

    def disparity_px(self, depth_m: float) -> np.ndarray:
        """Expected disparity ``f b_inplane / z`` of each frame for depth ``z``, (N,)."""
        return disparity_px(self.focal_px, self.inplane_mm / 1000.0, depth_m)

    def summary(self, depth_m: float) -> dict:
        """JSON-ready per-bundle numbers."""
        disp = self.disparity_px(depth_m)
        steps = np.linalg.norm(np.diff(self.centres_mm, axis=0), axis=1)
        return {
            "name": self.name,
            "num_frames": self.num_frames,
            "duration_s": float(self.timestamps[-1] - self.timestamps[0]),
            "max_baseline_mm": self.max_baseline_mm,
            "median_displacement_mm": self.median_displacement_mm,
            "final_displacement_mm": float(self.displacement_mm[-1]),
            "max_inplane_baseline_mm": float(self.inplane_mm.max()),
            "max_depth_motion_mm": float(np.abs(self.centres_mm[:, 2]).max()),
            "path_length_mm": float(steps.sum()),
            "max_rotation_deg": float(self.rotation_deg.max()),
            "median_rotation_deg": float(np.median(self.rotation_deg[1:]))
            if self.num_frames > 1 else 0.0,
            "focal_px": self.focal_px,
            "depth_m": float(depth_m),
            "max_disparity_px": float(disp.max()),
            "median_disparity_px": float(np.median(disp[1:])) if self.num_frames > 1 else 0.0,
        }


def shake_stats(bundle, name: str | None = None) -> ShakeStats:
    """Measure the hand shake of a frame bundle or a pose-only bundle.

    Parameters
    ----------
    bundle : Bundle
    name : str, optional
        Label (default: the file's parent folder and name).

    Returns
    -------
    ShakeStats
    """
    if bundle.K is not None:
        K = bundle.K[0]
    else:
        K = portrait_intrinsics(bundle.infos[0].intrinsics, FULL_IMAGE_SHAPE[1])
    centres = bundle.camera_centres_ref() * 1000.0
    if name is None:
        p = Path(bundle.path)
        name = f"{p.parent.name}/{p.name}" if p.parent.name else p.name
    return ShakeStats(
        name=name,
        num_frames=bundle.num_frames,
        timestamps=np.asarray(bundle.timestamps, dtype=np.float64),
        centres_mm=centres,
        displacement_mm=np.linalg.norm(centres, axis=1),
        inplane_mm=np.linalg.norm(centres[:, :2], axis=1),
        rotation_deg=np.asarray(bundle.rotations_deg(), dtype=np.float64),
        focal_px=float(0.5 * (K[0, 0] + K[1, 1])),
    )


def aggregate_summary(stats: list[ShakeStats], depth_m: float) -> dict:
    """Across-bundle numbers (the paper's "median effective baseline")."""
    mb = np.array([s.max_baseline_mm for s in stats])
    md = np.array([s.median_displacement_mm for s in stats])
    return {
        "num_inputs": len(stats),
        "median_max_baseline_mm": float(np.median(mb)),
        "mean_max_baseline_mm": float(np.mean(mb)),
        "min_max_baseline_mm": float(mb.min()),
        "max_max_baseline_mm": float(mb.max()),
        "median_of_median_displacement_mm": float(np.median(md)),
        "max_rotation_deg": float(max(s.rotation_deg.max() for s in stats)),
        "depth_m": float(depth_m),
    }


def plot_shake(stats: list[ShakeStats], out_dir, depth_m: float, dpi: int = 90) -> list[Path]:
    """Write the hand-shake figures.

    * ``shake_paths.png``: in-plane camera-centre paths (mm, reference x/y), with a
      circle at each bundle's median displacement (paper Fig. "hand shake" b).
    * ``shake_distribution.png``: 2-D histogram of in-plane positions of all frames
      of all inputs, and the distribution of displacements (paper Fig. a).
    * ``shake_rotation.png``: rotation angle vs time.
    * ``shake_disparity.png``: expected disparity ``f b / z`` vs time at ``depth_m``.

    Returns
    -------
    paths : list of Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hndr_classic.atomic import atomic_path

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig, name):
        p = out_dir / name
        with atomic_path(p, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi)
        plt.close(fig)
        paths.append(p)

    colors = plt.cm.tab10(np.arange(len(stats)) % 10)
    # Paths.
    fig, ax = plt.subplots(figsize=(6, 6), constrained_layout=True)
    lim = 1.0
    for s, c in zip(stats, colors):
        x, y = s.centres_mm[:, 0], s.centres_mm[:, 1]
        ax.plot(x, y, "-", color=c, lw=1, label=f"{s.name} (max {s.max_baseline_mm:.2f} mm)")
        ax.plot(x[-1:], y[-1:], "o", color=c, ms=4)
        ax.add_patch(plt.Circle((0, 0), s.median_displacement_mm, color=c, fill=False, ls="--",
                                lw=0.8))
        lim = max(lim, float(np.abs(s.centres_mm[:, :2]).max()) * 1.1)
    ax.plot([0], [0], "k+", ms=10)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(lim, -lim)  # image y points down
    ax.set_aspect("equal")
    ax.set_xlabel("camera x (right) relative to frame 0 [mm]")
    ax.set_ylabel("camera y (down) relative to frame 0 [mm]")
    ax.set_title("in-plane hand-shake path (dashed: median displacement)")
    if len(stats) <= 10:
        ax.legend(fontsize=7, loc="upper right")
    save(fig, "shake_paths.png")

    # Distribution.
    xy = np.concatenate([s.centres_mm[:, :2] for s in stats])
    disp = np.concatenate([s.displacement_mm[1:] for s in stats]) if any(
        s.num_frames > 1 for s in stats) else np.zeros(1)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), constrained_layout=True)
    hb = axes[0].hist2d(xy[:, 0], xy[:, 1], bins=40, range=[[-lim, lim], [-lim, lim]],
                        cmap="viridis", cmin=1)
    fig.colorbar(hb[3], ax=axes[0], label="frames")
    axes[0].set_ylim(lim, -lim)
    axes[0].set_aspect("equal")
    axes[0].set_xlabel("camera x relative to frame 0 [mm]")
    axes[0].set_ylabel("camera y relative to frame 0 [mm]")
    axes[0].set_title(f"positions of all frames ({len(stats)} bundle(s))")
    axes[1].hist(disp, bins=30, color="0.4", label="all frames")
    mb = [s.max_baseline_mm for s in stats]
    for v in mb:
        axes[1].axvline(v, color="tab:red", lw=0.8, alpha=0.6)
    axes[1].axvline(float(np.median(mb)), color="tab:red", lw=2,
                    label=f"median max baseline {np.median(mb):.2f} mm")
    axes[1].set_xlabel("displacement from frame 0 [mm]")
    axes[1].set_ylabel("frames")
    axes[1].legend(fontsize=8)
    axes[1].set_title("distribution of displacements (red: per-bundle max)")
    save(fig, "shake_distribution.png")

    # Rotation.
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for s, c in zip(stats, colors):
        ax.plot(s.timestamps, s.rotation_deg, color=c, lw=1, label=s.name)
    ax.set_xlabel("time since frame 0 [s]")
    ax.set_ylabel("rotation relative to frame 0 [deg]")
    ax.set_title("rotation magnitude over time")
    if len(stats) <= 10:
        ax.legend(fontsize=7)
    save(fig, "shake_rotation.png")

    # Disparity.
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for s, c in zip(stats, colors):
        ax.plot(s.timestamps, s.disparity_px(depth_m), color=c, lw=1, label=s.name)
    ax.set_xlabel("time since frame 0 [s]")
    ax.set_ylabel(f"expected disparity at {depth_m:g} m [px]")
    ax.set_title("f * b_inplane / z relative to frame 0")
    if len(stats) <= 10:
        ax.legend(fontsize=7)
    save(fig, "shake_disparity.png")
    return paths
