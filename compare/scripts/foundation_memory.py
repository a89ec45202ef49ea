"""Peak RSS and wall time of ``hndr inspect`` and ``hndr refine --method zavg`` on a
full-resolution 120-frame bundle (issue 2: inspectable, and its LiDAR baseline
computable, in under 2.5 GB peak RSS).

Not a unit test: it writes a ~1 GB bundle (random-ish textured images at 1920x1440,
a plane-with-box depth at 256x192 with noise, hand-shake poses in an arbitrary world
frame, streamed through ``write_bundle``), then runs each command in a subprocess and
reads that child's own peak RSS from ``os.wait4``.

Usage::

    python compare/scripts/foundation_memory.py [--frames 120] [--work-dir DIR] [--keep]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hndr_classic.bundle import Frame, write_bundle
from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE, arkit_from_opencv
from hndr_classic.geometry.pose import so3_exp

LIMIT_GB = 2.5


def _frames(n: int, seed: int = 0):
    """Yield ``n`` full-resolution frames without holding more than one."""
    rng = np.random.default_rng(seed)
    H, W = 1920, 1440
    # one random-ish base texture (blocky noise), shifted per frame by the shake
    base = rng.integers(0, 256, (H // 8 + 8, W // 8 + 8, 3), dtype=np.uint8)
    base = np.repeat(np.repeat(base, 8, axis=0), 8, axis=1)
    r, c = np.mgrid[0:256, 0:192]
    depth0 = (0.45 + 0.0004 * (r - 128)).astype(np.float32)
    depth0[80:170, 60:130] = 0.36
    T_world_from_ref = np.eye(4)
    T_world_from_ref[:3, :3] = so3_exp(np.array([0.4, -1.1, 0.6]))
    T_world_from_ref[:3, 3] = [0.8, -0.3, 1.7]
    walk = np.cumsum(rng.normal(0, 0.0004, (n, 3)), axis=0)
    walk -= walk[0]
    walk[:, 2] *= 0.1
    tremor = np.cumsum(rng.normal(0, np.radians(0.02), (n, 3)), axis=0)
    tremor -= tremor[0]
    for i in range(n):
        T_ref_from_cam = np.eye(4)
        T_ref_from_cam[:3, :3] = so3_exp(tremor[i])
        T_ref_from_cam[:3, 3] = walk[i]
        T_cam_from_world = np.linalg.inv(T_world_from_ref @ T_ref_from_cam)
        dy, dx = int(4 + 4 * np.tanh(walk[i, 1] * 500)), int(4 + 4 * np.tanh(walk[i, 0] * 500))
        img = np.ascontiguousarray(base[dy:dy + H, dx:dx + W])
        depth = (depth0 + rng.normal(0, 0.002, depth0.shape)).astype(np.float32)
        info = {
            "timestamp": i / 60.0,
            "euler_angles": np.zeros(3, np.float32),
            "world_pose": np.linalg.inv(T_cam_from_world).astype(np.float32),
            "intrinsics": IPHONE12PRO_K_LANDSCAPE.astype(np.float32),
            "world_to_camera": arkit_from_opencv(T_cam_from_world).astype(np.float32),
        }
        yield Frame(img, depth, np.full(depth.shape, 2, np.uint8), info)


def measure(cmd: list[str]) -> tuple[int, float, float, list[str]]:
    """Run ``cmd``; return (exit code, wall s, peak RSS MB of that child, stderr tail).

    The tail is a one-item list: stderr's last line (``""`` when empty).
    """
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert p.stderr is not None  # stderr=PIPE
    err = p.stderr.read().decode(errors="replace")
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    return p.returncode, wall, ru.ru_maxrss / 1024.0, err.strip().splitlines()[-1:] or [""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--work-dir", default=None)
    ap.add_argument("--keep", action="store_true", help="keep the bundle afterwards")
    args = ap.parse_args(argv)
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="hndr_mem_"))
    work.mkdir(parents=True, exist_ok=True)
    bundle = work / "frame_bundle_full.npz"
    t0 = time.perf_counter()
    write_bundle(bundle, _frames(args.frames))
    t_write = time.perf_counter() - t0
    size_gb = bundle.stat().st_size / 1e9
    hndr = [sys.executable, "-m", "compare.cli"]
    rows = [("write_bundle (in this process)", 0, t_write, float("nan"), "")]
    for name, cmd in [
        ("hndr inspect --json", hndr + ["inspect", str(bundle), "--json"]),
        ("hndr refine --method zavg", hndr + ["refine", str(bundle), "--method", "zavg",
                                              "--out", str(work / "zavg.npz"), "--quiet"]),
    ]:
        rc, wall, rss, tail = measure(cmd)
        rows.append((name, rc, wall, rss, tail[0]))
    print(f"bundle: {args.frames} frames, 1920x1440, {size_gb:.2f} GB at {bundle}")
    print(f"{'command':<32} {'rc':>3} {'wall s':>8} {'peak RSS MB':>12}  {'< 2.5 GB':>8}")
    ok = True
    for name, rc, wall, rss, _ in rows:
        under = "" if np.isnan(rss) else ("yes" if rss < LIMIT_GB * 1024 else "NO")
        ok &= rc == 0 and under != "NO"
        rss_s = "-" if np.isnan(rss) else f"{rss:.0f}"
        print(f"{name:<32} {rc:>3} {wall:>8.2f} {rss_s:>12}  {under:>8}")
    for name, rc, _, _, last in rows:
        if rc:
            print(f"{name}: {last}")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
