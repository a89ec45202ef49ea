"""Bad-input sweep of the ``hndr`` CLI (issue 10): crafted and careless inputs, each
run as a subprocess under a 3 GiB address-space limit, classified by outcome.

Outcomes
--------
``ok``       the expected result: a clean one-line error (exit 2, no traceback) where
             the input is bad, exit 0 where it is fine (optionally with a warning the
             case asks for), and every file check passed;
``crash``    a traceback, a signal, an out-of-memory kill, a timeout, or a multi-line
             error;
``wrong``    ran without crashing but did the wrong thing: exit 0 on input that must be
             refused, a destroyed input, a file written outside ``--out``, a missing
             warning, a temp file left behind.

Usage::

    python compare/scripts/bad_input_sweep.py [--code DIR] [--json FILE] [-k SUBSTR]

``--code`` is the checkout whose ``hndr`` is swept (default: this one), so the same
cases can be run against an older branch for a before/after count. Self-contained: the
crafted files are built here with numpy and zipfile only.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import pickle
import resource
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MEM_LIMIT = 3 << 30
REPO = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------- crafting


def rigid(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def members(num_frames=3, H=24, W=18, h=8, w=6, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 8.5], [0, 0, 1]], np.float32)
    m = {"num_frames": np.array(num_frames)}
    for i in range(num_frames):
        T = rigid(rot_y(0.3 + 0.01 * i), [0.002 * i, 0.1, 0.5])
        info = np.empty((), dtype=object)
        info[()] = {"timestamp": i / 60.0, "euler_angles": np.zeros(3, np.float32),
                    "world_pose": np.linalg.inv(T).astype(np.float32), "intrinsics": K,
                    "world_to_camera": T.astype(np.float32)}
        m[f"img_{i}"] = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        m[f"depth_{i}"] = (0.4 + 0.01 * rng.random((h, w))).astype(np.float32)
        m[f"conf_{i}"] = np.full((h, w), 2, np.uint8)
        m[f"info_{i}"] = info
    return m


def npy_bytes(header, payload=b"", version=(1, 0)) -> bytes:
    text = header if isinstance(header, str) else repr(header)
    text = text + " " * ((64 - (len(text) + 11) % 64) % 64) + "\n"
    raw = text.encode("latin1")
    if version == (1, 0):
        return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(raw)) + raw + payload
    return b"\x93NUMPY" + bytes(version) + struct.pack("<I", len(raw)) + raw + payload


def object_member(pk: bytes) -> bytes:
    return npy_bytes({"descr": "|O", "fortran_order": False, "shape": ()}, pk)


def write_zip(path, m: dict, raw: dict | None = None, compression=zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for k, v in m.items():
            if raw and k in raw:
                continue
            buf = io.BytesIO()
            np.save(buf, v, allow_pickle=v.dtype.hasobject)
            zf.writestr(k + ".npy", buf.getvalue())
        for k, data in (raw or {}).items():
            zf.writestr(k + ".npy", data)
    return Path(path)


class Reduce:
    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


_NP_CORE = getattr(np, "_core", None)
_RECON = _NP_CORE and _NP_CORE.multiarray._reconstruct


def crafted_array(shape, dtype, data):
    return Reduce(_RECON, (np.ndarray, (0,), b"b"), (1, shape, np.dtype(dtype), False, data))


def outer(obj) -> bytes:
    a = np.empty((), dtype=object)
    a[()] = obj
    return pickle.dumps(a, protocol=2)


def info(i=1, **fields):
    d = dict(members()[f"info_{i}"].item())
    d.update(fields)
    return d


def tuple_dag(levels=30) -> bytes:
    key = b"euler_angles"
    out = [b"\x80\x02}", b"X" + struct.pack("<I", len(key)) + key,
           b"G" + struct.pack(">d", 1.0), b"q\x00", b"h\x00", b"\x86", b"q\x01", b"0"]
    for k in range(1, levels):
        out += [b"h" + bytes([k]), b"h" + bytes([k]), b"\x86", b"q" + bytes([k + 1]), b"0"]
    inner = b"".join(out) + b"h" + bytes([levels]) + b"s."
    return inner


def with_info(path, pk: bytes, key="info_1", compression=zipfile.ZIP_STORED):
    return write_zip(path, members(), {key: object_member(pk)}, compression)


def with_member(path, key, data: bytes, compression=zipfile.ZIP_STORED):
    return write_zip(path, members(), {key: data}, compression)


def hdr(shape, descr="|u1"):
    return {"descr": descr, "fortran_order": False, "shape": shape}


def set_cd_flag(path):
    data = bytearray(Path(path).read_bytes())
    pos = data.find(b"PK\x01\x02")
    while pos >= 0:
        data[pos + 8] |= 1
        pos = data.find(b"PK\x01\x02", pos + 4)
    Path(path).write_bytes(bytes(data))
    return path


def raw_recording(folder: Path, depth_fill=None, pose_only=False, n=2):
    """Raw app recording files, built with the project's own encoder (loaded from
    the checkout being swept, in a subprocess, so the sweep stays self-contained)."""
    folder.mkdir(parents=True, exist_ok=True)
    script = f"""
