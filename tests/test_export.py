"""``hndr export`` / ``hndr refine --export``: every file read back with a reader other
than the one that wrote it, and checked against the result ``.npz`` and the bundle."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import png  # pypng: a pure-Python PNG reader, independent of Pillow and OpenCV
import pytest
from PIL import Image

from compare.cli import main as cli_main
from compare.tiny_scene import write_tiny_bundle
from hndr_classic.atomic import write_npz
from hndr_classic.bundle import load_bundle
from hndr_classic.viz import depth_normals

PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4",
             "uint": "u4", "float": "f4", "double": "f8"}


def read_ply(path: Path) -> tuple[np.ndarray, list[str]]:
    """A minimal binary-little-endian PLY reader (vertex element only), written from the
    format's description so that the test does not read back with plyfile."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    fields, count, comments = [], None, []
    for line in header[2:]:
        parts = line.split()
        if parts[0] == "comment":
            comments.append(line[len("comment "):])
        elif parts[0] == "element":
            assert parts[1] == "vertex"
            count = int(parts[2])
        elif parts[0] == "property":
            fields.append((parts[2], "<" + PLY_TYPES[parts[1]]))
    data = np.frombuffer(raw[end:], dtype=np.dtype(fields), count=count)
    assert len(raw) == end + data.nbytes  # nothing left over
    return data, comments


