"""Natural hand-tremor analysis of bundles (the paper's hand-shake figure).

Everything is measured relative to frame 0, in the reference camera's OpenCV axes
(x right, y down, z forward): the camera-centre path ``c_i`` (mm), its in-plane part
``(x, y)`` that produces parallax, the rotation angle of every frame, and the
disparity ``f b / z`` a point at a chosen depth would show for each baseline.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hndr_classic.geometry.camera import FULL_IMAGE_SHAPE, portrait_intrinsics
from hndr_classic.capture.parallax import disparity_px

if TYPE_CHECKING:  # matplotlib is imported lazily, only when plotting
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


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

    matplotlib.use("Agg")  # before pyplot's first import: files only, no display
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # One colour per bundle, the same in every figure.
    colors = plt.cm.tab10(np.arange(len(stats)) % 10)
    lim = _inplane_limit_mm(stats)
    # List items evaluate in order: each figure is drawn, saved and closed before
    # the next is drawn, so only one is open at a time.
    return [
        _save_png(_draw_paths(stats, colors, lim), out_dir / "shake_paths.png", dpi),
        _save_png(_draw_distribution(stats, lim), out_dir / "shake_distribution.png", dpi),
        _save_png(_draw_rotation(stats, colors), out_dir / "shake_rotation.png", dpi),
        _save_png(_draw_disparity(stats, colors, depth_m), out_dir / "shake_disparity.png", dpi),
    ]


def _inplane_limit_mm(stats: list[ShakeStats]) -> float:
    """Half-width of the square in-plane plot window, mm.

    10 % beyond the largest ``|x|`` or ``|y|`` of any camera centre, and at least
    1 mm so that a camera that barely moved still gets a readable window. The path
    figure and the position histogram share it, so both show the same square.
    """
    lim = 1.0
    for s in stats:
        lim = max(lim, float(np.abs(s.centres_mm[:, :2]).max()) * 1.1)
    return lim


def _save_png(fig: Figure, path: Path, dpi: int) -> Path:
    """Write ``fig`` to the PNG ``path`` atomically (no half-written file on
    failure), close it and return ``path``."""
    import matplotlib.pyplot as plt

    from hndr_classic.atomic import atomic_path

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return path


def _draw_paths(stats: list[ShakeStats], colors: np.ndarray, lim: float) -> Figure:
    """Figure: each bundle's in-plane camera-centre path, with a dashed circle at
    its median displacement.

    Parameters
    ----------
    stats : list of ShakeStats
    colors : (S, 4) float64
        RGBA colour of each of the S bundles.
    lim : float
        Half-width of the plot window, mm (reference x right, y down).
    """
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6), constrained_layout=True)
    for s, c in zip(stats, colors):
        x, y = s.centres_mm[:, 0], s.centres_mm[:, 1]
        ax.plot(x, y, "-", color=c, lw=1, label=f"{s.name} (max {s.max_baseline_mm:.2f} mm)")
        ax.plot(x[-1:], y[-1:], "o", color=c, ms=4)  # marks where the capture ended
        ax.add_patch(plt.Circle((0, 0), s.median_displacement_mm, color=c, fill=False, ls="--",
                                lw=0.8))
    ax.plot([0], [0], "k+", ms=10)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(lim, -lim)  # image y points down
    ax.set_aspect("equal")
    ax.set_xlabel("camera x (right) relative to frame 0 [mm]")
    ax.set_ylabel("camera y (down) relative to frame 0 [mm]")
    ax.set_title("in-plane hand-shake path (dashed: median displacement)")
    if len(stats) <= 10:  # beyond that the legend would hide the paths
        ax.legend(fontsize=7, loc="upper right")
    return fig


def _draw_distribution(stats: list[ShakeStats], lim: float) -> Figure:
    """Figure: a position histogram (left) and a displacement histogram (right)
    pooled over all frames of all bundles.

    Parameters
    ----------
    stats : list of ShakeStats
    lim : float
        Half-width of the position histogram's window, mm.
    """
    import matplotlib.pyplot as plt

    xy = np.concatenate([s.centres_mm[:, :2] for s in stats])
    # Frame 0 sits at zero displacement by construction, so it is left out; if no
    # bundle has a second frame a single zero keeps the histogram drawable.
    disp = np.concatenate([s.displacement_mm[1:] for s in stats]) if any(
        s.num_frames > 1 for s in stats) else np.zeros(1)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), constrained_layout=True)
    _draw_position_histogram(fig, axes[0], xy, len(stats), lim)
    _draw_displacement_histogram(axes[1], disp, [s.max_baseline_mm for s in stats])
    return fig


def _draw_position_histogram(fig: Figure, ax: Axes, xy_mm: np.ndarray, num_bundles: int,
                             lim: float) -> None:
    """Panel: 2-D histogram of in-plane camera positions, with a colour bar.

    Parameters
    ----------
    fig : Figure
        The figure that holds ``ax`` (the colour bar goes next to it).
    ax : Axes
    xy_mm : (M, 2) float64
        In-plane camera centres of all M frames, mm (reference x right, y down).
    num_bundles : int
        For the title.
    lim : float
        Half-width of the histogram's window, mm.
    """
    # cmin=1 leaves empty bins blank instead of painting them the lowest colour.
    hb = ax.hist2d(xy_mm[:, 0], xy_mm[:, 1], bins=40, range=[[-lim, lim], [-lim, lim]],
                   cmap="viridis", cmin=1)
    fig.colorbar(hb[3], ax=ax, label="frames")
    ax.set_ylim(lim, -lim)  # image y points down
    ax.set_aspect("equal")
    ax.set_xlabel("camera x relative to frame 0 [mm]")
    ax.set_ylabel("camera y relative to frame 0 [mm]")
    ax.set_title(f"positions of all frames ({num_bundles} bundle(s))")


def _draw_displacement_histogram(ax: Axes, disp_mm: np.ndarray,
                                 max_baselines_mm: list[float]) -> None:
    """Panel: histogram of displacements from frame 0, with each bundle's largest
    (thin red lines) and their median (thick red line).

    Parameters
    ----------
    ax : Axes
    disp_mm : (M,) float64
        Distance of every frame's camera centre from its bundle's frame 0, mm.
    max_baselines_mm : list of float
        Largest displacement of each bundle, mm.
    """
    ax.hist(disp_mm, bins=30, color="0.4", label="all frames")
    for v in max_baselines_mm:
        ax.axvline(v, color="tab:red", lw=0.8, alpha=0.6)
    ax.axvline(float(np.median(max_baselines_mm)), color="tab:red", lw=2,
               label=f"median max baseline {np.median(max_baselines_mm):.2f} mm")
    ax.set_xlabel("displacement from frame 0 [mm]")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    ax.set_title("distribution of displacements (red: per-bundle max)")


def _draw_rotation(stats: list[ShakeStats], colors: np.ndarray) -> Figure:
    """Figure: each bundle's rotation angle relative to frame 0 (deg) against time."""
    return _draw_over_time(stats, colors, [s.rotation_deg for s in stats],
                           "rotation relative to frame 0 [deg]", "rotation magnitude over time")


def _draw_disparity(stats: list[ShakeStats], colors: np.ndarray, depth_m: float) -> Figure:
    """Figure: each bundle's expected disparity ``f b_inplane / z`` (px) at
    ``depth_m`` against time."""
    return _draw_over_time(stats, colors, [s.disparity_px(depth_m) for s in stats],
                           f"expected disparity at {depth_m:g} m [px]",
                           "f * b_inplane / z relative to frame 0")


def _draw_over_time(stats: list[ShakeStats], colors: np.ndarray, values: list[np.ndarray],
                    ylabel: str, title: str) -> Figure:
    """Figure: one curve per bundle of a per-frame quantity against time.

    Parameters
    ----------
    stats : list of ShakeStats
        Give the timestamps (s since frame 0) and the legend labels.
    colors : (S, 4) float64
        RGBA colour of each of the S bundles.
    values : list of (N_i,) float64
        The quantity, one value per frame of each bundle.
    ylabel, title : str
    """
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for s, c, v in zip(stats, colors, values):
        ax.plot(s.timestamps, v, color=c, lw=1, label=s.name)
    ax.set_xlabel("time since frame 0 [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if len(stats) <= 10:  # beyond that the legend would hide the curves
        ax.legend(fontsize=7)
    return fig
