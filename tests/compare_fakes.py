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


def _kill_my_worker() -> None:
    """SIGKILL the process that started this job process: under ``--workers`` that is
    the Dask worker, which dies mid-job as if killed by the OOM killer."""
    import os
    import signal

    os.kill(os.getppid(), signal.SIGKILL)
    time.sleep(30)  # PR_SET_PDEATHSIG ends this process with its parent
    raise AssertionError("the worker should be dead")


def worker_killer(bundle, request):
    """Kills its Dask worker every time (a job that always runs out of memory)."""
    _kill_my_worker()


def worker_killer_once(bundle, request):
    """Kills its Dask worker on the first attempt only (marker file in the folder
    named by ``HNDR_TEST_MARKER_DIR``), then behaves like ``Z_avg``."""
    import os
    from pathlib import Path

    marker = Path(os.environ["HNDR_TEST_MARKER_DIR"]) / f"killed-once-{Path(bundle.path).stem}"
    if not marker.exists():
        marker.write_text("1")
        _kill_my_worker()
    base = refine_zavg(bundle, request)
    return DepthResult(base.depth, base.confidence, "killonce", base.runtime_s, config={})
