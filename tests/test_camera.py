"""Intrinsics and axis conventions (hndr_classic.geometry.camera), checked against
derivations made here from bundle-format.md, not against the code's own formulas."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hndr_classic.errors import HndrError
from hndr_classic.geometry import camera
from hndr_classic.geometry.camera import (
    ARKIT_TO_OPENCV,
    IPHONE12PRO_K_LANDSCAPE,
    arkit_from_opencv,
    depth_grid_intrinsics,
    intrinsics_params,
    landscape_intrinsics,
    opencv_from_arkit,
    paper_code_portrait_intrinsics,
    portrait_intrinsics,
    scale_intrinsics,
)

from conftest import R_L_FROM_P, rigid, rodrigues

K_L = IPHONE12PRO_K_LANDSCAPE
W_FULL = 1440

landscape_K = st.builds(
    lambda f1, f2, cx, cy: np.array([[f1, 0, cx], [0, f2, cy], [0, 0, 1.0]]),
    st.floats(100, 3000), st.floats(100, 3000), st.floats(0, 1919), st.floats(0, 1439),
)


def test_portrait_intrinsics_of_iphone_matrix():
    K = portrait_intrinsics(K_L, W_FULL)
    assert K[0, 0] == pytest.approx(1574.1)
    assert K[1, 1] == pytest.approx(1574.1)
    assert K[0, 2] == pytest.approx(1439 - 721.9)
    assert K[1, 2] == pytest.approx(962.7)
    assert K[0, 1] == 0 and K[1, 0] == 0 and K[2].tolist() == [0, 0, 1]


def test_exact_vs_paper_code_principal_point_differ_as_documented():
    """A point projected with both portrait matrices lands (W-1) - 2 K[1,2] px apart
    in u (about 5 px on an iPhone 12 Pro) and at the same v."""
    K_exact = portrait_intrinsics(K_L, W_FULL)
    K_paper = paper_code_portrait_intrinsics(K_L)
    p = np.array([0.031, -0.017, 0.42])
    u_e = K_exact @ p / p[2]
    u_p = K_paper @ p / p[2]
    expected = (W_FULL - 1) - 2 * K_L[1, 2]
    assert expected == pytest.approx(-4.8)
    assert u_e[0] - u_p[0] == pytest.approx(expected, abs=1e-9)
    assert u_e[1] == pytest.approx(u_p[1], abs=1e-12)
    assert abs(u_e[0] - u_p[0]) == pytest.approx(4.8, abs=1e-9)


@given(landscape_K)
@settings(max_examples=60, deadline=None)
def test_portrait_landscape_round_trip(K):
    assert np.allclose(landscape_intrinsics(portrait_intrinsics(K, W_FULL), W_FULL), K)
    assert np.allclose(portrait_intrinsics(landscape_intrinsics(K, W_FULL), W_FULL), K)


def _mark_and_rotate(Hl, Wl, xl, yl):
    L = np.zeros((Hl, Wl), np.uint8)
    L[yl, xl] = 255
    P = np.flip(L.T, 1)
    (v,), (u,) = np.nonzero(P)
    return P, u, v


@pytest.mark.parametrize("scale", [1, 4])
def test_portrait_rotation_lands_on_same_pixel(scale):
    """Build a landscape image with a marked pixel, rotate with np.flip(L.T, 1), and
    check that projecting the 3-D point with the landscape K in landscape camera
    axes and with portrait_intrinsics in portrait axes lands on the marked pixel of
    the rotated image."""
    Hl, Wl = 1440 // scale, 1920 // scale
    K_l = scale_intrinsics(K_L, 1.0 / scale)
    rng = np.random.default_rng(scale)
    for _ in range(5):
        xl, yl = int(rng.integers(0, Wl)), int(rng.integers(0, Hl))
        # the 3-D point (landscape camera axes) that projects exactly to (xl, yl)
        Z = rng.uniform(0.2, 0.6)
        P_l = np.array([(xl - K_l[0, 2]) / K_l[0, 0] * Z, (yl - K_l[1, 2]) / K_l[1, 1] * Z, Z])
        img_p, u_mark, v_mark = _mark_and_rotate(Hl, Wl, xl, yl)
        assert img_p.shape == (Wl, Hl)
        K_p = portrait_intrinsics(K_l, Hl)
        P_p = R_L_FROM_P.T @ P_l  # portrait axes: X_p = -Y_l, Y_p = X_l
        uv = K_p @ P_p / P_p[2]
        assert uv[0] == pytest.approx(u_mark, abs=1e-9)
        assert uv[1] == pytest.approx(v_mark, abs=1e-9)
        # the paper code's principal point misses it by (W-1) - 2 cy_l
        uv_paper = paper_code_portrait_intrinsics(K_l) @ P_p / P_p[2]
        assert uv[0] - uv_paper[0] == pytest.approx((Hl - 1) - 2 * K_l[1, 2], abs=1e-9)


def test_scale_intrinsics_matches_area_resize_alignment():
    """A point's pixel in the small image is (x + 0.5) s - 0.5 of its pixel in the big."""
    import cv2

    K = portrait_intrinsics(K_L, W_FULL)
    s = 0.25
    Ks = scale_intrinsics(K, s)
    p = np.array([0.02, 0.05, 0.4])
    big = K @ p / p[2]
    small = Ks @ p / p[2]
    assert np.allclose(small[:2], (big[:2] + 0.5) * s - 0.5)
    # and it is cv2.resize's INTER_AREA/LINEAR alignment: a 4x4 block average
    img = np.zeros((16, 16), np.float32)
    img[4:8, 8:12] = 1.0
    out = cv2.resize(img, (4, 4), interpolation=cv2.INTER_AREA)
    assert out[1, 2] == pytest.approx(1.0) and out.sum() == pytest.approx(1.0)
    # centre of that block (9.5, 5.5) maps to small pixel (2, 1)
    assert (np.array([9.5, 5.5]) + 0.5) * s - 0.5 == pytest.approx([2.0, 1.0])


