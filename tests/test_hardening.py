"""Issue 10: no crafted or careless input crashes ``hndr``, exhausts memory, destroys a
file or writes outside ``--out``. Every test builds its crafted input itself."""

from __future__ import annotations

import io
import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from compare.cli import main
from hndr_classic.bundle import load_bundle, parse_info
from hndr_classic.bundle.safe_pickle import safe_loads
from hndr_classic.errors import BundleError, ConfigError, HndrError

from conftest import save_members, tiny_members

REPO = Path(__file__).resolve().parents[1]


def run_main(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def run_cli(*argv, timeout=120, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "compare.cli", *map(str, argv)],
                          capture_output=True, text=True, cwd=REPO, timeout=timeout,
                          env=env, **kw)


# ------------------------------------------------------------ crafting helpers


def npy_bytes(header: dict | str, payload: bytes = b"", version=(1, 0)) -> bytes:
    """A ``.npy`` member: magic, a header (a dict, or raw text), then ``payload``."""
    text = header if isinstance(header, str) else repr(header)
    text = text + " " * ((64 - (len(text) + 11) % 64) % 64) + "\n"
    raw = text.encode("latin1")
    if version == (1, 0):
        head = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(raw))
    else:
        head = b"\x93NUMPY" + bytes(version) + struct.pack("<I", len(raw))
    return head + raw + payload


def object_member(pickle_bytes: bytes) -> bytes:
    return npy_bytes({"descr": "|O", "fortran_order": False, "shape": ()}, pickle_bytes)


def write_zip(path, members: dict, compression=zipfile.ZIP_STORED, raw: dict | None = None):
    """``members``: arrays saved with ``np.save``; ``raw``: exact member bytes."""
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for k, v in members.items():
            buf = io.BytesIO()
            np.save(buf, v, allow_pickle=v.dtype.hasobject)
            zf.writestr(k + ".npy", buf.getvalue())
        for k, data in (raw or {}).items():
            zf.writestr(k + ".npy", data)
    return Path(path)


def with_member(path, key, data: bytes, members=None, compression=zipfile.ZIP_STORED):
    m = dict(members or tiny_members())
    m.pop(key, None)
    return write_zip(path, m, compression=compression, raw={key: data})


