"""``hndr synth``: render a synthetic bundle from the command line.

The top-level CLI calls :func:`register` to add the subcommand; the handler is
``args.func(args)`` and returns an exit code. Bad input raises
:class:`hndr_classic.errors.HndrError` with a one-line message (the top-level CLI
prints it without a traceback).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hndr_classic.errors import HndrError


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand to an argparse subparsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction

    Returns
    -------
    parser : argparse.ArgumentParser
        The subcommand's parser (``func`` default set to the handler).
    """
    p = subparsers.add_parser(
        "synth",
        help="render a synthetic hand-shake bundle with ground truth",
        description="Ray cast a synthetic bundle (frame_bundle.npz format with gt_depth, "
        "gt_world_to_camera and scene_name). See docs/synthetic-bundles.md.",
    )
    p.add_argument("--scene", required=True,
                   help="scene name: relief, tabletop or motorcycle")
    p.add_argument("--frames", type=int, default=120, help="number of frames (60 Hz)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--scale", type=int, default=1,
                   help="image down-scaling k in 1, 2, 4 (image 1920/k x 1440/k)")
    d = _defaults()
    g = p.add_argument_group(
        "tracking error of the stored poses",
        "realistic by default (docs/synthetic-bundles.md); --exact-poses stores the true poses")
    g.add_argument("--exact-poses", action="store_true",
                   help="store the true poses (no tracking error: the special case)")
    g.add_argument("--pose-noise-mm", type=float, default=d.pose_noise_mm,
                   help="per-axis translation noise of every stored pose, frame 0 included "
                        "(mm, default %(default)s)")
    g.add_argument("--pose-noise-deg", type=float, default=d.pose_noise_deg,
                   help="per-axis rotation noise of every stored pose (degrees, default %(default)s)")
    g.add_argument("--pose-scale-pct", type=float, default=d.pose_scale_pct,
                   help="std of the path-scale error, one draw per bundle (%%, default %(default)s)")
    g.add_argument("--pose-drift-mm", type=float, default=d.pose_drift_mm,
                   help="per-axis position drift after 2 s (mm, default %(default)s)")
    g.add_argument("--pose-drift-deg", type=float, default=d.pose_drift_deg,
                   help="per-axis orientation drift after 2 s (degrees, default %(default)s)")
    c = p.add_argument_group(
        "hand motion, shutter and exposure",
        "defaults: the Brownian shake, a global shutter and one exposure for all frames "
        "(docs/synthetic-bundles.md)")
    c.add_argument("--motion", choices=("brownian", "smooth"), default="brownian",
                   help="hand-motion model: brownian per-frame steps, or smooth drift "
                        "plus 8-12 Hz tremor (default %(default)s)")
    c.add_argument("--exposure-jitter-pct", type=float, default=d.exposure_jitter_pct,
                   help="std of a per-frame brightness gain, frame 0 included (%%; auto-"
                        "exposure, gain steps or light flicker; default %(default)s)")
    c.add_argument("--readout-ms", type=float, default=0.0,
                   help="rolling-shutter readout time, first line to last (ms; 0 = global "
                        "shutter, the default; iPhone-class sensors: 10-30)")
    c.add_argument("--readout-axis", default="u_desc",
                   help="line direction: u_desc (portrait columns from the right, a "
                        "portrait phone; default), u_asc, v_asc (rows top down), v_desc")
    c.add_argument("--pose-line", choices=("middle", "first"), default="middle",
                   help="which line the stored pose refers to (default %(default)s)")
    c.add_argument("--readout-band-px", type=int, default=4,
                   help="lines ray cast at one pose (default %(default)s)")
    p.add_argument("--out", required=True, help="output .npz path")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def _defaults():
    from hndr_classic.synth.tracking import TrackingError

    t = TrackingError()
    return argparse.Namespace(pose_noise_mm=t.noise_mm, pose_noise_deg=t.noise_deg,
                              pose_scale_pct=t.scale_pct, pose_drift_mm=t.drift_mm,
                              pose_drift_deg=t.drift_deg, exposure_jitter_pct=0.0)


def run(args: argparse.Namespace) -> int:
    """Handler of ``hndr synth``.

    Returns
    -------
    exit_code : int
        0 on success.

    Raises
    ------
    HndrError
        For an unknown scene, a bad scale or another invalid value.
    """
    from tqdm import tqdm

    from hndr_classic.bundle.reader import load_bundle
    from hndr_classic.pose_metrics import relative_pose_errors, relative_poses
    from hndr_classic.synth.bundle import render_bundle
    from hndr_classic.synth.config import SynthConfig
    from hndr_classic.synth.shake import max_baseline_m

    config = SynthConfig(
        scene=args.scene,
        num_frames=args.frames,
        seed=args.seed,
        scale=args.scale,
        pose_noise_mm=args.pose_noise_mm,
        pose_noise_deg=args.pose_noise_deg,
        pose_scale_pct=args.pose_scale_pct,
        pose_drift_mm=args.pose_drift_mm,
        pose_drift_deg=args.pose_drift_deg,
        motion=args.motion,
        readout_ms=args.readout_ms,
        readout_axis=args.readout_axis,
        pose_line=args.pose_line,
        readout_band_px=args.readout_band_px,
        exposure_jitter_pct=args.exposure_jitter_pct,
    )
    if args.exact_poses:
        config = config.with_exact_poses()
    if not str(args.out).endswith(".npz"):
        raise HndrError(f"--out: expected a .npz path, got {args.out!r}")
    start = time.perf_counter()
    with tqdm(total=config.num_frames, unit="frame", desc=f"synth {config.scene}",
              disable=args.no_progress) as bar:
        path = render_bundle(config, args.out, progress=lambda i: bar.update(1))
    elapsed = time.perf_counter() - start
    with load_bundle(path) as b:
        base_mm = max_baseline_m(b.gt_T_cam_from_world) * 1e3
        gt = b.gt_depth
        H, W = b.image_shape
        print(path)
        print(
            f"{config.scene}: {b.num_frames} frames {H}x{W}, max baseline {base_mm:.2f} mm, "
            f"depth {np.nanmin(gt):.3f}-{np.nanmax(gt):.3f} m, rendered in {elapsed:.1f} s"
        )
        shutter = (f"rolling shutter {config.readout_ms:g} ms ({config.readout_axis}, "
                   f"pose at the {config.pose_line} line)" if config.readout_ms > 0
                   else "global shutter")
        print(f"motion: {config.motion}, {shutter}")
        if config.exposure_jitter_pct > 0:
            from hndr_classic.synth.bundle import exposure_gains

            g = exposure_gains(config)
            print(f"exposure: per-frame gain {g.min():.3f}-{g.max():.3f} "
                  f"({config.exposure_jitter_pct:g} % jitter)")
        if not config.tracking.is_exact:
            err = relative_pose_errors(relative_poses(b.T_cam_from_world),
                                       relative_poses(b.gt_T_cam_from_world))
            print(f"stored poses: relative translation error {err['translation_rms_mm']:.3f} mm "
                  f"RMS, rotation {err['rotation_rms_deg']:.4f} deg RMS, baseline scale "
                  f"{err['baseline_scale_pct']:+.2f} %")
        else:
            print("stored poses: exact (--exact-poses)")
    return 0


def main(argv=None) -> int:
    """Stand-alone entry point (``python -m hndr_classic.synth.cli synth ...``)."""
    parser = argparse.ArgumentParser(prog="hndr")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except HndrError as exc:
        print(f"error: {exc}")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
