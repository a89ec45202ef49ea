"""Photometric error PE (hndr_classic.photometric) against the independent
implementation in conftest.py, and its discrimination of true vs wrong depth."""

import numpy as np
import pytest

from hndr_classic.bundle import load_bundle
from hndr_classic.errors import HndrError
from hndr_classic.photometric import photometric_error, resize_depth, warp_query_to_ref

from conftest import own_bilinear, own_photometric_error


@pytest.fixture(scope="module")
def bundle(scene_bundle):
    with load_bundle(scene_bundle.path) as b:
        yield b


def test_true_depth_pe_far_below_constant_depth(bundle, scene_bundle):
    gt = scene_bundle.gt_depth
    pe_true = photometric_error(bundle, gt)
    for const in [float(np.median(gt)), 0.3, 1.0]:
        pe_const = photometric_error(bundle, np.full(gt.shape, const, np.float32))
        assert pe_true.mae < 0.5 * pe_const.mae
        assert pe_true.mse < 0.25 * pe_const.mse
    # the true depth leaves only image noise (sigma 1) + interpolation error
    assert pe_true.mae < 3.0
    assert pe_true.frames == list(range(1, scene_bundle.num_frames))
    assert pe_true.n_samples > 0.9 * 3 * gt.size * (scene_bundle.num_frames - 1)


def test_pe_matches_independent_implementation(bundle, scene_bundle):
    gt = scene_bundle.gt_depth
    rng = np.random.default_rng(0)
    wrong = gt + rng.normal(0, 0.003, gt.shape).astype(np.float32)
    for depth in (gt, wrong):
        pe = photometric_error(bundle, depth)
        mae, mse, n = own_photometric_error(scene_bundle, depth)
        assert pe.mae == pytest.approx(mae, rel=1e-4)
        assert pe.mse == pytest.approx(mse, rel=1e-4)
        assert abs(pe.n_samples - n) <= 3 * 50  # boundary pixels may differ in rounding
    pe = photometric_error(bundle, gt, frames=[2, 4])
    mae, mse, _ = own_photometric_error(scene_bundle, gt, frames=[2, 4])
    assert pe.frames == [2, 4] and pe.mae == pytest.approx(mae, rel=1e-4)


def test_pe_per_pixel_and_invalid_pixels(bundle, scene_bundle):
    gt = scene_bundle.gt_depth.copy()
    gt[:10] = np.nan
    gt[10:20] = -1.0
    pe = photometric_error(bundle, gt, per_pixel=True)
    pp = pe.per_pixel_mae
    assert pp.shape == gt.shape
    assert np.isnan(pp[:20]).all()
    full = photometric_error(bundle, scene_bundle.gt_depth)
    assert pe.n_samples < full.n_samples
    assert np.nanmean(pp) == pytest.approx(pe.mae, rel=0.05)
    with pytest.raises(HndrError, match="shape"):
        photometric_error(bundle, np.ones((10, 10)))
    with pytest.raises(HndrError, match="no reference pixel"):
        photometric_error(bundle, np.full(gt.shape, np.nan))
    with pytest.raises(HndrError, match="frames"):
        photometric_error(bundle, scene_bundle.gt_depth, frames=[0])


def test_warp_uses_exact_bilinear(bundle, scene_bundle):
    """warp_query_to_ref (cv2.remap on float32) equals float64 bilinear sampling."""
    H, W = scene_bundle.image_shape
    K = scene_bundle.K_portrait
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = scene_bundle.gt_depth.astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    T = bundle.T_qry_from_ref(5)
    warped, valid = warp_query_to_ref(bundle.image(5), pts.astype(np.float32), T, bundle.K[5])
    Q = pts @ T[:3, :3].T + T[:3, 3]
    uq = K[0, 0] * Q[..., 0] / Q[..., 2] + K[0, 2]
    vq = K[1, 1] * Q[..., 1] / Q[..., 2] + K[1, 2]
    own, ok = own_bilinear(scene_bundle.images[5], uq, vq)
    both = valid & ok
    assert both.sum() > 0.95 * ok.sum()
    assert np.abs(warped[both] - own[both]).max() < 0.05


def test_resize_depth():
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert resize_depth(d, (3, 4)) is not None and np.array_equal(resize_depth(d, (3, 4)), d)
    up = resize_depth(d, (6, 8))
    assert up.shape == (6, 8) and up.dtype == np.float32
    assert up.min() >= d.min() and up.max() <= d.max()
