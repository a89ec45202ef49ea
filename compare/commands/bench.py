"""``hndr bench NAME [...]``: benchmarks, one per solver, registered from a dict.

Each entry of :data:`BENCHES` maps a subcommand name to ``"module:function"``; the
function is ``main(argv: list[str]) -> int`` and parses its own arguments, so a
benchmark module is imported only when its subcommand runs (``neural`` does not
need PyTorch for ``hndr bench classic``). Add one with :func:`add_bench` or by
adding a line to :data:`BENCHES`.
"""

from __future__ import annotations

import argparse
import importlib

from hndr_classic.errors import HndrError

#: name -> (target "module:function", one-line help)
BENCHES: dict[str, tuple[str, str]] = {
    "classic": ("hndr_classic.explicit.bench:main",
                "explicit solver: accuracy vs Z_avg, speed, memory, scaling table"),
    "neural": ("hndr_neural.bench:main", "implicit (MLP) solver benchmark"),
    "uncertainty": ("compare.scripts.uncertainty_cost:main",
                    "explicit solver: depth_std cost as a ratio of solve time, and calibration"),
}


def add_bench(name: str, target: str, help: str = "") -> None:
    """Register (or replace) a benchmark subcommand before :func:`register` runs."""
    if ":" not in target:
        raise ValueError(f"target: expected 'module:function', got {target!r}")
    BENCHES[name] = (target, help)


def load_bench(name: str):
    """Import a benchmark's ``main`` lazily, with a clear error if it is absent."""
    if name not in BENCHES:
        raise HndrError(f"bench: unknown '{name}' (choose from {', '.join(BENCHES)})")
    target = BENCHES[name][0]
    module, func = target.split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and module.startswith(exc.name):
            raise HndrError(f"bench '{name}' is unavailable: {module} is not built "
                            "in this checkout") from None
        raise
    return getattr(mod, func)


def _run(args) -> int:
    return int(load_bench(args.bench)(list(args.bench_args)) or 0)


def register(sub) -> None:
    p = sub.add_parser("bench", help="speed / accuracy benchmarks of the solvers",
                       description="Run a solver benchmark; 'hndr bench NAME --help' "
                       "lists its options.")
    bsub = p.add_subparsers(dest="bench", metavar="NAME")
    bsub.required = True
    for name, (target, help_) in BENCHES.items():
        q = bsub.add_parser(name, help=help_ or target, add_help=False,
                            prefix_chars="\0")
        q.add_argument("bench_args", nargs=argparse.REMAINDER)
        q.set_defaults(func=_run, bench=name)
