"""Atomic file output: write to a temporary file beside the target, then rename.

A crash or a user error half-way through never leaves a truncated output file, and
never destroys a previous output of the same name.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any
from collections.abc import Iterator

import numpy as np

from hndr_classic.errors import HndrError, fmt_path


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.resolve() == b.resolve():
            return True
        return a.exists() and b.exists() and os.path.samefile(a, b)  # hard links too
    except (OSError, ValueError):
        return False


def refuse_overwrite(out, inputs, what: str = "--out") -> None:
    """Refuse an output path that is (or resolves to, or is a hard link of) an input.

    Writing ``hndr refine x.npz --out x.npz`` would replace the bundle with the
    result. Outputs are written atomically, so the input is only gone once the new
    file is complete: this check is the only thing that stops it.

    Parameters
    ----------
    out : path-like
        The output file.
    inputs : iterable of path-like or None
        Files the command reads (``None`` entries are skipped).
    what : str
        Option named in the message.

    Raises
    ------
    HndrError
    """
    out = Path(out)
    for p in inputs:
        if p is not None and _same_file(out, Path(p)):
            raise HndrError(
                f"{what}: {fmt_path(out)} is an input of this command; refusing to "
                "overwrite it"
            )


def refuse_inside(out_dir, path, what: str = "--out") -> Path:
    """Resolve ``path`` and refuse it unless it lies inside ``out_dir``.

    Names derived from input paths (a folder called ``..``) must never move an
    output outside the folder the user named.
    """
    root = Path(out_dir).resolve()
    target = Path(path).resolve()
    if target != root and root not in target.parents:
        raise HndrError(
            f"{what}: refusing to write {fmt_path(path)}, which is outside {fmt_path(out_dir)}"
        )
    return Path(path)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on
    success, delete it on failure.

    Parameters
    ----------
    path : path-like
        Final output path. Its parent folder is created if needed.
    suffix : str, optional
        Suffix of the temporary file (some writers pick a format from it).
    """
    path = Path(path)
    if path.is_dir():
        raise HndrError(f"{fmt_path(path)}: is a folder, expected a file name")
    if path.parent.exists() and not path.parent.is_dir():
        raise HndrError(f"{fmt_path(path.parent)}: is a file, cannot hold {path.name!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=suffix if suffix is not None else ".tmp",
        dir=path.parent,
    )
    # everything after mkstemp is inside the cleanup: a SIGTERM turned into an
    # exception (compare.cli) right after the file appears must not leave it behind
    try:
        os.close(fd)
        tmp_path = Path(tmp)
        # mkstemp creates the file 0600; give the output the permissions a plain
        # open() would (0666 less the umask), so renaming does not make it private.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file for writing that replaces ``path`` when closed cleanly.

    Parameters
    ----------
    path : path-like
    mode : {"w", "wb"}
    """
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def write_json(path: str | os.PathLike, obj: object) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.write("\n")


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Write an uncompressed ``.npz`` atomically (no pickled objects allowed)."""
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            members: dict[str, Any] = {k: np.asarray(v) for k, v in arrays.items()}
            np.savez(f, **members)
