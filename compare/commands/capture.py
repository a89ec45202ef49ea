"""``hndr import-app``, ``hndr shake`` and ``hndr parallax``: capture and teaching
tools (raw app recordings -> bundles, hand-tremor analysis, the micro-baseline
disparity curve and plane-rectified anaglyphs)."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any
from pathlib import Path

import numpy as np

from hndr_classic.atomic import write_json
from hndr_classic.errors import HndrError

if TYPE_CHECKING:  # bundles are loaded lazily, only by the commands that read one
    from hndr_classic.bundle import Bundle


# --------------------------------------------------------------------------- import-app
def _cmd_import_app(args) -> int:
    from hndr_classic.capture.app_import import import_app

    done = import_app(args.dir, args.out, progress=not args.quiet, preview=not args.no_preview)
    if args.json:
        print(json.dumps([d.to_dict() for d in done]))
    elif not args.quiet:
        for d in done:
            print(f"{d.name}: {d.kind}, {d.num_frames} frames, {d.duration_s:.3f} s -> {d.path}")
    return 0


# --------------------------------------------------------------------------- shake
def _cmd_shake(args) -> int:
    from hndr_classic.bundle import load_bundle
    from hndr_classic.capture.shake import aggregate_summary, plot_shake, shake_stats

    if not args.depth_m > 0:
        raise HndrError(f"depth-m: must be positive, got {args.depth_m}")
    stats = []
    for path in args.bundles:
        with load_bundle(path, warn=False) as b:
            stats.append(shake_stats(b, name=str(path)))
    out = Path(args.out)
    plots = plot_shake(stats, out, args.depth_m)
    summary: dict[str, Any] = {
        "inputs": [s.summary(args.depth_m) for s in stats],
        "aggregate": aggregate_summary(stats, args.depth_m),
        "plots": [p.name for p in plots],
    }
    write_json(out / "summary.json", summary)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{'input':<40} {'frames':>6} {'max b [mm]':>10} {'median d [mm]':>13} "
          f"{'max rot [deg]':>13} {'disp@' + format(args.depth_m, 'g') + 'm [px]':>14}")
    for s in summary["inputs"]:
        print(f"{s['name'][-40:]:<40} {s['num_frames']:>6} {s['max_baseline_mm']:>10.3f} "
              f"{s['median_displacement_mm']:>13.3f} {s['max_rotation_deg']:>13.4f} "
              f"{s['max_disparity_px']:>14.2f}")
    agg = summary["aggregate"]
    print(f"median max baseline over {agg['num_inputs']} input(s): "
          f"{agg['median_max_baseline_mm']:.3f} mm; summary and plots in {out}")
    return 0


# --------------------------------------------------------------------------- parallax
def parallax_table(focal_px: float, baseline_m: float, depths_m: np.ndarray,
                   feature_m: float, precision_px: float = 0.1) -> list[dict]:
    """Rows of the disparity table printed by ``hndr parallax``."""
    from hndr_classic.capture.parallax import (
        depth_step_for_disparity,
        disparity_px,
        feature_disparity_px,
    )

    disp = disparity_px(focal_px, baseline_m, depths_m)
    delta = feature_disparity_px(focal_px, baseline_m, depths_m, feature_m)
    step = depth_step_for_disparity(focal_px, baseline_m, depths_m, precision_px)
    return [
        {"depth_m": float(z), "disparity_px": float(a), "feature_disparity_px": float(b),
         f"depth_step_mm_at_{precision_px:g}px": float(c * 1000.0)}
        for z, a, b, c in zip(depths_m, disp, delta, step)
    ]


def _plot_curve(path, focal_px, baseline_m, depths, feature_m, dpi=90):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hndr_classic.atomic import atomic_path
    from hndr_classic.capture.parallax import disparity_px, feature_disparity_px

    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)
    delta = feature_disparity_px(focal_px, baseline_m, depths, feature_m)
    ax.plot(depths * 100, delta, "k-", lw=2,
            label=f"{feature_m * 1000:g} mm feature, b = {baseline_m * 1000:g} mm")
    ax.axhline(1.0, color="0.6", ls=":", lw=1)
    ax.set_xlabel("target depth z [cm]")
    ax.set_ylabel("observed disparity difference Δ [px]")
    ax.set_title(f"f b/(z-d) - f b/z with f = {focal_px:.1f} px")
    ax2 = ax.twinx()
    ax2.plot(depths * 100, disparity_px(focal_px, baseline_m, depths), color="tab:blue",
             lw=1, ls="--", label="disparity f b / z (right axis)")
    ax2.set_ylabel("disparity of the target f b / z [px]", color="tab:blue")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper right")
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


def write_anaglyph_figures(bundle, out: Path, rectify_depth_m: float, curve=None,
                           frame: int | None = None) -> dict:
    """Anaglyph, absolute difference and a paper-style composite for a bundle.

    Returns
    -------
    info : dict
        JSON-ready: frame, baseline, rotation, mean absolute differences with the raw
        query frame, the rotation-only warp and the plane rectification.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hndr_classic.atomic import atomic_path
    from hndr_classic.capture.parallax import anaglyph, rectified_pair, to_gray
    from hndr_classic.viz import save_png

    pair = rectified_pair(bundle, rectify_depth_m, frame)
    ref, warped, valid = pair["ref"], pair["warped"], pair["valid"]
    ana = anaglyph(ref, warped)
    ana[~valid] = 0
    diff = np.abs(to_gray(ref) - to_gray(warped))
    diff[~valid] = 0
    raw_diff = np.abs(to_gray(ref) - to_gray(bundle.image(pair["frame"])))
    # Warping with a plane at infinity removes only the rotation.
    from hndr_classic.capture.parallax import rectify_to_reference

    H_inf = bundle.K[pair["frame"]] @ pair["T_qry_from_ref"][:3, :3] @ np.linalg.inv(bundle.K[0])
    rot_only = rectify_to_reference(bundle.image(pair["frame"]), H_inf, bundle.image_shape)
    rot_diff = np.abs(to_gray(ref) - to_gray(rot_only))
    out.mkdir(parents=True, exist_ok=True)
    vmax = max(float(np.percentile(diff[valid], 99)), 1.0) if valid.any() else 1.0
    p_ana = save_png(out / "anaglyph.png", ana)
    p_diff = save_png(out / "absdiff.png", diff, cmap="inferno", vmin=0.0, vmax=vmax)
    ncols = 3 if curve is not None else 2
    fig, axes = plt.subplots(1, ncols, figsize=(4.2 * ncols, 4.6), constrained_layout=True)
    s = max(1, ref.shape[0] // 480)
    axes[0].imshow(ana[::s, ::s])
    axes[0].set_title(f"(a) anaglyph, frame 0 (red) vs {pair['frame']} (cyan)\n"
                      f"b = {pair['baseline_mm']:.2f} mm, plane-rectified at "
                      f"{rectify_depth_m:g} m", fontsize=8)
    im = axes[1].imshow(diff[::s, ::s], cmap="inferno", vmin=0, vmax=vmax)
    axes[1].set_title("(b) |frame 0 - rectified frame| (gray levels)", fontsize=8)
    fig.colorbar(im, ax=axes[1], fraction=0.046)
    for ax in axes[:2]:
        ax.axis("off")
    if curve is not None:
        depths, delta, label = curve
        axes[2].plot(depths * 100, delta, "k-", lw=2)
        axes[2].set_xlabel("target depth [cm]")
        axes[2].set_ylabel("disparity difference Δ [px]")
        axes[2].set_title(f"(c) {label}", fontsize=8)
    with atomic_path(out / "parallax_figure.png", suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return {
        "frame": pair["frame"],
        "baseline_mm": pair["baseline_mm"],
        "rotation_deg": pair["rotation_deg"],
        "rectify_depth_m": float(rectify_depth_m),
        "mean_absdiff_raw": float(raw_diff.mean()),
        "mean_absdiff_rotation_removed": float(rot_diff[valid].mean()) if valid.any() else None,
        "mean_absdiff_rectified": float(diff[valid].mean()) if valid.any() else None,
        "anaglyph": p_ana.name,
        "absdiff": p_diff.name,
        "figure": "parallax_figure.png",
    }


def _cmd_parallax(args) -> int:
    from hndr_classic.capture.parallax import parse_depth_range

    depths = parse_depth_range(args.depth_m)
    feature_m = args.feature_mm / 1000.0
    bundle, K, source = _parallax_camera(args)
    try:   # the bundle is closed on every way out, errors included
        focal = float(K[0, 0])
        baseline_m = _parallax_baseline_m(args, bundle)
        rows = parallax_table(focal, baseline_m, depths, feature_m)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        curve_path = _plot_curve(out / "parallax_curve.png", focal, baseline_m, depths,
                                 feature_m)
        result = {"intrinsics": source, "focal_px": focal, "baseline_mm": baseline_m * 1000.0,
                  "feature_mm": args.feature_mm, "table": rows, "plot": curve_path.name}
        if bundle is not None:
            result["anaglyph"] = _parallax_anaglyph(args, bundle, out, focal, baseline_m,
                                                    depths, feature_m)
    finally:
        if bundle is not None:
            bundle.close()
    write_json(out / "parallax.json", result)
    if args.json:
        print(json.dumps(result))
        return 0
    _print_parallax_report(result, out)
    return 0


def _parallax_camera(args) -> tuple[Bundle | None, np.ndarray, str]:
    """Intrinsics for ``hndr parallax``: frame 0 of ``--bundle``, else the iPhone
    12 Pro default at full resolution.

    Returns
    -------
    bundle : Bundle or None
        The open ``--bundle`` (the caller closes it); None without one.
    K : (3, 3) float64
        Portrait intrinsics, px.
    source : str
        Where ``K`` came from, for the report.
    """
    from hndr_classic.geometry.camera import (
        FULL_IMAGE_SHAPE,
        IPHONE12PRO_K_LANDSCAPE,
        portrait_intrinsics,
    )

    if not args.bundle:
        K = portrait_intrinsics(IPHONE12PRO_K_LANDSCAPE, FULL_IMAGE_SHAPE[1])
        return None, K, "iPhone 12 Pro default (1920x1440)"
    from hndr_classic.bundle import load_bundle

    bundle = load_bundle(args.bundle, warn=False)
    if bundle.K is None:
        bundle.close()
        raise HndrError(f"{args.bundle}: pose-only bundle; parallax needs a frame bundle")
    assert bundle.image_shape is not None  # set with K on frame bundles
    source = f"{args.bundle} (frame 0, {bundle.image_shape[0]}x{bundle.image_shape[1]})"
    return bundle, bundle.K[0], source


def _parallax_baseline_m(args, bundle: Bundle | None) -> float:
    """Baseline for ``hndr parallax``, m: ``--baseline-mm``, else the bundle's
    largest baseline from frame 0, else 6 mm."""
    if args.baseline_mm is not None:
        baseline_m = args.baseline_mm / 1000.0
    elif bundle is not None:
        baseline_m = float(bundle.baselines_m().max())
        if baseline_m <= 0:
            raise HndrError(f"{args.bundle}: zero baseline; give --baseline-mm")
    else:
        baseline_m = 0.006
    if not baseline_m > 0:  # also rejects NaN
        raise HndrError(f"baseline-mm: must be positive, got {args.baseline_mm}")
    return baseline_m


def _parallax_anaglyph(args, bundle: Bundle, out: Path, focal_px: float, baseline_m: float,
                       depths_m: np.ndarray, feature_m: float) -> dict:
    """Write the bundle's anaglyph figures, the composite with the feature-disparity
    curve ``f b/(z-d) - f b/z`` (px) over ``depths_m`` ((D,), m); return their info."""
    from hndr_classic.capture.parallax import feature_disparity_px

    label = f"{args.feature_mm:g} mm feature, b = {baseline_m * 1000:.2f} mm"
    return write_anaglyph_figures(
        bundle, out, args.rectify_depth_m,
        curve=(depths_m, feature_disparity_px(focal_px, baseline_m, depths_m, feature_m), label),
        frame=args.frame)


def _print_parallax_report(result: dict[str, Any], out: Path) -> None:
    """Print the plain-text form of ``hndr parallax``'s JSON ``result``."""
    print(f"intrinsics: {result['intrinsics']}, f = {result['focal_px']:.1f} px; "
          f"baseline {result['baseline_mm']:.3f} mm; feature {result['feature_mm']:g} mm")
    _print_parallax_table(result["table"])
    if "anaglyph" in result:
        a = result["anaglyph"]
        print(f"anaglyph: frame 0 vs frame {a['frame']} (baseline {a['baseline_mm']:.3f} mm, "
              f"rotation {a['rotation_deg']:.4f} deg), plane-rectified at "
              f"{a['rectify_depth_m']:g} m; mean |diff| raw {a['mean_absdiff_raw']:.2f}, "
              f"rotation removed {a['mean_absdiff_rotation_removed']:.2f}, "
              f"rectified {a['mean_absdiff_rectified']:.2f}")
    print(f"plots and parallax.json in {out}")


def _print_parallax_table(rows: list[dict]) -> None:
    """Print about a dozen evenly spaced rows of :func:`parallax_table`, always
    ending with the last depth (long depth ranges would flood the terminal)."""
    key = [k for k in rows[0] if k.startswith("depth_step")][0]
    print(f"{'depth [m]':>9} {'f b / z [px]':>13} {'feature Δ [px]':>15} {'dz @0.1px [mm]':>15}")
    step = max(1, len(rows) // 12)
    for r in rows[::step] + ([rows[-1]] if (len(rows) - 1) % step else []):
        print(f"{r['depth_m']:>9.3f} {r['disparity_px']:>13.3f} "
              f"{r['feature_disparity_px']:>15.4f} {r[key]:>15.3f}")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import-app", help="convert the capture app's raw recordings to .npz bundles",
        description="Convert a folder of the iPhone app's raw recordings (one subfolder per "
                    "bundle with image*/depth*/conf*.bin, or info*.bin for '-poses' folders) "
                    "into OUT/<bundle>/frame_bundle.npz or info_bundle.npz plus preview.png.")
    p.add_argument("dir", help="folder of recording folders (or one recording folder)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-preview", action="store_true", help="skip the preview PNGs")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_import_app)

    p = subparsers.add_parser(
        "shake", help="hand-tremor analysis of bundles or pose-only bundles",
        description="Camera-centre paths, displacement distribution, baselines, rotation "
                    "and expected disparity; writes plots and OUT/summary.json.")
    p.add_argument("bundles", nargs="+", metavar="BUNDLE",
                   help="frame_bundle.npz or info_bundle.npz files")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--depth-m", type=float, default=0.5,
                   help="depth for the expected disparity f b / z (default 0.5 m)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_shake)

    p = subparsers.add_parser(
        "parallax", help="disparity of a depth feature vs depth; plane-rectified anaglyph",
        description="Print and plot f b/(z-d) - f b/z for a baseline b and feature size d "
                    "over a depth range, with a bundle's intrinsics or the iPhone 12 Pro "
                    "default. With --bundle also write an anaglyph and absolute difference "
                    "of frame 0 and the largest-baseline frame, plane-rectified.")
    p.add_argument("--baseline-mm", type=float, default=None,
                   help="baseline (default 6 mm, or the bundle's largest baseline)")
    p.add_argument("--depth-m", default="0.2:0.8",
                   help="START:STOP[:COUNT] or one depth, metres (default 0.2:0.8)")
    p.add_argument("--feature-mm", type=float, default=10.0,
                   help="height of the depth feature (default 10 mm)")
    p.add_argument("--bundle", help="frame bundle: its intrinsics and the anaglyph")
    p.add_argument("--rectify-depth-m", type=float, default=1.0,
                   help="depth of the fronto-parallel rectification plane (default 1 m, "
                        "as in the paper)")
    p.add_argument("--frame", type=int, default=None,
                   help="query frame for the anaglyph (default: largest baseline)")
    p.add_argument("--out", default=".", help="output folder (default: current folder)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_cmd_parallax)
