"""Robustness of the explicit solver to synthetic-generator parameters it was not tuned on.

The solver's defaults are meant to come from the data or from physics, not from our
generator's settings (LiDAR blur, noise levels, baselines). This script renders
480x360 bundles with each generator parameter moved away from its default, one at a
time, and prints the classic solver's ground-truth error against ``Z_avg``'s on each,
so that a default which secretly depends on a generator setting shows up as a row
where the ratio jumps.

Usage::

    python compare/scripts/generator_stress.py --out /tmp/stress [--scenes relief,tabletop]
        [--seed 57] [--frames 30] [--variants default,lidar_blur_px=5,...] [--json FILE]
        [--config overrides.json]

Every bundle carries the default realistic tracking error unless a variant changes it.
Outputs (bundles, depth files, the JSON table) go under ``--out`` only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from hndr_classic.atomic import write_json
from hndr_classic.bundle import load_bundle
from hndr_classic.lidar import z_avg
from hndr_classic.metrics import depth_metrics
from hndr_classic.result import RefineRequest
from hndr_classic.synth import SynthConfig, render_bundle

#: One generator parameter moved at a time, in both directions where it matters.
DEFAULT_VARIANTS = (
    "default",
    "lidar_blur_px=1.5", "lidar_blur_px=6",
    "lidar_noise_mm=3",
    "lidar_bias_mm=8",
    "image_noise_dn=5",
    "exposure_jitter_pct=2",
    "shake_baseline_mm=3", "shake_baseline_mm=12",
)


def parse_variant(text: str) -> dict:
    """``"name=value"`` -> ``{name: float(value)}``; ``"default"`` -> ``{}``."""
    if text == "default":
        return {}
    name, sep, value = text.partition("=")
    fields = {f.name for f in dataclasses.fields(SynthConfig)}
    if not sep or name not in fields:
        raise SystemExit(f"variant {text!r}: expected NAME=VALUE with NAME a SynthConfig field")
    return {name: float(value)}


def run_one(scene: str, variant: str, args, out: Path) -> dict:
    """Render one bundle, solve it, and score Z_avg and classic against the truth."""
    from hndr_classic.explicit.api import refine_classic

    cfg = SynthConfig(scene=scene, num_frames=args.frames, seed=args.seed, scale=4,
                      **parse_variant(variant))
    tag = f"{scene}_{variant.replace('=', '-')}"
    path = render_bundle(cfg, out / f"{tag}.npz")
    bundle = load_bundle(path)
    gt = bundle.gt_depth
    if gt is None:
        raise SystemExit(f"{path}: the synthetic bundle has no gt_depth")
    t0 = time.perf_counter()
    res = refine_classic(bundle, RefineRequest(progress=False, overrides=args.overrides))
    seconds = time.perf_counter() - t0
    m_z = depth_metrics(z_avg(bundle), gt)
    m_c = depth_metrics(res.depth, gt)
    return {"scene": scene, "variant": variant, "zavg_mae_mm": m_z["gt_mae_mm"],
            "classic_mae_mm": m_c["gt_mae_mm"], "ratio": m_c["gt_mae_mm"] / m_z["gt_mae_mm"],
            "classic_bias_mm": m_c["gt_bias_mm"], "zavg_bias_mm": m_z["gt_bias_mm"],
            "seconds": seconds, "finite": bool(np.isfinite(res.depth).all())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="folder for bundles and the table")
    p.add_argument("--scenes", default="relief,tabletop,motorcycle")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS))
    p.add_argument("--seed", type=int, default=57, help="a seed no default was chosen on")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--json", default=None, help="table as JSON (default OUT/stress.json)")
    p.add_argument("--config", default=None,
                   help="JSON object of classic config fields (e.g. an ablation's overrides)")
    args = p.parse_args(argv)
    args.overrides = {}
    if args.config:
        from hndr_classic.explicit.config import load_config

        args.overrides = json.loads(Path(args.config).read_text())
        load_config(overrides=args.overrides)  # fail before rendering anything
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        parse_variant(v)  # fail before rendering anything
    rows = []
    print("| scene | generator variant | Z_avg mm | classic mm | ratio | bias mm (Z_avg) | s |")
    print("|---|---|---|---|---|---|---|")
    for scene in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        for v in variants:
            r = run_one(scene, v, args, out)
            rows.append(r)
            print(f"| {scene} | {v} | {r['zavg_mae_mm']:.3f} | {r['classic_mae_mm']:.3f} | "
                  f"{r['ratio']:.2f} | {r['classic_bias_mm']:+.2f} ({r['zavg_bias_mm']:+.2f}) | "
                  f"{r['seconds']:.1f} |", flush=True)
    write_json(args.json or out / "stress.json", {"seed": args.seed, "frames": args.frames, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
