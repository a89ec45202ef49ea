"""Rolling-shutter geometry (hndr_classic.geometry.rolling_shutter): analytic
Jacobians vs central finite differences and casadi, round trips, bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hndr_classic.errors import HndrError
from hndr_classic.geometry import rolling_shutter as RS
from hndr_classic.geometry import symbolic as S
from hndr_classic.geometry.camera import IPHONE12PRO_K_LANDSCAPE, portrait_intrinsics, scale_intrinsics
from hndr_classic.geometry.pose import invert_rigid, so3_exp
from hndr_classic.geometry.projection import project, transform_points

SHAPE = (480, 360)
K = portrait_intrinsics(scale_intrinsics(IPHONE12PRO_K_LANDSCAPE, 0.25), SHAPE[1])


def _pose(rng):
    T = np.eye(4)
    T[:3, :3] = so3_exp(rng.normal(size=3) * 0.5)
    T[:3, 3] = rng.normal(size=3) * 0.3
    return T


def _velocity(rng, scale=1.0):
    # hand motion: a few deg/s and a few cm/s (scale > 1 exaggerates it)
    return np.concatenate([rng.normal(size=3) * np.radians(5.0), rng.normal(size=3) * 0.03]) * scale


def _case(seed, n=7, axis="u_desc", line="middle", readout=0.02, vscale=1.0):
    rng = np.random.default_rng(seed)
    T = _pose(rng)
    nu = _velocity(rng, vscale)
    sh = RS.RollingShutter(readout, SHAPE, axis, line)
    pix = rng.uniform([0, 0], [SHAPE[1] - 1, SHAPE[0] - 1], size=(n, 2))
    z = rng.uniform(0.2, 0.7, n)
    X = RS.unproject_rolling(pix, z, K, T, nu, sh)
    return T, nu, sh, pix, z, X


def _fd(f, x, eps):
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for j in range(x.size):
        d = np.zeros_like(x)
        d.flat[j] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_line_times_follow_the_portrait_readout():
    sh = RS.RollingShutter(0.015, SHAPE)          # u_desc, middle
    W = SHAPE[1]
    # the first line read is the rightmost portrait column, the last the leftmost
    t = sh.offset(np.array([[W - 1, 10.0], [0.0, 10.0], [W - 1, 400.0]]))
    assert t[0] == pytest.approx(-0.0075)
    assert t[1] == pytest.approx((W - 1) / W * 0.015 - 0.0075)
    assert t[2] == t[0]                            # a column is one line
    first = RS.RollingShutter(0.015, SHAPE, "v_asc", "first")
    assert first.offset(np.array([[5.0, 0.0]]))[0] == 0.0
    assert first.offset_range()[1] == pytest.approx((SHAPE[0] - 1) / SHAPE[0] * 0.015)


@pytest.mark.parametrize("axis", RS.READOUT_AXES)
@pytest.mark.parametrize("line", list(RS.POSE_LINES))
def test_projection_lands_on_its_own_line(axis, line):
    T, nu, sh, pix, z, X = _case(1, axis=axis, line=line, vscale=3.0)
    proj = RS.project_rolling(X, K, T, nu, sh)
    np.testing.assert_allclose(proj.pixels, pix, atol=1e-8)
    np.testing.assert_allclose(proj.tau, sh.offset(pix), atol=1e-12)
    assert np.all(proj.residual_s < 1e-12)
    np.testing.assert_allclose(proj.points_cam[:, 2], z, rtol=1e-10)
    # and it differs from the global-shutter projection at the stored pose
    gs = project(transform_points(T, X), K)
    assert np.max(np.abs(gs - pix)) > 0.05


def test_zero_readout_is_the_global_shutter():
    T, nu, _, pix, z, _ = _case(2)
    sh = RS.RollingShutter(0.0, SHAPE)
    X = RS.unproject_rolling(pix, z, K, T, nu, sh)
    np.testing.assert_allclose(project(transform_points(T, X), K), pix, atol=1e-9)


def test_jacobians_match_finite_differences():
    T, nu, sh, pix, z, X = _case(3, vscale=3.0)
    _, J = RS.project_rolling_jacobians(X, K, T, nu, sh)
    for i in range(len(X)):
        Jx = _fd(lambda x: RS.project_rolling(x, K, T, nu, sh, 8).pixels, X[i], 1e-6)
        np.testing.assert_allclose(J.d_point[i], Jx, rtol=1e-5, atol=1e-4)

        def by_pose(xi):
            E = np.eye(4)
            E[:3, :3] = so3_exp(xi[:3])
            E[:3, 3] = xi[3:]
            return RS.project_rolling(X[i], K, E @ T, nu, sh, 8).pixels

        np.testing.assert_allclose(J.d_pose[i], _fd(by_pose, np.zeros(6), 1e-7),
                                   rtol=1e-5, atol=1e-3)
        Jv = _fd(lambda v: RS.project_rolling(X[i], K, T, v, sh, 8).pixels, nu, 1e-6)
        np.testing.assert_allclose(J.d_velocity[i], Jv, rtol=1e-5, atol=1e-4)

        def by_readout(r):
            s = RS.RollingShutter(float(r[0]), SHAPE, sh.axis, sh.pose_line)
            return RS.project_rolling(X[i], K, T, nu, s, 8).pixels

        Jr = _fd(by_readout, np.array([sh.readout_s]), 1e-7)[:, 0]
        np.testing.assert_allclose(J.d_readout[i], Jr, rtol=1e-5, atol=1e-3)
    # the readout derivative is real: pixels move by > 1 px per second of readout
    assert np.max(np.abs(J.d_readout)) > 1.0


@pytest.mark.parametrize("axis", ["u_desc", "v_asc"])
def test_jacobians_match_casadi(axis):
    T, nu, sh, pix, z, X = _case(4, axis=axis, vscale=3.0)
    proj, J = RS.project_rolling_jacobians(X, K, T, nu, sh)
    f = S.rolling_project_function(12)
    Gr = sh.line_gradient()
    # line fraction minus s0 = c + g . x
    c = sh.offset(np.zeros(2), 1.0)
    for i in range(len(X)):
        out = f(X[i], S.k_vector(K), T, np.zeros(6), nu, sh.readout_s, Gr, float(c))
        np.testing.assert_allclose(np.asarray(out[0]).ravel(), proj.pixels[i], atol=1e-9)
        np.testing.assert_allclose(np.asarray(out[1]), J.d_point[i], rtol=1e-8, atol=1e-6)
        np.testing.assert_allclose(np.asarray(out[2]), J.d_pose[i], rtol=1e-8, atol=1e-6)
        np.testing.assert_allclose(np.asarray(out[3]), J.d_velocity[i], rtol=1e-8, atol=1e-6)
        np.testing.assert_allclose(np.asarray(out[4]).ravel(), J.d_readout[i], rtol=1e-8,
                                   atol=1e-6)


def test_left_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    for phi in (rng.normal(size=3) * 0.3, np.array([1e-7, 0.0, 2e-7])):
        qv = rng.normal(size=3)
        num = _fd(lambda p: so3_exp(p) @ qv, phi, 1e-6)
        from hndr_classic.geometry.pose import skew
        ana = -skew(so3_exp(phi) @ qv) @ RS.so3_left_jacobian(phi)
        np.testing.assert_allclose(ana, num, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), readout=st.floats(0.0, 0.05),
       axis=st.sampled_from(RS.READOUT_AXES), line=st.sampled_from(list(RS.POSE_LINES)))
def test_round_trip_between_two_rolling_cameras(seed, readout, axis, line):
    """Unproject at the line-time pose, project into another rolling-shutter camera,
    unproject there at the point's depth and project back: the same pixel."""
    T, nu, sh, pix, z, X = _case(seed, n=5, axis=axis, line=line, readout=readout)
    rng = np.random.default_rng(seed + 1)
    D = np.eye(4)
    D[:3, :3] = so3_exp(rng.normal(size=3) * 0.003)
    D[:3, 3] = rng.normal(size=3) * 0.004
    T2 = D @ T
    nu2 = _velocity(rng)
    p2 = RS.project_rolling(X, K, T2, nu2, sh)
    ok = np.all(np.isfinite(p2.pixels), axis=-1)
    X2 = RS.unproject_rolling(p2.pixels[ok], p2.points_cam[ok, 2], K, T2, nu2, sh)
    np.testing.assert_allclose(X2, X[ok], atol=1e-9)
    back = RS.project_rolling(X2, K, T, nu, sh)
    np.testing.assert_allclose(back.pixels, pix[ok], atol=1e-7)


def test_line_pose_moves_along_the_velocity():
    rng = np.random.default_rng(6)
    T = _pose(rng)
    nu = _velocity(rng)
    T1 = RS.line_pose(T, nu, 0.01)
    D = T1 @ invert_rigid(T)
    np.testing.assert_allclose(D[:3, 3], 0.01 * nu[3:], atol=1e-15)
    np.testing.assert_allclose(D[:3, :3], so3_exp(0.01 * nu[:3]), atol=1e-15)


@pytest.mark.parametrize("kwargs,key", [
    ({"readout_s": -1.0}, "readout_s"), ({"readout_s": float("nan")}, "readout_s"),
    ({"axis": "x"}, "readout_axis"), ({"pose_line": "last"}, "pose_line"),
])
def test_bad_shutter_is_rejected(kwargs, key):
    args = {"readout_s": 0.01, "shape": SHAPE, **kwargs}
    with pytest.raises(HndrError, match=key):
        RS.RollingShutter(**args)


def test_bad_velocity_is_rejected():
    with pytest.raises(HndrError, match="velocity"):
        RS.line_pose(np.eye(4), np.zeros(5), 0.0)
