"""``hndr export OUT.npz --bundle BUNDLE --out DIR``: depth as TIFF/PNG, PLY, camera JSON.

The formats and their encodings are described in :mod:`hndr_classic.export`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from hndr_classic.errors import HndrError
from hndr_classic.export import (
    DEFAULT_PNG_SCALE_M,
    FORMATS,
    ExportInput,
    ExportOptions,
    export_result,
    load_export_input,
    parse_formats,
)


def add_export_options(p, prefix: str = "") -> None:
    """The export options shared by ``hndr export`` and ``hndr refine --export``."""
    p.add_argument(f"--{prefix}format", dest="export_format", default="all",
                   help=f"comma-separated subset of {','.join(FORMATS)} (default all)")
    p.add_argument(f"--{prefix}frame", dest="export_frame", default="camera",
                   choices=["camera", "world"],
                   help="point-cloud frame: reference camera (OpenCV axes) or ARKit world")
    p.add_argument(f"--{prefix}png-scale", dest="export_png_scale", type=float,
                   default=DEFAULT_PNG_SCALE_M,
                   help=f"metres per unit of the 16-bit depth PNG (default {DEFAULT_PNG_SCALE_M:g})")
    p.add_argument(f"--{prefix}stride", dest="export_stride", type=int, default=1,
                   help="keep every K-th pixel (u and v) in the point cloud")
    p.add_argument(f"--{prefix}min-confidence", dest="export_min_conf", type=float, default=0.0,
                   help="drop points below this confidence")
    p.add_argument(f"--{prefix}max-depth", dest="export_max_depth", type=float, default=None,
                   help="drop points farther than this (metres)")
    p.add_argument(f"--{prefix}min-depth", dest="export_min_depth", type=float, default=None,
                   help="drop points nearer than this (metres)")


def options_from_args(args) -> ExportOptions:
    return ExportOptions(
        formats=parse_formats(args.export_format), png_scale_m=args.export_png_scale,
        frame=args.export_frame, stride=args.export_stride, min_confidence=args.export_min_conf,
        min_depth_m=args.export_min_depth, max_depth_m=args.export_max_depth)


def check_out_dir(out_dir: Path, inputs: list[Path]) -> None:
    """Refuse an output folder that is an existing file or would overwrite an input."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise HndrError(f"--out: {out_dir} exists and is not a folder")
    names = {"depth.tiff", "depth.png", "confidence.tiff", "confidence.png", "depth_std.tiff",
             "depth_std.png", "normals.png", "points.ply", "camera.json", "export.json"}
    for p in inputs:
        p = Path(p).resolve()
        if p.parent == out_dir.resolve() and p.name in names:
            raise HndrError(f"--out: writing to {out_dir} would overwrite the input {p.name}")


def run_export(inp: ExportInput, bundle, out_dir, options: ExportOptions, quiet: bool = False) -> dict:
    sidecar = export_result(inp, bundle, out_dir, options)
    if not quiet:
        names = ", ".join(f["file"] for f in sidecar["files"].values())
        print(f"export: wrote {names}, export.json to {out_dir}", file=sys.stderr)
    return sidecar


def _cmd_export(args) -> int:
    from hndr_classic.bundle import load_bundle

    options = options_from_args(args)
    check_out_dir(args.out, [args.result, args.bundle])
    inp = load_export_input(args.result)
    with load_bundle(args.bundle) as bundle:
        run_export(inp, bundle, args.out, options, quiet=args.quiet)
    return 0


def register(sub) -> None:
    p = sub.add_parser("export", help="write a result as TIFF/16-bit PNG depth, PLY points, "
                                      "camera JSON")
    p.add_argument("result", type=Path, metavar="OUT.npz", help="a refine output .npz")
    p.add_argument("--bundle", required=True, type=Path, help="the bundle it was computed from")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    add_export_options(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_export)
