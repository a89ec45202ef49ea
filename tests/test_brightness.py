"""Per-frame affine brightness (``brightness = "affine"``, hndr_classic/explicit/brightness.py)
and the synthetic generator's exposure jitter."""

from __future__ import annotations

import numpy as np
import pytest

from hndr_classic.bundle import load_bundle
from hndr_classic.explicit.brightness import MIN_PIXELS, estimate_brightness, match_moments
from hndr_classic.synth.bundle import exposure_gains, render_bundle
from hndr_classic.synth.config import SynthConfig


def test_match_moments_recovers_gain_and_offset_despite_outliers():
    rng = np.random.default_rng(0)
    q = rng.uniform(0.1, 0.9, 50_000)
    ref = 0.93 * q + 0.021 + rng.normal(0, 0.004, q.size)
    bad = rng.random(q.size) < 0.03          # occlusions / specular spots
    ref[bad] = rng.uniform(0, 1, bad.sum())
    gain, offset = match_moments(ref, q)
    assert gain == pytest.approx(0.93, rel=2e-3)
    assert offset == pytest.approx(0.021, abs=2e-3)
    # without the trimming the outliers pull the moments off
    g0, _ = match_moments(ref, q, iterations=0)
    assert abs(g0 - 0.93) > 5 * abs(gain - 0.93)


def test_match_moments_is_unbiased_where_least_squares_is_attenuated():
    """Misregistration noise on the query attenuates a least-squares slope; the
    moment ratio of two samples of the same content is not."""
    rng = np.random.default_rng(1)
    content = rng.uniform(0.2, 0.8, 40_000)
    q = content + rng.normal(0, 0.08, content.size)          # a pixel off: noisy query
    ref = 1.05 * (content + rng.normal(0, 0.08, content.size))
    gain, _ = match_moments(ref, q, iterations=0)
    slope = np.polyfit(q, ref, 1)[0]
    assert gain == pytest.approx(1.05, rel=1e-2)
    assert slope < 0.9 * 1.05   # var(content) / (var(content) + 0.08^2) = 0.82


def test_gain_model_is_a_ratio_of_means_and_ignores_interpolation():
    """The gain model fits ``ref = a qry``; a sub-pixel resampling of a point-sampled
    texture (half a pixel by bilinear interpolation) keeps its mean, so the gain
    stays 1, while its standard deviation drops and an unblurred affine fit reads
    a spurious contrast gain."""
    rng = np.random.default_rng(2)
    q = rng.uniform(0.2, 0.8, 30_000)
    gain, offset = match_moments(0.95 * q, q, model="gain")
    assert (gain, offset) == (pytest.approx(0.95, rel=1e-9), 0.0)
    img = rng.uniform(0.1, 0.9, (200, 201))
    ref = img[:, 1:-1]
    half = 0.5 * (img[:, :-2] + img[:, 1:-1])      # the same texture, half a pixel over
    g_gain, _ = match_moments(ref.ravel(), half.ravel(), model="gain", iterations=0)
    g_aff, _ = match_moments(ref.ravel(), half.ravel(), model="affine", iterations=0)
    assert g_gain == pytest.approx(1.0, abs=2e-3)
    assert g_aff > 1.3                                # sqrt(2) for white texture
    with pytest.raises(ValueError, match="model"):
        match_moments(q, q, model="gamma")


def test_match_moments_declines_what_it_cannot_fit():
    assert match_moments(np.ones(MIN_PIXELS - 1), np.ones(MIN_PIXELS - 1)) == (1.0, 0.0)
    assert match_moments(np.linspace(0, 1, 5000), np.full(5000, 0.5)) == (1.0, 0.0)
    with pytest.raises(ValueError, match="same length"):
        match_moments(np.ones(10), np.ones(11))


def test_exposure_gains_are_reproducible_and_off_by_default():
    cfg = SynthConfig("relief", num_frames=40, seed=3, scale=4)
    assert np.array_equal(exposure_gains(cfg), np.ones(40))
    jit = SynthConfig("relief", num_frames=40, seed=3, scale=4, exposure_jitter_pct=2.0)
    g = exposure_gains(jit)
    assert np.array_equal(g, exposure_gains(jit))
    assert 0.01 < float(np.std(g)) < 0.03 and g[0] != 1.0   # frame 0 has its own draw
    from hndr_classic.errors import HndrError

    with pytest.raises(HndrError, match="exposure_jitter_pct"):
        SynthConfig("relief", num_frames=4, exposure_jitter_pct=-1.0)


@pytest.fixture(scope="module")
def jittered(tmp_path_factory):
    """Relief, 8 frames, exact poses, 3 % exposure jitter: (bundle, gains)."""
    cfg = SynthConfig("relief", num_frames=8, seed=5, scale=4,
                      exposure_jitter_pct=3.0).with_exact_poses()
    b = load_bundle(render_bundle(cfg, tmp_path_factory.mktemp("bright") / "j.npz"))
    return b, exposure_gains(cfg)


def _pose_level_problem(bundle, depth):
    from hndr_classic.explicit import api
    from hndr_classic.result import RefineRequest

    plan = api._plan(bundle, RefineRequest(progress=False))
    run = api._load(bundle, plan, RefineRequest(progress=False))
    lv = api._pose_level(plan.shapes, plan.cfg)
    shape = plan.shapes[lv]
    z = api._resize_depth(depth, shape)
    return run, run.problem(lv, run.z_lidar(lv)), lv, z


