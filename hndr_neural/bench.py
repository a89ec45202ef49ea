"""``hndr bench neural``: seconds per training epoch of the neural solver.

* 480x360 with 120 frames (119 query steps): one whole epoch is measured.
* Full resolution 1920x1440: a few steps are timed on a bundle of a few frames (the
  cost of a step does not depend on the number of frames) and the epoch is
  estimated as ``119 * median step + per-epoch work`` (median filter of ``C``, lr
  decay), also measured. Reconstruction time at full size is measured too unless
  ``--no-recon``.

Bundles are rendered by :mod:`hndr_neural.synthetic` into a temporary folder unless
``--bundle`` names one.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()


def time_steps(trainer, steps: int, warmup: int = 2) -> list[float]:
    """Wall time of ``steps`` optimisation steps (after ``warmup`` untimed ones).

    Returns
    -------
    seconds : list of float
    """
    from hndr_neural.train import epoch_generator, training_step

    gen = epoch_generator(trainer.seed, 0)
    nq = trainer.data.num_query
    out = []
    for k in range(warmup + steps):
        _sync(trainer.device)
        t0 = time.perf_counter()
        res = training_step(trainer.model, trainer.data, 1 + k % nq, trainer.cfg, gen,
                            trainer.weights, trainer.win_offsets)
        assert res is not None  # the synthetic benchmark bundles always have valid pixels
        trainer.optimizer.zero_grad(set_to_none=True)
        res.loss.backward()
        trainer.optimizer.step()
        _sync(trainer.device)
        if k >= warmup:
            out.append(time.perf_counter() - t0)
    return out


def time_epoch_overhead(trainer) -> float:
    """Per-epoch work besides the steps: median filter of ``C`` and the lr step."""
    import torch

    from hndr_neural.model import median_filter

    _sync(trainer.device)
    t0 = time.perf_counter()
    size = trainer.cfg.confidence.median_size
    with torch.no_grad():
        if size > 1:
            trainer.model.confidence.copy_(median_filter(
                trainer.model.confidence, size, padding=trainer.cfg.confidence.median_padding))
    _sync(trainer.device)
    return time.perf_counter() - t0


def time_reconstruction(trainer, bundle) -> float:
    """Seconds of one full-grid reconstruction from ``Z_avg`` (device-synchronised)."""
    from hndr_classic.lidar import z_avg

    z0 = z_avg(bundle)
    _sync(trainer.device)
    t0 = time.perf_counter()
    trainer.reconstruct(z0)
    _sync(trainer.device)
    return time.perf_counter() - t0


def make_trainer(bundle_path, frames, overrides, device, threads, preset: str = "paper"):
    import torch

    from hndr_classic.bundle import load_bundle
    from hndr_neural.config import load_config
    from hndr_neural.data import build_frame_data
    from hndr_neural.train import Trainer, cpu_threads, resolve_device

    b = load_bundle(bundle_path)
    cfg = load_config(preset, overrides=overrides)
    dev = resolve_device(device)
    if dev.type == "cpu":
        torch.set_num_threads(cpu_threads(threads))
    q = list(range(1, min(b.num_frames, frames)))
    data = build_frame_data(b, q, cfg.train.downscale, dev)
    return b, Trainer(data, cfg, progress=False)


def bench(frames: int = 120, steps: int = 5, device: str = "auto", threads: int = 0,
          bundle: str | None = None, full: bool = True, recon: bool = True,
          lowres_epoch: bool = True, median_size: int | None = None,
          preset: str = "paper", overrides: dict | None = None) -> dict:
    """Run the benchmark and return its numbers (see the module docstring)."""
    import torch

    from hndr_neural.synthetic import make_planes_bundle

    overrides = {**(overrides or {}), "num_threads": threads}
    if median_size is not None:
        overrides["median_size"] = median_size
    out: dict = {"preset": preset, "frames": frames, "query_steps_per_epoch": frames - 1}
    with tempfile.TemporaryDirectory(prefix="hndr_bench_neural_") as tmp:
        if lowres_epoch:
            path: str | Path | None = bundle
            if path is None:
                path = Path(tmp) / "b480.npz"
                make_planes_bundle(path, num_frames=frames, image_shape=(480, 360),
                                   depth_shape=(256, 192), seed=0)
            b, tr = make_trainer(path, frames, overrides, device, threads, preset)
            out["device"] = str(tr.device)
            out["torch_threads"] = torch.get_num_threads()
            out["lowres_shape"] = list(tr.data.shape)
            time_steps(tr, 1, warmup=1)
            _sync(tr.device)
            t0 = time.perf_counter()
            tr.train_epoch()
            _sync(tr.device)
            out["lowres_epoch_s"] = time.perf_counter() - t0
            out["lowres_steps"] = tr.data.num_query
            out["lowres_step_s"] = out["lowres_epoch_s"] / max(tr.data.num_query, 1)
            del tr, b
        if full:
            path = Path(tmp) / "bfull.npz"
            make_planes_bundle(path, num_frames=3, image_shape=(1920, 1440),
                               depth_shape=(256, 192), seed=0)
            b, tr = make_trainer(path, 3, overrides, device, threads, preset)
            out["device"] = str(tr.device)
            ts = time_steps(tr, steps, warmup=2)
            step = float(np.median(ts))
            over = time_epoch_overhead(tr)
            out["full_shape"] = list(tr.data.shape)
            out["full_step_s"] = step
            out["full_epoch_overhead_s"] = over
            out["full_epoch_s_estimated"] = step * (frames - 1) + over
            out["full_images_uint8_mb_estimated"] = frames * 1920 * 1440 * 3 / 2**20
            if recon:
                out["full_reconstruct_s"] = time_reconstruction(tr, b)
            if tr.device.type == "cuda":
                out["cuda_peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
            del tr, b
    return out


def compare_presets(presets: list[str], bundle: str | None = None, frames: int = 30,
                    rounds: int = 5, steps: int = 4, threads: int = 1, device: str = "cpu",
                    overrides: dict | None = None) -> dict:
    """Per-epoch cost of several presets, interleaved in one process.

    Each round times ``steps`` optimisation steps and one per-epoch pass (median
    filter of ``C``, the scale gauge with pose refinement) of every preset in turn,
    in CPU seconds of this process (``time.process_time``, so a busy machine's
    other jobs count less than in wall time), on the same 480x360 bundle. The
    epoch is estimated as ``(frames - 1) * median step + median per-epoch pass``
    and reported with its ratio to the first preset; ``paired_ratio`` is the
    median over rounds of each round's own ratio (the load changes between
    rounds, not between the presets of a round), with its interquartile range.
    The presets' order alternates from round to round.

    Returns
    -------
    dict
        ``presets`` (name -> step_s, epoch_pass_s, epoch_s, ratio, paired_ratio,
        paired_ratio_iqr), ``frames``,
        ``rounds``, ``steps``, ``clock``.
    """
    import torch

    from hndr_neural.synthetic import make_planes_bundle

    overrides = {**(overrides or {}), "num_threads": threads}
    clock = time.process_time if device == "cpu" else time.perf_counter
    with tempfile.TemporaryDirectory(prefix="hndr_bench_neural_") as tmp:
        path: str | Path | None = bundle
        if path is None:
            path = Path(tmp) / "b480.npz"
            make_planes_bundle(path, num_frames=frames, image_shape=(480, 360),
                               depth_shape=(256, 192), seed=0)
        trainers = {}
        for name in presets:
            _, tr = make_trainer(path, frames, overrides, device, threads, name)
            time_steps(tr, 0, warmup=2)
            trainers[name] = tr
        nq = next(iter(trainers.values())).data.num_query
        step_t: dict[str, list[float]] = {n: [] for n in presets}
        pass_t: dict[str, list[float]] = {n: [] for n in presets}
        for k in range(rounds):
            # Alternate the order: a preset timed right after another one's steps
            # starts with that one's memory in the cache.
            order = list(trainers.items()) if k % 2 == 0 else list(trainers.items())[::-1]
            for name, tr in order:
                _sync(tr.device)
                t0 = clock()
                time_steps(tr, steps, warmup=0)
                _sync(tr.device)
                step_t[name].append((clock() - t0) / steps)
                t0 = clock()
                time_epoch_overhead(tr)
                if tr.gauge:
                    tr.apply_scale_gauge()
                _sync(tr.device)
                pass_t[name].append(clock() - t0)
        del trainers
        torch_threads = torch.get_num_threads()
    out: dict = {"frames": frames, "rounds": rounds, "steps": steps, "threads": torch_threads,
                 "clock": "process_time" if device == "cpu" else "perf_counter", "presets": {}}
    first = None
    per_round = {n: nq * np.asarray(step_t[n]) + np.asarray(pass_t[n]) for n in presets}
    for name in presets:
        st, ps = float(np.median(step_t[name])), float(np.median(pass_t[name]))
        epoch = nq * st + ps
        first = epoch if first is None else first
        paired = per_round[name] / per_round[presets[0]]
        out["presets"][name] = {"step_s": st, "epoch_pass_s": ps, "epoch_s": epoch,
                                "ratio": epoch / first,
                                "paired_ratio": float(np.median(paired)),
                                "paired_ratio_iqr": [float(q) for q in
                                                     np.percentile(paired, [25, 75])]}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hndr bench neural",
                                description="seconds per epoch of the neural solver")
    p.add_argument("--frames", type=int, default=120, help="frames in the bundle (120)")
    p.add_argument("--steps", type=int, default=5, help="timed steps at full size (5)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, default=0, help="CPU threads (0 = auto)")
    p.add_argument("--bundle", default=None, help="a 480x360 bundle to time instead")
    p.add_argument("--median-size", type=int, default=None, help="confidence median size")
    p.add_argument("--preset", default="paper", help="paper (default), official or quick")
    p.add_argument("--refine-poses", action="store_true", help="with pose refinement")
    p.add_argument("--no-full", action="store_true", help="skip the full-resolution estimate")
    p.add_argument("--no-lowres", action="store_true", help="skip the 480x360 epoch")
    p.add_argument("--no-recon", action="store_true", help="skip full-size reconstruction")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--compare", default=None, metavar="P1,P2,...",
                   help="time these presets interleaved in one process (480x360, CPU "
                        "seconds) and print their per-epoch ratios to the first")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds (--compare)")
    args = p.parse_args(argv)
    if args.frames < 2:
        from hndr_classic.errors import HndrError

        raise HndrError(f"frames: need at least 2, got {args.frames}")
    if args.compare is not None:
        names = [n.strip() for n in args.compare.split(",") if n.strip()]
        if not names or args.rounds < 1 or args.steps < 1:
            from hndr_classic.errors import HndrError

            raise HndrError("compare: needs preset names, --rounds >= 1 and --steps >= 1")
        cmp = compare_presets(names, args.bundle, args.frames, args.rounds, args.steps,
                              args.threads or 1, "cpu" if args.device == "auto" else args.device,
                              {"refine_poses": True} if args.refine_poses else None)
        if args.json:
            print(json.dumps(cmp))
        else:
            for name, r in cmp["presets"].items():
                print(f"{name:>10}: step {r['step_s']:.4f} s, per-epoch pass "
                      f"{r['epoch_pass_s']:.4f} s, epoch {r['epoch_s']:.3f} s, "
                      f"ratio {r['ratio']:.3f} (paired {r['paired_ratio']:.3f}, "
                      f"IQR {r['paired_ratio_iqr'][0]:.3f}-{r['paired_ratio_iqr'][1]:.3f})")
        return 0
    res = bench(args.frames, args.steps, args.device, args.threads, args.bundle,
                full=not args.no_full, recon=not args.no_recon,
                lowres_epoch=not args.no_lowres, median_size=args.median_size,
                preset=args.preset,
                overrides={"refine_poses": True} if args.refine_poses else None)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>32}: {v:.3f}" if isinstance(v, float) else f"{k:>32}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
