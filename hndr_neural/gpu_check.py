"""GPU check of the neural solver: ``python -m hndr_neural.gpu_check``.

Prints ONE JSON line with seconds per epoch at full resolution (1920x1440) on CUDA.
The cost of a training step does not depend on how many frames a bundle has, so a
3-frame full-size bundle is rendered and one epoch's worth of steps (119, the paper's
120-frame bundle) is timed for real, cycling over its query frames, plus the
per-epoch median filter of ``C``. Also: 480x360 steps, full-size reconstruction,
peak GPU memory, and whether a CPU and a CUDA step give the same loss from the same
weights and samples. Designed to finish in well under 3 minutes on one H100.

Options: ``--steps N`` (default 119), ``--no-lowres``, ``--no-recon``, ``--no-compare``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    import torch

    p = argparse.ArgumentParser(prog="python -m hndr_neural.gpu_check")
    p.add_argument("--steps", type=int, default=119)
    p.add_argument("--no-lowres", action="store_true")
    p.add_argument("--no-recon", action="store_true")
    p.add_argument("--no-compare", action="store_true")
    p.add_argument("--device", default="cuda", help="cuda (default); cpu = smoke test")
    args = p.parse_args(argv)
    dev = args.device
    out: dict = {"ok": False, "torch": torch.__version__,
                 "cuda_available": torch.cuda.is_available()}
    if dev == "cuda" and not torch.cuda.is_available():
        out["error"] = "no CUDA device visible to torch"
        print(json.dumps(out))
        return 1
    out["gpu"] = torch.cuda.get_device_name(0) if dev == "cuda" else None
    from hndr_neural.bench import (
        make_trainer,
        time_epoch_overhead,
        time_reconstruction,
        time_steps,
    )
    from hndr_neural.synthetic import make_planes_bundle
    from hndr_neural.train import epoch_generator, training_step

    t_start = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory(prefix="hndr_gpu_check_") as tmp:
            t0 = time.perf_counter()
            full = Path(tmp) / "full.npz"
            make_planes_bundle(full, num_frames=3, image_shape=(1920, 1440),
                               depth_shape=(256, 192), seed=0)
            out["render_s"] = time.perf_counter() - t0
            b, tr = make_trainer(full, 3, {}, dev, 0)
            if dev == "cuda":
                torch.cuda.reset_peak_memory_stats()
            ts = time_steps(tr, args.steps, warmup=3)
            over = time_epoch_overhead(tr)
            out["full_shape"] = list(tr.data.shape)
            out["full_steps_timed"] = len(ts)
            out["full_step_median_s"] = float(np.median(ts))
            out["full_epoch_s"] = float(np.sum(ts)) * 119 / len(ts) + over
            out["full_epoch_overhead_s"] = over
            out["paper_200_epochs_min"] = out["full_epoch_s"] * 200 / 60
            if not args.no_recon:
                out["full_reconstruct_s"] = time_reconstruction(tr, b)
            if dev == "cuda":
                out["cuda_peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
            if not args.no_compare:
                # Same weights, same CPU-drawn samples: CPU and CUDA losses agree.
                _, tc = make_trainer(full, 3, {}, "cpu", 0)
                tc.model.load_state_dict({k: v.cpu() for k, v in tr.model.state_dict().items()})
                lc = training_step(tc.model, tc.data, 1, tc.cfg, epoch_generator(0, 5),
                                   tc.weights, tc.win_offsets)
                lg = training_step(tr.model, tr.data, 1, tr.cfg, epoch_generator(0, 5),
                                   tr.weights, tr.win_offsets)
                assert lc is not None and lg is not None  # the synthetic bundle has valid pixels
                out["cpu_loss"] = float(lc.loss.detach())
                out["cuda_loss"] = float(lg.loss.detach())
                out["cpu_cuda_rel_diff"] = abs(out["cpu_loss"] - out["cuda_loss"]) / max(
                    abs(out["cpu_loss"]), 1e-30)
                del tc
            del tr, b
            if not args.no_lowres:
                low = Path(tmp) / "low.npz"
                make_planes_bundle(low, num_frames=3, image_shape=(480, 360),
                                   depth_shape=(256, 192), seed=0)
                _, tl = make_trainer(low, 3, {}, dev, 0)
                ts = time_steps(tl, args.steps, warmup=3)
                out["lowres_epoch_s"] = float(np.sum(ts)) * 119 / len(ts) + time_epoch_overhead(tl)
        out["ok"] = True
    except Exception as exc:  # report, don't hide: one line of JSON either way
        out["error"] = f"{exc.__class__.__name__}: {exc}"
    out["total_s"] = time.perf_counter() - t_start
    print(json.dumps(out))
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
