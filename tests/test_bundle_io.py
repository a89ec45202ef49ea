"""Bundle reading and writing (hndr_classic.bundle): a bundle from the independent
renderer of conftest.py, write/read round trips, the crafted-pickle rejection and
every bad-input case of issue 2."""

import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest

from hndr_classic.bundle import (
    DepthMaskedWarning,
    Frame,
    FrameInfo,
    load_bundle,
    parse_info,
    require_parallax,
    write_bundle,
)
from hndr_classic.errors import BundleError, HndrError

from conftest import rigid, rodrigues, save_members, tiny_members, truncate_file


# ------------------------------------------------------------ independent bundle


def test_independent_bundle_loads_with_right_geometry(scene_bundle):
    s = scene_bundle
    with load_bundle(s.path) as b:
        assert b.num_frames == s.num_frames
        assert b.image_shape == s.image_shape == (480, 360)
        assert b.depth_shape == s.depth_shape == (256, 192)
        for i in range(b.num_frames):
            assert np.allclose(b.K[i], s.K_portrait, atol=1e-4)
            # T_cam_from_world is the OpenCV portrait camera the renderer used
            assert np.allclose(b.T_cam_from_world[i], s.T_p_from_world[i], atol=1e-5)
            assert np.array_equal(b.image(i), s.images[i])
            assert np.array_equal(b.depths[i], s.depths[i])
        assert b.confs.dtype == np.uint8 and (b.confs == 2).all()
        assert np.allclose(b.baselines_m() * 1000, s.baselines_mm, atol=1e-3)
        assert np.allclose(b.rotations_deg(), s.rotations_deg, atol=1e-3)
        assert np.allclose(b.timestamps, np.arange(s.num_frames) / 60.0)
        assert np.array_equal(b.gt_depth, s.gt_depth)
        assert np.allclose(b.gt_T_cam_from_world, s.T_p_from_world, atol=1e-5)
        assert b.scene_name == "conftest_step"
        assert b.masked_depth_pixels == 0
        # relative pose maps reference-camera points to query-camera points
        p_world = np.array([0.3, -0.2, 1.1, 1.0])
        T3 = b.T_qry_from_ref(3)
        assert np.allclose(T3 @ (s.T_p_from_world[0] @ p_world), s.T_p_from_world[3] @ p_world,
                           atol=1e-5)
        # the depth-grid camera: renderer's depth pixel centres
        Kd = b.K_depth(0)
        assert Kd[0, 0] == pytest.approx(s.K_portrait[0, 0] * 192 / 360)
        assert "frame" in repr(b)


def test_reference_is_not_at_world_identity(scene_bundle):
    with load_bundle(scene_bundle.path) as b:
        assert not np.allclose(b.T_cam_from_world[0], np.eye(4), atol=0.1)
        assert np.allclose(b.T_qry_from_ref(0), np.eye(4), atol=1e-6)


def test_image_index_errors(scene_bundle):
    with load_bundle(scene_bundle.path) as b:
        with pytest.raises(IndexError):
            b.image(scene_bundle.num_frames)
        with pytest.raises(IndexError):
            b.T_qry_from_ref(-1)


# ---------------------------------------------------------------- round trip


def test_write_bundle_round_trip_and_paper_reader(scene_bundle, tmp_path):
    s = scene_bundle
    with load_bundle(s.path) as b:
        frames = [Frame(b.image(i), s.depths[i], b.confs[i], b.infos[i]) for i in range(b.num_frames)]
        out = tmp_path / "copy.npz"
        seen = []
        n = write_bundle(out, frames, gt_depth=b.gt_depth,
                         gt_world_to_camera=s.world_to_camera, scene_name="copy",
                         progress=seen.append)
        assert n == b.num_frames and seen == list(range(n))
        with load_bundle(out) as c:
            assert c.num_frames == b.num_frames
            assert np.array_equal(c.image(2), b.image(2))
            assert np.array_equal(c.depths, b.depths)
            assert np.allclose(c.K, b.K) and np.allclose(c.T_cam_from_world, b.T_cam_from_world)
            assert c.scene_name == "copy"
            assert np.array_equal(c.gt_depth, b.gt_depth)
    # the paper's own reader: np.load(..., allow_pickle=True) and dict access
    data = np.load(out, allow_pickle=True)
    assert int(data["num_frames"]) == n
    info = data["info_1"].item()
    assert set(info) >= {"timestamp", "euler_angles", "world_pose", "intrinsics", "world_to_camera"}
    assert np.allclose(info["world_to_camera"], s.world_to_camera[1], atol=1e-6)
    assert data["img_0"].shape == (480, 360, 3) and data["img_0"].dtype == np.uint8
    assert data["depth_0"].dtype == np.float32 and data["conf_0"].dtype == np.uint8


