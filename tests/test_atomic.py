"""Atomic output: a failure mid-write keeps the previous file; permissions are normal."""

import os
import stat

import numpy as np
import pytest

from hndr_classic.atomic import atomic_open, write_json, write_npz


def test_failed_write_keeps_previous_file(tmp_path):
    path = tmp_path / "out.json"
    write_json(path, {"v": 1})
    with pytest.raises(RuntimeError):
        with atomic_open(path, "w") as f:
            f.write('{"v": 2, "half')
            raise RuntimeError("crash mid-write")
    assert path.read_text().strip().startswith("{")
    assert '"v": 1' in path.read_text()
    # No temporary file is left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_npz_written_with_umask_permissions(tmp_path):
    path = tmp_path / "d.npz"
    write_npz(path, depth=np.ones((3, 4), np.float32))
    umask = os.umask(0)
    os.umask(umask)
    mode = stat.S_IMODE(path.stat().st_mode)
    assert mode == 0o666 & ~umask
    with np.load(path) as z:
        assert z["depth"].shape == (3, 4)
