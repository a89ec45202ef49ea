"""casadi projection chain (hndr_classic.geometry.symbolic) vs numpy
(hndr_classic.geometry.projection) vs central finite differences."""

import casadi as ca
import numpy as np
import pytest

from hndr_classic.errors import HndrError
from hndr_classic.geometry import projection as P
from hndr_classic.geometry import symbolic as S
from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE, portrait_intrinsics, scale_intrinsics
from hndr_classic.geometry.pose import skew, small_angle_pose, so3_exp

from conftest import rigid, rodrigues

K = portrait_intrinsics(scale_intrinsics(IPHONE12PRO_K_LANDSCAPE, 0.25), 360)
K_Q = K.copy()
K_Q[1, 1] *= 0.999
k, k_q = S.k_vector(K), S.k_vector(K_Q)


def _case(seed, n=6):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    w *= np.radians(0.4) / np.linalg.norm(w)
    t = np.array([*rng.uniform(-0.006, 0.006, 2), rng.uniform(-0.001, 0.001)])
    T = rigid(rodrigues(w), t)
    pix = rng.uniform([0, 0], [359, 479], size=(n, 2))
    z = rng.uniform(0.15, 0.7, n)
    return T, pix, z, w, t


def _fd(f, x, eps):
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for j in range(x.size):
        d = np.zeros_like(x)
        d.flat[j] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))).ravel() / (2 * eps))
    return np.stack(cols, axis=-1)


def _np(x):
    return np.asarray(ca.DM(x)).astype(np.float64)


