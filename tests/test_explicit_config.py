"""ClassicConfig: defaults, JSON loading, overrides, rejection of bad fields."""

import json

import pytest

from hndr_classic.errors import ConfigError, HndrError
from hndr_classic.explicit.config import ClassicConfig, load_config


def test_defaults_match_paper():
    cfg = load_config()
    assert cfg.patch_size == 11 and cfg.alpha == 0.01 and cfg.patch_sigma is None
    assert cfg.use_offsets and cfg.lidar_init == "zavg"
    # the search's own settings differ from the refinement's on purpose
    assert cfg.search_patch_size < cfg.patch_size and cfg.search_alpha == 0.0
    assert load_config(None, {"search_alpha": None}).search_alpha is None


def test_json_then_overrides(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"patch_size": 7, "alpha": 0.1, "iterations": [3, 2]}))
    cfg = load_config(p, {"alpha": 0.0, "use_offsets": False, "lidar_init": "constant_1m"})
    assert cfg.patch_size == 7 and cfg.iterations == [3, 2]
    assert cfg.alpha == 0.0 and cfg.use_offsets is False and cfg.lidar_init == "constant_1m"
    assert isinstance(cfg.alpha, float)


@pytest.mark.parametrize("values, key", [
    ({"patch_sizee": 11}, "patch_sizee"),
    ({"patch_size": 10}, "patch_size"),
    ({"patch_size": "11"}, "patch_size"),
    ({"alpha": -1}, "alpha"),
    ({"alpha": True}, "alpha"),
    ({"search_best_frames": 0.0}, "search_best_frames"),
    ({"search_best_frames": 1.5}, "search_best_frames"),
    ({"robust": "tukey"}, "robust"),
    ({"lidar_init": "phone"}, "lidar_init"),
    ({"use_offsets": 1}, "use_offsets"),
    ({"iterations": []}, "iterations"),
    ({"iterations": [2, -1]}, "iterations"),
    ({"conf_min": 0}, "conf_min"),
    ({"linear_solver": "magic"}, "linear_solver"),
    ({"max_step_px": 0}, "max_step_px"),
    ({"search_patch_size": 6}, "search_patch_size"),
    ({"search_alpha": -0.1}, "search_alpha"),
    ({"search_alpha": "0"}, "search_alpha"),
    ({"lidar_target": "lidar"}, "lidar_target"),
    ({"search_min_range_m": -1}, "search_min_range_m"),
    ({"search_shift_px": -1}, "search_shift_px"),
    ({"fine_max_frames": 0}, "fine_max_frames"),
    ({"fine_level_pixels": -5}, "fine_level_pixels"),
    ({"lidar_noise_trend_degree": 3}, "lidar_noise_trend_degree"),
    ({"lidar_noise_trend_degree": -1}, "lidar_noise_trend_degree"),
    ({"lidar_noise_trend_degree": 1.5}, "lidar_noise_trend_degree"),
    ({"pose_prior_structure": "correlated"}, "pose_prior_structure"),
])
def test_bad_fields_rejected_naming_the_key(values, key):
    with pytest.raises(ConfigError) as exc:
        load_config(None, values)
    assert str(exc.value).startswith(key + ":")
    assert isinstance(exc.value, HndrError)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.json")
    p = tmp_path / "bad.json"
    p.write_text("{ alpha: 1 ")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(p)
    p.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="JSON object"):
        load_config(p)


def test_to_dict_roundtrip():
    cfg = ClassicConfig(patch_size=5)
    assert load_config(None, cfg.to_dict()).to_dict() == cfg.to_dict()


def test_lidar_noise_trend_degree_follows_pose_refinement_unless_set():
    from hndr_classic.explicit.config import lidar_trend_degree

    assert load_config().lidar_noise_trend_degree is None
    assert lidar_trend_degree(load_config()) == 2
    assert lidar_trend_degree(load_config(None, {"refine_poses": False})) == 0
    assert lidar_trend_degree(load_config(None, {"refine_poses": False,
                                                 "lidar_noise_trend_degree": 1})) == 1
    assert lidar_trend_degree(load_config(None, {"lidar_noise_trend_degree": 0})) == 0
    assert load_config(None, {"lidar_noise_trend_degree": None}).lidar_noise_trend_degree is None
