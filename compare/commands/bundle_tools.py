"""``hndr inspect``, ``hndr refine`` and ``hndr evaluate``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from hndr_classic.bundle import load_bundle
from hndr_classic.geometry.camera import FULL_IMAGE_SHAPE, portrait_intrinsics
from hndr_classic.lidar import parse_frame_spec
from hndr_classic.metrics import depth_metrics
from hndr_classic.photometric import photometric_error, resize_depth
from hndr_classic.result import RefineRequest, load_depth_file, save_result


def inspect_bundle(bundle) -> dict:
    """Summary of a bundle as a JSON-ready dict (the ``inspect`` contract)."""
    info0 = bundle.infos[0]
    if bundle.image_shape:
        width = bundle.image_shape[1]
    else:
        # Pose-only bundle: no image to measure. The portrait width is the landscape
        # height, ~2 (cy_l + 0.5); pick the nearest documented size (1440 / k).
        guess = 2.0 * (float(info0.intrinsics[1, 2]) + 0.5)
        width = min((FULL_IMAGE_SHAPE[1] // k for k in (1, 2, 4)), key=lambda w: abs(w - guess))
    fx_, fy_, cx_, cy_ = (None,) * 4
    K = bundle.K[0] if bundle.K is not None else portrait_intrinsics(info0.intrinsics, width)
    fx_, fy_, cx_, cy_ = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    out = {
        "path": str(bundle.path),
        "kind": "frame_bundle" if bundle.has_images else "pose_only",
        "num_frames": bundle.num_frames,
        "image_shape": list(bundle.image_shape) if bundle.image_shape else None,
        "depth_shape": list(bundle.depth_shape) if bundle.depth_shape else None,
        "fx": fx_, "fy": fy_, "cx": cx_, "cy": cy_,
        "max_baseline_mm": float(bundle.baselines_m().max() * 1000.0),
        "max_rotation_deg": float(bundle.rotations_deg().max()),
        "duration_s": float(bundle.timestamps[-1] - bundle.timestamps[0]),
        "depth_min_m": None,
        "depth_max_m": None,
        "masked_depth_pixels": int(bundle.masked_depth_pixels),
        "has_gt": bundle.gt_depth is not None,
        "scene_name": bundle.scene_name,
    }
    if bundle.depths is not None:
        out["depth_min_m"] = float(np.nanmin(bundle.depths))
        out["depth_max_m"] = float(np.nanmax(bundle.depths))
    return out


def _cmd_inspect(args) -> int:
    bundle = load_bundle(args.bundle)
    info = inspect_bundle(bundle)
    if args.json:
        print(json.dumps(info))
        return 0
    for k, v in info.items():
        if isinstance(v, float):
            v = f"{v:.4f}"
        print(f"{k:>20}: {v}")
    return 0


def evaluate_depth(bundle, depth: np.ndarray, frames=None, progress: bool = False) -> dict:
    """PE and (when the bundle has ``gt_depth``) ground-truth metrics of a depth map.

    A depth map of another size is bilinearly resized to the image first.
    """
    depth = resize_depth(depth, bundle.image_shape)
    pe = photometric_error(bundle, depth, frames=frames, progress=progress)
    out = {"pe_mae": pe.mae, "pe_mse": pe.mse, "pe_frames": len(pe.frames),
           "pe_samples": pe.n_samples}
    if bundle.gt_depth is not None:
        out.update(depth_metrics(depth, bundle.gt_depth))
    return out


def _cmd_evaluate(args) -> int:
    bundle = load_bundle(args.bundle)
    depth = load_depth_file(args.depth)
    frames = parse_frame_spec(args.frames, bundle.num_frames)
    result = evaluate_depth(bundle, depth, frames=frames, progress=not args.json)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>16}: {v:.6g}" if isinstance(v, float) else f"{k:>16}: {v}")
    return 0


def _cmd_refine(args) -> int:
    from compare.methods import get_method
    from hndr_classic.viz import save_depth_pngs

    spec = get_method(args.method)
    run = spec.load()
    bundle = load_bundle(args.bundle)
    request = RefineRequest(
        frames=parse_frame_spec(args.frames, bundle.num_frames),
        config_path=args.config,
        preset=args.preset,
        device=args.device,
        seed=args.seed,
        resume=args.resume,
        work_dir=args.work_dir,
        progress=not args.quiet,
    )
    result = run(bundle, request)
    save_result(args.out, result)
    if args.save_png:
        save_depth_pngs(args.save_png, result.depth, result.confidence, bundle.K[0],
                        prefix=f"{result.method}_")
    print(f"{result.method}: wrote {args.out} ({result.runtime_s:.2f} s)", file=sys.stderr)
    return 0


def register(sub) -> None:
    p = sub.add_parser("inspect", help="validate a bundle and summarise it")
    p.add_argument("bundle", help="frame_bundle.npz or info_bundle.npz")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("refine", help="compute a refined reference depth map")
    p.add_argument("bundle")
    p.add_argument("--method", default="zavg", help="zavg, classic or neural")
    p.add_argument("--out", required=True, type=Path, help="output .npz")
    p.add_argument("--frames", default=None,
                   help="query frames: 'all' (default), 'stride:K', 'A:B' or '1,2,3'")
    p.add_argument("--config", default=None, help="JSON file with method config fields")
    p.add_argument("--preset", default=None, help="method preset (neural: paper|quick|official)")
    p.add_argument("--device", default=None, help="cpu or cuda (neural)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="resume from --work-dir checkpoint")
    p.add_argument("--work-dir", default=None, help="folder for checkpoints and logs")
    p.add_argument("--save-png", default=None, type=Path,
                   help="folder for depth, normals and confidence PNGs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_refine)

    p = sub.add_parser("evaluate", help="photometric and ground-truth error of a depth map")
    p.add_argument("bundle")
    p.add_argument("depth", help=".npy array or a refine output .npz")
    p.add_argument("--frames", default=None, help="query frames as for refine")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_evaluate)
