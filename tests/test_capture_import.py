"""Round trip of the capture app's raw binaries through ``hndr import-app``."""

from __future__ import annotations


import numpy as np
import pytest

from compare.cli import main
from hndr_classic.bundle import load_bundle
from hndr_classic.capture import app_import as ai
from hndr_classic.errors import BundleError, HndrError
from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE, portrait_intrinsics
from hndr_classic.geometry.pose import so3_exp

H, W = 1920, 1440


def _image(rng, i):
    """Portrait RGB whose chroma is constant on 2x2 blocks (so 4:2:0 is lossless
    up to rounding) while luma varies per pixel."""
    base = rng.integers(40, 216, size=(H // 2, W // 2, 3)).astype(np.float64)
    base = np.repeat(np.repeat(base, 2, 0), 2, 1)
    luma = rng.integers(-30, 31, size=(H, W, 1))
    return np.clip(base + luma + i, 0, 255).astype(np.uint8)


def _info(i, rng, t0=5000.123):
    R = so3_exp(rng.normal(size=3) * 0.3)
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = rng.normal(size=3) * 0.5
    wp = np.eye(4)
    wp[:3, :3] = so3_exp(rng.normal(size=3))
    wp[:3, 3] = rng.normal(size=3)
    return {
        "timestamp": t0 + i / 60.0,
        "euler_angles": rng.normal(size=3).astype(np.float32),
        "world_pose": wp.astype(np.float32),
        "intrinsics": IPHONE12PRO_K_LANDSCAPE.astype(np.float32),
        "world_to_camera": w2c.astype(np.float32),
    }


def _write_frame(folder, key, img, depth, conf, info):
    (folder / f"image{key}.bin").write_bytes(ai.encode_image(img))
    (folder / f"depth{key}.bin").write_bytes(ai.encode_depth(info, depth))
    (folder / f"conf{key}.bin").write_bytes(ai.encode_conf(conf))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A raw export: one 3-frame bundle (frame keys 1, 2, 10 to test natural sort)
    and one pose-only bundle of 12 frames."""
    root = tmp_path_factory.mktemp("raw")
    rng = np.random.default_rng(0)
    b = root / "2022-01-01-bundle"
    b.mkdir()
    truth = []
    for i, key in enumerate(["1", "2", "10"]):
        img = _image(rng, i)
        depth = rng.uniform(0.2, 3.0, size=(256, 192)).astype(np.float32)
        conf = rng.integers(0, 3, size=(256, 192)).astype(np.uint8)
        info = _info(i, rng)
        _write_frame(b, key, img, depth, conf, info)
        truth.append((img, depth, conf, info))
    p = root / "2022-01-01-poses"
    p.mkdir()
    pose_truth = []
    for i in range(12):
        info = _info(i, rng, t0=77.5)
        # Pose-only files hold just the header (here unpadded).
        (p / f"info{i}.bin").write_bytes(ai.format_header(info).rstrip(b"\0"))
        pose_truth.append(info)
    (root / "notes").mkdir()  # no frames: skipped
    return root, truth, pose_truth


@pytest.fixture(scope="module")
def imported(recording, tmp_path_factory):
    root, _, _ = recording
    out = tmp_path_factory.mktemp("out")
    with pytest.warns(UserWarning, match="no frame files"):
        rc = main(["import-app", str(root), "--out", str(out), "--quiet", "--json"])
    assert rc == 0
    return out


def test_header_round_trip_transposes_column_major_matrices():
    rng = np.random.default_rng(1)
    info = _info(0, rng)
    hdr = ai.format_header(info)
    assert len(hdr) == ai.HEADER_BYTES
    # The text lists the matrix column by column: the first four numbers after
    # WorldToCamera are the first column.
    text = hdr.decode().split("WorldToCamera:Optional(simd_float4x4([[")[1]
    first = [float(x) for x in text.split("]")[0].split(",")]
    np.testing.assert_array_equal(np.float32(first), info["world_to_camera"][:, 0])
    back = ai.parse_header(hdr, "x.bin")
    for k in ("euler_angles", "world_pose", "intrinsics", "world_to_camera"):
        np.testing.assert_array_equal(back[k], info[k])
        assert back[k].dtype == np.float32
    assert back["timestamp"] == info["timestamp"]


def test_swift_style_header_with_spaces_and_exponents():
    text = (
        b"Time:1234.5,EulerAngles:SIMD3<Float>(0.1, -2e-05, 3.0),"
        b"WorldPose:simd_float4x4([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], "
        b"[0.0, 0.0, 1.0, 0.0], [0.5, -0.25, 1.0, 1.0]]),"
        b"Intrinsics:Optional(simd_float3x3([[1574.1, 0.0, 0.0], [0.0, 1574.1, 0.0], "
        b"[962.7, 721.9, 1.0]])),"
        b"WorldToCamera:Optional(simd_float4x4([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], "
        b"[0.0, 0.0, 1.0, 0.0], [0.1, 0.2, 0.3, 1.0]]))<ENDHEADER>"
    ).ljust(1024, b" ")
    info = ai.parse_header(text, "depth0.bin")
    assert info["timestamp"] == 1234.5
    np.testing.assert_allclose(info["euler_angles"], [0.1, -2e-5, 3.0], rtol=1e-6)
    np.testing.assert_allclose(info["world_pose"][:3, 3], [0.5, -0.25, 1.0])
    np.testing.assert_allclose(info["intrinsics"], IPHONE12PRO_K_LANDSCAPE, rtol=1e-6)
    np.testing.assert_allclose(info["world_to_camera"][:3, 3], [0.1, 0.2, 0.3], rtol=1e-6)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda t: t.replace("<ENDHEADER>", ""), "ENDHEADER"),
        (lambda t: t.replace("Time:", "Tim:"), "'Time'"),
        (lambda t: t.replace("EulerAngles:SIMD3<Float>(", "EulerAngles:SIMD3<Float>(1.0, "),
         "'EulerAngles' has 4 numbers"),
        (lambda t: t.replace("Intrinsics:Optional(simd_float3x3", "Intrinsics:Optional(nil"),
         "'Intrinsics'"),
        (lambda t: t.replace("1574.0999755859375", "nan", 1), "non-finite"),
        (lambda t: t.replace("[[1.0", "[[2.0"), "not rigid"),
    ],
)
def test_malformed_headers_are_rejected(mutate, match):
    rng = np.random.default_rng(2)
    info = _info(0, rng)
    info["world_to_camera"] = np.eye(4, dtype=np.float32)
    info["world_pose"] = np.eye(4, dtype=np.float32)
    text = ai.format_header(info).rstrip(b"\0").decode()
    bad = mutate(text).encode().ljust(1024, b"\0")[:1024]
    with pytest.raises(BundleError, match=match) as exc:
        ai.parse_header(bad, "bundle/depth7.bin")
    assert "bundle/depth7.bin" in str(exc.value)


def test_orientation_of_planes_matches_the_documented_rotation():
    """Portrait pixel (v, u) = landscape (row (W-1)-u, column v), independent of
    the encoder used in the round-trip tests."""
    luma = np.full(ai.LUMA_SHAPE_LANDSCAPE, 100, np.uint8)
    luma[10, 20] = 200  # landscape row y_l=10, column x_l=20
    uv = np.full((*ai.CHROMA_SHAPE_LANDSCAPE, 2), 128, np.uint8)
    uv[5, 7, 1] = 200  # V at landscape chroma row 5, col 7 -> luma rows 10..11, cols 14..15
    img = ai.decode_image(luma.tobytes() + uv.tobytes())
    assert img.shape == (1920, 1440, 3)
    assert img[20, 1439 - 10].tolist() == [200, 200, 200]
    red = np.argwhere(img[..., 0] > img[..., 1] + 50)
    assert {tuple(x) for x in red} == {(v, 1439 - y) for y in (10, 11) for v in (14, 15)}
    d = np.zeros(ai.DEPTH_SHAPE_LANDSCAPE, "<f4")
    d[3, 40] = 1.5
    rng = np.random.default_rng(3)
    _, depth = ai.decode_depth(ai.format_header(_info(0, rng)) + d.tobytes())
    assert depth.shape == (256, 192)
    assert np.argwhere(depth == 1.5).tolist() == [[40, 191 - 3]]


def test_yuv_conversion_is_bt709():
    # Pure colours through the documented equations.
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [128, 128, 128]]], np.uint8)
    y, u, v = ai.rgb_to_yuv(rgb)
    np.testing.assert_allclose(y[0, :3], [255 * 0.2126, 255 * 0.7152, 255 * 0.0722])
    assert u[0, 3] == pytest.approx(128) and v[0, 3] == pytest.approx(128)
    back = ai.yuv_to_rgb(np.rint(y), np.rint(u), np.rint(v))
    assert np.abs(back.astype(int) - rgb).max() <= 2


def test_natural_sort():
    names = ["image10.bin", "image2.bin", "image1.bin", "image100.bin"]
    assert sorted(names, key=ai.natural_key) == [
        "image1.bin", "image2.bin", "image10.bin", "image100.bin"]


def test_frame_bundle_round_trip(recording, imported):
    _, truth, _ = recording
    path = imported / "2022-01-01-bundle" / "frame_bundle.npz"
    b = load_bundle(path)
    assert b.num_frames == 3 and b.image_shape == (1920, 1440) and b.depth_shape == (256, 192)
    for i, (img, depth, conf, info) in enumerate(truth):  # natural order 1, 2, 10
        diff = np.abs(b.image(i).astype(int) - img.astype(int))
        assert diff.max() <= 2, f"frame {i}: RGB off by {diff.max()}"
        assert diff.mean() < 0.6
        np.testing.assert_array_equal(b.depths[i], depth)
        np.testing.assert_array_equal(b.confs[i], conf)
        np.testing.assert_array_equal(b.infos[i].world_to_camera, info["world_to_camera"])
        np.testing.assert_array_equal(b.infos[i].world_pose, info["world_pose"])
        np.testing.assert_array_equal(b.infos[i].euler_angles, info["euler_angles"])
        np.testing.assert_array_equal(b.infos[i].intrinsics, info["intrinsics"])
        assert b.infos[i].timestamp == pytest.approx(i / 60.0, abs=1e-9)
    np.testing.assert_allclose(
        b.K[0], portrait_intrinsics(IPHONE12PRO_K_LANDSCAPE.astype(np.float32), 1440), rtol=1e-6)
    assert b.timestamps[0] == 0.0
    preview = imported / "2022-01-01-bundle" / "preview.png"
    assert preview.stat().st_size > 1000
    b.close()


def test_pose_only_round_trip(recording, imported):
    _, _, pose_truth = recording
    b = load_bundle(imported / "2022-01-01-poses" / "info_bundle.npz")
    assert not b.has_images and b.num_frames == 12
    for i, info in enumerate(pose_truth):
        np.testing.assert_array_equal(b.infos[i].world_to_camera, info["world_to_camera"])
    np.testing.assert_allclose(b.timestamps, np.arange(12) / 60.0, atol=1e-9)
    assert not (imported / "2022-01-01-poses" / "preview.png").exists()
    assert not (imported / "notes").exists()


def _copy_bundle(src, dst):
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())


@pytest.mark.parametrize("victim, cut, match", [
    ("image2.bin", 1000, "image2.bin: truncated"),
    ("depth10.bin", 4, "depth10.bin: truncated"),
    ("conf1.bin", -10, "conf1.bin: too long"),
])
def test_truncated_binaries_are_rejected(recording, tmp_path, victim, cut, match):
    root, _, _ = recording
    b = tmp_path / "rec"
    _copy_bundle(root / "2022-01-01-bundle", b)
    data = (b / victim).read_bytes()
    (b / victim).write_bytes(data[:-cut] if cut > 0 else data + b"\0" * -cut)
    with pytest.raises(BundleError, match=match):
        ai.import_app(b, tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "rec" / "frame_bundle.npz").exists()


def test_missing_file_and_bad_header_via_cli(recording, tmp_path, capsys):
    root, _, _ = recording
    b = tmp_path / "rec"
    _copy_bundle(root / "2022-01-01-bundle", b)
    (b / "conf2.bin").unlink()
    assert main(["import-app", str(b), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "conf2.bin: missing" in err and "\n" == err[-1] and err.count("\n") == 1
    _copy_bundle(root / "2022-01-01-bundle", tmp_path / "rec2")
    d = bytearray((tmp_path / "rec2" / "depth1.bin").read_bytes())
    d[:5] = b"XXXXX"  # "Time:" destroyed
    (tmp_path / "rec2" / "depth1.bin").write_bytes(bytes(d))
    assert main(["import-app", str(tmp_path / "rec2"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "depth1.bin: header field 'Time'" in capsys.readouterr().err


def test_empty_folder_is_rejected(tmp_path):
    with pytest.raises(HndrError, match="no recording folders"):
        ai.discover_bundles(tmp_path)


def test_json_report_of_a_single_pose_only_folder(recording, tmp_path, capsys):
    import json

    root, _, _ = recording
    rc = main(["import-app", str(root / "2022-01-01-poses"), "--out", str(tmp_path), "--json",
               "--quiet"])
    assert rc == 0
    (rep,) = json.loads(capsys.readouterr().out)
    assert rep["kind"] == "pose_only" and rep["num_frames"] == 12
    assert rep["duration_s"] == pytest.approx(11 / 60.0, abs=1e-9)
    assert rep["path"].endswith("2022-01-01-poses/info_bundle.npz") and rep["preview"] is None
