"""Reading small JSON files given by the user (``--config``) with one-line errors.

``json.loads(Path(p).read_text())`` fails in many ways that are not
``JSONDecodeError``: a folder or an unreadable file (``OSError``), bytes that are not
UTF-8 (``UnicodeDecodeError``), an integer of more than 4300 digits (``ValueError``),
nesting thousands of levels deep (``RecursionError``), a 2 GB file (memory). Each
becomes a :class:`~hndr_classic.errors.ConfigError` naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path

from hndr_classic.errors import ConfigError, fmt_path

#: Largest config file read (real ones are under 2 kB).
MAX_JSON_BYTES = 1 << 20


def read_json(path, what: str = "config") -> object:
    """Parse a UTF-8 JSON file.

    Parameters
    ----------
    path : path-like
    what : str
        What the file is, for messages ("config file").

    Returns
    -------
    value : object
        The decoded JSON value.

    Raises
    ------
    ConfigError
        If the file is missing, not a regular readable file, larger than
        :data:`MAX_JSON_BYTES`, not UTF-8, or not valid JSON within Python's limits.
    """
    p = Path(path)
    name = fmt_path(p)
    try:
        if not p.exists():
            raise ConfigError(f"{name}: {what} not found")
        if not p.is_file():
            raise ConfigError(f"{name}: {what} is not a regular file")
        with open(p, "rb") as f:
            data = f.read(MAX_JSON_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read {what} ({exc.strerror or exc})") from None
    if len(data) > MAX_JSON_BYTES:
        raise ConfigError(f"{name}: {what} larger than {MAX_JSON_BYTES >> 10} kB")
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise ConfigError(f"{name}: {what} is UTF-16; save it as UTF-8")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{name}: {what} is not UTF-8 text (byte {exc.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f"{name}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise ConfigError(f"{name}: JSON nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        msg = str(exc).split(";")[0].splitlines()[0][:120]
        raise ConfigError(f"{name}: not valid JSON ({msg})") from None
