"""Typed configuration of the implicit (neural) solver, its presets and JSON files.

Resolution order (later wins): preset (``paper`` unless told otherwise) -> JSON file
(``--config FILE``, a flat object of field names; it may name its own ``"preset"``)
-> ``RefineRequest.overrides``. Every value is checked by :meth:`NeuralConfig.validate`
and a bad one raises :class:`~hndr_classic.errors.ConfigError` naming the key.

Where the paper's text and its public code differ, the chosen default and the
alternative are listed in ``docs/neural-solver.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from hndr_classic.jsonfile import read_json
from hndr_classic.errors import ConfigError


@dataclass
class ModelConfig:
    """The coordinate MLP and its input encoding.

    Attributes
    ----------
    num_freqs : int
        ``L`` of the NeRF positional encoding of each of the 3 point coordinates.
    include_input : bool
        Keep the raw coordinates beside the sin/cos features (code: yes), giving
        ``(2L + 1) * 3`` values.
    use_rgb : bool
        Append the patch-centre RGB in ``[0, 1]`` to the encoding.
    rgb_source : str
        ``"query"``: ``I_q(x)`` as in the paper's Eq. (ray generation);
        ``"reference"``: ``I_r(x_r)``, the colour reconstruction uses.
    hidden_width : int
        Width of every hidden layer (256).
    hidden_layers : int
        Hidden layers after the first one (4): first layer + 4 hidden + linear out.
    use_offsets : bool
        ``True`` (paper): ``z' = z + relu(C) dz``. ``False``: the paper's "direct
        depth" ablation, ``z' = dz`` (``C`` unused).
    """

    num_freqs: int = 6
    include_input: bool = True
    use_rgb: bool = True
    rgb_source: str = "query"
    hidden_width: int = 256
    hidden_layers: int = 4
    use_offsets: bool = True


@dataclass
class ConfidenceConfig:
    """The explicit learnable ``H x W`` confidence map ``C`` (applied as ``relu(C) dz``).

    Attributes
    ----------
    init : str
        ``"texture"``: the code's edge-filter initialisation; ``"constant"``: every
        pixel ``eps + scale`` (an ablation).
    eps, scale : float
        ``C0 = eps + scale * E / max(E)`` (code: 1e-5 and 0.02).
    pool : int
        Max-pool factor at full resolution (1920 rows); scaled with the image so the
        map covers the same part of the scene at any size.
    blur_taps : int
        Gaussian blur kernel size on the pooled map (25).
    blur_sigma : float
        Its sigma in pooled pixels (15).
    median_size : int
        Median filter applied to ``C`` once per epoch (paper 5, code 11; 0 or 1 = off).
    learnable : bool
        Train ``C`` (paper: yes).
    """

    init: str = "texture"
    eps: float = 1e-5
    scale: float = 0.02
    pool: int = 4
    blur_taps: int = 25
    blur_sigma: float = 15.0
    median_size: int = 5
    learnable: bool = True


@dataclass
class TrainConfig:
    """Optimisation of the MLP and ``C`` with the backward-forward projection step.

    Attributes
    ----------
    epochs : int
        One epoch = one pass over the N-1 query frames, one frame per step (200).
    lr : float
        Adam learning rate (paper 1e-5, code 5e-5).
    lr_decay : float
        Exponential decay of the learning rate per epoch (0.985).
    num_samples : int
        ``M`` query pixels per step (4096).
    patch_size : int
        Side ``K`` of the Gaussian-weighted patches (11).
    patch_sigma : float or None
        Gaussian sigma in pixels; ``None`` = ``K / 5`` (code).
    alpha : float
        Weight of the LiDAR (depth offset) term (0.01).
    jitter_px : float
        Std of Gaussian jitter added to the MLP's pixel inputs in training (0.05).
    min_depth : float
        Clamp of the refined depth, metres (0.05).
    margin : float or None
        Query pixels are drawn uniformly inside this margin; ``None`` = ``(K - 1) / 2``.
    offset_direction : str
        ``"ray"``: the refined point moves along the reference ray through ``x_r``
        (so depth ``z'`` belongs to pixel ``x_r``, as reconstruction assumes);
        ``"z"``: the paper's literal Eq. (mlp_forward), ``[x, y, z + dz]``.
    shuffle : bool
        Visit the query frames in a fresh random order each epoch.
    downscale : int
        Train on images reduced by this integer factor (area resize, intrinsics
        scaled); reconstruction is always at the bundle's resolution. 1 = as stored.
    lidar_init : str
        ``"lidar"`` (paper): phone depth in training, ``Z_avg`` in reconstruction.
        ``"constant_1m"``: the paper's no-LiDAR ablation, ``Z = 1 m`` everywhere
        (use with ``alpha = 0``).
    """

    epochs: int = 200
    lr: float = 5e-5
    lr_decay: float = 0.985
    num_samples: int = 4096
    patch_size: int = 11
    patch_sigma: float | None = None
    alpha: float = 0.01
    jitter_px: float = 0.05
    min_depth: float = 0.05
    margin: float | None = None
    offset_direction: str = "ray"
    shuffle: bool = True
    downscale: int = 1
    lidar_init: str = "lidar"


@dataclass
class RuntimeConfig:
    """Where and how it runs (none of this changes the trained model on one device).

    Attributes
    ----------
    device : str
        ``"auto"`` (CUDA if available), ``"cpu"`` or ``"cuda"``.
    recon_chunk : int
        Pixels per MLP call in reconstruction.
    checkpoint_every : int
        Epochs between checkpoints in ``work_dir`` (the last epoch always saves).
    log_csv : bool
        Write ``losses.csv`` (one row per epoch) in ``work_dir``.
    deterministic : bool
        ``torch.use_deterministic_algorithms`` during training (CPU runs are then
        bit-reproducible for a seed).
    num_threads : int
        CPU threads for torch during the run (1). A fixed count keeps CPU runs
        bit-reproducible for a seed whatever the machine's load (reductions split
        across threads round differently); on the shared 2-core machine 1 thread was
        also measured up to 16x faster than 2 (no spinning on busy cores).
        0 = auto: 1 thread when the machine is already busy (1-minute load average
        >= 1), else torch's default.
    """

    device: str = "auto"
    recon_chunk: int = 1 << 17
    checkpoint_every: int = 1
    log_csv: bool = True
    deterministic: bool = True
    num_threads: int = 1


@dataclass
class NeuralConfig:
    """Complete configuration of the neural solver.

    Attributes
    ----------
    preset : str
        Name of the preset it started from (informational).
    model, confidence, train, runtime : the sections above.
    """

    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    confidence: ConfidenceConfig = field(default_factory=ConfidenceConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    # ----------------------------------------------------------------- helpers
    def to_dict(self) -> dict:
        """Nested JSON-ready dict."""
        return dataclasses.asdict(self)

    def model_dict(self) -> dict:
        """Fields that determine the trained weights (checked on ``--resume``)."""
        d = self.to_dict()
        d.pop("runtime")
        d.pop("preset")
        d["train"].pop("epochs")  # a resumed run may be extended
        return d

    def validate(self) -> NeuralConfig:
        """Check every value; raise :class:`ConfigError` naming the first bad key."""
        m, c, t, r = self.model, self.confidence, self.train, self.runtime
        _int(m.num_freqs, "model.num_freqs", 0, 20)
        _bool(m.include_input, "model.include_input")
        _bool(m.use_rgb, "model.use_rgb")
        _choice(m.rgb_source, "model.rgb_source", ("query", "reference"))
        _int(m.hidden_width, "model.hidden_width", 1, 8192)
        _int(m.hidden_layers, "model.hidden_layers", 0, 64)
        _bool(m.use_offsets, "model.use_offsets")
        if not m.include_input and m.num_freqs == 0 and not m.use_rgb:
            raise ConfigError("model: the MLP has no input (num_freqs = 0, no raw input, no RGB)")
        _choice(c.init, "confidence.init", ("texture", "constant"))
        _num(c.eps, "confidence.eps", 0.0, None)
        _num(c.scale, "confidence.scale", 0.0, None, strict_low=True)
        _int(c.pool, "confidence.pool", 1, 64)
        _odd(c.blur_taps, "confidence.blur_taps")
        _num(c.blur_sigma, "confidence.blur_sigma", 0.0, None, strict_low=True)
        _int(c.median_size, "confidence.median_size", 0, 31)
        if c.median_size > 1 and c.median_size % 2 == 0:
            raise ConfigError(f"confidence.median_size: must be odd (or 0 = off), got {c.median_size}")
        _bool(c.learnable, "confidence.learnable")
        _int(t.epochs, "train.epochs", 0, 100000)
        _num(t.lr, "train.lr", 0.0, 1.0, strict_low=True)
        _num(t.lr_decay, "train.lr_decay", 0.0, 1.0, strict_low=True)
        _int(t.num_samples, "train.num_samples", 1, 1 << 22)
        _odd(t.patch_size, "train.patch_size")
        if t.patch_sigma is not None:
            _num(t.patch_sigma, "train.patch_sigma", 0.0, None, strict_low=True)
        _num(t.alpha, "train.alpha", 0.0, None)
        _num(t.jitter_px, "train.jitter_px", 0.0, None)
        _num(t.min_depth, "train.min_depth", 0.0, None, strict_low=True)
        if t.margin is not None:
            _num(t.margin, "train.margin", 0.0, None)
        _choice(t.offset_direction, "train.offset_direction", ("ray", "z"))
        _bool(t.shuffle, "train.shuffle")
        _int(t.downscale, "train.downscale", 1, 16)
        _choice(t.lidar_init, "train.lidar_init", ("lidar", "constant_1m"))
        _choice(r.device, "runtime.device", ("auto", "cpu", "cuda"))
        _int(r.recon_chunk, "runtime.recon_chunk", 1, 1 << 24)
        _int(r.checkpoint_every, "runtime.checkpoint_every", 1, 100000)
        _bool(r.log_csv, "runtime.log_csv")
        _bool(r.deterministic, "runtime.deterministic")
        _int(r.num_threads, "runtime.num_threads", 0, 256)
        return self

    @property
    def patch_margin(self) -> float:
        t = self.train
        return (t.patch_size - 1) / 2.0 if t.margin is None else float(t.margin)


# ---------------------------------------------------------------- validators
def _bool(v, key):
    if not isinstance(v, bool):
        raise ConfigError(f"{key}: expected true or false, got {v!r}")


def _int(v, key, lo, hi):
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{key}: expected an integer, got {v!r}")
    if v < lo or (hi is not None and v > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise ConfigError(f"{key}: {v} is out of range ({rng})")


def _odd(v, key):
    _int(v, key, 1, 101)
    if v % 2 != 1:
        raise ConfigError(f"{key}: must be odd, got {v}")


def _num(v, key, lo, hi, strict_low=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{key}: expected a number, got {v!r}")
    v = float(v)
    if v != v or v in (float("inf"), float("-inf")):
        raise ConfigError(f"{key}: must be finite, got {v}")
    if lo is not None and (v <= lo if strict_low else v < lo):
        raise ConfigError(f"{key}: must be {'>' if strict_low else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ConfigError(f"{key}: must be <= {hi}, got {v}")


def _choice(v, key, options):
    if v not in options:
        raise ConfigError(f"{key}: {v!r} is not one of {', '.join(options)}")


# ---------------------------------------------------------------- presets
def paper_config() -> NeuralConfig:
    """The paper's method and schedule (200 epochs; hours on a CPU at full size)."""
    return NeuralConfig(preset="paper")