def read_png16(path: Path) -> np.ndarray:
    w, h, rows, info = png.Reader(filename=str(path)).read()
    assert info["bitdepth"] == 16
    a = np.vstack([np.asarray(r, np.uint16) for r in rows])
    planes = info["planes"]
    return a.reshape(h, w, planes) if planes > 1 else a.reshape(h, w)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A tiny bundle and a result with holes, a far pixel, confidence and depth_std."""
    tmp = tmp_path_factory.mktemp("exp")
    bundle_path = write_tiny_bundle(tmp / "tiny.npz", num_frames=5)
    assert cli_main(["refine", str(bundle_path), "--method", "zavg", "--out",
                     str(tmp / "z.npz"), "--quiet"]) == 0
    with np.load(tmp / "z.npz") as z:
        depth = z["depth"].copy()
        conf = z["confidence"].copy()
    rng = np.random.default_rng(0)
    # Sub-millimetre detail, which a 1 mm PNG would round away.
    depth = depth + rng.uniform(-3e-4, 3e-4, depth.shape).astype(np.float32)
    depth[10:14, 20:30] = np.nan          # holes
    depth[40, 50] = 7.0                   # beyond 65535 x 0.1 mm
    conf = np.clip(conf * rng.uniform(0.2, 1.0, conf.shape), 0, 1).astype(np.float32)
    std = rng.uniform(1e-4, 2e-3, depth.shape).astype(np.float32)
    res = tmp / "res.npz"
    write_npz(res, depth=depth, confidence=conf, depth_std=std, method=np.array("zavg"),
              runtime_s=np.array(0.0), config=np.array("{}"))
    out = tmp / "out"
    with pytest.warns(UserWarning, match="beyond"):
        assert cli_main(["export", str(res), "--bundle", str(bundle_path), "--out", str(out),
                         "--quiet"]) == 0
    return {"bundle": bundle_path, "res": res, "out": out, "depth": depth, "conf": conf,
            "std": std, "tmp": tmp}


def test_tiff_is_lossless(case):
    for name, ref in (("depth", case["depth"]), ("confidence", case["conf"]),
                      ("depth_std", case["std"])):
        im = Image.open(case["out"] / f"{name}.tiff")  # Pillow, not tifffile
        assert im.mode == "F"
        a = np.asarray(im)
        np.testing.assert_array_equal(a, ref)  # NaN where NaN, else bit-exact


def test_depth_png_within_quantisation(case):
    side = json.loads((case["out"] / "export.json").read_text())["files"]
    scale = side["depth_png"]["scale"]
    assert scale == pytest.approx(1e-4)
    assert side["depth_png"]["saturated_pixels"] == 1
    text = Image.open(case["out"] / "depth.png").text  # the PNG's own tEXt chunks
    assert float(text["hndr:scale"]) == scale and text["hndr:quantity"] == "depth"
    units = read_png16(case["out"] / "depth.png")
    d = case["depth"].astype(np.float64)
    ok = np.isfinite(d) & (d < 65535 * scale)
    assert np.all(units[~ok] == 0) and np.all(units[ok] > 0)
    err = np.abs(units[ok] * scale - d[ok])
    assert err.max() <= scale / 2 * (1 + 1e-6)
    # the sub-millimetre detail survives: a 1 mm quantisation would have errors up to 0.5 mm
    assert err.max() < 0.06e-3
    std_units = read_png16(case["out"] / "depth_std.png")
    assert np.abs(std_units * scale - case["std"]).max() <= scale / 2 * (1 + 1e-6)
    conf = read_png16(case["out"] / "confidence.png") / 65535.0
    assert np.abs(conf - case["conf"]).max() <= 0.5 / 65535 + 1e-9


def test_png_scale_option(case, tmp_path):
    assert cli_main(["export", str(case["res"]), "--bundle", str(case["bundle"]), "--out",
                     str(tmp_path), "--format", "png", "--png-scale", "1e-3", "--quiet"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "confidence.png", "depth.png", "depth_std.png", "export.json"]
    units = read_png16(tmp_path / "depth.png")
    ok = np.isfinite(case["depth"])
    assert float(Image.open(tmp_path / "depth.png").text["hndr:scale"]) == 1e-3
    assert np.abs(units[ok] * 1e-3 - case["depth"][ok]).max() <= 0.5e-3 * (1 + 1e-6)


def test_normals_png(case):
    with load_bundle(case["bundle"]) as b:
        K = b.K[0]
    rgb = read_png16(case["out"] / "normals.png")
    assert rgb.shape == case["depth"].shape + (3,)
    undefined = np.all(rgb == 0, axis=-1)
    n = rgb / 65535.0 * 2 - 1
    ref = depth_normals(case["depth"], K)
    ok = np.all(np.isfinite(ref), axis=-1)
    np.testing.assert_array_equal(undefined, ~ok)
    assert np.abs(n[ok] - ref[ok]).max() <= 1.0 / 65535 + 1e-9
    assert np.abs(np.linalg.norm(n[ok], axis=-1) - 1).max() < 1e-4
    assert np.all(n[ok][:, 2] < 0)  # facing the camera (OpenCV z forward)


def _project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.stack([K[0, 0] * points_cam[:, 0] / points_cam[:, 2] + K[0, 2],
                     K[1, 1] * points_cam[:, 1] / points_cam[:, 2] + K[1, 2]], axis=-1)


def test_ply_camera_frame_reprojects_to_pixel_grid(case):
    v, comments = read_ply(case["out"] / "points.ply")
    assert set(v.dtype.names) >= {"x", "y", "z", "red", "green", "blue", "nx", "ny", "nz",
                                  "confidence", "sigma"}
    assert any("OpenCV" in c for c in comments)
    d = case["depth"]
    mask = np.isfinite(d)
    assert len(v) == mask.sum()
    vv, uu = np.nonzero(mask)  # row-major order
    with load_bundle(case["bundle"]) as b:
        K, img = b.K[0], b.image(0)
    xyz = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64)
    uv = _project(xyz, K)
    assert np.abs(uv[:, 0] - uu).max() < 1e-3 and np.abs(uv[:, 1] - vv).max() < 1e-3
    np.testing.assert_allclose(v["z"], d[mask], rtol=1e-6)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], -1), img[mask])
    np.testing.assert_array_equal(v["confidence"], case["conf"][mask])
    np.testing.assert_array_equal(v["sigma"], case["std"][mask])
    nrm = np.stack([v["nx"], v["ny"], v["nz"]], -1)
    ref = np.nan_to_num(depth_normals(d, K)[mask])
    np.testing.assert_allclose(nrm, ref, atol=1e-6)


def test_ply_world_frame_stride_and_masks(case, tmp_path):
    assert cli_main(["export", str(case["res"]), "--bundle", str(case["bundle"]), "--out",
                     str(tmp_path), "--format", "ply,camera", "--frame", "world",
                     "--stride", "3", "--min-confidence", "0.5", "--max-depth", "0.44",
                     "--quiet"]) == 0
    v, comments = read_ply(tmp_path / "points.ply")
    assert any("ARKit world" in c for c in comments)
    cam = json.loads((tmp_path / "camera.json").read_text())
    d, c = case["depth"], case["conf"]
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(d) & (c >= 0.5) & (d <= 0.44)
    grid = np.zeros_like(mask)
    grid[::3, ::3] = True
    mask &= grid
    assert 0 < len(v) == mask.sum() < np.isfinite(d).sum() / 9
    vv, uu = np.nonzero(mask)
    # Project with OpenCV from the JSON alone (what a user of the files would do).
    K = np.array(cam["K"])
    T = np.array(cam["T_cam_from_world"])
    np.testing.assert_allclose(np.array(cam["T_world_from_cam"]) @ T, np.eye(4), atol=1e-12)
    xyz = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(xyz, rvec, T[:3, 3], K, None)
    uv = uv.reshape(-1, 2)
    assert np.abs(uv[:, 0] - uu).max() < 1e-3 and np.abs(uv[:, 1] - vv).max() < 1e-3
    # Normals rotate with the points.
    nrm_cam = np.stack([v["nx"], v["ny"], v["nz"]], -1).astype(np.float64) @ T[:3, :3].T
    with load_bundle(case["bundle"]) as b:
        ref = np.nan_to_num(depth_normals(d, b.K[0])[mask])
    np.testing.assert_allclose(nrm_cam, ref, atol=1e-5)


def test_camera_json_matches_bundle(case):
    cam = json.loads((case["out"] / "camera.json").read_text())
    with load_bundle(case["bundle"]) as b:
        K, T, shape = b.K[0], b.T_cam_from_world[0], b.image_shape
    assert (cam["height"], cam["width"]) == tuple(shape)
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"]) == (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    # Open3D's PinholeCameraIntrinsic JSON stores K column-major.
    np.testing.assert_array_equal(np.array(cam["intrinsic_matrix"]).reshape(3, 3).T, K)
    np.testing.assert_allclose(np.array(cam["T_cam_from_world"]), T)
    np.testing.assert_allclose(np.linalg.inv(np.array(cam["T_world_from_cam"])), T, atol=1e-12)


def test_refine_export_writes_the_same(case, tmp_path):
    out = tmp_path / "e"
    assert cli_main(["refine", str(case["bundle"]), "--method", "zavg", "--out",
                     str(tmp_path / "z.npz"), "--export", str(out), "--quiet"]) == 0
    with np.load(tmp_path / "z.npz") as z:
        depth = z["depth"]
    np.testing.assert_array_equal(np.asarray(Image.open(out / "depth.tiff")), depth)
    files = json.loads((out / "export.json").read_text())["files"]
    assert {"depth_tiff", "depth_png", "confidence_png", "normals_png", "points_ply",
            "camera_json"} <= set(files)
    assert "depth_std_png" not in files  # zavg has no depth_std
    v, _ = read_ply(out / "points.ply")
    assert "sigma" not in v.dtype.names and len(v) == np.isfinite(depth).sum()


def test_export_errors(case, tmp_path, capsys):
    base = ["export", str(case["res"]), "--bundle", str(case["bundle"]), "--quiet"]
    assert cli_main(base + ["--out", str(tmp_path), "--format", "tiff,jpeg"]) == 2
    assert "format: unknown 'jpeg'" in capsys.readouterr().err
    assert cli_main(base + ["--out", str(tmp_path), "--stride", "0"]) == 2
    assert "stride" in capsys.readouterr().err
    afile = tmp_path / "file"
    afile.write_text("x")
    assert cli_main(base + ["--out", str(afile)]) == 2
    assert "not a folder" in capsys.readouterr().err
    small = tmp_path / "small.npz"
    write_npz(small, depth=np.ones((4, 3), np.float32))
    assert cli_main(["export", str(small), "--bundle", str(case["bundle"]), "--out",
                     str(tmp_path / "o")]) == 2
    assert "does not match the bundle's image shape" in capsys.readouterr().err
    assert not (tmp_path / "o" / "export.json").exists()
