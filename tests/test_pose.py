"""Rigid poses, so3 maps and the paper's small-angle pose (hndr_classic.geometry.pose)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hndr_classic.errors import HndrError
from hndr_classic.geometry.pose import (
    camera_centres,
    check_rigid,
    invert_rigid,
    relative_pose,
    rigid_error,
    rotation_angle_deg,
    skew,
    small_angle_error_bound,
    small_angle_pose,
    so3_exp,
    so3_log,
)

from conftest import rigid, rodrigues

vec3 = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(np.array)
rotvec = st.lists(st.floats(-1.7, 1.7), min_size=3, max_size=3).map(np.array).filter(
    lambda w: np.linalg.norm(w) < 3.0
)


@given(rotvec)
@settings(max_examples=80, deadline=None)
def test_so3_exp_matches_independent_rodrigues_and_log_inverts(w):
    R = so3_exp(w)
    assert np.allclose(R, rodrigues(w), atol=1e-12)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(so3_log(R), w, atol=1e-9)
    assert rotation_angle_deg(R) == pytest.approx(np.degrees(np.linalg.norm(w)), abs=1e-7)


def test_so3_near_zero():
    for th in [0.0, 1e-12, 1e-9, 1e-6]:
        w = np.array([th, -th / 2, th / 3])
        assert np.allclose(so3_exp(w), rodrigues(w), atol=1e-15)
        assert np.allclose(so3_log(so3_exp(w)), w, atol=1e-15)
    batch = np.stack([np.zeros(3), np.array([0.1, 0.2, -0.3])])
    assert so3_exp(batch).shape == (2, 3, 3)
    assert np.allclose(so3_log(so3_exp(batch)), batch)


def test_rotation_angle_of_float32_stored_poses_is_precise():
    """ARKit stores poses as float32. The relative rotation of two such poses must
    be measurable at the 0.001 degree level of hand-shake tremor / pose noise
    (``arccos`` of the trace loses precision there: it was off by up to 0.02 deg)."""
    rng = np.random.default_rng(3)
    f32 = lambda M: M.astype(np.float32).astype(np.float64)  # noqa: E731
    for th_deg in [0.0, 0.001, 0.003, 0.05, 0.3]:
        for _ in range(30):
            R = rodrigues(rng.standard_normal(3))
            a = rng.standard_normal(3)
            a *= np.radians(th_deg) / np.linalg.norm(a)
            R2 = rodrigues(a) @ R
            got = rotation_angle_deg(f32(R2) @ f32(R).T)
            assert got == pytest.approx(th_deg, abs=2e-5)
            assert np.degrees(np.linalg.norm(so3_log(f32(R2) @ f32(R).T))) == pytest.approx(
                th_deg, abs=2e-5
            )


@given(rotvec, vec3)
@settings(max_examples=60, deadline=None)
def test_invert_rigid_round_trip(w, t):
    T = rigid(rodrigues(w), t)
    Ti = invert_rigid(T)
    assert np.allclose(Ti @ T, np.eye(4), atol=1e-12)
    assert np.allclose(Ti, np.linalg.inv(T), atol=1e-12)
    assert np.allclose(invert_rigid(Ti), T, atol=1e-12)


def test_invert_rigid_batched_and_relative_pose():
    rng = np.random.default_rng(0)
    Ts = np.stack([rigid(rodrigues(rng.normal(size=3)), rng.normal(size=3)) for _ in range(5)])
    assert np.allclose(invert_rigid(Ts) @ Ts, np.eye(4), atol=1e-12)
    T_ref = Ts[0]
    T_rel = relative_pose(Ts, T_ref)
    # maps reference-camera points to query-camera points
    p_world = np.array([0.1, -0.2, 0.5, 1.0])
    p_ref = T_ref @ p_world
    for i in range(5):
        assert np.allclose(T_rel[i] @ p_ref, Ts[i] @ p_world)
    assert np.allclose(T_rel[0], np.eye(4), atol=1e-12)
    # camera centres: T C = 0
    C = camera_centres(Ts)
    for i in range(5):
        assert np.allclose(Ts[i] @ np.append(C[i], 1.0), [0, 0, 0, 1], atol=1e-12)


def test_skew_is_cross_product():
    rng = np.random.default_rng(1)
    for _ in range(10):
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(skew(a) @ b, np.cross(a, b))
    assert skew(np.zeros((4, 3))).shape == (4, 3, 3)


def test_check_rigid_rejects_bad_poses():
    good = rigid(rodrigues([0.1, 0.2, 0.3]), [1, 2, 3])
    assert np.array_equal(check_rigid(good, "T"), good)
    # float32 storage noise is accepted
    check_rigid(good.astype(np.float32), "T")
    with pytest.raises(HndrError, match="4x4"):
        check_rigid(np.eye(3), "T")
    bad = good.copy()
    bad[0, 0] = np.nan
    with pytest.raises(HndrError, match="non-finite"):
        check_rigid(bad, "T")
    scaled = good.copy()
    scaled[:3, :3] *= 1.1
    with pytest.raises(HndrError, match="not rigid"):
        check_rigid(scaled, "T")
    refl = good.copy()
    refl[:3, 0] *= -1
    with pytest.raises(HndrError, match="not rigid"):
        check_rigid(refl, "T")
    sing = good.copy()
    sing[:3, :3] = 0
    with pytest.raises(HndrError, match="singular"):
        check_rigid(sing, "T")
    row = good.copy()
    row[3] = [0, 0, 0.5, 1]
    with pytest.raises(HndrError, match="not rigid"):
        check_rigid(row, "my_key")
    orth, det, last = rigid_error(good)
    assert orth < 1e-12 and det == pytest.approx(1) and last == 0


def test_small_angle_pose_is_eq1():
    r = np.array([1e-3, -2e-3, 5e-4])
    t = np.array([0.004, -0.002, 0.0005])
    P = small_angle_pose(r, t)
    expected = np.array(
        [[1, -r[2], r[1], t[0]], [r[2], 1, -r[0], t[1]], [-r[1], r[0], 1, t[2]], [0, 0, 0, 1]]
    )
    assert np.allclose(P, expected)
    assert small_angle_pose(np.zeros((3, 3)), np.zeros(3)).shape == (3, 4, 4)


@given(st.floats(0.0, 0.5), vec3, vec3)
@settings(max_examples=100, deadline=None)
def test_small_angle_error_bounded_for_hand_shake(angle_deg, axis, point_dir):
    """For rotations <= 0.5 deg the small-angle pose moves points within 0.6 m by
    less than the documented bound, and that bound is below 25 um (far below the
    mm-scale parallax the solvers measure)."""
    if np.linalg.norm(axis) < 1e-3 or np.linalg.norm(point_dir) < 1e-3:
        return
    th = np.radians(angle_deg)
    w = axis / np.linalg.norm(axis) * th
    p = point_dir / np.linalg.norm(point_dir) * 0.6
    t = np.array([0.003, -0.004, 0.001])
    exact = so3_exp(w) @ p + t
    approx = small_angle_pose(w, t)[:3, :3] @ p + t
    err = np.linalg.norm(exact - approx)
    bound = small_angle_error_bound(th, 0.6)
    assert err <= bound + 1e-15
    assert bound <= 0.6 * np.radians(0.5) ** 2 / 2 * 1.01
    assert bound < 25e-6


def test_small_angle_error_bound_is_tight_enough():
    """The bound is within 2x of the worst case (a point orthogonal to the axis)."""
    th = np.radians(0.5)
    w = np.array([0.0, 0.0, th])
    p = np.array([0.6, 0.0, 0.0])
    err = np.linalg.norm(so3_exp(w) @ p - small_angle_pose(w, np.zeros(3))[:3, :3] @ p)
    assert small_angle_error_bound(th, 0.6) < 2 * err