def quick_config() -> NeuralConfig:
    """For tests and the demo: minutes on 2 CPU cores at 480x360 with 30 frames.

    Same model, step and loss as ``paper``; fewer epochs with a larger learning rate
    and faster decay so most of the paper's total step size is covered.
    """
    cfg = NeuralConfig(preset="quick")
    cfg.train.epochs = 30
    cfg.train.lr = 5e-4
    cfg.train.lr_decay = 0.95
    cfg.train.num_samples = 4096
    return cfg


PRESETS = {"paper": paper_config, "quick": quick_config}

_SECTIONS = {"model": ModelConfig, "confidence": ConfidenceConfig,
             "train": TrainConfig, "runtime": RuntimeConfig}


def _field_index() -> dict[str, tuple[str, str]]:
    """Map ``"section.name"`` and unambiguous bare ``"name"`` to (section, name)."""
    out: dict[str, tuple[str, str]] = {}
    bare: dict[str, list[tuple[str, str]]] = {}
    for sec, cls in _SECTIONS.items():
        for f in fields(cls):
            out[f"{sec}.{f.name}"] = (sec, f.name)
            bare.setdefault(f.name, []).append((sec, f.name))
    for name, targets in bare.items():
        if len(targets) == 1:
            out.setdefault(name, targets[0])
    return out


