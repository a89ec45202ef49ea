"""Safe reading and streaming writing of HNDR bundle files."""

from hndr_classic.bundle.reader import (
    Bundle,
    DepthMaskedWarning,
    FrameInfo,
    load_bundle,
    parse_info,
    require_parallax,
)
from hndr_classic.bundle.writer import Frame, write_bundle

__all__ = [
    "Bundle",
    "DepthMaskedWarning",
    "Frame",
    "FrameInfo",
    "load_bundle",
    "parse_info",
    "require_parallax",
    "write_bundle",
]
