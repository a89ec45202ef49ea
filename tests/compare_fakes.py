"""Fake depth methods for the comparison tests (importable by spawn children).

``fake_solver`` sharpens ``Z_avg`` towards the ground truth on textured pixels, so
the harness and report see two genuinely different, GT-checkable depth maps.
It supports the ``patch_size`` override, and raises ``ConfigError`` for every
other override, like a method that cannot do an ablation.
"""

from __future__ import annotations

import time

import numpy as np

from hndr_classic.errors import ConfigError
from hndr_classic.lidar import refine_zavg
from hndr_classic.result import DepthResult


def fake_solver(bundle, request):
    t0 = time.perf_counter()
    bad = set(request.overrides) - {"patch_size"}
    if bad:
        raise ConfigError(f"{sorted(bad)[0]}: not a field of the fake solver")
    base = refine_zavg(bundle, request)
    k = int(request.overrides.get("patch_size", 11))
    w = 0.8 if k > 1 else 0.3
    depth = base.depth if bundle.gt_depth is None else (1 - w) * base.depth + w * bundle.gt_depth
    conf = np.full(depth.shape, 0.5, np.float32)
    return DepthResult(depth, conf, "fake", time.perf_counter() - t0,
                       config={"patch_size": k, "preset": request.preset})


def crashing_solver(bundle, request):
    import os

    os._exit(3)  # dies without a Python exception, like a segfault


def hungry_solver(bundle, request):
    """Touches ~300 MB, so its peak RSS must show it (and not the parent's)."""
    block = np.ones((300, 1024, 128))  # 300 MiB of float64
    base = refine_zavg(bundle, request)
    return DepthResult(base.depth, base.confidence, "hungry", 0.0,
                       config={"touched_mb": block.nbytes / 2**20})


def sleepy_solver(bundle, request):
    """Runs for a minute (for timeout and orphan tests)."""
    time.sleep(60)
    raise AssertionError("should have been stopped")
