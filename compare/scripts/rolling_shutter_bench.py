"""Rolling-shutter benchmark (issue 14): the explicit solver with and without the
rolling-shutter model on rolling-shutter and global-shutter renders of the same
scenes, side by side.

Bundles (rendered once into ``--work-dir`` unless given): per scene, smooth hand
motion, realistic tracking error, ``--readout-ms`` (15) and 0 (global shutter)::

    hndr synth --scene S --frames 30 --seed 11 --scale 4 --motion smooth --readout-ms 15
    hndr synth --scene S --frames 30 --seed 11 --scale 4 --motion smooth --readout-ms 0

Rows: ``<scene> rs<ms> <variant>`` with variants ``global`` (``rolling_shutter``
false: the solver as it was) and ``rolling`` (the model on, readout estimated with
its prior). Columns: Z_avg and classic GT MAE (mm), their ratio, the classic bias,
the estimated readout time against the true one, wall time and peak RSS of the run
(its own child process).

Usage::

    PYTHONPATH=. python compare/scripts/rolling_shutter_bench.py --work-dir /tmp/h14/b \\
        [--scenes relief,tabletop,motorcycle] [--frames 30] [--scale 4] [--seed 11] \\
        [--readout-ms 15] [--variants global,rolling] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

SCENES = ("relief", "tabletop", "motorcycle")
VARIANTS = {"global": {"rolling_shutter": False}, "rolling": {"rolling_shutter": True}}


def ensure_bundle(work: Path, scene: str, frames: int, scale: int, seed: int,
                  readout_ms: float) -> Path:
    """Render (once) the bundle of one scene and readout time."""
    name = f"{scene}_rs{readout_ms:g}.npz" if (frames, scale, seed) == (30, 4, 11) else \
        f"{scene}_n{frames}_k{scale}_s{seed}_rs{readout_ms:g}.npz"
    path = work / name
    if not path.exists():
        cmd = [sys.executable, "-m", "compare.cli", "synth", "--scene", scene, "--frames",
               str(frames), "--seed", str(seed), "--scale", str(scale), "--motion", "smooth",
               "--readout-ms", str(readout_ms), "--no-progress", "--out", str(path)]
        subprocess.run(cmd, check=True)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work-dir", default="/tmp/h14/b")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--scale", type=int, default=4)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--readout-ms", type=float, default=15.0)
    ap.add_argument("--variants", default="global,rolling")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", default=None, help="JSON of ClassicConfig fields for all rows")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    from hndr_classic.bundle import load_bundle
    from hndr_classic.explicit.bench import _run_child, evaluate

    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    base = json.loads(Path(args.config).read_text()) if args.config else {}
    variants = [v for v in args.variants.split(",") if v]
    rows = []
    for scene in args.scenes.split(","):
        for ro in (args.readout_ms, 0.0):
            bp = ensure_bundle(work, scene, args.frames, args.scale, args.seed, ro)
            with load_bundle(bp, warn=False) as b:
                true_ro = b.gt_readout_s
            for var in variants:
                out = work / f"{bp.stem}.{var}.npz"
                run = _run_child(bp, out, {**base, **VARIANTS[var]}, "all", args.threads)
                ev = evaluate(bp, out)
                est = run["extras"].get("readout_ms")
                row = {"scene": scene, "readout_true_ms": None if true_ro is None else true_ro * 1e3,
                       "variant": var, "readout_est_ms": est, "wall_s": run["wall_s"],
                       "rss_mb": run["rss_mb"], **ev}
                row["ratio"] = row["classic_gt_mae_mm"] / row["zavg_gt_mae_mm"]
                rows.append(row)
                print(f"{scene:10s} rs{ro:<4g} {var:8s} zavg {row['zavg_gt_mae_mm']:.3f} "
                      f"classic {row['classic_gt_mae_mm']:.3f} ratio {row['ratio']:.2f} "
                      f"bias {row['classic_gt_bias_mm']:+.2f} readout "
                      f"{'-' if est is None else f'{est:.1f}'} ms "
                      f"t {row['wall_s']:.0f} s", flush=True)
    print("\n| scene | true readout ms | variant | Z_avg GT MAE mm | classic | ratio | bias mm "
          "| est. readout ms | time s | RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        est = r["readout_est_ms"]
        print(f"| {r['scene']} | {r['readout_true_ms']:g} | {r['variant']} | "
              f"{r['zavg_gt_mae_mm']:.3f} | {r['classic_gt_mae_mm']:.3f} | {r['ratio']:.2f} | "
              f"{r['classic_gt_bias_mm']:+.2f} | {'-' if est is None else f'{est:.1f}'} | "
              f"{r['wall_s']:.0f} | {r['rss_mb']:.0f} |")
    # the comparisons: rolling model on the RS render vs the global-shutter
    # render, and the model on GS renders vs without it
    print("\nchecks (rolling = model on):")
    by = {(r["scene"], r["readout_true_ms"], r["variant"]): r for r in rows}
    for scene in args.scenes.split(","):
        rs = by.get((scene, args.readout_ms, "rolling"))
        gs = by.get((scene, 0.0, "global"))
        gs_on = by.get((scene, 0.0, "rolling"))
        if rs and gs:
            print(f"  {scene}: RS with model / GS render without: "
                  f"{rs['classic_gt_mae_mm'] / gs['classic_gt_mae_mm']:.2f} (target <= 1.2); "
                  f"ratio to Z_avg {rs['ratio']:.2f} (target <= 0.8 with depth edges, <= 1)")
            if rs["readout_est_ms"] is not None:
                err = rs["readout_est_ms"] / args.readout_ms - 1
                print(f"    readout {rs['readout_est_ms']:.1f} ms vs {args.readout_ms:g} "
                      f"({err:+.0%}, target within 20 %)")
        if gs and gs_on:
            print(f"  {scene}: GS render with model / without: "
                  f"{gs_on['classic_gt_mae_mm'] / gs['classic_gt_mae_mm']:.3f} (target <= 1.05)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