def apply_values(cfg: NeuralConfig, values: dict, source: str) -> NeuralConfig:
    """Set config fields from a dict.

    Accepts nested sections (``{"train": {"lr": 1e-4}}``), dotted keys
    (``{"train.lr": 1e-4}``) or unambiguous bare field names (``{"lr": 1e-4}``).

    Raises
    ------
    ConfigError
        On unknown keys or wrong structure; values are validated afterwards.
    """
    if not isinstance(values, dict):
        raise ConfigError(f"{source}: expected a JSON object of config fields")
    index = _field_index()
    for key, value in values.items():
        if key == "preset":
            continue
        if key in _SECTIONS and isinstance(value, dict):
            for sub, v in value.items():
                full = f"{key}.{sub}"
                if full not in index:
                    raise ConfigError(f"{full}: unknown config key (in {source})")
                setattr(getattr(cfg, key), sub, _coerce(v))
            continue
        if key not in index:
            raise ConfigError(f"{key}: unknown config key (in {source})")
        sec, name = index[key]
        setattr(getattr(cfg, sec), name, _coerce(value))
    return cfg


def _coerce(v: Any) -> Any:
    # JSON has one number type: 1.0 for an int field is accepted as 1 by validation
    # only if it is integral.
    if isinstance(v, float) and v.is_integer() and abs(v) < 2**31:
        return _IntegralFloat(v)
    return v


