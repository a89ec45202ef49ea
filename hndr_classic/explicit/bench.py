"""``hndr bench classic``: accuracy, photometric error, speed and memory of the
explicit solver against ``Z_avg`` on synthetic bundles, and a scaling table.

Each solver run happens in a child process so that its peak RSS is its own.
Targets of issue 3 are printed next to the measurements:

* GT mean absolute error <= 0.8 x Z_avg's (480x360, 30 frames) / 0.5 x (full, 120);
* PE MSE no higher than Z_avg's;
* time <= 10 s (480x360 x 30) / 120 s and 3 GB RSS (1920x1440 x 120).

Pose variants (issue 9), each a row per bundle (``--variants``):

* ``refined``: the default config, stored poses refined (realistic case, first);
* ``stored``: ``refine_poses=false``, the stored poses trusted (the paper's way);
* ``exact``: the bundle's true poses put in place of the stored ones (the special
  case of perfect tracking), default config.

Pose errors of the stored and the written poses are printed beside the depth errors.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hndr_classic.atomic import atomic_open

SCENES = ("relief", "tabletop", "motorcycle")


VARIANTS = ("refined", "stored", "exact")


def _child(bundle_path: str, out_path: str, overrides: str, frames: str,
           variant: str = "refined") -> int:
    """Run one refine in this (child) process and print a JSON line."""
    from hndr_classic.bundle import load_bundle
    from hndr_classic.explicit.api import refine_classic
    from hndr_classic.lidar import refine_zavg
    from hndr_classic.result import RefineRequest, save_result

    b = load_bundle(bundle_path)
    fr = None if frames == "all" else list(range(int(frames)))
    ov = json.loads(overrides)
    if variant == "stored":
        ov["refine_poses"] = False
    elif variant == "exact":
        if b.gt_T_cam_from_world is None:
            raise SystemExit("variant 'exact' needs a bundle with gt_world_to_camera")
        b.T_cam_from_world = b.gt_T_cam_from_world.copy()
    req = RefineRequest(frames=fr, overrides=ov, progress=False)
    t0 = time.perf_counter()
    za = refine_zavg(b, RefineRequest(frames=fr))
    t_z = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = refine_classic(b, req)
    wall = time.perf_counter() - t0
    save_result(out_path, res)
    np.save(out_path + ".zavg.npy", za.depth)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # MB (Linux: KiB)
    print(json.dumps({"wall_s": wall, "zavg_s": t_z, "rss_mb": rss,
                      "extras": {k: v for k, v in res.extras.items()}}))
    return 0


def _run_child(bundle, out, overrides, frames, threads, variant="refined"):
    env = dict(os.environ)
    if threads:
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[k] = str(threads)
    cmd = [sys.executable, "-m", "hndr_classic.explicit.bench", "--_child", str(bundle),
           str(out), json.dumps(overrides), str(frames), variant]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"child failed on {bundle}:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _textureless_mask(img_grey: np.ndarray) -> np.ndarray:
    import cv2

    gx = cv2.Sobel(img_grey, cv2.CV_32F, 1, 0) / 8
    gy = cv2.Sobel(img_grey, cv2.CV_32F, 0, 1) / 8
    e = cv2.GaussianBlur(gx * gx + gy * gy, (0, 0), 3)
    return e < (0.004 ** 2)


def evaluate(bundle_path, out_path, frames="all",
             gt_range_m: tuple[float, float] | None = None) -> dict:
    """GT and PE metrics of Z_avg, classic and the true depth; pose errors. The GT
    metrics count the true depths in ``gt_range_m`` (default 0.15-0.65 m, or the
    bundle's own range where that keeps under half of its true depths)."""
    from compare.commands.bundle_tools import evaluate_poses
    from hndr_classic.result import load_result_poses

    from hndr_classic.bundle import load_bundle
    from hndr_classic.explicit.api import grey
    from hndr_classic.metrics import (depth_metrics, evaluation_mask, evaluation_range,
                                      level_split, resolve_gt_range)
    from hndr_classic.photometric import photometric_error
    from hndr_classic.result import load_depth_file

    b = load_bundle(bundle_path)
    lo, hi = (resolve_gt_range(b.gt_depth, gt_range_m)[:2] if b.gt_depth is not None
              else evaluation_range(gt_range_m))
    fr = None if frames == "all" else list(range(int(frames)))
    d_c = load_depth_file(out_path)
    d_z = np.load(str(out_path) + ".zavg.npy")
    out = {}
    gt = b.gt_depth
    mask = evaluation_mask(gt, lo, hi) if gt is not None else None
    # A real phone bundle has no ground truth: PE and timing only.
    maps = [("zavg", d_z), ("classic", d_c)] + ([("gt", gt)] if gt is not None else [])
    for name, d in maps:
        pe = photometric_error(b, np.nan_to_num(d, nan=1.0), frames=fr)
        out[f"{name}_pe_mse"] = pe.mse
        if gt is not None and mask is not None and name != "gt":
            m = depth_metrics(d, gt, mask=mask)
            out[f"{name}_gt_mae_mm"] = m["gt_mae_mm"]
            out[f"{name}_gt_bias_mm"] = m["gt_bias_mm"]
            level = level_split(d, gt, mask)
            out[f"{name}_gt_level_pct"] = level["gt_level_pct"]
            out[f"{name}_gt_mae_mm_level_aligned"] = level["gt_mae_mm_level_aligned"]
    out.update(evaluate_poses(b, load_result_poses(out_path)))
    if gt is not None and mask is not None:
        out.update(gt_min_depth_m=float(lo), gt_max_depth_m=float(hi))
        flat = _textureless_mask(grey(b.image(0))) & mask
        if flat.sum() > 100:
            err_c = np.abs(d_c - gt)[flat].mean() * 1e3
            err_z = np.abs(d_z - gt)[flat].mean() * 1e3
            out["textureless_px"] = int(flat.sum())
            out["textureless_excess_mm"] = float(err_c - err_z)
    return out


def _na(x, fmt: str, width: int = 0) -> str:
    """``format(x, fmt)``, or ``n/a`` for a missing / NaN value (no ground truth)."""
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return f"{'n/a':>{width}s}" if width else "n/a"
    return format(x, fmt)


def _ensure_bundle(work: Path, scene: str, frames: int, scale: int, seed: int) -> Path:
    path = work / f"{scene}_f{frames}_s{scale}_seed{seed}.npz"
    if not path.exists():
        r = subprocess.run([sys.executable, "-m", "compare.cli", "synth", "--scene", scene,
                            "--frames", str(frames), "--seed", str(seed), "--scale",
                            str(scale), "--out", str(path), "--no-progress"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"hndr synth failed: {r.stderr[-1000:]}")
    return path


@dataclass(frozen=True)
class _Setup:
    """What every solver run of one bench shares.

    Attributes
    ----------
    work : Path
        Folder of the synthesised bundles and the runs' outputs.
    overrides : dict
        ClassicConfig fields from ``--config``.
    threads : int
        BLAS/OpenMP threads of each child (0: the environment's).
    gt_range : (float, float) or None
        True depths (m) the GT metrics count; None for the default.
    """

    work: Path
    overrides: dict[str, Any]
    threads: int
    gt_range: tuple[float, float] | None


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Parse the command line of ``hndr bench classic``."""
    ap = argparse.ArgumentParser(prog="hndr bench classic", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="*", help="bundles to use (default: synthesise)")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--frames", type=int, default=30, help="frames of synthesised bundles")
    ap.add_argument("--scale", type=int, default=4, help="1, 2 or 4 (480x360)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work-dir", default="/tmp/hndr_bench", help="bundles and outputs")
    ap.add_argument("--config", default=None, help="JSON of ClassicConfig fields")
    ap.add_argument("--threads", type=int, default=2, help="BLAS/OpenMP threads of the runs")
    ap.add_argument("--table", action="store_true",
                    help="also time frame counts 8/15/all on the first bundle and "
                         "the scales given by --table-scales")
    ap.add_argument("--table-scales", default="4", help="comma list, e.g. 4,2")
    ap.add_argument("--json", default=None, help="write all numbers to this file")
    ap.add_argument("--variants", default="refined,stored",
                    help="comma list of refined (default config), stored "
                         "(refine_poses=false), exact (true poses in place of the stored)")
    ap.add_argument("--gt-range", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                    help="true depths (m) the GT metrics count (default 0.15 0.65)")
    return ap.parse_args(argv)


def _checked_gt_range(gt_range: list[float] | None) -> tuple[float, float] | None:
    """``--gt-range`` as a tuple; SystemExit if it is invalid."""
    from hndr_classic.metrics import evaluation_range

    checked = (gt_range[0], gt_range[1]) if gt_range is not None else None
    try:
        evaluation_range(checked)   # checked before any solve
        return checked
    except ValueError as exc:
        raise SystemExit(f"--gt-range: {exc}") from None


def _prepare_bundles(args: argparse.Namespace, work: Path) -> list[Path]:
    """The bundles given, or else one synthesised per ``--scenes`` entry."""
    if args.bundles:
        return [Path(p) for p in args.bundles]
    return [_ensure_bundle(work, s, args.frames, args.scale, args.seed)
            for s in args.scenes.split(",")]


def _parse_variants(spec: str) -> list[str]:
    """The pose variants of ``--variants``; SystemExit on an unknown or empty list."""
    variants = [v.strip() for v in spec.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise SystemExit(f"--variants: choose from {', '.join(VARIANTS)}, got {spec!r}")
    return variants


def _run_variant(bp: Path, variant: str, setup: _Setup) -> dict[str, Any]:
    """Solve one bundle in one pose variant and evaluate it: one row of the tables."""
    out = setup.work / f"{bp.stem}.classic.{variant}.npz"
    run = _run_child(bp, out, setup.overrides, "all", setup.threads, variant)
    ev = evaluate(bp, out, gt_range_m=setup.gt_range)
    if variant == "exact":
        # the run was given the true poses: its starting pose error is zero
        for key in [k for k in ev if k.startswith("pose_stored_")]:
            ev[key] = 0.0
    return {"bundle": bp.name, "variant": variant, **run, **ev}


def _add_setting(row: dict[str, Any], bp: Path) -> None:
    """Add the bundle's size, its setting and the targets of issue 3 to ``row``."""
    from hndr_classic.bundle import load_bundle

    # Targets of issue 3 depend on the setting: full resolution (1920x1440, 120
    # frames) or the 480x360 / 30-frame one. Read each bundle's size from its file
    # rather than from its name.
    with load_bundle(bp, warn=False) as b:
        row["image_shape"] = list(b.image_shape)
        row["num_frames"] = b.num_frames
    full = row["image_shape"][1] >= 1440
    row["setting"] = "full" if full else "reduced"
    row["mae_target"] = 0.5 if full else 0.8
    row["time_target_s"] = 120.0 if full else 10.0
    row["rss_target_mb"] = 3000.0 if full else None


def _judge_targets(row: dict[str, Any]) -> None:
    """Add the MAE ratio and the met / missed flags of each target to ``row``.

    A flag is None where its target does not apply (no ground truth, no RSS target).
    """
    ratio = meets_mae = None
    if "zavg_gt_mae_mm" in row:
        ratio = row["classic_gt_mae_mm"] / row["zavg_gt_mae_mm"]
        meets_mae = bool(ratio <= row["mae_target"])
    row["mae_ratio"] = ratio
    row["meets_mae"] = meets_mae
    row["meets_pe"] = bool(row["classic_pe_mse"] <= row["zavg_pe_mse"])
    row["meets_time"] = bool(row["wall_s"] <= row["time_target_s"])
    row["meets_rss"] = None if row["rss_target_mb"] is None else bool(
        row["rss_mb"] <= row["rss_target_mb"])
    flat = row.get("textureless_excess_mm")
    row["meets_textureless"] = None if flat is None else bool(flat <= 0.2)
    row["pe_halfway"] = None if "gt_pe_mse" not in row else bool(
        row["classic_pe_mse"] <= 0.5 * (row["zavg_pe_mse"] + row["gt_pe_mse"]))


def _print_summary(rows: list[dict[str, Any]]) -> None:
    """Print the fixed-width table of errors, PE, times and RSS, one line a row."""
    print(f"\n{'bundle:variant':42s} {'zavg mm':>8s} {'classic':>8s} {'ratio':>6s} {'PE zavg':>8s} "
          f"{'PE cls':>8s} {'PE gt':>8s} {'flat+mm':>7s} {'t zavg':>7s} {'t cls':>7s} "
          f"{'x zavg':>7s} {'RSS MB':>7s}")
    for r in rows:
        print(f"{r['label']:42s} {_na(r.get('zavg_gt_mae_mm'), '8.3f', 8)} "
              f"{_na(r.get('classic_gt_mae_mm'), '8.3f', 8)} {_na(r['mae_ratio'], '6.2f', 6)} "
              f"{r['zavg_pe_mse']:8.3f} {r['classic_pe_mse']:8.3f} "
              f"{_na(r.get('gt_pe_mse'), '8.3f', 8)} "
              f"{r.get('textureless_excess_mm', np.nan):7.3f} {r['zavg_s']:7.2f} "
              f"{r['wall_s']:7.2f} {r['wall_s'] / max(r['zavg_s'], 1e-9):7.1f} "
              f"{r['rss_mb']:7.0f}")


def _ok(flag: bool | None) -> str:
    """``OK`` for a met target, ``MISS`` otherwise."""
    return "OK" if flag else "MISS"


def _print_verdicts(rows: list[dict[str, Any]]) -> None:
    """Print the targets of issue 3 and, per row, which of them it meets."""
    print("targets: full resolution: mae ratio <= 0.5, time <= 120 s, RSS <= 3000 MB; "
          "480x360: mae ratio <= 0.8, time <= 10 s; both: PE classic <= PE zavg, "
          "textureless regions <= Z_avg + 0.2 mm")
    for r in rows:
        flat_s = "n/a" if r["meets_textureless"] is None else _ok(r["meets_textureless"])
        rss_s = "" if r["meets_rss"] is None else f", RSS {_ok(r['meets_rss'])}"
        mae_s = "n/a (no ground truth)" if r["meets_mae"] is None else \
            f"{_ok(r['meets_mae'])} (<= {r['mae_target']})"
        half_s = "" if r["pe_halfway"] is None else \
            f" (half-way to GT: {'yes' if r['pe_halfway'] else 'no'})"
        print(f"  {r['label']} ({r['setting']} {r['image_shape'][0]}x{r['image_shape'][1]}, "
              f"{r['num_frames']} frames): mae {mae_s}, PE {_ok(r['meets_pe'])}"
              f"{half_s}, "
              f"time {_ok(r['meets_time'])} (<= {r['time_target_s']:.0f} s)"
              f"{rss_s}, textureless {flat_s}")


def _pose_text(r: dict[str, Any]) -> str:
    """Stored -> written pose errors of a row, or "" where the bundle has no true poses."""
    if "pose_stored_translation_rms_mm" not in r:
        return ""
    return (f"t {r['pose_stored_translation_rms_mm']:.4f} -> "
            f"{r['pose_refined_translation_rms_mm']:.4f} mm, "
            f"R {r['pose_stored_rotation_rms_deg']:.4f} -> "
            f"{r['pose_refined_rotation_rms_deg']:.4f} deg, "
            f"scale {r['pose_stored_baseline_scale_pct']:+.2f} -> "
            f"{r['pose_refined_baseline_scale_pct']:+.2f} %")


def _print_bias_level_poses(rows: list[dict[str, Any]]) -> None:
    """Print each row's bias, depth level and pose errors."""
    print("\nbias, level and poses: classic mean signed error (mm); level (the median "
          "depth / truth ratio, %) and the MAE with it divided out (mm), Z_avg's beside; "
          "relative-pose errors of the stored -> written poses: translation RMS mm, "
          "rotation RMS deg, baseline scale %")
    for r in rows:
        level = ""
        if r.get("classic_gt_level_pct") is not None and r.get("zavg_gt_level_pct") is not None:
            level = (f"level {r['classic_gt_level_pct']:+.2f} % (Z_avg "
                     f"{r['zavg_gt_level_pct']:+.2f}), aligned "
                     f"{r['classic_gt_mae_mm_level_aligned']:.3f} mm (Z_avg "
                     f"{r['zavg_gt_mae_mm_level_aligned']:.3f})  ")
        print(f"  {r['label']:42s} bias {r.get('classic_gt_bias_mm', np.nan):+.3f} mm "
              f"(Z_avg {r.get('zavg_gt_bias_mm', np.nan):+.3f})  {level}{_pose_text(r)}")


def _print_markdown(rows: list[dict[str, Any]]) -> None:
    """Print the rows as the Markdown table of docs/explicit-solver.md."""
    print("\n| bundle:variant | Z_avg GT MAE mm | classic | ratio (target) | bias mm | "
          "PE MSE Z_avg / classic / GT | textureless excess mm (<= 0.2) | "
          "time s (Z_avg s) | RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        flat = r.get("textureless_excess_mm")
        mae_s = "n/a" if r["meets_mae"] is None else \
            f"{r['mae_ratio']:.2f} (<= {r['mae_target']}) {_ok(r['meets_mae'])}"
        print(f"| {r['label']} | {_na(r.get('zavg_gt_mae_mm'), '.3f')} | "
              f"{_na(r.get('classic_gt_mae_mm'), '.3f')} | {mae_s} | "
              f"{_na(r.get('classic_gt_bias_mm'), '+.2f')} | "
              f"{r['zavg_pe_mse']:.2f} / "
              f"{r['classic_pe_mse']:.2f} / {_na(r.get('gt_pe_mse'), '.2f')} | "
              f"{'n/a' if flat is None else f'{flat:+.3f}'} | {r['wall_s']:.1f} "
              f"({r['zavg_s']:.2f}) | {r['rss_mb']:.0f} |")


def _scaling_table(args: argparse.Namespace, setup: _Setup,
                   first_bundle: Path) -> list[dict[str, Any]]:
    """Time 8, 15 and all frames at each ``--table-scales`` scale; print and return them.

    Given bundles cannot be re-rendered at another scale, so then the first one is
    timed at every scale; otherwise the first scene is synthesised at each.
    """
    print("\nscaling (first scene): frames x resolution -> classic wall s (Z_avg s)")
    scene = args.scenes.split(",")[0]
    table: list[dict[str, Any]] = []
    for sc in [int(s) for s in args.table_scales.split(",")]:
        bp = first_bundle if (args.bundles or sc == args.scale) else _ensure_bundle(
            setup.work, scene, args.frames, sc, args.seed)
        for nf in (8, 15, "all"):
            run = _run_child(bp, setup.work / f"table_{sc}_{nf}.npz", setup.overrides, nf,
                             setup.threads)
            table.append({"scale": sc, "frames": nf, "wall_s": run["wall_s"],
                          "zavg_s": run["zavg_s"], "rss_mb": run["rss_mb"]})
            print(f"  scale {sc} ({1920 // sc}x{1440 // sc}) frames {nf!s:>4}: "
                  f"{run['wall_s']:7.2f} s ({run['zavg_s']:.2f}), RSS {run['rss_mb']:.0f} MB")
    return table


def main(argv=None) -> int:
    """``hndr bench classic``: run, evaluate and tabulate every bundle x variant.

    Parameters
    ----------
    argv : list of str, optional
        Command line without the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0; bad options exit through SystemExit.
    """
    if argv and argv[0] == "--_child":
        return _child(*argv[1:6])
    args = _parse_args(argv)
    gt_range = _checked_gt_range(args.gt_range)
    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    overrides = json.loads(Path(args.config).read_text()) if args.config else {}
    setup = _Setup(work=work, overrides=overrides, threads=args.threads, gt_range=gt_range)
    # before any bundle is synthesised: a typo must not cost a render
    variants = _parse_variants(args.variants)
    bundles = _prepare_bundles(args, work)
    pairs = [(bp, variant) for bp in bundles for variant in variants]
    rows = [_run_variant(bp, variant, setup) for bp, variant in pairs]
    for r, (bp, _) in zip(rows, pairs):
        _add_setting(r, bp)
    for r in rows:
        r["label"] = f"{r['bundle']}:{r['variant']}"
        _judge_targets(r)
    _print_summary(rows)
    _print_verdicts(rows)
    _print_bias_level_poses(rows)
    _print_markdown(rows)
    table = _scaling_table(args, setup, pairs[0][0]) if args.table else []
    if args.json:
        with atomic_open(args.json) as f:
            f.write(json.dumps({"rows": rows, "table": table}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