def test_estimated_gains_match_the_rendered_exposures(jittered):
    """At the true depth and poses each frame's correction is ``g_0 / g_i``, the
    ratio of the reference's exposure to the frame's (offset 0), to 0.3 %."""
    import functools

    b, g = jittered
    run, problem, lv, z = _pose_level_problem(b, b.gt_depth)
    est = estimate_brightness(problem, z, functools.partial(run.cache.raw, level=lv))
    assert sorted(est) == list(range(1, b.num_frames))
    for i, (gain, offset) in est.items():
        assert gain == pytest.approx(g[0] / g[i], rel=3e-3), i
        assert abs(offset) < 3e-3
    # at the LiDAR depth (a pixel or so off) the first estimate is nearly as good
    est0 = estimate_brightness(problem, run.z_lidar(lv), functools.partial(run.cache.raw, level=lv))
    for i, (gain, _) in est0.items():
        assert gain == pytest.approx(g[0] / g[i], rel=6e-3), i


def test_corrected_images_are_what_get_image_returns(jittered):
    b, _ = jittered
    run, problem, lv, z = _pose_level_problem(b, b.gt_depth)
    run.cache.brightness[2] = (1.1, -0.02)
    for level in (0, lv):
        raw = run.cache.raw(2, level)
        assert np.allclose(run.cache.get(2, level), 1.1 * raw - 0.02, atol=1e-6)
        assert np.array_equal(run.cache.get(3, level), run.cache.raw(3, level))


def test_solver_with_exposure_jitter_matches_one_exposure(tmp_path):
    """3 % per-frame exposure jitter (realistic tracking error, 12 frames, relief
    seed 23): trusting brightness constancy on the raw images takes the refined
    depth off (the gain reads as a zoom to the pose step: 3.30 mm against 2.96 since
    stop 31, when the scale gauge began to trust the LiDAR's level more and took back
    most of the depth level the zoom had moved; 4.6 against 2.9 at stop 29, over twice
    2.9 before it, when the final solve took the smooth error this leaves for the
    phone depth's and weighed the LiDAR less); the
    affine model gives the depth of the same bundle rendered at one exposure, and
    so does the pose step's high-pass without it."""
    from hndr_classic.explicit.api import refine_classic
    from hndr_classic.metrics import depth_metrics
    from hndr_classic.result import RefineRequest

    cfg = SynthConfig("relief", num_frames=12, seed=23, scale=4)
    clean = load_bundle(render_bundle(cfg, tmp_path / "c.npz"))
    jit = load_bundle(render_bundle(SynthConfig("relief", num_frames=12, seed=23, scale=4,
                                                exposure_jitter_pct=3.0), tmp_path / "j.npz"))

    def mae(b, **ov):
        r = refine_classic(b, RefineRequest(progress=False, overrides=dict(uncertainty=False, **ov)))
        return depth_metrics(r.depth, b.gt_depth)["gt_mae_mm"]

    m_clean, m_aff = mae(clean), mae(jit)
    # brightness constancy breaks the pose step only on the raw images: the pose
    # step's high-pass (pose_highpass_frac) removes most of a global gain's effect
    m_none_raw = mae(jit, brightness="none", pose_highpass_frac=0.0)
    m_none = mae(jit, brightness="none")
    print({"clean": m_clean, "affine": m_aff, "none (raw pose images)": m_none_raw,
           "none": m_none})
    assert m_aff < 1.05 * m_clean
    assert m_none_raw > 1.08 * m_aff
    assert m_none < 1.1 * m_clean


def test_brightness_ablation_switches_the_model_both_ways():
    from compare.ablations import ABLATIONS, parse_ablations
    from hndr_classic.errors import ConfigError
    from hndr_classic.explicit.config import load_config
    from hndr_neural.config import load_config as neural_config

    assert parse_ablations(["poses,brightness"]) == ["poses", "brightness"]
    v = {x.label: dict(x.overrides) for x in ABLATIONS["brightness"].variants}
    assert v == {"brightness constancy": {"brightness": "none"},
                 "per-frame gain and offset": {"brightness": "affine"}}
    assert load_config().brightness == "affine"
    assert load_config(overrides=v["brightness constancy"]).brightness == "none"
    with pytest.raises(ConfigError, match="brightness"):   # harness: "not supported"
        neural_config("quick", None, v["brightness constancy"])
    with pytest.raises(ConfigError, match="brightness"):
        load_config(overrides={"brightness": "gamma"})


def test_progress_bar_total_counts_the_frame_visits(jittered, monkeypatch):
    """The classic progress bar's total is the run's frame visits (brightness passes,
    the repeated sweep's refit included): it neither overshoots nor stops far short
    (levels that converge early visit a few frames less)."""
    import tqdm.auto

    from hndr_classic.explicit.api import refine_classic
    from hndr_classic.result import RefineRequest

    bars = []

    class Recorder:
        def __init__(self, *args, total=None, **kwargs):
            self.total, self.n = total, 0
            bars.append(self)

        def update(self, k=1):
            self.n += k

        def set_postfix_str(self, *args, **kwargs):
            pass

        def close(self):
            pass

    monkeypatch.setattr(tqdm.auto, "tqdm", Recorder)
    b, _ = jittered
    refine_classic(b, RefineRequest(progress=False, overrides={"uncertainty": False}))
    bar = bars[0]
    assert bar.total > 0
    assert 0.97 * bar.total <= bar.n <= bar.total


def test_refine_tells_the_user_when_exposures_differ():
    from compare.commands.bundle_tools import brightness_note

    assert brightness_note({}) is None
    assert brightness_note({"brightness_gain_range": [0.999, 1.002]}) is None
    # the estimator's error on frames of one exposure (independent renderer): silent
    assert brightness_note({"brightness_gain_range": [1.002, 1.009]}) is None
    assert brightness_note({"brightness_gain_range": [0.985, 1.004]}) is not None
    note = brightness_note({"brightness_gain_range": [0.9592, 1.0665]})
    assert note is not None and "0.959-1.067" in note and "brightness" in note
