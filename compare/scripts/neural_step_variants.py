"""Step time of the neural solver under config variants, interleaved in one process.

For a choice inside a preset (``train.windows = centred | shiftable``, the support,
the robust loss) the question is what it adds to a training step, not to a run whose
length also depends on the machine's load. Every variant gets its own trainer on the
same bundle; each round times ``--steps`` optimisation steps
(:meth:`hndr_neural.train.Trainer.optimisation_step`: loss, backward, update, gauge)
of every trainer in turn, the order reversed every other round, in CPU
seconds of this process (``time.process_time``). Printed per variant: the median step
and the median of the per-round ratios to the first variant, with its interquartile
range.

Usage::

    python compare/scripts/neural_step_variants.py B.npz --preset quick \\
        --variant windows=centred --variant windows=shiftable [--rounds 8] [--steps 8]

``--variant`` takes comma-separated ``key=value`` config overrides of scalar fields
(values parsed as JSON where they can be, else strings); the first variant is the
baseline.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def parse_variant(text: str) -> dict:
    """``"a=1,b=x"`` -> ``{"a": 1, "b": "x"}`` (scalar JSON values where they parse)."""
    out: dict = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        if "=" not in part:
            raise SystemExit(f"--variant: '{part}' is not key=value")
        key, value = part.split("=", 1)
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value.strip()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--variant", action="append", required=True,
                    help="comma-separated key=value overrides (repeat; first = baseline)")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    from hndr_classic.bundle import load_bundle
    from hndr_classic.errors import HndrError
    from hndr_classic.result import RefineRequest
    from hndr_neural.api import prepare_trainer
    from hndr_neural.train import epoch_generator

    torch.set_num_threads(args.threads)
    variants = [parse_variant(v) for v in args.variant]
    trainers = []
    try:
        with load_bundle(args.bundle, warn=False) as bundle:
            for over in variants:
                req = RefineRequest(preset=args.preset, progress=False,
                                    overrides={**over, "num_threads": args.threads})
                trainers.append(prepare_trainer(bundle, req)[0])
    except HndrError as exc:   # a bad bundle or override: one line, no traceback
        raise SystemExit(f"error: {exc}") from None
    nq = trainers[0].data.num_query
    times = np.zeros((args.rounds, len(trainers)))
    for rnd in range(args.rounds):
        order = range(len(trainers)) if rnd % 2 == 0 else reversed(range(len(trainers)))
        for i in order:
            t = trainers[i]
            gen = epoch_generator(0, rnd)
            t0 = time.process_time()
            for k in range(args.steps):
                t.optimisation_step(1 + k % nq, gen)
            times[rnd, i] = (time.process_time() - t0) / args.steps
    base = times[:, 0]
    print(f"{args.bundle}: preset {args.preset}, {args.rounds} rounds x {args.steps} steps, "
          f"{args.threads} thread(s), CPU seconds per step")
    for i, label in enumerate(args.variant):
        ratio = times[:, i] / base
        q1, q3 = np.percentile(ratio, [25, 75])
        print(f"  {label:40s} {np.median(times[:, i]):.4f} s   ratio {np.median(ratio):.3f} "
              f"(IQR {q1:.3f}-{q3:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