class _IntegralFloat(float):
    """A JSON number with an integral value: valid for int and float fields."""


def _normalise_types(cfg: NeuralConfig) -> None:
    for sec, cls in _SECTIONS.items():
        obj = getattr(cfg, sec)
        for f in fields(cls):
            v = getattr(obj, f.name)
            default = f.default
            int_field = isinstance(default, int) and not isinstance(default, bool)
            if isinstance(v, _IntegralFloat):
                setattr(obj, f.name, int(v) if int_field else float(v))
            elif (isinstance(default, float) or default is None) and isinstance(v, int) \
                    and not isinstance(v, bool):
                setattr(obj, f.name, float(v))


def load_config(preset: str | None = None, config_path: str | Path | None = None,
                overrides: dict | None = None) -> NeuralConfig:
    """Build and validate a config.

    Parameters
    ----------
    preset : str, optional
        ``"paper"`` (default) or ``"quick"``.
    config_path : path-like, optional
        JSON file of fields (nested, dotted or bare names); may hold ``"preset"``.
    overrides : dict, optional
        Fields applied last.

    Returns
    -------
    NeuralConfig

    Raises
    ------
    ConfigError
    """
    file_values = None
    if config_path is not None:
        path = Path(config_path)
        file_values = read_json(path, "config file")
        if not isinstance(file_values, dict):
            raise ConfigError(f"{path}: expected a JSON object of config fields")
        if preset is None and "preset" in file_values:
            preset = file_values["preset"]
    name = preset or "paper"
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown {name!r} (choose from {', '.join(PRESETS)})")
    cfg = PRESETS[name]()
    if file_values is not None:
        apply_values(cfg, file_values, str(config_path))
    if overrides:
        apply_values(cfg, overrides, "overrides")
    _normalise_types(cfg)
    return cfg.validate()


def config_from_dict(d: dict) -> NeuralConfig:
    """Rebuild a config from :meth:`NeuralConfig.to_dict` output (checkpoints)."""
    cfg = NeuralConfig(preset=d.get("preset", "paper"))
    apply_values(cfg, {k: v for k, v in d.items() if k != "preset"}, "checkpoint")
    _normalise_types(cfg)
    return cfg.validate()
