"""Hand-shake analysis (``hndr shake``) and parallax maths (``hndr parallax``)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from compare.cli import main
from hndr_classic.bundle import Frame, load_bundle, write_bundle
from hndr_classic.capture import parallax as px
from hndr_classic.capture.shake import shake_stats
from hndr_classic.errors import HndrError
from hndr_classic.geometry.camera import (
    IPHONE12PRO_K_LANDSCAPE,
    arkit_from_opencv,
    landscape_intrinsics,
    portrait_intrinsics,
    scale_intrinsics,
)
from hndr_classic.geometry.pose import so3_exp
from hndr_classic.geometry.projection import pixel_grid, reproject

IMG = (480, 360)  # scale-4 portrait image
K_PORTRAIT = portrait_intrinsics(scale_intrinsics(IPHONE12PRO_K_LANDSCAPE, 0.25), IMG[1])
F_FULL = 1574.1


def _world_from_ref():
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.3, -1.2, 0.4]))
    T[:3, 3] = [0.7, -0.2, 1.5]
    return T


def _poses(centres_ref_m, rotvecs):
    """OpenCV T_cam_from_world for cameras with centres (ref coords) and rotations
    ref->cam; the reference sits at an arbitrary world pose."""
    T_ref_from_world = np.linalg.inv(_world_from_ref())
    out = []
    for c, r in zip(centres_ref_m, rotvecs):
        T = np.eye(4)
        T[:3, :3] = so3_exp(r)
        T[:3, 3] = -T[:3, :3] @ c
        out.append(T @ T_ref_from_world)
    return np.array(out)


def _info(T_cv, t):
    return {"timestamp": t, "euler_angles": np.zeros(3), "world_pose": np.eye(4),
            "intrinsics": landscape_intrinsics(K_PORTRAIT, IMG[1]),
            "world_to_camera": arkit_from_opencv(T_cv)}


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, size=(IMG[0] // 4, IMG[1] // 4, 3)).astype(np.float32)
    img = cv2.resize(noise, (IMG[1], IMG[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 255).astype(np.uint8)


def make_plane_bundle(path, centres_mm, rotvecs, plane_m=0.4, info_only=False):
    """A bundle of a textured fronto-parallel plane at ``plane_m`` (reference
    camera), query images rendered through the plane homography."""
    centres = np.asarray(centres_mm, float) / 1000.0
    T = _poses(centres, rotvecs)
    ref = _texture()

    def frames():
        for i in range(len(T)):
            T_q_r = T[i] @ np.linalg.inv(T[0])
            if info_only:
                img = None
            else:
                Hm = px.plane_homography(K_PORTRAIT, K_PORTRAIT, T_q_r, plane_m)
                img = cv2.warpPerspective(ref, Hm, (IMG[1], IMG[0]), flags=cv2.INTER_LINEAR,
                                          borderMode=cv2.BORDER_REFLECT)
            yield Frame(img, np.full((256, 192), plane_m, np.float32),
                        np.full((256, 192), 2, np.uint8), _info(T[i], i / 60.0))

    write_bundle(path, frames(), info_only=info_only)
    return path


# ------------------------------------------------------------------------ parallax maths
def test_feature_disparity_matches_projection():
    """f b/(z-d) - f b/z equals the difference of the projected shifts of a point at
    z - d and one at z when the camera moves by b along x."""
    K = portrait_intrinsics(IPHONE12PRO_K_LANDSCAPE, 1440)
    b, z, d = 0.006, 0.5, 0.01
    T = np.eye(4)
    T[0, 3] = -b  # camera moved +b along x: points move -b in its frame
    pix = np.array([[700.0, 950.0], [700.0, 950.0]])
    depth = np.array([z - d, z])
    moved, _ = reproject(pix, depth, K, T, K)
    shift = np.abs(moved[:, 0] - pix[:, 0])
    delta = px.feature_disparity_px(K[0, 0], b, z, d)
    assert delta == pytest.approx(shift[0] - shift[1], rel=1e-9)
    assert delta == pytest.approx(0.3855, abs=1e-3)  # the paper's ~0.4 px at 50 cm
    assert px.disparity_px(K[0, 0], b, z) == pytest.approx(F_FULL * b / z)
    # Precision: a 0.1 px disparity step at 0.5 m resolves about 2.6 mm.
    assert px.depth_step_for_disparity(F_FULL, b, 0.5, 0.1) == pytest.approx(0.002647, rel=1e-3)


def test_depth_range_parsing():
    np.testing.assert_allclose(px.parse_depth_range("0.2:0.8:4"), [0.2, 0.4, 0.6, 0.8])
    assert px.parse_depth_range("0.2:0.8").size == 61
    assert px.parse_depth_range("0.5").tolist() == [0.5]
    for bad in ("0.8:0.2", "a:b", "0:1", "0.2:0.8:1", "1:2:3:4", "-1"):
        with pytest.raises(HndrError, match="depth-m"):
            px.parse_depth_range(bad)
    with pytest.raises(HndrError, match="exceed the feature"):
        px.feature_disparity_px(F_FULL, 0.006, np.array([0.005, 0.5]), 0.01)


def test_plane_homography_agrees_with_reproject_on_and_off_the_plane():
    K = K_PORTRAIT
    T = _poses(np.array([[0, 0, 0], [0.004, -0.003, 0.001]]),
               np.array([[0, 0, 0], [0.002, -0.001, 0.003]]))
    T_q_r = T[1] @ np.linalg.inv(T[0])
    d0 = 0.6
    H = px.plane_homography(K, K, T_q_r, d0)
    pix = pixel_grid(IMG)[::37, ::29].reshape(-1, 2)
    ph = np.c_[pix, np.ones(len(pix))] @ H.T
    via_H = ph[:, :2] / ph[:, 2:]
    on_plane, _ = reproject(pix, np.full(len(pix), d0), K, T_q_r, K)
    np.testing.assert_allclose(via_H, on_plane, atol=1e-9)
    # A pure x translation: off-plane residual is f b (1/z - 1/d0) along x.
    T2 = np.eye(4)
    T2[0, 3] = -0.006
    H2 = px.plane_homography(K, K, T2, d0)
    z = 0.3
    q, _ = reproject(pix, np.full(len(pix), z), K, T2, K)
    ph2 = np.c_[pix, np.ones(len(pix))] @ H2.T
    resid = q - ph2[:, :2] / ph2[:, 2:]
    np.testing.assert_allclose(resid[:, 0], -K[0, 0] * 0.006 * (1 / z - 1 / d0), rtol=1e-9)
    np.testing.assert_allclose(resid[:, 1], 0, atol=1e-9)


def test_anaglyph_channels():
    a = np.full((4, 5, 3), 200, np.uint8)
    b = np.zeros((4, 5, 3), np.uint8)
    out = px.anaglyph(a, b)
    assert out.shape == (4, 5, 3)
    assert out[..., 0].min() == 200 and out[..., 1:].max() == 0
    with pytest.raises(HndrError, match="shapes differ"):
        px.anaglyph(a, b[:3])


# ------------------------------------------------------------------------ bundles
CENTRES_MM = np.array([[0, 0, 0], [1.0, 0.5, 0.1], [2.0, -1.0, 0.2], [4.0, 3.0, -0.5],
                       [1.0, 1.0, 0.0], [0.5, 2.0, 0.3]])
ROTS = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 2e-3, 0], [0, 0, -1e-3], [5e-4, 5e-4, 0],
                 [0, -4e-3, 1e-3]])


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("capture_bundles")
    fb = make_plane_bundle(root / "plane.npz", CENTRES_MM, ROTS)
    pb = make_plane_bundle(root / "poses.npz", CENTRES_MM[:4] * 2, ROTS[:4], info_only=True)
    return fb, pb


def test_shake_stats_of_a_known_path(bundles):
    fb, _ = bundles
    with load_bundle(fb) as b:
        s = shake_stats(b)
    np.testing.assert_allclose(s.centres_mm, CENTRES_MM, atol=1e-3)
    d = np.linalg.norm(CENTRES_MM, axis=1)
    assert s.max_baseline_mm == pytest.approx(d.max(), abs=1e-3)  # 5.02 mm, frame 3
    assert s.median_displacement_mm == pytest.approx(np.median(d[1:]), abs=1e-3)
    ang = np.degrees(np.linalg.norm(ROTS, axis=1))
    np.testing.assert_allclose(s.rotation_deg, ang, atol=1e-3)
    assert s.focal_px == pytest.approx(F_FULL / 4, rel=1e-6)
    np.testing.assert_allclose(
        s.disparity_px(0.5), F_FULL / 4 * np.linalg.norm(CENTRES_MM[:, :2], axis=1) / 1000 / 0.5,
        rtol=1e-4, atol=1e-6)


def test_shake_cli_on_frame_and_pose_only_bundles(bundles, tmp_path, capsys):
    fb, pb = bundles
    out = tmp_path / "shake"
    assert main(["shake", str(fb), str(pb), "--out", str(out), "--depth-m", "0.4"]) == 0
    text = capsys.readouterr().out
    assert "median max baseline over 2 input(s)" in text
    summary = json.loads((out / "summary.json").read_text())
    a, p = summary["inputs"]
    d = np.linalg.norm(CENTRES_MM, axis=1)
    assert a["max_baseline_mm"] == pytest.approx(d.max(), abs=1e-3)
    assert a["median_displacement_mm"] == pytest.approx(np.median(d[1:]), abs=1e-3)
    assert a["max_rotation_deg"] == pytest.approx(np.degrees(4.123e-3), abs=2e-3)
    # Pose-only bundle: twice the path of the first 4 frames (in-plane max 10 mm at
    # frame 3); its focal length comes from the stored (scale-4) intrinsics.
    assert p["num_frames"] == 4
    assert p["max_baseline_mm"] == pytest.approx(2 * d[:4].max(), abs=1e-3)
    assert p["max_disparity_px"] == pytest.approx(F_FULL / 4 * 0.010 / 0.4, rel=1e-3)
    assert summary["aggregate"]["median_max_baseline_mm"] == pytest.approx(
        np.median([d.max(), 2 * d[:4].max()]), abs=1e-3)
    for name in ("shake_paths.png", "shake_distribution.png", "shake_rotation.png",
                 "shake_disparity.png"):
        assert (out / name).stat().st_size > 5000


def test_shake_cli_rejects_bad_input(tmp_path, capsys):
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    assert main(["shake", str(tmp_path / "x.npz"), "--out", str(tmp_path / "o")]) == 2
    assert "x.npz" in capsys.readouterr().err


def test_rectification_aligns_the_plane_and_leaves_off_plane_parallax(bundles):
    fb, _ = bundles
    with load_bundle(fb) as b:
        assert px.largest_baseline_frame(b) == 3
        good = px.rectified_pair(b, 0.4)
        wrong = px.rectified_pair(b, 1.0)
        assert good["frame"] == 3 and good["baseline_mm"] == pytest.approx(5.02, abs=0.01)
        ref = px.to_gray(good["ref"])

        def err(pair):
            m = pair["valid"].copy()
            m[:8], m[-8:], m[:, :8], m[:, -8:] = False, False, False, False
            return float(np.abs(ref - px.to_gray(pair["warped"]))[m].mean())

        # At the plane's true depth the frames align to interpolation error; at 1 m the
        # residual parallax f b (1/0.4 - 1/1) ~ 3 px stays visible.
        assert err(good) < 1.5
        assert err(wrong) > 4 * err(good)


def test_parallax_cli_default_intrinsics(tmp_path, capsys):
    out = tmp_path / "p"
    rc = main(["parallax", "--baseline-mm", "6", "--depth-m", "0.2:0.8:13", "--feature-mm", "10",
               "--out", str(out), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["focal_px"] == pytest.approx(F_FULL)
    row = [r for r in res["table"] if abs(r["depth_m"] - 0.5) < 1e-9][0]
    assert row["feature_disparity_px"] == pytest.approx(0.3855, abs=1e-3)
    assert row["disparity_px"] == pytest.approx(F_FULL * 0.006 / 0.5)
    deltas = [r["feature_disparity_px"] for r in res["table"]]
    assert all(x > y for x, y in zip(deltas, deltas[1:]))  # falls with depth
    assert (out / "parallax_curve.png").stat().st_size > 5000
    # Plain-text mode prints the table.
    assert main(["parallax", "--out", str(out)]) == 0
    assert "feature Δ [px]" in capsys.readouterr().out


def test_parallax_cli_with_bundle_writes_anaglyph(bundles, tmp_path, capsys):
    fb, pb = bundles
    out = tmp_path / "pb"
    rc = main(["parallax", "--bundle", str(fb), "--rectify-depth-m", "0.4", "--out", str(out),
               "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["focal_px"] == pytest.approx(F_FULL / 4)
    assert res["baseline_mm"] == pytest.approx(5.02, abs=0.01)  # bundle's largest
    a = res["anaglyph"]
    assert a["frame"] == 3
    assert a["mean_absdiff_rectified"] < a["mean_absdiff_raw"]
    for name in ("anaglyph.png", "absdiff.png", "parallax_figure.png", "parallax.json"):
        assert (out / name).stat().st_size > 100
    ana = cv2.imread(str(out / "anaglyph.png"))
    assert ana.shape == (*IMG, 3)
    assert main(["parallax", "--bundle", str(pb), "--out", str(out)]) == 2
    assert "pose-only" in capsys.readouterr().err
    assert main(["parallax", "--bundle", str(fb), "--frame", "6", "--out", str(out)]) == 2
    assert "frame: must be in 1..5" in capsys.readouterr().err


def test_parallax_cli_closes_the_bundle_on_errors(bundles, tmp_path, monkeypatch):
    import hndr_classic.bundle as hb

    fb, pb = bundles
    opened, closed = [], []
    real = hb.load_bundle

    def tracking_load(*a, **kw):
        b = real(*a, **kw)
        opened.append(b)
        close = b.close
        b.close = lambda: (closed.append(b), close())[1]
        return b

    monkeypatch.setattr(hb, "load_bundle", tracking_load)
    out = tmp_path / "err"
    assert main(["parallax", "--bundle", str(pb), "--out", str(out)]) == 2
    assert main(["parallax", "--bundle", str(fb), "--frame", "6", "--out", str(out)]) == 2
    assert main(["parallax", "--bundle", str(fb), "--out", str(out)]) == 0
    assert len(opened) == 3 and [id(b) for b in closed] == [id(b) for b in opened]
