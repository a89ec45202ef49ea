"""The MLP's patch cost across depth edges, from the true depth to the phone depth's.

Where an estimate stays at the blurred phone depth beside a depth edge, the question
is whether the loss prefers the truth there at all, and how strongly. For pixels in
bands by distance from the true edges (background and foreground side apart, as in
:func:`hndr_classic.metrics.edge_side_profile`), this evaluates the neural solver's
patch cost (``quick``'s adaptive support; centred and shiftable windows) summed over
every query frame at depths ``z_gt + s (Z_avg - z_gt)`` for ``s`` in
{-0.25, 0, 0.25, ..., 1.25}, under the poses of a result file (the refined ones of a
``hndr refine`` output, or the bundle's stored poses). Printed per band: the median
over pixels of the cost relative to its value at the truth (``s = 0``). A flat row
(1.0 ... 1.1) is a loss that barely separates the truth from the phone depth there.

Usage::

    python compare/scripts/edge_cost_landscape.py B.npz [RESULT.npz] [--samples 600]
        [--seed 0] [--patch 11]

Needs ``gt_depth`` in the bundle. Nothing is written.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

STEPS = np.linspace(-0.25, 1.25, 7)
BANDS_PX = ((0.0, 0.5), (0.5, 1.5), (1.5, 2.5), (2.5, 4.5), (4.5, 7.0))
MIN_ERROR_M = 0.02   # pixels whose phone depth is this close to the truth say nothing


def band_pixels(gt: np.ndarray, zavg: np.ndarray, border: int = 8) -> dict:
    """``{(side, lo, hi): (v, u)}``: pixels per side and distance band whose phone
    depth is more than :data:`MIN_ERROR_M` off, away from the image border."""
    from hndr_classic.metrics import edge_sides

    sides = edge_sides(gt, BANDS_PX[-1][1] + 5.0)
    if sides is None:
        raise SystemExit("edge_cost_landscape: the true depth has no depth edge")
    dist, background = sides
    inner = np.zeros(gt.shape, bool)
    inner[border:-border, border:-border] = True
    with np.errstate(invalid="ignore"):
        off = np.abs(zavg - gt) > MIN_ERROR_M
    out = {}
    for side, sel in (("background", background), ("foreground", ~background)):
        for lo, hi in BANDS_PX:
            m = sel & inner & off & (dist >= lo) & (dist < hi)
            out[(side, lo, hi)] = np.nonzero(m)
    return out


def band_costs(data, T_qry_from_ref: np.ndarray, u, v, z_gt, z_avg, patch: int) -> dict:
    """Median relative cost per step for centred and shiftable windows."""
    import torch

    from hndr_neural.geometry import (patch_weight_tensor, project, sample_patches_window,
                                      transform_points, unproject, window_offsets)
    from hndr_neural.train import (adaptive_support_weights, shiftable_window_masks,
                                   shiftable_window_weights, weighted_patch_ssd)

    offsets = window_offsets(patch, data.shape[1])
    patch_r, _ = sample_patches_window(data.images[0], data.shape, u, v, patch, offsets)
    support = adaptive_support_weights(patch_r, patch_weight_tensor(patch, dtype=u.dtype))
    masks = shiftable_window_masks(patch)
    costs = {"centred": np.zeros((len(STEPS), len(u))), "shiftable": np.zeros((len(STEPS), len(u)))}
    for j, s in enumerate(STEPS):
        z = z_gt + s * (z_avg - z_gt)
        points_r = unproject(u, v, z, data.K[0])
        sums = {k: torch.zeros(len(u), dtype=u.dtype) for k in costs}
        for row, q in enumerate(data.frame_ids[1:], start=1):
            T = torch.as_tensor(T_qry_from_ref[q], dtype=u.dtype)
            uq, vq = project(transform_points(T, points_r), data.K[row])
            patch_q, ok = sample_patches_window(data.images[row], data.shape, uq, vq, patch, offsets)
            with torch.no_grad():
                c = weighted_patch_ssd(patch_q, patch_r, support)
                sh = weighted_patch_ssd(patch_q, patch_r,
                                        shiftable_window_weights(patch_q, patch_r, support, masks))
            sums["centred"] += torch.where(ok, c, 0.0)
            sums["shiftable"] += torch.where(ok, sh, 0.0)
        for k in costs:
            costs[k][j] = sums[k].numpy()
    at_truth = int(np.argmin(np.abs(STEPS)))
    return {k: np.median(c / np.maximum(c[at_truth], 1e-30), axis=1) for k, c in costs.items()}


def main(argv=None) -> int:
    import torch

    from hndr_classic.bundle import load_bundle
    from hndr_classic.errors import HndrError
    from hndr_classic.lidar import z_avg
    from hndr_neural.data import build_frame_data

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle")
    ap.add_argument("result", nargs="?", default=None,
                    help="hndr refine output whose T_qry_from_ref to use (default: stored poses)")
    ap.add_argument("--samples", type=int, default=600, help="pixels per band (600)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--patch", type=int, default=11, help="patch size K (11)")
    args = ap.parse_args(argv)
    try:
        bundle = load_bundle(args.bundle, warn=False)
        if bundle.gt_depth is None:
            raise SystemExit("edge_cost_landscape: the bundle has no gt_depth")
        frames = list(range(bundle.num_frames))
        if args.result is None:
            T = np.stack([bundle.T_qry_from_ref(i) for i in frames])
        else:
            with np.load(args.result, allow_pickle=False) as f:
                if "T_qry_from_ref" not in f:
                    raise SystemExit(f"{args.result}: no T_qry_from_ref")
                T = np.asarray(f["T_qry_from_ref"], np.float64)
            if T.shape != (bundle.num_frames, 4, 4):
                raise SystemExit(f"{args.result}: T_qry_from_ref shape {T.shape}, "
                                 f"bundle has {bundle.num_frames} frames")
        gt = np.asarray(bundle.gt_depth, np.float64)
        zavg = np.asarray(z_avg(bundle), np.float64)
        data = build_frame_data(bundle, frames[1:], dtype=torch.float64)
    except (HndrError, OSError, ValueError) as e:
        raise SystemExit(f"edge_cost_landscape: {e}") from None
    rng = np.random.default_rng(args.seed)
    print("s (0 = truth, 1 = Z_avg):", " ".join(f"{s:+.2f}" for s in STEPS))
    for (side, lo, hi), (vv, uu) in band_pixels(gt, zavg).items():
        if len(uu) == 0:
            continue
        pick = rng.choice(len(uu), min(args.samples, len(uu)), replace=False)
        u = torch.as_tensor(uu[pick], dtype=torch.float64)
        v = torch.as_tensor(vv[pick], dtype=torch.float64)
        rel = band_costs(data, T, u, v, torch.as_tensor(gt[vv[pick], uu[pick]]),
                         torch.as_tensor(zavg[vv[pick], uu[pick]]), args.patch)
        for k, r in rel.items():
            print(f"{side:10s} {f'{lo:.1f}-{hi:.1f}px':>9s} {f'n={len(u)}':>6s} {k:9s} "
                  + " ".join(f"{x:5.2f}" for x in r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
