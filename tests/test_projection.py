"""Projection chain (hndr_classic.geometry.projection): round trips, and the analytic
Jacobians against central finite differences."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hndr_classic.errors import HndrError
from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE, portrait_intrinsics
from hndr_classic.geometry.projection import (
    pixel_grid,
    project,
    project_jacobian,
    reproject,
    reproject_jacobian_depth,
    transform_points,
    unproject,
    unproject_jacobian_depth,
)

from conftest import rigid, rodrigues

K = portrait_intrinsics(IPHONE12PRO_K_LANDSCAPE, 1440)
K_Q = K.copy()
K_Q[0, 0] *= 1.001  # a slightly different query camera


def _hand_shake(seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    w *= np.radians(0.3) / np.linalg.norm(w)
    t = np.array([*rng.uniform(-0.006, 0.006, 2), rng.uniform(-0.001, 0.001)])
    return rigid(rodrigues(w), t)


pix_strategy = st.tuples(st.floats(0, 1439), st.floats(0, 1919), st.floats(0.1, 2.0))


@given(pix_strategy)
@settings(max_examples=80, deadline=None)
def test_unproject_project_round_trip(uvz):
    u, v, z = uvz
    p = unproject(np.array([u, v]), np.array(z), K)
    assert p[2] == pytest.approx(z)
    assert np.allclose(project(p, K), [u, v], atol=1e-9)


def test_unproject_formula_independent():
    pix = np.array([[100.0, 200.0], [717.1, 962.7]])
    z = np.array([0.5, 0.3])
    p = unproject(pix, z, K)
    assert np.allclose(p[0], [(100 - K[0, 2]) / K[0, 0] * 0.5, (200 - K[1, 2]) / K[1, 1] * 0.5, 0.5])
    assert np.allclose(p[1], [0, 0, 0.3])  # principal point is on the optical axis


def test_project_behind_camera_is_nan_and_shapes():
    pts = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.1, 0.1, 1.0]])
    uv = project(pts, K)
    assert np.all(np.isnan(uv[:2]))
    assert np.all(np.isfinite(uv[2]))
    grid = pixel_grid((3, 4))
    assert grid.shape == (3, 4, 2)
    assert grid[2, 1].tolist() == [1.0, 2.0]  # (u, v) = (column, row)
    p = unproject(grid, np.full((3, 4), 0.4), K)
    assert p.shape == (3, 4, 3)
    with pytest.raises(HndrError):
        unproject(grid, np.ones(3), K)
    with pytest.raises(HndrError):
        project(np.ones((4, 2)), K)
    with pytest.raises(HndrError):
        transform_points(np.eye(3), np.ones(3))


def test_transform_points_batched_poses():
    rng = np.random.default_rng(0)
    Ts = np.stack([_hand_shake(i) for i in range(3)])
    pts = rng.normal(size=(3, 3))
    out = transform_points(Ts, pts)
    for i in range(3):
        assert np.allclose(out[i], Ts[i, :3, :3] @ pts[i] + Ts[i, :3, 3])
    out1 = transform_points(Ts[0], pts)
    assert np.allclose(out1, (Ts[0] @ np.c_[pts, np.ones(3)].T).T[:, :3])


def test_reproject_identity_and_inverse():
    rng = np.random.default_rng(1)
    pix = rng.uniform([0, 0], [1439, 1919], size=(50, 2))
    z = rng.uniform(0.2, 0.6, 50)
    q, zq = reproject(pix, z, K, np.eye(4), K)
    assert np.allclose(q, pix) and np.allclose(zq, z)
    T = _hand_shake(2)
    q, zq = reproject(pix, z, K, T, K_Q)
    back, zb = reproject(q, zq, K_Q, np.linalg.inv(T), K)
    assert np.allclose(back, pix, atol=1e-8) and np.allclose(zb, z, atol=1e-12)


def test_reproject_parallax_magnitude():
    """A pure 6 mm x-translation moves a point at z by f b / z pixels in u."""
    T = rigid(np.eye(3), [-0.006, 0, 0])
    pix = np.array([[700.0, 900.0]])
    for z in [0.2, 0.38, 0.6]:
        q, _ = reproject(pix, np.array([z]), K, T, K)
        assert q[0, 0] - pix[0, 0] == pytest.approx(-K[0, 0] * 0.006 / z, rel=1e-9)
        J = reproject_jacobian_depth(pix, np.array([z]), K, T, K)
        assert J[0, 0] == pytest.approx(K[0, 0] * 0.006 / z**2, rel=1e-9)
    # 1 mm at 0.38 m is ~0.065 px (paper-notes.md)
    J = reproject_jacobian_depth(pix, np.array([0.38]), K, T, K)
    assert J[0, 0] * 1e-3 == pytest.approx(0.065, abs=0.002)


def _fd(f, x, eps):
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for j in range(x.size):
        d = np.zeros_like(x)
        d.flat[j] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("seed", range(5))
def test_jacobians_vs_finite_differences(seed):
    rng = np.random.default_rng(seed)
    T = _hand_shake(seed)
    pix = rng.uniform([0, 0], [1439, 1919], size=(8, 2))
    z = rng.uniform(0.15, 0.7, 8)
    # unproject wrt depth
    Jd = unproject_jacobian_depth(pix, K)
    for n in range(8):
        fd = _fd(lambda d: unproject(pix[n], d.reshape(()), K), np.array([z[n]]), 1e-6)[:, 0]
        assert np.allclose(Jd[n], fd, rtol=1e-7, atol=1e-9)
    # project wrt point
    pts = unproject(pix, z, K)
    Jp = project_jacobian(pts, K)
    for n in range(8):
        fd = _fd(lambda p: project(p, K), pts[n], 1e-7)
        assert np.allclose(Jp[n], fd, rtol=1e-6, atol=1e-4)
    # reproject wrt depth
    Jr = reproject_jacobian_depth(pix, z, K, T, K_Q)
    for n in range(8):
        fd = _fd(lambda d: reproject(pix[n], d.reshape(()), K, T, K_Q)[0], np.array([z[n]]), 1e-6)[:, 0]
        assert np.allclose(Jr[n], fd, rtol=1e-6, atol=1e-6)
