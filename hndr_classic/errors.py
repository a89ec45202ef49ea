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
