"""Progress display shared by all long-running work (tqdm, on stderr)."""

from __future__ import annotations

import sys
from typing import TypeVar
from collections.abc import Iterable

from tqdm.auto import tqdm

T = TypeVar("T")


def progress_bar(iterable: Iterable[T], desc: str, unit: str = "it", enable: bool = True,
                 total: int | None = None, **kwargs) -> Iterable[T]:
    """Wrap an iterable in a tqdm bar on stderr, or return it unchanged.

    Parameters
    ----------
    iterable : iterable
    desc : str
        Label shown at the left of the bar.
    unit : str
    enable : bool
        ``False`` returns ``iterable`` itself (no output at all).
    total : int, optional
    """
    if not enable:
        return iterable
    return tqdm(iterable, desc=desc, unit=unit, total=total, file=sys.stderr,
                dynamic_ncols=True, leave=False, **kwargs)
