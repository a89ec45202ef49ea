"""Config presets, JSON files and validation of the neural solver."""

import json

import pytest

pytest.importorskip("torch")

from hndr_classic.errors import ConfigError  # noqa: E402
from hndr_neural.config import config_from_dict, load_config  # noqa: E402
from hndr_neural.train import resolve_device  # noqa: E402


def test_paper_preset_has_the_papers_numbers():
    c = load_config("paper")
    assert c.model.num_freqs == 6 and c.model.include_input and c.model.use_rgb
    assert c.model.hidden_width == 256 and c.model.hidden_layers == 4
    assert c.train.num_samples == 4096 and c.train.patch_size == 11
    assert c.train.alpha == 0.01 and c.train.lr_decay == 0.985 and c.train.epochs == 200
    assert c.train.min_depth == 0.05 and c.train.jitter_px == 0.05
    assert c.train.lr == 5e-5          # the code's (the text says 1e-5), documented
    assert c.confidence.median_size == 5 and c.confidence.median_padding == "reflect"
    assert load_config("official").confidence.median_size == 11
    assert c.patch_margin == 5.0
    assert load_config().to_dict() == c.to_dict()


def test_quick_preset_is_shorter_and_same_model():
    q, p = load_config("quick"), load_config("paper")
    assert q.train.epochs < p.train.epochs
    assert q.model == p.model


def test_json_file_nested_dotted_and_bare_keys(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"preset": "quick", "train": {"lr": 1e-4}, "confidence.median_size": 11,
                             "epochs": 3, "alpha": 0}))
    c = load_config(config_path=f)
    assert c.preset == "quick" and c.train.lr == 1e-4 and c.confidence.median_size == 11
    assert c.train.epochs == 3 and isinstance(c.train.epochs, int)
    assert c.train.alpha == 0.0 and isinstance(c.train.alpha, float)
    # overrides win over the file; the CLI preset wins over the file's
    c2 = load_config("paper", f, {"epochs": 7})
    assert c2.preset == "paper" and c2.train.epochs == 7
    assert config_from_dict(c2.to_dict()).to_dict() == c2.to_dict()


@pytest.mark.parametrize("values, key", [
    ({"epochs": -1}, "train.epochs"),
    ({"epochs": 2.5}, "train.epochs"),
    ({"lr": 0}, "train.lr"),
    ({"lr": "fast"}, "train.lr"),
    ({"patch_size": 10}, "train.patch_size"),
    ({"median_size": 4}, "confidence.median_size"),
    ({"lr_decay": 1.5}, "train.lr_decay"),
    ({"num_samples": 0}, "train.num_samples"),
    ({"min_depth": 0.0}, "train.min_depth"),
    ({"rgb_source": "left"}, "model.rgb_source"),
    ({"device": "tpu"}, "runtime.device"),
    ({"include_input": 1}, "model.include_input"),
    ({"no_such_key": 1}, "no_such_key"),
    ({"train": {"nope": 1}}, "train.nope"),
])
def test_bad_values_are_rejected_with_the_key(values, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("quick", overrides=values)


def test_bad_files_and_presets(tmp_path):
    with pytest.raises(ConfigError, match="preset"):
        load_config("fast")
    with pytest.raises(ConfigError, match="not found"):
        load_config(config_path=tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="JSON"):
        load_config(config_path=bad)
    arr = tmp_path / "arr.json"
    arr.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="object"):
        load_config(config_path=arr)


def test_device_resolution():
    import torch

    assert resolve_device("cpu").type == "cpu"
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="cuda"):
            resolve_device("cuda")
    with pytest.raises(ConfigError, match="device"):
        resolve_device("gpu0")
