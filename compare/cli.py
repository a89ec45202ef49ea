"""The ``hndr`` command line.

Each subcommand lives in its own module exposing ``register(subparsers)``; the
parser sets ``args.func`` to a handler returning an exit code. User errors
(:class:`hndr_classic.errors.HndrError`, missing files) print one line to stderr and
exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import signal
import sys
import warnings

from hndr_classic.errors import HndrError, fmt_path, one_line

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


class Terminated(BaseException):
    """SIGTERM or SIGHUP, raised in the main thread so that ``finally`` blocks and
    :func:`hndr_classic.atomic.atomic_path` remove their temporary files (the default
    action of these signals kills the process on the spot)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def install_signal_handlers() -> None:
    """Turn SIGTERM and SIGHUP into :class:`Terminated` (SIGINT already raises
    KeyboardInterrupt)."""
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            signal.signal(sig, _raise_terminated)


def os_error_message(exc: OSError) -> str:
    """One line for an OSError: the file name(s), quoted when odd, and the reason."""
    reason = "file not found" if exc.errno == errno.ENOENT else (
        exc.strerror or str(exc) or type(exc).__name__)
    names = [fmt_path(os.fsdecode(n)) for n in (exc.filename, exc.filename2)
             if isinstance(n, (str, bytes, os.PathLike))]
    return ": ".join([*names, str(reason)])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.formatwarning = _format_warning
    install_signal_handlers()
    cmd = args.command
    try:
        return int(args.func(args) or 0)
    except HndrError as exc:
        print(f"hndr {cmd}: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:  # read-only folder, --out a directory, name too long, ...
        print(f"hndr {cmd}: error: {one_line(os_error_message(exc))}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"hndr {cmd}: error: out of memory (input too large for this machine)",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hndr {cmd}: interrupted", file=sys.stderr)
        return 130
    except Terminated as exc:
        print(f"hndr {cmd}: terminated by signal {exc.signum}", file=sys.stderr)
        return 128 + exc.signum


if __name__ == "__main__":
    sys.exit(main())
