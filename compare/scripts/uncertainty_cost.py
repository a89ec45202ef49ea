"""Cost and calibration of the explicit solver's ``depth_std``, in one process.

    hndr bench uncertainty BUNDLE [BUNDLE ...] [--json OUT]

For each bundle: one ``refine_classic`` run with the default config; prints the
solve time without the uncertainty, the uncertainty's time (the sweep's posterior
moments plus the finest level's estimate) and their ratio, and, where the bundle
has ground truth, the uncertainty metrics of ``hndr evaluate`` (coverage within
1/2/3 sigma overall / near depth edges / elsewhere, NLL, AUSE, MAE drop when the
20 % largest-sigma pixels are removed). Not a timed unit test: a measurement.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    from hndr_classic.atomic import write_json
    from hndr_classic.bundle import load_bundle
    from hndr_classic.explicit.api import refine_classic
    from hndr_classic.metrics import uncertainty_metrics
    from hndr_classic.result import RefineRequest

    ap = argparse.ArgumentParser(prog="hndr bench uncertainty",
                                 description="depth_std cost and calibration")
    ap.add_argument("bundles", nargs="+")
    ap.add_argument("--json", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    rows = []
    for path in args.bundles:
        b = load_bundle(path)
        res = refine_classic(b, RefineRequest(progress=False))
        unc_s = float(res.extras["uncertainty_seconds"])
        row = {"bundle": path, "shape": list(res.depth.shape), "runtime_s": res.runtime_s,
               "uncertainty_s": unc_s, "cost_ratio": unc_s / (res.runtime_s - unc_s)}
        if b.gt_depth is not None and res.depth_std is not None:
            m = uncertainty_metrics(res.depth, res.depth_std, b.gt_depth)
            row.update({k: v for k, v in m.items() if not isinstance(v, list)})
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