def test_pose_only_bundle(tmp_path, scene_bundle):
    with load_bundle(scene_bundle.path) as b:
        frames = [Frame(None, None, None, info) for info in b.infos]
        out = tmp_path / "info_bundle.npz"
        write_bundle(out, frames, info_only=True)
        with load_bundle(out) as p:
            assert not p.has_images and p.depths is None and p.num_frames == b.num_frames
            assert np.allclose(p.baselines_m(), b.baselines_m())
            with pytest.raises(BundleError, match="pose-only"):
                p.image(0)


def test_write_bundle_rejects_bad_frames(tmp_path):
    m = tiny_members()
    info = m["info_0"].item()
    with pytest.raises(BundleError, match="img_0"):
        write_bundle(tmp_path / "x.npz", [Frame(np.zeros((4, 3, 3), np.float32), m["depth_0"], m["conf_0"], info)])
    with pytest.raises(BundleError, match="num_frames"):
        write_bundle(tmp_path / "y.npz", [])
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "y.npz").exists()


def test_frame_info_to_dict_round_trip():
    info = tiny_members()["info_1"].item()
    fi = parse_info(info, "info_1")
    assert isinstance(fi, FrameInfo)
    again = parse_info(fi.to_dict(), "info_1")
    assert np.allclose(again.world_to_camera, fi.world_to_camera)
    assert again.timestamp == pytest.approx(1 / 60)


# ------------------------------------------------------------- crafted pickles


class _Evil:
    def __init__(self, func, arg):
        self.func, self.arg = func, arg

    def __reduce__(self):
        return (self.func, (self.arg,))


@pytest.mark.parametrize("how", ["os.system", "eval", "exec_in_dict"])
def test_crafted_pickle_is_rejected_without_side_effect(tmp_path, how):
    marker = tmp_path / f"pwned_{how.replace('.', '_')}"
    if how == "os.system":
        payload = _Evil(os.system, f"touch {marker}")
    elif how == "eval":
        payload = _Evil(eval, f"open({str(marker)!r}, 'w').close()")
    else:  # hidden inside an otherwise valid info dict
        payload = None
    m = tiny_members()
    arr = np.empty((), dtype=object)
    if payload is None:
        d = dict(m["info_1"].item())
        d["euler_angles"] = _Evil(exec, f"open({str(marker)!r}, 'w').close()")
        arr[()] = d
    else:
        arr[()] = payload
    m["info_1"] = arr
    path = save_members(tmp_path / "evil.npz", m)
    # sanity: a trusting reader really would run the payload
    with pytest.raises(BundleError, match="refusing to unpickle"):
        load_bundle(path)
    assert not marker.exists()
    np.load(path, allow_pickle=True)["info_1"]
    assert marker.exists()  # proves the file was dangerous


def test_unpickle_allows_numpy_scalars_and_plain_types(tmp_path):
    m = tiny_members()
    d = dict(m["info_0"].item())
    d["timestamp"] = np.float64(0.0)
    d["extra"] = {"note": "text", "values": [1, 2.5, (3, 4)], "flag": True}
    arr = np.empty((), dtype=object)
    arr[()] = d
    m["info_0"] = arr
    with load_bundle(save_members(tmp_path / "ok.npz", m)) as b:
        assert b.num_frames == 3


def test_corrupt_pickle_stream(tmp_path):
    m = tiny_members()
    path = save_members(tmp_path / "b.npz", m)
    # rewrite info_2 with a garbage pickle stream behind a valid object-array header
    import zipfile

    out = tmp_path / "corrupt.npz"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "info_2.npy":
                data = data[: len(data) - 20]
            zout.writestr(item, data)
    with pytest.raises(BundleError, match="info_2"):
        load_bundle(out)


# ---------------------------------------------------------------- bad inputs


def _expect(tmp_path, members, match, name="bad.npz"):
    path = save_members(tmp_path / name, members)
    with pytest.raises(BundleError, match=match) as exc:
        load_bundle(path)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_tiny_bundle_is_valid(tmp_path, tiny_bundle_members):
    with load_bundle(save_members(tmp_path / "ok.npz", tiny_bundle_members)) as b:
        assert b.num_frames == 3 and b.image_shape == (24, 18) and b.depth_shape == (8, 6)


@pytest.mark.parametrize("key", ["num_frames", "img_1", "depth_2", "conf_0", "info_1"])
def test_missing_keys(tmp_path, tiny_bundle_members, key):
    del tiny_bundle_members[key]
    msg = _expect(tmp_path, tiny_bundle_members, match=key)
    assert "missing" in msg


