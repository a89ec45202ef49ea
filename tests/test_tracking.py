"""Tracking-error model of synthetic stored poses, and relative-pose error metrics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hndr_classic.errors import ConfigError, HndrError
from hndr_classic.geometry.pose import so3_exp
from hndr_classic.pose_metrics import relative_pose_errors, relative_poses
from hndr_classic.synth.bundle import plan_bundle
from hndr_classic.synth.config import SynthConfig
from hndr_classic.synth.tracking import TrackingError, apply_tracking_error


def _rngs(seed):
    return [np.random.default_rng([seed, k]) for k in (1, 2, 3)]


def _true_path(n=120, seed=0):
    cfg = SynthConfig("relief", num_frames=n, seed=seed, scale=4).with_exact_poses()
    return plan_bundle(cfg).T_true


def test_default_synth_poses_carry_tracking_error_and_exact_is_special_case():
    cfg = SynthConfig("relief", num_frames=30, seed=1, scale=4)
    assert not cfg.tracking.is_exact
    plan = plan_bundle(cfg)
    # every stored pose differs from the truth, frame 0 included
    diff = np.abs(plan.T_stored - plan.T_true).max(axis=(1, 2))
    assert (diff > 1e-7).all()
    exact = plan_bundle(cfg.with_exact_poses())
    assert np.array_equal(exact.T_stored, exact.T_true)
    # the rendering (true poses) does not depend on the tracking error
    assert np.array_equal(exact.T_true, plan.T_true)


def test_path_scale_error_scales_every_baseline():
    T = _true_path()
    model = TrackingError(0.0, 0.0, 2.0, 0.0, 0.0)
    T_s = apply_tracking_error(T, model, *_rngs(5))
    s = 1.0 + np.random.default_rng([5, 1]).standard_normal() * 0.02
    rel_s, rel_t = relative_poses(T_s), relative_poses(T)
    # camera centres in the reference frame scale by s, orientations unchanged
    c_s = -np.einsum("nji,nj->ni", rel_s[:, :3, :3], rel_s[:, :3, 3])
    c_t = -np.einsum("nji,nj->ni", rel_t[:, :3, :3], rel_t[:, :3, 3])
    # float32-rounded true rotations are orthonormal to ~1e-7: sub-micrometre slack
    assert np.allclose(c_s, s * c_t, atol=5e-7)
    err = relative_pose_errors(rel_s, rel_t)
    assert err["baseline_scale_pct"] == pytest.approx(100 * (s - 1), rel=1e-3)
    assert err["rotation_rms_deg"] < 1e-9


def test_frame0_noise_enters_every_relative_pose():
    T = _true_path(30)
    model = TrackingError(0.05, 0.003, 0.0, 0.0, 0.0)
    T_s = apply_tracking_error(T, model, *_rngs(2))
    assert np.abs(T_s[0] - T[0]).max() > 1e-6
    # with frame 0 alone perturbed, all relative poses change alike
    T_only0 = T.copy()
    T_only0[0] = T_s[0]
    e = relative_poses(T_only0)[1:] - relative_poses(T)[1:]
    assert (np.abs(e).max(axis=(1, 2)) > 1e-6).all()


def test_drift_is_a_random_walk_of_the_stated_size():
    T = _true_path(120)
    model = TrackingError(0.0, 0.0, 0.0, 0.2, 0.01)
    ends_t, ends_r, starts = [], [], []
    for seed in range(300):
        rel = relative_poses(apply_tracking_error(T, model, *_rngs(seed)))
        ref = relative_poses(T)
        ends_t.append(rel[-1, :3, 3] - ref[-1, :3, 3])
        starts.append(np.abs(rel[0] - np.eye(4)).max())
        D = rel[-1, :3, :3] @ ref[-1, :3, :3].T
        ends_r.append(np.degrees([D[2, 1], D[0, 2], D[1, 0]]))
    assert max(starts) < 1e-6  # no drift at frame 0 (and no noise in this model)
    # per-axis std after 2 s (119 steps of 1/120 variance each): 0.2 mm, 0.01 deg
    assert np.std(np.array(ends_t) * 1e3) == pytest.approx(0.2 * np.sqrt(119 / 120), rel=0.15)
    assert np.std(np.array(ends_r)) == pytest.approx(0.01 * np.sqrt(119 / 120), rel=0.15)


def test_tracking_error_rejects_bad_values():
    with pytest.raises(ConfigError, match="tracking_scale_pct"):
        TrackingError(scale_pct=80.0)
    with pytest.raises(ConfigError, match="tracking_noise_mm"):
        TrackingError(noise_mm=float("nan"))
    with pytest.raises(ConfigError, match="pose_drift_mm"):
        SynthConfig("relief", pose_drift_mm=-1.0)


def test_relative_pose_errors_recover_known_perturbations():
    rng = np.random.default_rng(0)
    n = 20
    true = np.tile(np.eye(4), (n, 1, 1))
    true[:, :3, :3] = so3_exp(rng.normal(0, 0.005, (n, 3)))
    true[1:, :3, 3] = rng.normal(0, 3e-3, (n - 1, 3))
    est = true.copy()
    # 0.001 degree about a random axis per frame, stored in float32 as a phone does
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    est[:, :3, :3] = so3_exp(axes * np.radians(0.001)) @ true[:, :3, :3]
    est[1:, :3, 3] += np.array([0.0, 0.0, 0.1e-3])
    err = relative_pose_errors(est, true)
    assert err["rotation_rms_deg"] == pytest.approx(0.001, rel=1e-6)
    assert err["translation_rms_mm"] == pytest.approx(0.1, rel=1e-9)
    assert err["frames"] == n - 1
    with pytest.raises(HndrError, match="T_qry_from_ref"):
        relative_pose_errors(est[:3], true)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.5, 2.0), st.integers(0, 10_000))
def test_scale_error_is_the_least_squares_scale(scale, seed):
    rng = np.random.default_rng(seed)
    true = np.tile(np.eye(4), (8, 1, 1))
    true[1:, :3, 3] = rng.normal(0, 3e-3, (7, 3))
    est = true.copy()
    est[:, :3, 3] *= scale
    err = relative_pose_errors(est, true)
    assert err["baseline_scale_pct"] == pytest.approx(100 * (scale - 1), abs=1e-9)
    assert err["translation_rms_mm"] == pytest.approx(
        abs(scale - 1) * np.sqrt(np.mean(np.sum(true[1:, :3, 3] ** 2, 1))) * 1e3, rel=1e-9)


def test_refine_writes_poses_and_evaluate_reports_pose_errors(tmp_path, capsys):
    import json

    from compare.cli import main
    from hndr_classic.synth.bundle import render_bundle

    path = render_bundle(SynthConfig("relief", num_frames=4, seed=3, scale=4), tmp_path / "b.npz")
    out = tmp_path / "z.npz"
    assert main(["refine", str(path), "--method", "zavg", "--out", str(out), "--quiet"]) == 0
    with np.load(out) as f:
        T = f["T_qry_from_ref"]
    assert T.shape == (4, 4, 4) and T.dtype == np.float64
    assert np.allclose(T[0], np.eye(4))
    capsys.readouterr()
    assert main(["evaluate", str(path), str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    # zavg does not refine poses: the written poses are the stored ones
    assert res["pose_refined_translation_rms_mm"] == pytest.approx(
        res["pose_stored_translation_rms_mm"])
    assert 0 < res["pose_stored_translation_rms_mm"] < 1.0
    assert "gt_bias_mm" in res