def test_depth_grid_intrinsics_pixel_centres():
    """Depth pixel (r, c) sits at image pixel ((r+.5)s-.5, (c+.5)s-.5)."""
    K = portrait_intrinsics(K_L, W_FULL)
    Kd = depth_grid_intrinsics(K, (1920, 1440), (256, 192))
    s = 1920 / 256
    for r, c in [(0, 0), (100, 50), (255, 191)]:
        u_img, v_img = (c + 0.5) * s - 0.5, (r + 0.5) * s - 0.5
        ray = np.array([(u_img - K[0, 2]) / K[0, 0], (v_img - K[1, 2]) / K[1, 1], 1.0])
        uvd = Kd @ ray
        assert uvd[0] == pytest.approx(c, abs=1e-9)
        assert uvd[1] == pytest.approx(r, abs=1e-9)
    with pytest.raises(HndrError):
        depth_grid_intrinsics(K, (1920, 1440), (256, 100))


def test_arkit_opencv_axes():
    """ARKit camera: x right, y up, z back. A point 0.4 m in front of the camera and
    above the optical axis has ARKit (0, +y, -0.4) and OpenCV (0, -y, +0.4)."""
    T_world = rigid(rodrigues([0.2, -0.5, 0.9]), [0.3, 0.1, -0.7])  # ARKit view matrix
    p_ark = np.array([0.0, 0.05, -0.4, 1.0])
    p_world = np.linalg.inv(T_world) @ p_ark
    T_cv = opencv_from_arkit(T_world)
    p_cv = T_cv @ p_world
    assert np.allclose(p_cv[:3], [0.0, -0.05, 0.4])
    # projection of this point is above the principal point (smaller v)
    K = portrait_intrinsics(K_L, W_FULL)
    uv = K @ p_cv[:3] / p_cv[2]
    assert uv[1] < K[1, 2]
    assert np.allclose(arkit_from_opencv(T_cv), T_world)
    assert np.allclose(ARKIT_TO_OPENCV @ ARKIT_TO_OPENCV, np.eye(4))
    # batched
    Ts = np.stack([T_world, T_world])
    assert opencv_from_arkit(Ts).shape == (2, 4, 4)


def test_intrinsics_params_and_validation():
    K = portrait_intrinsics(K_L, W_FULL)
    fx, fy, cx, cy = intrinsics_params(K)
    assert (fx, fy, cx, cy) == pytest.approx((1574.1, 1574.1, 717.1, 962.7))
    with pytest.raises(HndrError, match="intrinsics"):
        portrait_intrinsics(np.eye(4), W_FULL)
    with pytest.raises(HndrError, match="non-finite"):
        portrait_intrinsics(np.full((3, 3), np.nan), W_FULL)
    with pytest.raises(HndrError, match="scale"):
        scale_intrinsics(K, 0.0)
    assert camera.FULL_IMAGE_SHAPE == (1920, 1440)
    assert camera.DEPTH_SHAPE == (256, 192)


def test_scale_intrinsics_separate_row_scale():
    K = np.array([[400.0, 0, 180.2], [0, 401.0, 240.7], [0, 0, 1]])
    Ks = scale_intrinsics(K, 0.5, 0.25)
    assert Ks[0, 0] == 200.0 and Ks[1, 1] == 401.0 * 0.25
    assert Ks[0, 2] == (180.2 + 0.5) * 0.5 - 0.5
    assert Ks[1, 2] == (240.7 + 0.5) * 0.25 - 0.5
    np.testing.assert_array_equal(scale_intrinsics(K, 0.5, 0.5), scale_intrinsics(K, 0.5))