import numpy as np, sys
from pathlib import Path
from hndr_classic.capture import app_import as ai
from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE as K
f = Path({str(folder)!r})
for i in range({n}):
    info = {{"timestamp": 1.0 + i, "euler_angles": np.zeros(3), "world_pose": np.eye(4),
             "intrinsics": K, "world_to_camera": np.eye(4)}}
    if {pose_only}:
        (f / f"info{{i}}.bin").write_bytes(ai.format_header(info))
        continue
    fill = float({str(depth_fill)!r}) if {depth_fill is not None} else None
    d = np.full((256, 192), 1.0 if (fill is None or i == 0) else fill, np.float32)
    (f / f"image{{i}}.bin").write_bytes(ai.encode_image(np.zeros((1920, 1440, 3), np.uint8)))
    (f / f"depth{{i}}.bin").write_bytes(ai.encode_depth(info, d))
    (f / f"conf{{i}}.bin").write_bytes(ai.encode_conf(np.zeros((256, 192), np.uint8)))
"""
    subprocess.run([sys.executable, "-c", script], check=True, cwd=REPO)


# ------------------------------------------------------------------- cases


@dataclass
class Case:
    name: str
    argv: list
    expect: str = "error"          # "error" (exit 2) or "ok" (exit 0)
    warn: str | None = None        # substring the stderr must contain
    keep: list = field(default_factory=list)      # files that must be unchanged
    inside: Path | None = None     # folder outside which nothing may be written
    signal_after: str | None = None  # send SIGTERM/SIGHUP once a temp file appears
    watch: Path | None = None


def build_cases(d: Path) -> list[Case]:
    cases: list[Case] = []
    good = write_zip(d / "good.npz", members(seed=1))
    good2 = write_zip(d / "good2.npz", members(seed=2))

    bundles = {
        "obj-array-1000": with_info(d / "seg1000.npz", outer(info(euler_angles=crafted_array(
            (1000,), object, [1.0])))),
        "obj-array-2": with_info(d / "seg2.npz", outer(info(euler_angles=crafted_array(
            (2,), object, [1.0])))),
        "obj-array-nested": with_info(d / "objn.npz", outer(info(euler_angles=crafted_array(
            (3,), object, [1.0, 2.0, 3.0])))),
        "array-data-short": with_info(d / "short.npz", outer(info(euler_angles=crafted_array(
            (3,), np.float32, b"\0" * 5)))),
        "array-shape-negative": with_info(d / "neg.npz", outer(info(euler_angles=crafted_array(
            (-1,), np.float32, b"")))),
        "array-shape-overflow": with_info(d / "ovf.npz", outer(info(euler_angles=crafted_array(
            (2**62, 4), np.float32, b"")))),
        "tuple-dag-2^30": with_info(d / "dag.npz", tuple_dag(30)),
        "bytes(10**9)": with_info(d / "bytes.npz", outer(info(x=Reduce(bytes, (10**9,))))),
        "deep-nesting": with_info(d / "deep.npz", b"\x80\x02" + b"]" * 100000 + b"." ),
        "memo-index-2^31": with_info(d / "memo.npz", b"\x80\x02K\x01r\xff\xff\xff\x7f."),
        "info-pad-256MiB": with_info(d / "pad.npz", outer(info()) + b"\0" * (256 << 20),
                                     compression=zipfile.ZIP_DEFLATED),
        "global-os.system": with_info(d / "evil.npz", outer(Reduce(os.system, ("true",)))),
        "hdr-negative-dim": with_member(d / "hneg.npz", "img_0",
                                        npy_bytes(hdr((24, -18, 3)), b"\0" * 100)),
        "hdr-prod-wraps": with_member(d / "hwrap.npz", "img_0",
                                      npy_bytes(hdr((2**32, 2**32, 3)), b"\0" * 100)),
        "hdr-prod-wraps-2": with_member(d / "hwrap2.npz", "img_0",
                                        npy_bytes(hdr((2**62, 4, 1)), b"\0" * 100)),
        "hdr-huge-declared": with_member(d / "hhuge.npz", "img_0",
                                         npy_bytes(hdr((20000, 20000, 3)), b"\0" * 100)),
        "hdr-5MB-declares-1.5GB": with_member(
            d / "h15.npz", "depth_0",
            npy_bytes(hdr((20000, 20000), "<f4"), b"\0" * (5 << 20)),
            compression=zipfile.ZIP_DEFLATED),
        "hdr-zero-dims": write_zip(d / "zero.npz", {**members(), **{
            f"{k}_{i}": np.zeros((0, 6), np.float32 if k == "depth" else np.uint8)
            for i in range(3) for k in ("depth", "conf")}}),
        "hdr-bad-descr": with_member(d / "hdescr.npz", "depth_0", npy_bytes(
            "{'descr': 'xyz', 'fortran_order': False, 'shape': (2,)}", b"\0" * 8)),
        "hdr-object-field": with_member(d / "hobj.npz", "depth_0", npy_bytes(
            "{'descr': [('a', 'O')], 'fortran_order': False, 'shape': (2,)}", b"\0" * 16)),
        "hdr-not-a-dict": with_member(d / "hnd.npz", "depth_0", npy_bytes("oops", b"")),
        "hdr-too-long": with_member(d / "hlong.npz", "depth_0", npy_bytes(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2,), "
            + "'x': 1, " * 3000 + "}", b"\0" * 8)),
        "hdr-4GB-length": with_member(d / "h4g.npz", "depth_0",
                                      b"\x93NUMPY\x02\x00\xff\xff\xff\xff" + b"{" * 64),
        "hdr-version-9": with_member(d / "hv9.npz", "depth_0",
                                     npy_bytes(hdr((8, 6), "<f4"), b"\0" * 192, (9, 0))),
        "name-non-ascii-digit": write_zip(d / "sq.npz", {**members(),
                                                         "img_\u00b2": members()["img_0"]}),
        "zip-bzip2": write_zip(d / "bz.npz", members(), compression=zipfile.ZIP_BZIP2),
        "zip-lzma": write_zip(d / "lz.npz", members(), compression=zipfile.ZIP_LZMA),
        "zip-encrypted": set_cd_flag(write_zip(d / "enc.npz", members())),
        "zip-truncated": None,
        "pose-translation-1e30": with_info(d / "t30.npz", outer(info(world_to_camera=rigid(
            rot_y(0.3), [1e30, 0, 0]).astype(np.float32)))),
        "intrinsics-focal-1e30": with_info(d / "f30.npz", outer(info(intrinsics=np.array(
            [[1e30, 0, 11.5], [0, 1e30, 8.5], [0, 0, 1]], np.float32)))),
        "timestamp-1e300": with_info(d / "ts.npz", outer(info(timestamp=1e300))),
        "euler-int-10**400": with_info(d / "int400.npz", outer(info(euler_angles=[10**400, 0, 0]))),
        "depth-all-1e30": write_zip(d / "d30.npz", {**members(), "depth_1": np.full(
            (8, 6), 1e30, np.float32)}),
    }
    data = good.read_bytes()
    (d / "trunc.npz").write_bytes(data[: len(data) // 2])
    bundles["zip-truncated"] = d / "trunc.npz"
    cdir = bytearray(data)
    end = cdir.rfind(b"PK\x05\x06")
    cdir[end + 16:end + 20] = b"\xff\xff\xff\x7f"
    (d / "cdir.npz").write_bytes(bytes(cdir))
    bundles["zip-bad-directory"] = d / "cdir.npz"

    for name, path in bundles.items():
        ok = name in ("name-non-ascii-digit",)
        cases.append(Case(f"inspect {name}", ["inspect", path], "ok" if ok else "error",
                          keep=[path]))
        cases.append(Case(f"refine {name}", ["refine", path, "--out", d / f"o_{name}.npz",
                                             "--quiet"], "ok" if ok else "error", keep=[path]))
    # 1e30 in some pixels: masked with a warning, result plausible
    part = members()
    part["depth_1"] = part["depth_1"].copy()
    part["depth_1"][:2] = 1e30
    far = write_zip(d / "far.npz", part)
    cases.append(Case("refine depth-some-1e30 (masked, warned)",
                      ["refine", far, "--out", d / "far_o.npz", "--quiet"], "ok", warn="masked"))

    # ------------------------------------------------------- data safety
    # on their own copies: a run that destroys its input must not spoil later cases
    victim, victim2 = (write_zip(d / f"victim{k}.npz", members(seed=1)) for k in (1, 2))
    cases.append(Case("refine --out = input", ["refine", victim, "--out", victim, "--quiet"],
                      keep=[victim]))
    (d / "link.npz").symlink_to(victim2)
    cases.append(Case("refine --out = symlink to input",
                      ["refine", victim2, "--out", d / "link.npz", "--quiet"], keep=[victim2]))
    root = d / "ROOT-poses"
    (root / "sub").mkdir(parents=True)
    raw_recording(root, pose_only=True)
    out = d / "OUT"
    out.mkdir()
    (out / "info_bundle.npz").write_bytes(b"keep me")
    cases.append(Case("import-app ROOT/sub/.. --out OUT/inner",
                      ["import-app", root / "sub" / "..", "--out", out / "inner", "--quiet"],
                      "ok", keep=[out / "info_bundle.npz"], inside=out / "inner"))
    nanroot = d / "nanraw" / "nanrec"
    raw_recording(nanroot, depth_fill=float("nan"))
    cases.append(Case("import-app all-NaN depth", ["import-app", nanroot.parent, "--out",
                                                    d / "nanout", "--quiet", "--no-preview"],
                      inside=d / "nanout"))
    for sig in ("SIGTERM", "SIGHUP"):
        sdir = d / f"synth_{sig}"
        cases.append(Case(f"synth killed by {sig}", ["synth", "--scene", "tabletop",
                                                     "--frames", "120", "--scale", "2",
                                                     "--out", sdir / "b.npz", "--no-progress"],
                          "signal", signal_after=sig, watch=sdir))
    nl = d / "a\nhndr inspect: error: forged.npz"
    nl.write_bytes(b"junk")
    cases.append(Case("file name with a newline", ["inspect", nl]))

    # ------------------------------------------------------- OSErrors
    (d / "adir").mkdir()
    (d / "afile").write_text("x")
    ro = d / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    os_cases = {
        "--out is a folder": ["refine", good, "--out", d / "adir", "--quiet"],
        "--out under a file": ["refine", good, "--out", d / "afile" / "o.npz", "--quiet"],
        "--out name too long": ["refine", good, "--out", d / ("n" * 300 + ".npz"), "--quiet"],
        "--out ''": ["refine", good, "--out", "", "--quiet"],
        "--save-png a file": ["refine", good, "--out", d / "sp.npz", "--save-png", d / "afile",
                              "--quiet"],
        "shake --out a file": ["shake", good, "--out", d / "afile"],
        "compare --out a file": ["compare", good, "--methods", "zavg", "--out", d / "afile",
                                 "--quiet", "--no-report"],
        "--work-dir a file": ["refine", good, "--method", "neural", "--preset", "quick",
                              "--work-dir", d / "afile", "--out", d / "wd.npz", "--quiet"],
        "--config a folder": ["refine", good, "--method", "classic", "--config", d / "adir",
                              "--out", d / "cf.npz", "--quiet"],
        "bundle name too long": ["inspect", d / ("n" * 5000)],
    }
    if os.geteuid() != 0:
        os_cases["read-only folder"] = ["refine", good, "--out", ro / "o.npz", "--quiet"]
    for name, argv in os_cases.items():
        cases.append(Case(name, argv, keep=[good]))

    # ------------------------------------------------------- configs
    cfgs = {
        "config UTF-16": "{}".encode("utf-16"),
        "config not UTF-8": b'{"alpha": 0.1, "x": "\xe9"}',
        "config 5000-digit int": b'{"alpha": ' + b"9" * 5000 + b"}",
        "config 100k nesting": b"[" * 100_000 + b"]" * 100_000,
        "config iterations 1e9": b'{"iterations": [1000000000]}',
        "config weight 1e308": b'{"smooth_weight": 1e308}',
        "config patch 100001": b'{"patch_size": 100001}',
        "config candidates 1e8": b'{"search_candidates": 100000000}',
        "config window 1e9": b'{"search_window_px": 1e9}',
    }
    for name, content in cfgs.items():
        p = d / f"cfg_{len(cases)}.json"
        p.write_bytes(content)
        cases.append(Case(name, ["refine", good, "--method", "classic", "--config", p,
                                 "--out", d / f"cfgo_{len(cases)}.npz", "--quiet"]))
        cases.append(Case(name + " (neural)", ["refine", good, "--method", "neural",
                                               "--config", p, "--out", d / "n.npz",
                                               "--quiet"]))

    # ------------------------------------------------------- frames / evaluate
    cases.append(Case("--frames 1:100000000000", ["refine", good, "--frames", "1:100000000000",
                                                  "--out", d / "fr.npz", "--quiet"], "ok"))
    cases.append(Case("zavg empty --frames selection", ["refine", good, "--frames", "7:9",
                                                        "--out", d / "fe.npz", "--quiet"]))
    subprocess.run([sys.executable, "-m", "compare.cli", "refine", str(good), "--out",
                    str(d / "res.npz"), "--quiet"], cwd=REPO, env=_env(None), check=False,
                   capture_output=True)
    if (d / "res.npz").exists():
        shutil.copy(d / "res.npz", d / "depth.bin")
    cases.append(Case("evaluate zip named depth.bin", ["evaluate", good, d / "depth.bin"], "ok"))
    np.save(d / "empty.npy", np.zeros((0, 0), np.float32))
    cases.append(Case("evaluate empty depth", ["evaluate", good, d / "empty.npy"]))
    np.save(d / "mm.npy", np.full((24, 18), 400, np.uint16))
    cases.append(Case("evaluate integer millimetres", ["evaluate", good, d / "mm.npy"], "ok",
                      warn="millimetres"))

    # ------------------------------------------------------- compare
    cases.append(Case("compare good crafted good2",
                      ["compare", good, bundles["obj-array-1000"], good2, "--methods", "zavg",
                       "--out", d / "cmp", "--quiet", "--no-report"], "compare"))
    return cases


# ------------------------------------------------------------------- running


def _env(code: Path | None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(code or REPO)
    return env


def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (MEM_LIMIT, MEM_LIMIT))


def _snapshot(paths):
    return {str(p): (Path(p).read_bytes() if Path(p).is_file() else None) for p in paths}


def run_case(case: Case, code: Path | None, tmp: Path) -> tuple[str, str]:
    before = _snapshot(case.keep)
    outside_before = set()
    if case.inside is not None:
        outside_before = {p for p in case.inside.parent.rglob("*")}
    cmd = [sys.executable, "-m", "compare.cli", *map(str, case.argv)]
    t0 = time.time()
    proc = subprocess.Popen(cmd, cwd=tmp, env=_env(code), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_limit)
    if case.signal_after:
        assert case.watch is not None  # signal cases always name the file to watch
        while time.time() - t0 < 120 and proc.poll() is None and not (
                case.watch.exists() and any(case.watch.iterdir())):
            time.sleep(0.05)
        proc.send_signal(getattr(signal, case.signal_after))
    try:
        out, err = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return "crash", "timeout"
    rc = proc.returncode
    if "Traceback" in err or rc < 0 or rc not in (0, 2, 128 + 15, 128 + 1):
        last = (err.strip().splitlines() or [""])[-1][:160]
        return "crash", f"rc={rc} {last}"
    errors = [ln for ln in err.splitlines() if not ln.startswith("warning:")]
    if rc == 2 and len(errors) != 1:
        return "crash", f"multi-line error ({len(errors)} lines)"
    after = _snapshot(case.keep)
    if after != before:
        return "wrong", "an input was modified"
    if case.inside is not None:
        new = {p for p in case.inside.parent.rglob("*")} - outside_before
        stray = [p for p in new if case.inside not in p.parents and p != case.inside]
        if stray:
            return "wrong", f"wrote outside --out: {stray[0].name}"
    if case.expect == "signal":
        assert case.watch is not None  # signal cases always name the file to watch
        left = list(case.watch.iterdir()) if case.watch.exists() else []
        if left:
            return "wrong", f"left {left[0].name}"
        return ("ok", f"rc={rc}") if rc != 0 else ("wrong", "finished before the signal")
    if case.expect == "compare":
        res_path = Path(case.argv[case.argv.index("--out") + 1]) / "results.json"
        if rc != 0 or not res_path.exists():
            return "wrong", f"rc={rc}: {(errors or [''])[-1][:120]}"
        res = json.loads(res_path.read_text())
        if len(res.get("bundles", {})) != 2 or not res.get("failed_bundles"):
            return "wrong", "crafted bundle not recorded as failed"
        return "ok", "2 finished, 1 failed"
    want = 0 if case.expect == "ok" else 2
    if rc != want:
        return "wrong", f"rc={rc}, expected {want}: {(errors or [''])[-1][:120]}"
    if case.warn and case.warn not in err:
        return "wrong", f"no warning containing {case.warn!r}"
    return "ok", (errors[0][:120] if errors else "exit 0")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--code", type=Path, default=None, help="checkout to sweep")
    ap.add_argument("--json", type=Path, default=None, help="write per-case outcomes")
    ap.add_argument("-k", default=None, help="only cases whose name contains this")
    ap.add_argument("-v", action="store_true", help="print every case")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="hndr_sweep_"))
    try:
        cases = build_cases(tmp)
        if args.k:
            cases = [c for c in cases if args.k in c.name]
        counts = {"ok": 0, "crash": 0, "wrong": 0}
        rows = []
        for c in cases:
            outcome, detail = run_case(c, args.code, tmp)
            counts[outcome] += 1
            rows.append({"case": c.name, "outcome": outcome, "detail": detail})
            if args.v or outcome != "ok":
                print(f"{outcome:>5}  {c.name}: {detail}", flush=True)
        print(f"{len(cases)} cases: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        if args.json:
            args.json.write_text(json.dumps({"counts": counts, "cases": rows}, indent=1))
        return 0 if counts["ok"] == len(cases) else 1
    finally:
        for p in tmp.rglob("*"):
            if p.is_dir():
                p.chmod(0o700)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