@pytest.mark.parametrize("field", ["timestamp", "intrinsics", "world_to_camera"])
def test_missing_info_fields(tmp_path, tiny_bundle_members, field):
    d = dict(tiny_bundle_members["info_2"].item())
    del d[field]
    arr = np.empty((), dtype=object)
    arr[()] = d
    tiny_bundle_members["info_2"] = arr
    _expect(tmp_path, tiny_bundle_members, match=f"info_2.*{field}")


@pytest.mark.parametrize(
    "key,value,match",
    [
        ("img_1", np.zeros((24, 18, 3), np.float32), "img_1.*dtype"),
        ("img_1", np.zeros((24, 18, 4), np.uint8), "img_1.*shape"),
        ("img_0", np.zeros((24, 18), np.uint8), "img_0"),
        ("depth_1", np.ones((8, 5), np.float32), "depth_1.*shape"),
        ("depth_0", np.ones((8, 6), np.float64), "depth_0.*dtype"),
        ("conf_2", np.ones((8, 6), np.float32), "conf_2.*dtype"),
        ("num_frames", np.array(2.0), "num_frames"),
        ("num_frames", np.array([3, 3]), "num_frames"),
        ("info_0", np.zeros((3, 3)), "info_0"),
        ("depth_0", np.ones((9, 6), np.float32), "depth_0"),  # aspect ratio
    ],
)
def test_wrong_shapes_and_dtypes(tmp_path, tiny_bundle_members, key, value, match):
    tiny_bundle_members[key] = value
    if key == "depth_0" and value.shape == (9, 6):
        for i in range(3):
            tiny_bundle_members[f"depth_{i}"] = value
            tiny_bundle_members[f"conf_{i}"] = np.ones((9, 6), np.uint8)
    _expect(tmp_path, tiny_bundle_members, match=match)


def _set_info(m, i, **fields):
    d = dict(m[f"info_{i}"].item())
    d.update(fields)
    arr = np.empty((), dtype=object)
    arr[()] = d
    m[f"info_{i}"] = arr


@pytest.mark.parametrize(
    "pose,match",
    [
        (np.diag([1.2, 1.0, 1.0, 1.0]), "not rigid"),
        (np.diag([0.0, 0.0, 0.0, 1.0]), "singular"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "not rigid"),  # reflection
        (np.full((4, 4), np.nan), "non-finite"),
        (np.eye(3), "shape"),
    ],
)
def test_non_rigid_and_singular_poses(tmp_path, tiny_bundle_members, pose, match):
    _set_info(tiny_bundle_members, 1, world_to_camera=pose.astype(np.float32))
    msg = _expect(tmp_path, tiny_bundle_members, match=match)
    assert "info_1" in msg and "world_to_camera" in msg


def test_bad_intrinsics(tmp_path, tiny_bundle_members):
    K = np.array([[-20.0, 0, 11.5], [0, 20.0, 8.5], [0, 0, 1]], np.float32)
    _set_info(tiny_bundle_members, 0, intrinsics=K)
    _expect(tmp_path, tiny_bundle_members, match="info_0.*focal")


def test_bad_gt_keys(tmp_path, tiny_bundle_members):
    m = dict(tiny_bundle_members)
    m["gt_world_to_camera"] = np.stack([np.diag([2.0, 1, 1, 1])] * 3).astype(np.float32)
    _expect(tmp_path, m, match="gt_world_to_camera")
    m = dict(tiny_bundle_members)
    m["gt_depth"] = np.ones((5, 5), np.float32)
    _expect(tmp_path, m, match="gt_depth")


def test_num_frames_mismatch(tmp_path, tiny_bundle_members):
    m = dict(tiny_bundle_members)
    m["num_frames"] = np.array(2)
    _expect(tmp_path, m, match="num_frames")
    m = dict(tiny_bundle_members)
    m["num_frames"] = np.array(4)
    _expect(tmp_path, m, match="num_frames")
    m = dict(tiny_bundle_members)
    m["num_frames"] = np.array(0)
    _expect(tmp_path, m, match="num_frames")
    # an extra image beyond num_frames
    m = dict(tiny_bundle_members)
    m["img_3"] = m["img_0"]
    _expect(tmp_path, m, match="num_frames")


def test_truncated_and_non_zip_files(tmp_path, tiny_bundle_members):
    good = save_members(tmp_path / "good.npz", tiny_bundle_members)
    for frac in [0.9, 0.5, 0.1, 0.0]:
        bad = truncate_file(good, tmp_path / f"trunc{frac}.npz", frac)
        with pytest.raises(BundleError, match="not a valid .npz|truncated|corrupt"):
            load_bundle(bad)
    txt = tmp_path / "notes.npz"
    txt.write_text("this is not a zip file\n")
    with pytest.raises(BundleError, match="not a valid .npz"):
        load_bundle(txt)
    with pytest.raises(BundleError, match="not found"):
        load_bundle(tmp_path / "missing.npz")
    with pytest.raises(BundleError, match="not a file"):
        load_bundle(tmp_path)