def test_k_vector():
    assert np.allclose(k, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    with pytest.raises(HndrError):
        S.k_vector(np.eye(4))


@pytest.mark.parametrize("seed", range(4))
def test_single_point_functions_match_numpy(seed):
    T, pix, z, w, t = _case(seed)
    for n in range(len(z)):
        p_ref = _np(S.unproject_function()(pix[n], z[n], k)).ravel()
        assert np.allclose(p_ref, P.unproject(pix[n], np.array(z[n]), K), rtol=1e-13)
        ray = _np(S.unproject_jacobian_function()(pix[n], z[n], k)).ravel()
        assert np.allclose(ray, P.unproject_jacobian_depth(pix[n], K), rtol=1e-13)
        p_q = _np(S.transform_function()(T, p_ref)).ravel()
        assert np.allclose(p_q, P.transform_points(T, p_ref), rtol=1e-13)
        assert np.allclose(_np(S.transform_jacobian_function()(T, p_ref)), T[:3, :3])
        uv = _np(S.project_function()(p_q, k_q)).ravel()
        assert np.allclose(uv, P.project(p_q, K_Q), rtol=1e-13)
        J = _np(S.project_jacobian_function()(p_q, k_q))
        assert np.allclose(J, P.project_jacobian(p_q, K_Q), rtol=1e-12)
        uvq, zq = S.reproject_function()(pix[n], z[n], k, T, k_q)
        uv_np, zq_np = P.reproject(pix[n], np.array(z[n]), K, T, K_Q)
        assert np.allclose(_np(uvq).ravel(), uv_np, rtol=1e-13)
        assert float(zq) == pytest.approx(float(zq_np), rel=1e-13)


def test_small_angle_transform_matches_eq1():
    _, pix, z, w, t = _case(7)
    p = P.unproject(pix, z, K)
    Pm = small_angle_pose(w, t)
    for n in range(len(z)):
        got = _np(S.small_angle_transform_function()(w, t, p[n])).ravel()
        assert np.allclose(got, P.transform_points(Pm, p[n]), rtol=1e-13)


@pytest.mark.parametrize("seed", range(4))
def test_reproject_jacobians_vs_numpy_and_finite_differences(seed):
    T, pix, z, _, _ = _case(seed)
    f = S.reproject_jacobians_function()
    for n in range(len(z)):
        uv, jd, jx = (_np(o) for o in f(pix[n], z[n], k, T, k_q))
        # depth: casadi == numpy analytic == finite differences
        jd_np = P.reproject_jacobian_depth(pix[n], np.array(z[n]), K, T, K_Q)
        assert np.allclose(jd.ravel(), jd_np, rtol=1e-11)
        fd = _fd(lambda d: P.reproject(pix[n], d.reshape(()), K, T, K_Q)[0], [z[n]], 1e-6)
        assert np.allclose(jd.ravel(), fd.ravel(), rtol=1e-6, atol=1e-6)
        # pose: left perturbation exp(xi) @ T (exact SE(3) exponential), FD in xi at 0
        def perturbed(xi):
            Tp = rigid(so3_exp(xi[:3]), xi[3:]) @ T
            return P.reproject(pix[n], np.array(z[n]), K, Tp, K_Q)[0]

        fd_xi = _fd(perturbed, np.zeros(6), 1e-7)
        assert jx.shape == (2, 6)
        assert np.allclose(jx, fd_xi, rtol=1e-5, atol=1e-3)
        # and the closed form  J_proj @ [-[p_q]_x | I]
        p_q = P.transform_points(T, P.unproject(pix[n], np.array(z[n]), K))
        closed = P.project_jacobian(p_q, K_Q) @ np.hstack([-skew(p_q), np.eye(3)])
        assert np.allclose(jx, closed, rtol=1e-11)


def test_reproject_small_angle_jacobians_vs_finite_differences():
    _, pix, z, w, t = _case(11)
    f = S.reproject_small_angle_function()
    for n in range(len(z)):
        uv, jd, jrt = (_np(o) for o in f(pix[n], z[n], k, w, t, k_q))
        Pm = small_angle_pose(w, t)
        assert np.allclose(uv.ravel(), P.reproject(pix[n], np.array(z[n]), K, Pm, K_Q)[0])
        fd = _fd(lambda d: P.reproject(pix[n], d.reshape(()), K, Pm, K_Q)[0], [z[n]], 1e-6)
        assert np.allclose(jd.ravel(), fd.ravel(), rtol=1e-6, atol=1e-6)
        rt0 = np.concatenate([w, t])
        fd_rt = _fd(
            lambda rt: P.reproject(pix[n], np.array(z[n]), K, small_angle_pose(rt[:3], rt[3:]), K_Q)[0],
            rt0, 1e-7,
        )
        assert np.allclose(jrt, fd_rt, rtol=1e-5, atol=1e-3)


def test_mapped_functions_on_arrays():
    T, pix, z, _, _ = _case(3, n=40)
    n = len(z)
    fm = S.mapped(S.reproject_function(), n)
    uv, zq = fm(pix.T, z[None, :], k, T, k_q)  # shared k, T broadcast
    uv_np, zq_np = P.reproject(pix, z, K, T, K_Q)
    assert np.asarray(uv).shape == (2, n)
    assert np.allclose(np.asarray(uv).T, uv_np, rtol=1e-13)
    assert np.allclose(np.asarray(zq).ravel(), zq_np, rtol=1e-13)
    # the numpy helper (mapped reproject_jacobians) block layout
    uv2, jd, jx = S.reproject_numeric(pix, z, K, T, K_Q)
    assert uv2.shape == (n, 2) and jd.shape == (n, 2) and jx.shape == (n, 2, 6)
    assert np.allclose(uv2, uv_np, rtol=1e-13)
    assert np.allclose(jd, P.reproject_jacobian_depth(pix, z, K, T, K_Q), rtol=1e-11)
    single = S.reproject_jacobians_function()
    for i in [0, 17, n - 1]:
        assert np.allclose(jx[i], _np(single(pix[i], z[i], k, T, k_q)[2]))
    # mapped unproject / project / small-angle
    pts = np.asarray(S.mapped(S.unproject_function(), n)(pix.T, z[None, :], k)).T
    assert np.allclose(pts, P.unproject(pix, z, K))
    uvp = np.asarray(S.mapped(S.project_function(), n)(pts.T, k)).T
    assert np.allclose(uvp, pix)
    with pytest.raises(HndrError):
        S.mapped(S.project_function(), 0)
    with pytest.raises(HndrError):
        S.reproject_numeric(pix, z, K, np.eye(3), K_Q)


def test_functions_are_sx_and_cached():
    f = S.reproject_jacobians_function()
    assert f is S.reproject_jacobians_function()
    assert f.is_a("SXFunction")
    assert f.name_in() == ["pixel_ref", "depth_ref", "k_ref", "T_qry_from_ref", "k_qry"]
    assert f.size_out(2) == (2, 6)
    assert S.POSE_PARAM_NAMES[0] == "w_x" and len(S.POSE_PARAM_NAMES) == 6


def test_gauss_newton_on_depth_recovers_truth():
    """Use the casadi Jacobian as a solver would: from a depth 1 cm off, Gauss-Newton on
    the reprojection residual converges to the true depth of a correspondence."""
    T, pix, z_true, _, _ = _case(21, n=30)
    target, _ = P.reproject(pix, z_true, K, T, K_Q)
    z = z_true + np.where(np.arange(z_true.size) % 2, 0.01, -0.01)  # 1 cm off, as Z_avg
    for _ in range(6):
        uv, jd, _ = S.reproject_numeric(pix, z, K, T, K_Q)
        r = uv - target
        z = z - np.sum(jd * r, axis=1) / np.sum(jd * jd, axis=1)
    assert np.allclose(z, z_true, atol=1e-9)


def test_gauss_newton_on_pose_perturbation_recovers_truth():
    """The left-perturbation Jacobian recovers a small pose error from many points."""
    T, pix, z, _, _ = _case(22, n=200)
    xi_true = np.array([2e-4, -3e-4, 1e-4, 5e-4, -4e-4, 2e-4])
    T_true = rigid(so3_exp(xi_true[:3]), xi_true[3:]) @ T
    target, _ = P.reproject(pix, z, K, T_true, K_Q)
    T_est = T.copy()
    for _ in range(4):
        uv, _, jx = S.reproject_numeric(pix, z, K, T_est, K_Q)
        r = (uv - target).reshape(-1)
        J = jx.reshape(-1, 6)
        delta = -np.linalg.lstsq(J, r, rcond=None)[0]
        T_est = rigid(so3_exp(delta[:3]), delta[3:]) @ T_est
    assert np.allclose(T_est, T_true, atol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_project_jacobian_pose_matches_casadi_and_finite_differences(seed):
    T, pix, z, _, _ = _case(seed)
    f = S.reproject_jacobians_function()
    p_q = P.transform_points(T, P.unproject(pix, z, K))
    J = P.project_jacobian_pose(p_q, K_Q)
    assert J.shape == (len(z), 2, 6)
    for n in range(len(z)):
        _, _, jx = (_np(o) for o in f(pix[n], z[n], k, T, k_q))
        assert np.allclose(J[n], jx, rtol=1e-10, atol=1e-9)

        def perturbed(xi, n=n):
            Tp = rigid(so3_exp(xi[:3]), xi[3:]) @ T
            return P.reproject(pix[n], np.array(z[n]), K, Tp, K_Q)[0]

        assert np.allclose(J[n], _fd(perturbed, np.zeros(6), 1e-7), rtol=1e-5, atol=1e-3)
