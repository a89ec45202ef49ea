"""Exception types for user-facing errors.

Every error a user can cause with bad input derives from :class:`HndrError` (itself a
``ValueError``), carries a one-line message naming the offending key or file and the
problem, and is printed by the CLI without a traceback.
"""


class HndrError(ValueError):
    """Base class of all user-facing errors of the project."""


class BundleError(HndrError):
    """A bundle file is missing, malformed, truncated, unsafe or inconsistent."""


class ConfigError(HndrError):
    """A solver or tool configuration value is invalid."""


def fmt_path(path) -> str:
    """A file name for an error message: as is when it is plain printable text, else
    quoted with escapes, so a newline or control character in a name cannot forge
    extra lines (or hide text) in the one-line message."""
    text = str(path)
    if text and text.isprintable() and text.strip() == text and "'" not in text:
        return text
    return repr(text)


def one_line(text: str) -> str:
    """Escape line breaks and control characters of a message (the CLI's last guard)."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
