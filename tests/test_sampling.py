"""Image sampling (hndr_classic.geometry.sampling) vs an independent bilinear
implementation and vs the cv2.remap pixel-centre convention."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hndr_classic.errors import HndrError
from hndr_classic.geometry.sampling import (
    bilinear_sample,
    gaussian_filter_image,
    gaussian_patch_weights,
    image_gradients,
    in_bounds,
    patch_offsets,
    remap_image,
    sample_patches,
)


def ref_bilinear(img, u, v):
    """Textbook bilinear interpolation, one sample at a time, float64."""
    H, W = img.shape[:2]
    if not (0 <= u <= W - 1 and 0 <= v <= H - 1):
        return None
    x0, y0 = int(np.floor(u)), int(np.floor(v))
    x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
    a, b = u - x0, v - y0
    I = img.astype(np.float64)
    return ((1 - a) * (1 - b) * I[y0, x0] + a * (1 - b) * I[y0, x1]
            + (1 - a) * b * I[y1, x0] + a * b * I[y1, x1])


@pytest.fixture(scope="module")
def rgb():
    return np.random.default_rng(0).integers(0, 256, (23, 31, 3), dtype=np.uint8)


def test_bilinear_vs_independent_implementation(rgb):
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, -1], [31, 23], size=(400, 2))
    pts[:5] = [[0, 0], [30, 22], [30, 0], [0, 22], [15.5, 11.25]]
    vals, valid = bilinear_sample(rgb, pts)
    assert vals.dtype == np.float32 and vals.shape == (400, 3)
    for (u, v), val, ok in zip(pts, vals, valid):
        ref = ref_bilinear(rgb, u, v)
        assert ok == (ref is not None)
        if ok:
            assert np.allclose(val, ref, atol=1e-3)
        else:
            assert np.all(np.isnan(val))


@given(st.floats(0, 30), st.floats(0, 22))
@settings(max_examples=60, deadline=None)
def test_bilinear_hypothesis(u, v):
    img = np.random.default_rng(5).random((23, 31)).astype(np.float32)
    val, ok = bilinear_sample(img, np.array([u, v]))
    assert ok
    assert float(val) == pytest.approx(ref_bilinear(img, u, v), abs=1e-5)


def test_integer_coordinates_are_pixel_centres(rgb):
    for v, u in [(0, 0), (3, 7), (22, 30)]:
        val, ok = bilinear_sample(rgb, np.array([u, v], float))
        assert ok and np.array_equal(val, rgb[v, u].astype(np.float32))


def test_linear_ramp_is_exact_at_subpixel():
    """On a ramp, bilinear sampling returns the coordinate itself exactly (no 1/32 px
    quantisation)."""
    img = np.tile(np.arange(40, dtype=np.float64), (10, 1))
    u = np.array([3.0 + 1 / 64, 3.0 + 1e-4, 17.123456])
    vals, _ = bilinear_sample(img, np.stack([u, np.full(3, 4.5)], -1))
    assert np.allclose(vals, u, atol=1e-5)


def test_same_convention_as_cv2_remap(rgb):
    """cv2.remap(INTER_LINEAR) uses the same pixel-centre convention; on float32
    input it agrees with bilinear_sample (photometric.py relies on this)."""
    rng = np.random.default_rng(2)
    img = rgb.astype(np.float32)
    mu = rng.uniform(0, 30, (12, 9)).astype(np.float32)
    mv = rng.uniform(0, 22, (12, 9)).astype(np.float32)
    r = cv2.remap(img, mu, mv, cv2.INTER_LINEAR)
    b, ok = bilinear_sample(img, np.stack([mu, mv], -1))
    assert ok.all()
    assert np.allclose(r, b, atol=1e-3)
    # remap_image wrapper
    assert np.allclose(remap_image(img, mu, mv), b, atol=1e-3)
    # shifting the map by half a pixel gives the 2-pixel average (centres convention)
    out, _ = bilinear_sample(img, np.array([[4.5, 6.0]]))
    assert np.allclose(out[0], (img[6, 4] + img[6, 5]) / 2)


def test_in_bounds_and_fill():
    pts = np.array([[0, 0], [9, 4], [9.0001, 0], [-1e-9, 2], [np.nan, 1]])
    assert in_bounds(pts, (5, 10)).tolist() == [True, True, False, False, False]
    vals, ok = bilinear_sample(np.ones((5, 10)), pts, fill=-7.0)
    assert vals.tolist()[2:] == [-7.0] * 3 and ok.tolist()[:2] == [True, True]
    with pytest.raises(HndrError):
        bilinear_sample(np.ones((2, 2, 2, 2)), pts)
    with pytest.raises(HndrError):
        bilinear_sample(np.ones((5, 10)), np.ones((3, 3)))


def test_gaussian_patch_weights():
    w = gaussian_patch_weights()
    assert w.shape == (11, 11)
    assert w.sum() == pytest.approx(1.0)
    assert np.argmax(w) == 60 and np.allclose(w, w.T) and np.allclose(w, w[::-1, ::-1])
    # sigma = K / 5 = 2.2: ratio of centre to the (0, 1) neighbour is exp(1/(2 sigma^2))
    assert w[5, 5] / w[5, 6] == pytest.approx(np.exp(1 / (2 * 2.2**2)))
    assert w[5, 5] / w[5, 10] == pytest.approx(np.exp(25 / (2 * 2.2**2)))
    w7 = gaussian_patch_weights(7, 3.0)
    assert w7[3, 3] / w7[3, 4] == pytest.approx(np.exp(1 / 18))
    for bad in [0, 4, -3]:
        with pytest.raises(HndrError):
            gaussian_patch_weights(bad)
    with pytest.raises(HndrError):
        gaussian_patch_weights(5, 0.0)


def test_patch_sampling_aligned_with_weights(rgb):
    off = patch_offsets(5)
    assert off.shape == (25, 2)
    assert off[0].tolist() == [-2, -2] and off[1].tolist() == [-1, -2]  # row-major
    centres = np.array([[10.0, 8.0], [12.25, 9.5]])
    patches, valid = sample_patches(rgb, centres, 5)
    assert patches.shape == (2, 25, 3) and valid.all()
    # integer centre: the patch is the image block, row-major
    assert np.array_equal(patches[0].reshape(5, 5, 3), rgb[6:11, 8:13].astype(np.float32))
    for j, (du, dv) in enumerate(off):
        assert np.allclose(patches[1, j], ref_bilinear(rgb, 12.25 + du, 9.5 + dv), atol=1e-3)
    # weighted patch sum == separable Gaussian filter
    img = rgb[..., 0].astype(np.float32)
    w = gaussian_patch_weights(5)
    filt = gaussian_filter_image(img, 5)
    p, _ = sample_patches(img, np.array([[10.0, 8.0]]), 5)
    assert float(p[0] @ w.ravel()) == pytest.approx(float(filt[8, 10]), rel=1e-5)
    with pytest.raises(HndrError):
        sample_patches(rgb, np.ones(2), 5)


def test_image_gradients():
    v, u = np.mgrid[0:8, 0:9].astype(np.float32)
    img = 3 * u - 2 * v + 0.5 * u**2
    gu, gv = image_gradients(img)
    # central differences are exact for quadratics in the interior
    assert np.allclose(gu[:, 1:-1], 3 + u[:, 1:-1])
    assert np.allclose(gv, -2)
    assert np.allclose(gu[:, 0], img[:, 1] - img[:, 0])
    rgbimg = np.stack([img, -img], -1)
    gu3, gv3 = image_gradients(rgbimg)
    assert gu3.shape == rgbimg.shape and np.allclose(gu3[..., 1], -gu)


def test_bilinear_interpolate_matches_bilinear_sample_and_its_gradient_fd():
    from hndr_classic.geometry.sampling import (
        bilinear_interpolate,
        bilinear_interpolate_grad,
        bilinear_sample,
    )

    rng = np.random.default_rng(3)
    img = rng.random((23, 31)).astype(np.float64)
    u = rng.uniform(0.2, 29.8, size=500)
    v = rng.uniform(0.2, 21.8, size=500)
    ref, valid = bilinear_sample(img, np.stack([u, v], -1))
    assert valid.all()
    np.testing.assert_allclose(bilinear_interpolate(img, u, v), ref, atol=1e-5)
    val, gu, gv = bilinear_interpolate_grad(img, u, v)
    np.testing.assert_allclose(val, bilinear_interpolate(img, u, v), atol=1e-12)
    h = 1e-6
    # Finite differences inside a bilinear cell equal the analytic derivative.
    inside = (np.abs(u - np.round(u)) > 1e-3) & (np.abs(v - np.round(v)) > 1e-3)
    fd_u = (bilinear_interpolate(img, u + h, v) - bilinear_interpolate(img, u - h, v)) / (2 * h)
    fd_v = (bilinear_interpolate(img, u, v + h) - bilinear_interpolate(img, u, v - h)) / (2 * h)
    np.testing.assert_allclose(gu[inside], fd_u[inside], atol=1e-6)
    np.testing.assert_allclose(gv[inside], fd_v[inside], atol=1e-6)