def test_truncated_member_data(tmp_path, tiny_bundle_members):
    """A zip that is intact but whose image member is short."""
    import zipfile

    good = save_members(tmp_path / "good.npz", tiny_bundle_members)
    out = tmp_path / "short.npz"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "img_1.npy":
                data = data[:-100]
            zout.writestr(item, data)
    # the header's declared size is checked against the member's size at load
    with pytest.raises(BundleError, match="img_1: truncated"):
        load_bundle(out)


def test_invalid_depth_is_masked_with_counting_warning(tmp_path, tiny_bundle_members):
    m = tiny_bundle_members
    d0 = m["depth_0"].copy()
    d0[0, 0] = np.nan
    d0[1, 1] = np.inf
    d0[2, 2] = 0.0
    d0[3, 3] = -1.0
    d2 = m["depth_2"].copy()
    d2[0, :3] = np.nan
    m["depth_0"], m["depth_2"] = d0, d2
    path = save_members(tmp_path / "masked.npz", m)
    with pytest.warns(DepthMaskedWarning, match=r"masked 7 .* in 2 frame") as rec:
        b = load_bundle(path)
    assert len(rec) == 1
    assert b.masked_depth_pixels == 7
    assert np.isnan(b.depths[0][[0, 1, 2, 3], [0, 1, 2, 3]]).all()
    assert np.isfinite(b.depths[1]).all()
    assert np.nanmin(b.depths) > 0
    b.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_bundle(path, warn=False).close()


def test_frame_without_valid_depth_is_an_error(tmp_path, tiny_bundle_members):
    tiny_bundle_members["depth_1"] = np.full((8, 6), np.nan, np.float32)
    _expect(tmp_path, tiny_bundle_members, match="depth_1.*no valid depth")
    tiny_bundle_members["depth_1"] = np.zeros((8, 6), np.float32)
    _expect(tmp_path, tiny_bundle_members, match="depth_1.*no valid depth")


def test_require_parallax(tmp_path, tiny_bundle_members, scene_bundle):
    with load_bundle(scene_bundle.path) as b:
        assert require_parallax(b) == pytest.approx(scene_bundle.baselines_mm.max(), abs=1e-3)
        assert require_parallax(b, [0, 1]) == pytest.approx(scene_bundle.baselines_mm[1], abs=1e-3)
    # zero baseline: every frame at the same pose
    m = tiny_bundle_members
    T = rigid(rodrigues([0.1, 0.2, 0.3]), [0.5, 0.1, 0.2])
    for i in range(3):
        _set_info(m, i, world_to_camera=T.astype(np.float32))
    with load_bundle(save_members(tmp_path / "still.npz", m)) as b:
        with pytest.raises(BundleError, match="zero baseline"):
            require_parallax(b)
        with pytest.raises(BundleError, match="zero baseline"):
            require_parallax(b, [0])


def test_errors_are_value_errors():
    assert issubclass(BundleError, HndrError) and issubclass(HndrError, ValueError)


@pytest.mark.parametrize("protocol", range(6))
def test_safe_unpickler_reads_benign_info_in_every_protocol(protocol):
    """Real bundles were pickled by whatever numpy/Python the converter ran; every
    protocol, and numpy 1.x module names (numpy.core), must load."""
    from hndr_classic.bundle.safe_pickle import safe_loads

    d = dict(tiny_members()["info_1"].item())
    d["scalar"] = np.float32(2.5)
    arr = np.empty((), dtype=object)
    arr[()] = d
    data = pickle.dumps(arr, protocol=protocol)
    out = safe_loads(data, "info_1").item()
    assert np.array_equal(out["world_to_camera"], d["world_to_camera"])
    assert out["scalar"] == np.float32(2.5)
    if protocol <= 2:  # text GLOBAL opcodes: rename to the numpy 1.x module
        old = safe_loads(data.replace(b"numpy._core", b"numpy.core"), "info_1").item()
        assert np.array_equal(old["intrinsics"], d["intrinsics"])


def test_safe_unpickler_rejects_globals_even_if_harmless_looking():
    from hndr_classic.bundle.safe_pickle import safe_loads

    for obj in [len, getattr, Path("x"), np.load]:
        with pytest.raises(BundleError, match="refusing to unpickle"):
            safe_loads(pickle.dumps(obj), "info_0")
