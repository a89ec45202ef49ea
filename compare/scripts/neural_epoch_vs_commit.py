"""Per-epoch time of the neural solver's presets against an earlier commit's, in one
process (issue 11: "``official`` and ``paper`` presets at no more than today's
per-epoch time", where *today* is the commit the issue was filed against).

The earlier commit's ``hndr_neural`` is exported with ``git archive`` into a temporary
folder and imported under the name ``hndr_neural_base`` (its own imports renamed), so
both versions train on the same bundle, interleaved round by round, in CPU seconds of
this process (``time.process_time``: other jobs on a busy machine count less than in
wall time). The base commit's ``hndr_neural`` must still run on today's
``hndr_classic`` (true for 3459793, the default).

Each round times ``--steps`` optimisation steps and one per-epoch pass (the median
filter of ``C``) of every trainer in turn, the order reversed every other round. The
epoch is ``(frames - 1) * step + pass``, for 30 and 120 frames. Printed per preset:
the ratio of the medians and the median of the per-round ratios (the load changes
between rounds, not within one) with its interquartile range, against the base
commit's ``paper`` preset.

Usage::

    python compare/scripts/neural_epoch_vs_commit.py [--base 3459793] [--rounds 20]
        [--steps 5] [--presets paper,official] [--bundle B.npz] [--json FILE]
"""

from __future__ import annotations

import argparse
import importlib
import io
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

from hndr_classic.atomic import write_json

ROOT = Path(__file__).resolve().parents[2]
BASE_NAME = "hndr_neural_base"


def export_base_package(commit: str, dest: Path) -> Path:
    """``hndr_neural`` of ``commit`` under ``dest / hndr_neural_base``, its imports
    of itself renamed.

    Returns
    -------
    Path
        The folder to put on ``sys.path``.
    """
    try:
        tar = subprocess.run(["git", "archive", commit, "hndr_neural"], cwd=ROOT,
                             check=True, capture_output=True).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"base: git archive {commit} failed: "
                         f"{e.stderr.decode(errors='replace').strip()}") from e
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(dest, filter="data")
    pkg = dest / BASE_NAME
    (dest / "hndr_neural").rename(pkg)
    for f in pkg.rglob("*.py"):
        f.write_text(re.sub(r"\bhndr_neural\b", BASE_NAME, f.read_text()))
    return dest


def base_trainer(bundle: Path, frames: int, preset: str):
    """A trainer of the base commit's code (its ``make_trainer`` may predate presets)."""
    import torch

    from hndr_classic.bundle import load_bundle

    config = importlib.import_module(f"{BASE_NAME}.config")
    data_mod = importlib.import_module(f"{BASE_NAME}.data")
    train = importlib.import_module(f"{BASE_NAME}.train")
    b = load_bundle(bundle)
    cfg = config.load_config(preset, overrides={"num_threads": 1})
    q = list(range(1, min(b.num_frames, frames)))
    data = data_mod.build_frame_data(b, q, cfg.train.downscale, torch.device("cpu"))
    return train.Trainer(data, cfg, progress=False)


def measure(trainers: dict, rounds: int, steps: int) -> tuple[dict, dict]:
    """Per-round step and per-epoch-pass CPU seconds of every ``(bench module,
    trainer)``."""
    step_s: dict[str, list[float]] = {n: [] for n in trainers}
    pass_s: dict[str, list[float]] = {n: [] for n in trainers}
    for bench, tr in trainers.values():
        bench.time_steps(tr, 0, warmup=2)
    for k in range(rounds):
        order = list(trainers.items())
        for n, (bench, tr) in (order if k % 2 == 0 else order[::-1]):
            t0 = time.process_time()
            bench.time_steps(tr, steps, warmup=0)
            step_s[n].append((time.process_time() - t0) / steps)
            t0 = time.process_time()
            bench.time_epoch_overhead(tr)
            pass_s[n].append(time.process_time() - t0)
    return step_s, pass_s


def summarise(step_s: dict, pass_s: dict, reference: str, frames: int) -> dict:
    """Epoch estimates and their ratios to ``reference`` for ``frames`` frames."""
    epochs = {n: (frames - 1) * np.asarray(step_s[n]) + np.asarray(pass_s[n]) for n in step_s}
    med = {n: (frames - 1) * float(np.median(step_s[n])) + float(np.median(pass_s[n]))
           for n in step_s}
    out = {}
    for n in step_s:
        paired = epochs[n] / epochs[reference]
        out[n] = {"step_s": float(np.median(step_s[n])), "pass_s": float(np.median(pass_s[n])),
                  "epoch_s": med[n], "ratio": med[n] / med[reference],
                  "paired_ratio": float(np.median(paired)),
                  "paired_iqr": [float(q) for q in np.percentile(paired, [25, 75])]}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", default="3459793",
                   help="commit to compare against (default 3459793, issue 11's filing)")
    p.add_argument("--presets", default="paper,official", help="today's presets to time")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--bundle", default=None, help="a 480x360 bundle (default: synthetic)")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)

    import torch

    import hndr_neural.bench as bench_now
    from hndr_neural.synthetic import make_planes_bundle

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="hndr_epoch_vs_commit_") as tmp:
        base_path = str(export_base_package(args.base, Path(tmp)))
        sys.path.insert(0, base_path)
        try:
            bench_base = importlib.import_module(f"{BASE_NAME}.bench")
            bundle = Path(args.bundle) if args.bundle else Path(tmp) / "b480.npz"
            if args.bundle is None:
                make_planes_bundle(bundle, num_frames=30, image_shape=(480, 360),
                                   depth_shape=(256, 192), seed=0)
            reference = f"{args.base}:paper"
            trainers = {reference: (bench_base, base_trainer(bundle, 30, "paper"))}
            for name in [n.strip() for n in args.presets.split(",") if n.strip()]:
                trainers[name] = (bench_now, bench_now.make_trainer(
                    bundle, 30, {"num_threads": 1}, "cpu", 1, name)[1])
            step_s, pass_s = measure(trainers, args.rounds, args.steps)
        finally:
            sys.path.remove(base_path)
    results = {"base": args.base, "rounds": args.rounds, "steps": args.steps,
               "clock": "process_time", "threads": 1,
               "frames": {str(f): summarise(step_s, pass_s, reference, f) for f in (30, 120)}}
    for f, rows in results["frames"].items():
        print(f"{f} frames (epoch = {int(f) - 1} steps + one pass), against {reference}:")
        for n, r in rows.items():
            print(f"  {n:>16}: step {r['step_s']:.4f} s, pass {r['pass_s']:.4f} s, epoch "
                  f"{r['epoch_s']:.2f} s, ratio {r['ratio']:.3f}, paired {r['paired_ratio']:.3f} "
                  f"(IQR {r['paired_iqr'][0]:.3f}-{r['paired_iqr'][1]:.3f})")
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