class Reduce:
    """Pickles as ``func(*args)`` with an optional BUILD ``state``: lets a test name any
    global (here only the allowed numpy ones) with arguments of its choice."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        if self.state is None:
            return (self.func, self.args)
        return (self.func, self.args, self.state)


def info_dict(i=1):
    return dict(tiny_members()[f"info_{i}"].item())


def outer(obj) -> bytes:
    """The pickle of a 0-d object array holding ``obj`` (how info_i is stored)."""
    arr = np.empty((), dtype=object)
    arr[()] = obj
    return pickle.dumps(arr, protocol=2)


_recon = np._core.multiarray._reconstruct if hasattr(np, "_core") else np.core.multiarray._reconstruct


def crafted_array(shape, dtype, data):
    return Reduce(_recon, (np.ndarray, (0,), b"b"), (1, shape, np.dtype(dtype), False, data))


# ----------------------------------------------------------- safe pickle


@pytest.mark.parametrize("shape", [(1000,), (2,)])
def test_object_array_state_shorter_than_shape_is_refused(tmp_path, shape):
    """numpy's ndarray.__setstate__ reads past a 1-item list for shape (1000,) (a
    segfault) and returns stray memory for (2,): our stand-in checks the count."""
    d = info_dict()
    d["euler_angles"] = crafted_array(shape, object, [1.0])
    path = with_member(tmp_path / "seg.npz", "info_1", object_member(outer(d)))
    with pytest.raises(BundleError, match="info_1: refusing.*item"):
        load_bundle(path)


def test_nested_object_array_is_refused_even_when_consistent(tmp_path):
    d = info_dict()
    d["euler_angles"] = crafted_array((3,), object, [1.0, 2.0, 3.0])
    path = with_member(tmp_path / "obj.npz", "info_1", object_member(outer(d)))
    with pytest.raises(BundleError, match="object array inside"):
        load_bundle(path)


@pytest.mark.parametrize("data,match", [
    (b"\x00" * 7, "7 bytes"),                     # too short for (2,) float32
    (b"\x00" * 800, "800 bytes"),                 # too long
    ("abc", "3 bytes"),                           # py2 str, wrong size
])
def test_plain_array_data_must_match_shape(data, match):
    d = info_dict()
    d["euler_angles"] = crafted_array((2,), np.float32, data)
    with pytest.raises(BundleError, match=match):
        safe_loads(outer(d), "info_1")


@pytest.mark.parametrize("shape", [(-1,), (2**40, 2**40), (2**62, 4), (True,), ("3",)])
def test_crafted_array_shapes_are_refused(shape):
    d = info_dict()
    d["euler_angles"] = crafted_array(shape, np.float32, b"")
    with pytest.raises(BundleError, match="shape"):
        safe_loads(outer(d), "info_1")


def test_structured_and_odd_dtypes_are_refused():
    dt = Reduce(np.dtype, ("V8", False, True), (3, "|", None, ("a",), {"a": 0}, 8, 1, 0))
    d = info_dict()
    d["x"] = Reduce(_recon, (np.ndarray, (0,), b"b"), (1, (1,), dt, False, b"\0" * 8))
    with pytest.raises(BundleError, match="dtype"):
        safe_loads(outer(d), "info_1")


def _tuple_dag_pickle(levels: int) -> bytes:
    """``{'euler_angles': t}`` with t0 = (1.0, 1.0), t_k = (t_{k-1}, t_{k-1}): 2**levels
    leaves from a few hundred bytes, sharing nodes through memo references."""
    key = b"euler_angles"
    out = [b"\x80\x02}", b"X" + struct.pack("<I", len(key)) + key,
           b"G" + struct.pack(">d", 1.0), b"q\x00", b"h\x00", b"\x86", b"q\x01", b"0"]
    for k in range(1, levels):  # push t_k twice, pair them, memoise as k+1, pop
        out += [b"h" + bytes([k]), b"h" + bytes([k]), b"\x86", b"q" + bytes([k + 1]), b"0"]
    return b"".join(out) + b"h" + bytes([levels]) + b"s."


def test_tuple_dag_amplification_is_refused_within_memory():
    data = _tuple_dag_pickle(30)  # 2**30 leaves: ~8 GB as float64 under np.asarray
    assert len(data) < 2000
    tracemalloc.start()
    try:
        with pytest.raises(BundleError, match="more than"):
            parse_info(safe_loads(data, "info_1"), "info_1")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50 << 20


def test_deep_nesting_and_bytes_amplification_are_refused():
    deep: list = []
    cur = deep
    for _ in range(200):
        cur.append([])
        cur = cur[0]
    with pytest.raises(BundleError, match="nested deeper"):
        safe_loads(outer({"x": deep}), "info_1")
    # bytes(10**9) through the allowed 'builtins.bytes' would allocate 1 GB
    with pytest.raises(BundleError, match="bytes"):
        safe_loads(outer({"x": Reduce(bytes, (10**9,))}), "info_1")
    # huge memo index: the C unpickler would size its memo table by it
    evil = b"\x80\x02K\x01r\xff\xff\xff\x7f."
    assert safe_loads(evil, "info_1") == 1


def test_crafted_stand_ins_cannot_be_mutated_by_build():
    # BUILD on an allowed callable tries to set attributes on it (shared state)
    data = b"\x80\x02cbuiltins\nint\n}X\x0c\x00\x00\x00__defaults__)sb."
    with pytest.raises(BundleError):
        safe_loads(data, "info_1")
    assert safe_loads(pickle.dumps(int("7"), protocol=0), "x") == 7


def test_info_member_followed_by_padding_is_not_read_whole(tmp_path):
    """A small pickle followed by 256 MiB of zeros (deflated to ~250 kB)."""
    m = tiny_members()
    payload = outer(info_dict()) + b"\0" * (256 << 20)
    path = with_member(tmp_path / "pad.npz", "info_1", object_member(payload), m,
                       compression=zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 2 << 20
    tracemalloc.start()
    try:
        with pytest.raises(BundleError, match="info_1"):
            load_bundle(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 40 << 20


# ------------------------------------------------------------ npz edge cases


def _img_header(shape, descr="|u1"):
    return {"descr": descr, "fortran_order": False, "shape": shape}


@pytest.mark.parametrize("shape,match", [
    ((24, -18, 3), "negative"),
    ((2**32, 2**32, 3), "implausible size"),  # np.prod wraps to 0 here
    ((2**62, 4, 1), "implausible size"),
    ((0, 2**64, 3), "implausible size"),  # zero bytes, but numpy's reshape would raise
    ((200000, 200000, 3), "truncated or inconsistent"),
])
def test_npy_header_shapes_checked_before_allocating(tmp_path, shape, match):
    path = with_member(tmp_path / "h.npz", "img_0", npy_bytes(_img_header(shape), b"\0" * 100))
    tracemalloc.start()
    try:
        with pytest.raises(BundleError, match=f"img_0: .*{match}"):
            load_bundle(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 20 << 20


def test_deflate_bomb_member_is_refused_by_size(tmp_path):
    """A 5 MB-ish file whose depth member inflates beyond the member cap."""
    from hndr_classic.bundle.npz import MAX_MEMBER_BYTES

    n = MAX_MEMBER_BYTES + (1 << 20)
    data = npy_bytes({"descr": "<f4", "fortran_order": False, "shape": (n // 4,)}, b"\0" * n)
    path = with_member(tmp_path / "bomb.npz", "depth_0", data, compression=zipfile.ZIP_DEFLATED)
    del data
    assert path.stat().st_size < 4 << 20
    with pytest.raises(BundleError, match="depth_0: member of .* exceeds the limit"):
        load_bundle(path)


def test_zero_sized_images_and_depth_are_refused(tmp_path):
    m = tiny_members()
    for i in range(3):
        m[f"depth_{i}"] = np.zeros((0, 6), np.float32)
        m[f"conf_{i}"] = np.zeros((0, 6), np.uint8)
    with pytest.raises(BundleError, match="at least 2x2"):
        load_bundle(save_members(tmp_path / "z.npz", m))


def test_non_ascii_digit_member_name(tmp_path):
    m = tiny_members()
    m["img_\u00b2"] = m["img_0"]
    # '²'.isdigit() is True, int('²') raises: must not crash, not counted as a frame
    with load_bundle(save_members(tmp_path / "sq.npz", m)) as b:
        assert b.num_frames == 3


@pytest.mark.parametrize("how", ["bzip2", "lzma", "encrypted"])
def test_unsupported_compression_and_encrypted_members(tmp_path, how):
    m = tiny_members()
    path = tmp_path / f"{how}.npz"
    comp = {"bzip2": zipfile.ZIP_BZIP2, "lzma": zipfile.ZIP_LZMA}.get(how, zipfile.ZIP_STORED)
    write_zip(path, m, compression=comp)
    if how == "encrypted":  # set the 'encrypted' flag bit of every central-directory entry
        data = bytearray(path.read_bytes())
        pos = data.find(b"PK\x01\x02")
        while pos >= 0:
            data[pos + 8] |= 1
            pos = data.find(b"PK\x01\x02", pos + 4)
        path.write_bytes(bytes(data))
    match = "encrypted" if how == "encrypted" else "unsupported zip compression"
    with pytest.raises(BundleError, match=match) as exc:
        load_bundle(path)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("header", [
    "{'descr': 'xyz', 'fortran_order': False, 'shape': (2,)}",
    "{'descr': [('a', 'O')], 'fortran_order': False, 'shape': (2,)}",
    "{'descr': '<f4', 'fortran_order': False}",
    "not a dict at all",
    "oops",
    "{'descr': '<f4', 'fortran_order': False, 'shape': (2,), " + "'x': 1, " * 3000 + "}",
])
def test_numpy_header_errors_are_one_line(tmp_path, header):
    path = with_member(tmp_path / "h.npz", "depth_0", npy_bytes(header, b"\0" * 8))
    with pytest.raises(BundleError, match="depth_0") as exc:
        load_bundle(path)
    msg = str(exc.value)
    assert "\n" not in msg and "allow_pickle" not in msg
    # the same file, the same message: numpy's parser names an object by its address
    assert " at 0x" not in msg


def test_corrupt_zip_directory_is_one_line(tmp_path):
    good = save_members(tmp_path / "g.npz", tiny_members())
    data = bytearray(good.read_bytes())
    end = data.rfind(b"PK\x05\x06")
    data[end + 10:end + 12] = b"\xff\xff"  # entry count
    data[end + 16:end + 20] = b"\xff\xff\xff\x7f"  # directory offset
    bad = tmp_path / "dir.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(BundleError) as exc:
        load_bundle(bad)
    assert "\n" not in str(exc.value)


# --------------------------------------------------------- implausible geometry


def _set_info(path, i, **fields):
    m = tiny_members()
    d = dict(m[f"info_{i}"].item())
    d.update(fields)
    arr = np.empty((), dtype=object)
    arr[()] = d
    m[f"info_{i}"] = arr
    return save_members(path, m)


def test_translation_and_focal_length_bounds(tmp_path):
    T = info_dict()["world_to_camera"].astype(np.float64)
    T[:3, 3] = [1e30, 0, 0]
    with pytest.raises(BundleError, match="info_1: 'world_to_camera' translation"):
        load_bundle(_set_info(tmp_path / "t.npz", 1, world_to_camera=T))
    K = info_dict()["intrinsics"].astype(np.float64)
    K[0, 0] = 1e30
    with pytest.raises(BundleError, match="info_2: 'intrinsics' has a focal length"):
        load_bundle(_set_info(tmp_path / "k.npz", 2, intrinsics=K))
    with pytest.raises(BundleError, match="timestamp"):
        load_bundle(_set_info(tmp_path / "ts.npz", 1, timestamp=1e300))
    with pytest.raises(BundleError, match="not numeric"):  # int too large for float64
        load_bundle(_set_info(tmp_path / "big.npz", 1, euler_angles=[10**400, 0, 0]))


def test_samplers_map_non_finite_coordinates_to_the_border():
    from hndr_classic.geometry.sampling import bilinear_interpolate, bilinear_interpolate_grad

    img = np.arange(20, dtype=np.float32).reshape(4, 5)
    u = np.array([np.nan, np.inf, -np.inf, 1e30, 2.5], np.float32)
    v = np.array([1.0, np.nan, 2.0, -1e30, 1.5], np.float32)
    val = bilinear_interpolate(img, u, v)
    assert np.isfinite(val).all()
    assert val[0] == img[1, 0] and val[1] == img[0, 4] and val[3] == img[0, 4]
    val2, gu, gv = bilinear_interpolate_grad(img, u, v)
    assert np.array_equal(val, val2) and np.isfinite(gu).all() and np.isfinite(gv).all()


def test_phone_depth_of_1e30_is_masked_not_used(tmp_path, capsys):
    m = tiny_members()
    d = m["depth_1"].copy()
    d[:2] = 1e30
    m["depth_1"] = d
    path = save_members(tmp_path / "far.npz", m)
    with pytest.warns(UserWarning, match="masked 12"):
        with load_bundle(path) as b:
            assert np.nanmax(b.depths) < 1.0
    m["depth_2"] = np.full_like(d, 1e30)
    with pytest.raises(BundleError, match="depth_2: no valid depth"):
        load_bundle(save_members(tmp_path / "far2.npz", m))


def test_frames_range_is_clamped_before_building():
    from hndr_classic.lidar import parse_frame_spec

    tracemalloc.start()
    try:
        assert parse_frame_spec("1:100000000000", 5) == [1, 2, 3, 4]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    assert parse_frame_spec("100000000000:", 5) == []
    with pytest.raises(HndrError, match="negative"):
        parse_frame_spec("-3:2", 5)


def test_zavg_refuses_empty_frame_selection_like_classic(tmp_path, capsys):
    path = save_members(tmp_path / "b.npz", tiny_members())
    rc, _, err = run_main(capsys, "refine", path, "--method", "zavg", "--frames", "7:9",
                          "--out", tmp_path / "o.npz", "--quiet")
    assert rc == 2 and "no query frame selected" in err
    assert not (tmp_path / "o.npz").exists()


# ---------------------------------------------------------------- data safety


def test_out_equal_to_input_is_refused(tmp_path, capsys):
    path = save_members(tmp_path / "x.npz", tiny_members())
    before = path.read_bytes()
    rc, _, err = run_main(capsys, "refine", path, "--method", "zavg", "--out", path, "--quiet")
    assert rc == 2 and "input of this command" in err
    # the same file through a symlink and a hard link
    (tmp_path / "link.npz").symlink_to(path)
    os.link(path, tmp_path / "hard.npz")
    for other in ("link.npz", "hard.npz"):
        rc, _, err = run_main(capsys, "refine", path, "--method", "zavg",
                              "--out", tmp_path / other, "--quiet")
        assert rc == 2 and "refusing to overwrite" in err, other
    assert path.read_bytes() == before


def test_import_app_never_writes_outside_out(tmp_path, capsys):
    from hndr_classic.capture import app_import as ai
    from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE

    root = tmp_path / "ROOT-poses"
    (root / "sub").mkdir(parents=True)
    info = {"timestamp": 1.0, "euler_angles": np.zeros(3), "world_pose": np.eye(4),
            "intrinsics": IPHONE12PRO_K_LANDSCAPE, "world_to_camera": np.eye(4)}
    # a pose-only recording folder, reached as ROOT-poses/sub/..
    for i in range(2):
        (root / f"info{i}.bin").write_bytes(ai.format_header({**info, "timestamp": 1.0 + i}))
    out = tmp_path / "OUT"
    sentinel = out / "info_bundle.npz"
    out.mkdir()
    sentinel.write_bytes(b"keep me")
    rc, _, err = run_main(capsys, "import-app", root / "sub" / "..", "--out", out / "inner",
                          "--quiet")
    assert rc == 0, err
    assert sentinel.read_bytes() == b"keep me"
    written = [p.relative_to(out) for p in out.rglob("*") if p.is_file()]
    assert set(written) == {Path("info_bundle.npz"), Path("inner/ROOT-poses/info_bundle.npz")}
    assert ai.safe_folder_name("..") == "bundle" and ai.safe_folder_name("a/b\n") == "a_b_"


def test_import_app_all_nan_depth_is_refused(tmp_path, capsys):
    from hndr_classic.capture import app_import as ai
    from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE

    rec = tmp_path / "raw" / "nanrec"
    rec.mkdir(parents=True)
    info = {"timestamp": 1.0, "euler_angles": np.zeros(3), "world_pose": np.eye(4),
            "intrinsics": IPHONE12PRO_K_LANDSCAPE, "world_to_camera": np.eye(4)}
    img = np.zeros((1920, 1440, 3), np.uint8)
    for i in range(2):
        fi = {**info, "timestamp": 1.0 + i}
        (rec / f"image{i}.bin").write_bytes(ai.encode_image(img))
        (rec / f"depth{i}.bin").write_bytes(
            ai.encode_depth(fi, np.full((256, 192), np.nan if i else 1.0, np.float32)))
        (rec / f"conf{i}.bin").write_bytes(ai.encode_conf(np.zeros((256, 192), np.uint8)))
    # a non-ASCII digit in a frame name sorts without crashing
    assert ai.natural_key("image\u00b2") == ["image\u00b2"]
    out = tmp_path / "out"
    rc, _, err = run_main(capsys, "import-app", tmp_path / "raw", "--out", out, "--quiet",
                          "--no-preview")
    assert rc == 2 and "depth1.bin: no valid depth value" in err
    assert not list(out.rglob("*.npz")) and not list(out.rglob(".*"))


def test_sigterm_and_sighup_leave_no_temp_file(tmp_path):
    for sig in (signal.SIGTERM, signal.SIGHUP):
        out = tmp_path / f"s{int(sig)}" / "b.npz"
        env = dict(os.environ, PYTHONPATH=str(REPO))
        proc = subprocess.Popen(
            [sys.executable, "-m", "compare.cli", "synth", "--scene", "tabletop",
             "--frames", "120", "--scale", "2", "--out", str(out), "--no-progress"],
            cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
        t0 = time.time()
        while time.time() - t0 < 60 and not (out.parent.exists() and list(out.parent.iterdir())):
            time.sleep(0.05)
        assert out.parent.exists() and list(out.parent.iterdir()), "no temp file appeared"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + int(sig), err
        assert f"terminated by signal {int(sig)}" in err
        assert list(out.parent.iterdir()) == []


def test_newline_in_file_name_cannot_forge_lines(tmp_path):
    bad = tmp_path / "a\nhndr inspect: error: forged.npz"
    bad.write_bytes(b"not a zip")
    r = run_cli("inspect", bad)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "\\n" in r.stderr


# ---------------------------------------------------- OSError and config errors


def test_os_errors_are_one_line(tmp_path, capsys):
    bundle = save_members(tmp_path / "b.npz", tiny_members())
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("x")
    cases = [
        ["refine", bundle, "--out", tmp_path / "adir", "--quiet"],
        ["refine", bundle, "--out", tmp_path / "afile" / "o.npz", "--quiet"],
        ["refine", bundle, "--out", tmp_path / ("n" * 300 + ".npz"), "--quiet"],
        ["refine", bundle, "--out", "", "--quiet"],
        ["refine", bundle, "--out", tmp_path / "o.npz", "--save-png", tmp_path / "afile",
         "--quiet"],
        ["shake", bundle, "--out", tmp_path / "afile"],
        ["compare", bundle, "--methods", "zavg", "--out", tmp_path / "afile", "--no-report",
         "--quiet", "--in-process"],
        ["refine", bundle, "--method", "classic", "--config", tmp_path / "adir", "--quiet",
         "--out", tmp_path / "c.npz"],
        ["inspect", tmp_path / ("n" * 5000)],
    ]
    if os.geteuid() != 0:  # root ignores permissions
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        cases.append(["refine", bundle, "--out", ro / "o.npz", "--quiet"])
    for argv in cases:
        rc, _, err = run_main(capsys, *argv)
        assert rc == 2, (argv, err)
        assert err.count("\n") == 1 and "error:" in err and "Traceback" not in err, (argv, err)


def test_work_dir_that_is_a_file(tmp_path, capsys):
    pytest.importorskip("torch")
    bundle = save_members(tmp_path / "b.npz", tiny_members())
    (tmp_path / "afile").write_text("x")
    rc, _, err = run_main(capsys, "refine", bundle, "--method", "neural", "--preset", "quick",
                          "--work-dir", tmp_path / "afile", "--out", tmp_path / "o.npz",
                          "--quiet")
    assert rc == 2 and err.count("\n") == 1, err


@pytest.mark.parametrize("content,match", [
    (b"\xff\xfe{\x00}\x00", "UTF-16"),
    (b'{"alpha": 0.1, "x": "\xe9"}', "not UTF-8"),
    (b'{"alpha": ' + b"9" * 5000 + b"}", "not valid JSON"),
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply|not valid JSON"),
    (b'{"iterations": [1000000000]}', "iterations"),
    (b'{"smooth_weight": 1e308}', "smooth_weight: must be <="),
    (b'{"patch_size": 100001}', "patch_size: must be <="),
    (b'{"search_candidates": 100000000}', "search_candidates: must be <="),
    (b'{"search_window_px": 1e9}', "search_window_px"),
    (b'{"alpha": Infinity}', "alpha"),
])
def test_classic_config_parse_failures_and_upper_bounds(tmp_path, content, match):
    from hndr_classic.explicit.config import load_config

    p = tmp_path / "c.json"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=match) as exc:
        load_config(p)
    assert "\n" not in str(exc.value)


def test_evaluate_detects_zip_by_content_and_refuses_empty(tmp_path, capsys):
    path = save_members(tmp_path / "b.npz", tiny_members())
    rc, _, err = run_main(capsys, "refine", path, "--out", tmp_path / "r.npz", "--quiet")
    assert rc == 0, err
    os.replace(tmp_path / "r.npz", tmp_path / "depth.bin")
    rc, out, err = run_main(capsys, "evaluate", path, tmp_path / "depth.bin", "--json")
    assert rc == 0, err
    assert json.loads(out)["pe_frames"] == 2
    np.save(tmp_path / "empty.npy", np.zeros((0, 0), np.float32))
    rc, _, err = run_main(capsys, "evaluate", path, tmp_path / "empty.npy")
    assert rc == 2 and "empty" in err
    np.save(tmp_path / "mm.npy", np.full((24, 18), 400, np.uint16))
    with pytest.warns(UserWarning, match="millimetres"):
        rc, _, err = run_main(capsys, "evaluate", path, tmp_path / "mm.npy", "--json")
    assert rc == 0
    (tmp_path / "junk.npy").write_bytes(b"hello")
    rc, _, err = run_main(capsys, "evaluate", path, tmp_path / "junk.npy")
    assert rc == 2 and "neither" in err


# -------------------------------------------------------------- neural checkpoints


@pytest.fixture(scope="module")
def neural_bundle(tmp_path_factory):
    pytest.importorskip("torch")
    from hndr_neural.synthetic import make_planes_bundle

    path = tmp_path_factory.mktemp("nb") / "small.npz"
    make_planes_bundle(path, num_frames=3, image_shape=(48, 36), depth_shape=(32, 24),
                       baseline_mm=20.0, seed=5)
    return load_bundle(path)


def test_structurally_bad_checkpoints_on_resume(neural_bundle, tmp_path):
    import torch

    from hndr_classic.result import RefineRequest
    from hndr_neural.api import prepare_trainer
    from hndr_neural.train import CHECKPOINT_NAME

    fast = {"num_samples": 256, "num_threads": 1, "epochs": 1}
    work = tmp_path / "run"
    req = RefineRequest(preset="quick", overrides=fast, progress=False, work_dir=str(work))
    tr, _ = prepare_trainer(neural_bundle, req)
    tr.save_checkpoint()
    good = torch.load(work / CHECKPOINT_NAME, weights_only=True)
    name = next(iter(good["model"]))

    def bad_variants():
        yield "list", "is a list", [1, 2]
        yield "no model", "lacks model", {k: v for k, v in good.items() if k != "model"}
        yield "epoch", "epoch", {**good, "epoch": 1.5}
        wrong = dict(good["model"])
        wrong[name] = torch.zeros(3, 3, 3)
        yield "shape", "does not fit", {**good, "model": wrong}
        nan = {k: v.clone() for k, v in good["model"].items()}
        nan[name] = torch.full_like(nan[name], float("nan"))
        yield "nan", "NaN", {**good, "model": nan}

    for label, match, state in bad_variants():
        torch.save(state, work / CHECKPOINT_NAME)
        with pytest.raises(HndrError, match=match) as exc:
            prepare_trainer(neural_bundle, RefineRequest(
                preset="quick", overrides=fast, progress=False, work_dir=str(work),
                resume=True))
        assert "\n" not in str(exc.value), label


def test_all_nan_result_is_not_written(tmp_path, capsys, monkeypatch):
    from compare import methods
    from hndr_classic.result import DepthResult

    path = save_members(tmp_path / "b.npz", tiny_members())
    spec = methods.get_method("zavg")

    def nan_method(bundle, request):
        shape = bundle.image_shape
        return DepthResult(np.full(shape, np.nan), np.zeros(shape), "zavg", 0.0)

    monkeypatch.setattr(type(spec), "load", lambda self: nan_method)
    rc, _, err = run_main(capsys, "refine", path, "--out", tmp_path / "o.npz", "--quiet")
    assert rc == 2 and "NaN or infinite everywhere" in err
    assert not (tmp_path / "o.npz").exists()


# ------------------------------------------------------------------- compare


def test_compare_records_a_crafted_bundle_as_failed_and_finishes_the_others(tmp_path):
    good = save_members(tmp_path / "good.npz", tiny_members(seed=1))
    good2 = save_members(tmp_path / "good2.npz", tiny_members(seed=2))
    d = info_dict()
    d["euler_angles"] = crafted_array((1000,), object, [1.0])
    crafted = with_member(tmp_path / "crafted.npz", "info_1", object_member(outer(d)))
    out = tmp_path / "cmp"
    r = run_cli("compare", good, crafted, good2, "--methods", "zavg", "--out", out, "--quiet",
                timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert set(res["bundles"]) == {"good", "good2"}
    assert "refusing" in res["failed_bundles"]["crafted"]["error"]
    assert all(res["runs"][rid]["status"] == "ok" for rid in
               (res["main"]["good"]["zavg"], res["main"]["good2"]["zavg"]))
    table = (out / "table.md").read_text()
    assert "failed validation" in table and "crafted" in table
    report = (out / "report.html").read_text()
    assert "failed validation" in report and "crafted" in report


def test_validation_child_crash_is_recorded(tmp_path, monkeypatch):
    """A bundle whose validation kills the process (simulated by a bundle path the
    child's describe_bundle turns into os._exit) does not take the others down."""
    from compare.harness import describe_bundles_isolated

    good = save_members(tmp_path / "good.npz", tiny_members())
    out = describe_bundles_isolated([good, tmp_path / "missing.npz", good])
    assert isinstance(out[0], dict) and isinstance(out[2], dict)
    assert "file not found" in out[1]
    # a real crash: a directory named .npz makes describe fail cleanly, so kill the
    # child on purpose through a file the loader reads as a FIFO (blocks) with timeout
    fifo = tmp_path / "fifo.npz"
    os.mkfifo(fifo)
    out = describe_bundles_isolated([good, fifo, good], timeout_s=5)
    assert isinstance(out[0], dict) and isinstance(out[2], dict)
    assert out[1].startswith("validation crashed") or "not a file" in out[1]


# ------------------------------------------------------- property-based reader test

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_DESCRS = ["|u1", "<f4", ">f4", "<f8", "<i8", "|b1", "<U4", "|O", "|V8", "<c16", "xyz",
           "[('a', '<f4')]"]
_dims = st.one_of(st.integers(-3, 40), st.sampled_from([0, 2**31, 2**32, 2**62, 2**64]))
_BASE = tiny_members()
_BASE_PICKLE = outer(_BASE["info_1"].item())
_OPCODES = [bytes([c]) for c in b"()]}.0GJKMNQRXabcdehjlopqrstu"
            b"\x80\x81\x85\x86\x87\x88\x89\x8a\x8b\x8c\x8d\x8e\x8f\x92\x93\x94\x95\x96"]


@st.composite
def npy_member(draw):
    descr = draw(st.sampled_from(_DESCRS))
    shape = tuple(draw(st.lists(_dims, max_size=4)))
    header = (f"{{'descr': {descr if descr.startswith('[') else repr(descr)}, "
              f"'fortran_order': {draw(st.booleans())}, 'shape': {shape!r}, }}")
    payload = draw(st.binary(max_size=2048))
    version = draw(st.sampled_from([(1, 0), (2, 0), (3, 0), (9, 9)]))
    return npy_bytes(header, payload, version)


@st.composite
def pickle_member(draw):
    kind = draw(st.sampled_from(["mutate", "opcodes", "truncate"]))
    data = bytearray(_BASE_PICKLE)
    if kind == "mutate":
        for _ in range(draw(st.integers(1, 8))):
            pos = draw(st.integers(0, len(data) - 1))
            data[pos] = draw(st.integers(0, 255))
    elif kind == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    else:
        ops = draw(st.lists(st.sampled_from(_OPCODES) | st.binary(min_size=1, max_size=9),
                            max_size=60))
        data = bytearray(b"\x80\x02" + b"".join(ops) + b".")
    return object_member(bytes(data))


@st.composite
def crafted_bundle(draw):
    m = dict(_BASE)
    raw = {}
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(["img_0", "img_2", "depth_0", "depth_1", "conf_2",
                                    "num_frames", "gt_depth", "scene_name", "info_0",
                                    "info_1", "img_\u00b2", "info_x"]))
        m.pop(key, None)
        raw[key] = draw(pickle_member() if key.startswith("info") else npy_member())
    comp = draw(st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED]))
    return m, raw, comp


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(case=crafted_bundle())
def test_reader_property_every_outcome_is_a_valid_bundle_or_one_hndr_error(tmp_path, case):
    m, raw, comp = case
    path = write_zip(tmp_path / "p.npz", m, compression=comp, raw=raw)
    tracemalloc.start()
    try:
        try:
            b = load_bundle(path, warn=False)
        except HndrError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg
        else:
            with b:  # a bundle that loads is consistent
                assert b.num_frames == len(b.infos) == b.T_cam_from_world.shape[0]
                assert np.isfinite(b.T_cam_from_world).all() and np.isfinite(b.K).all()
                assert b.depths.shape == (b.num_frames, *b.depth_shape)
                for i in range(b.num_frames):
                    try:
                        assert b.image(i).shape == (*b.image_shape, 3)
                    except HndrError:
                        pass
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 << 20
