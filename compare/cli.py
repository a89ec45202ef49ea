"""The ``hndr`` command line.

Each subcommand lives in its own module exposing ``register(subparsers)``; the
parser sets ``args.func`` to a handler returning an exit code. User errors
(:class:`hndr_classic.errors.HndrError`, missing files) print one line to stderr and
exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from hndr_classic.errors import HndrError

#: Modules that contribute subcommands, in help order.
COMMAND_MODULES = [
    "compare.commands.bundle_tools",   # inspect, refine, evaluate
    "compare.commands.export",         # export
    "hndr_classic.synth.cli",          # synth
    "compare.commands.bench",          # bench
    "compare.commands.compare_cmd",    # compare, demo
    "compare.commands.capture",        # import-app, shake, parallax
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hndr",
        description="Handheld multi-frame depth refinement: explicit and implicit solvers.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            # A command module that is not present in this checkout is skipped; any
            # other import failure inside it is a bug and must surface.
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def _format_warning(message, category, filename, lineno, line=None):
    return f"warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.formatwarning = _format_warning
    try:
        return int(args.func(args) or 0)
    except HndrError as exc:
        print(f"hndr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"hndr {args.command}: error: {exc.filename}: file not found", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hndr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
