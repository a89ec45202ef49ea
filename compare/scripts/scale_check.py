"""Scale check of the explicit solver: the same bundle with the scene scaled by k.

Multiplying every depth (phone depth and ground truth) and every translation
(stored and true poses) by ``k`` leaves every image unchanged, so a method whose
decisions depend only on what the images and the relative geometry say returns
``k`` times the depth. What is metric in the explicit solver by design (the LiDAR
weight ``alpha``, the sweep margin ``search_margin_m``, the pose prior's
``pose_sigma_abs_mm``) still moves the result a little; a metric *decision* (the
sweep's former 2 cm edge test) moves it a lot. This is how that was measured
(``docs/explicit-solver.md``, "Scale").

Usage::

    python compare/scripts/scale_check.py B.npz [B2.npz ...] [--scales 1,3]
        [--config '{"uncertainty": false}'] [--json FILE]

Prints, per bundle and scale, GT MAE / k and mean error / k (mm, over every pixel
with a finite positive ``gt_depth``) and the sweep's accepted fraction. Nothing is
written except ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from hndr_classic.atomic import write_json
from hndr_classic.bundle import Bundle, load_bundle
from hndr_classic.explicit.api import refine_classic
from hndr_classic.result import RefineRequest


def scale_bundle(bundle: Bundle, k: float) -> None:
    """Scale the scene of ``bundle`` by ``k`` in place (images unchanged)."""
    for name in ("T_cam_from_world", "gt_T_cam_from_world"):
        T = getattr(bundle, name)
        if T is not None:
            T = T.copy()
            T[:, :3, 3] *= k
            setattr(bundle, name, T)
    if bundle.depths is not None:
        bundle.depths = (bundle.depths * k).astype(np.float32)
    if bundle.gt_depth is not None:
        bundle.gt_depth = (bundle.gt_depth * k).astype(np.float32)


def check_bundle(path: str, scales: list[float], config: dict) -> list[dict]:
    rows = []
    for k in scales:
        b = load_bundle(path)
        if b.gt_depth is None:
            raise SystemExit(f"scale_check: {path} has no gt_depth")
        scale_bundle(b, k)
        t0 = time.perf_counter()
        res = refine_classic(b, RefineRequest(progress=False, overrides=config))
        ok = np.isfinite(b.gt_depth) & (b.gt_depth > 0) & np.isfinite(res.depth)
        e = (res.depth - b.gt_depth)[ok].astype(np.float64)
        rows.append({"bundle": path, "scale": k, "mae_over_k_mm": 1e3 * np.abs(e).mean() / k,
                     "bias_over_k_mm": 1e3 * e.mean() / k,
                     "search_accepted_fraction": res.extras.get("search_accepted_fraction"),
                     "seconds": time.perf_counter() - t0})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bundles", nargs="+")
    ap.add_argument("--scales", default="1,3")
    ap.add_argument("--config", default='{"uncertainty": false}',
                    help="JSON of ClassicConfig overrides")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        scales = [float(x) for x in args.scales.split(",") if x]
    except ValueError:
        raise SystemExit(f"scale_check: --scales: expected numbers, got {args.scales!r}") from None
    if not scales or any(not (np.isfinite(k) and k > 0) for k in scales):
        raise SystemExit(f"scale_check: --scales: expected positive numbers, got {args.scales!r}")
    rows = []
    for path in args.bundles:
        for r in check_bundle(path, scales, json.loads(args.config)):
            rows.append(r)
            print(f"{path} k={r['scale']:g}: GT MAE / k {r['mae_over_k_mm']:.3f} mm, "
                  f"mean error / k {r['bias_over_k_mm']:+.2f} mm, sweep accepted "
                  f"{r['search_accepted_fraction']:.3f}, {r['seconds']:.0f} s", flush=True)
    if args.json:
        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
