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
    pe_pi : bool
        Frequencies ``2^k pi`` (NeRF, the paper's Eq.) or ``2^k`` (public code).
    coord_norm : str
        ``"wh"``: ``(u / (W-1), v / (H-1))``, both in [0, 1]; ``"code"``: the public
        code's ``(u / (H-1), v / (W-1))`` (swapped: a portrait image's ``u`` spans
        [0, 0.75], ``v`` [0, 1.33]).
    bias_init : str
        ``"zero"`` or ``"default"`` (PyTorch's uniform ``+-1/sqrt(fan_in)``, the code).
    """

    num_freqs: int = 6
    include_input: bool = True
    use_rgb: bool = True
    rgb_source: str = "query"
    hidden_width: int = 256
    hidden_layers: int = 4
    use_offsets: bool = True
    pe_pi: bool = True
    coord_norm: str = "wh"
    bias_init: str = "zero"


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
    median_padding : str
        Border of the median filter: ``"reflect"`` or ``"zero"`` (code).
    sample : str
        ``"point"``: ``relu(C(x_r))``, bilinear; ``"patch"`` (code): the ``K x K``
        patch of ``C`` around ``x_r`` averaged with the *unnormalised* Gaussian
        ``g`` (peak 1, sigma ``K/5``), ``relu(mean(g * C))`` (~0.245 x a smoothed C
        at K = 11).
    init_borders : str
        ``"reflect"``: same-size filters (reflect borders), ceil max-pool, bilinear
        upsampling; ``"valid"`` (code): unpadded edge filter and blur, floor
        max-pool, nearest-neighbour stretch of the smaller map back to ``H x W``.
    pool_scaling : bool
        Scale ``pool`` with the image rows (``round(pool H / 1920)``); the code uses
        the fixed numbers at any size.
    """

    init: str = "texture"
    eps: float = 1e-5
    scale: float = 0.02
    pool: int = 4
    blur_taps: int = 25
    blur_sigma: float = 15.0
    median_size: int = 5
    learnable: bool = True
    median_padding: str = "reflect"
    sample: str = "point"
    init_borders: str = "reflect"
    pool_scaling: bool = True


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
    loss_weights : str
        ``"gaussian"``: patch differences weighted by the normalised Gaussian of
        ``patch_sigma``; ``"uniform"`` (code): plain mean over the ``K x K`` RGB
        patch (``nn.MSELoss``).
    support : str
        ``"fixed"`` (paper, code): every patch uses the weights of ``loss_weights``.
        ``"adaptive"``: those weights times ``exp(-d_k / gamma)`` per sample,
        renormalised, with ``d_k`` the mean absolute RGB difference (0-255) of the
        reference patch's pixel ``k`` to its centre: adaptive support weights
        (Yoon and Kweon, CVPR 2005). A patch centred on the background next to a
        textured foreground otherwise matches at the foreground's disparity and the
        edge moves outward ("foreground fattening").
    windows : str
        ``"centred"`` (paper, code): each sample's patch is centred on its pixel.
        ``"shiftable"``: the patch cost is the lowest of five windows, the whole
        patch and its left, right, upper and lower halves (each keeping the centre
        row or column), with the support weights restricted to the window and
        renormalised (:func:`~hndr_neural.train.shiftable_window_weights`):
        shiftable windows, as in the explicit solver's plane sweep. A background
        pixel beside a depth edge is then matched on a window that does not reach
        across the edge, also where its colours do not tell it from the
        foreground's.
    robust : str
        ``"none"`` (paper, code): the loss is the patch MSE itself. ``"cauchy"``: each
        sample's patch MSE ``e`` enters as ``s^2 log(1 + e / s^2)``, ``s^2 =
        robust_scale`` times the step's median ``e`` (the explicit solver's robust
        loss and scale): a sample whose patch is occluded in the query frame, or
        lies on the other side of a depth edge there, stops dominating the step.
    robust_scale : float
        ``s^2`` in medians of the step's patch MSE (4, the explicit solver's).
    support_colour_scale : float or None
        ``gamma`` (0-255 units); ``None`` = measured per step, the median of
        ``d_k`` over the step's reference patches (the image's own contrast).
    out_of_bounds : str
        ``"drop"``: samples whose patches leave either image (or points behind a
        camera) are left out of both means; ``"zero"`` (code): bilinear samples
        outside the image read 0 (``grid_sample`` zero padding) and every sample
        counts in the means.
    sample_region : str
        ``"inside"``: centres uniform in ``[m, W-1-m] x [m, H-1-m]``; ``"code"``:
        ``m + U(0, 1) (W - 2m)`` (up to ``W - m``), as the code's random coords.
    refined_intrinsics : str
        Camera of the refined point's round trip: ``"own"`` (unproject the
        reference pixel with ``K_r``, project with ``K_q``) or ``"code"`` (the code
        unprojects with ``K_q`` and projects with ``K_r``; equal when all frames
        share ``K``).
    refine_poses : bool
        Learn a small 6-DoF correction of every query frame's relative pose,
        ``T_qry_from_ref <- exp(xi) T_qry_from_ref``, with a Gaussian prior.
    pose_sigma_t_mm, pose_sigma_t_frac : float
        Prior std of each translation component: ``mm / 1000 + frac * |t|`` metres
        with ``|t|`` the frame's stored baseline to the reference.
    pose_sigma_rot_deg : float
        Prior std of each rotation component (degrees).
    pose_lr : float
        Adam learning rate of the corrections in units of their prior sigmas.
    pose_noise_px : float
        Photometric noise std (grey levels, 0-255) that sets how strongly the
        data outweighs the prior: the prior enters the loss as
        ``0.5 |xi / sigma|^2 * 2 s^2 / (3 M)`` with ``s = pose_noise_px / 255``
        (one independent colour observation per sampled patch).
    pose_warmup_epochs : int
        Coarse-to-fine (BARF-style): the MLP's positional-encoding frequencies
        are switched on one by one over this many epochs while the poses settle
        (0 = off).
    rolling_shutter : bool
        Project with the rolling-shutter model (``hndr_neural/rolling.py``, the
        explicit solver's model): every line at its own pose, velocities from the
        stored path; off by default (global shutter, the paper's model).
    readout_ms : float
        Readout time of that model (fixed here; ``hndr refine --method classic``
        with ``rolling_shutter`` estimates it and prints it in its extras).
    readout_axis, pose_line : str
        Line direction (``u_desc``: portrait columns from the right, a portrait
        phone) and the line the stored pose refers to (``middle`` or ``first``).
    pose_scale_gauge : bool
        With ``refine_poses``: photometry sees only depth / baseline, so the
        corrections' common path-scale component (along the stacked stored
        translations) is projected out after every step, and once per epoch a
        separate path-scale factor is set from the LiDAR ("LiDAR fixes the scale,
        photometry the shape", as the explicit solver's gauge): the median ratio
        of the model's depth to ``Z_avg`` on textured reference pixels, weighed
        against the stored path's scale by ``lidar_scale_sigma`` vs
        ``pose_sigma_t_frac``.
    pose_gauge : str
        ``"scale_gamma"``: the two-mode gauge of the explicit solver. The LiDAR sees
        the sum of the path scale and the rotations' position along the
        inverse-depth mode (a rotation ``gamma (t_y, -t_x, 0)`` per frame moves
        the image like an inverse-depth offset ``gamma``); the per-step
        corrections cannot change the path scale, so without it the rotations
        slide along the mode to follow the LiDAR and the stored path's scale
        error stays. The gauge splits the LiDAR's disagreement between the two
        by their priors (``pose_sigma_t_frac``; the rotation priors' width along
        the mode; ``lidar_scale_sigma``). ``"scale"``: the path scale alone. Inert
        without ``refine_poses`` and ``pose_scale_gauge`` (no error: the poses
        ablation turns refinement off under any config).
    lidar_scale_sigma : float
        Relative std of the phone depth's global level in the gauge, the explicit
        solver's figure (0.3 % since stop 31, 1 % before): a time-of-flight ranging
        offset of 0.1-1 % of the depth, whose geometric mean minimises the worst excess
        error of the gauge's level against a 3 % stored path
        (``hndr_classic.explicit.config.ClassicConfig.lidar_scale_sigma``;
        docs/neural-solver.md, "The LiDAR's weight in the gauge").
    gauge_pixels : int
        Textured reference pixels the gauge queries the model at once per epoch.
    lidar_weight : str
        ``"alpha"`` (paper, code): the LiDAR term weighs ``alpha`` throughout.
        ``"measured"``: from epoch ``lidar_weight_start * epochs`` on, each sample's
        LiDAR term weighs ``max(alpha, sigma_e^2 / (Q_eff n (sigma_L^2 + v_b(x))))``,
        its likelihood with the photometric noise, the frames' correlation, the
        phone depth's error and blur footprint measured on the bundle at that
        epoch, and ``v_b`` the phone depth's own variance over its blur footprint
        (large at depth edges, which stay photometric): ``hndr_neural/lidar_likelihood.py``.
        Without a phone depth (``lidar_init = "constant_1m"``, the no-LiDAR
        ablation) there is nothing to measure and ``alpha`` stays.
    lidar_weight_start : float
        Fraction of the epochs trained with ``alpha`` before the measurement: the
        depth must have followed the photometry (and the scale gauge have read the
        path scale from it) for the phone depth's error to be measurable.
    lidar_floor : str
        The lower bound of the measured weight: ``"alpha"``, the paper's ``alpha``
        everywhere; ``"blur_scaled"``, ``alpha sigma_L^2 / (sigma_L^2 + v_b(x))``,
        the paper's weight read as the likelihood of a phone depth accurate to
        ``sigma_L`` and scaled down, like the measured weight, where the phone
        depth's blur variance ``v_b`` adds to its error (``alpha`` on smooth
        surfaces, ~0 at a depth edge, whose phone depth is off by up to half the
        step: there ``alpha`` times a 100 mm error squared is as large as a whole
        patch's photometric cost, and held the depth at the blurred phone depth).
    lidar_noise_trend_degree : int
        The measured weight's ``sigma_L`` is the robust spread of the model's depth
        minus the phone depth about their difference's median (0) or its robust
        trend over the image of this degree (1, 2; the explicit solver's
        ``lidar_noise_trend_degree``): a smooth field over the whole image (the
        imprint of a pose error, a low-order error of the phone depth) is not an
        error of each depth cell.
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
    loss_weights: str = "gaussian"
    support: str = "fixed"
    support_colour_scale: float | None = None
    windows: str = "centred"
    robust: str = "none"
    robust_scale: float = 4.0
    out_of_bounds: str = "drop"
    sample_region: str = "inside"
    refined_intrinsics: str = "own"
    refine_poses: bool = False
    pose_sigma_t_mm: float = 0.1
    pose_sigma_t_frac: float = 0.03
    pose_sigma_rot_deg: float = 0.01
    pose_lr: float = 0.2
    pose_noise_px: float = 2.0
    pose_warmup_epochs: int = 0
    rolling_shutter: bool = False
    readout_ms: float = 20.0
    readout_axis: str = "u_desc"
    pose_line: str = "middle"
    pose_scale_gauge: bool = True
    pose_gauge: str = "scale"
    lidar_scale_sigma: float = 0.003
    gauge_pixels: int = 16384
    lidar_weight: str = "alpha"
    lidar_weight_start: float = 0.5
    lidar_floor: str = "alpha"
    lidar_noise_trend_degree: int = 0


@dataclass
class ReconConfig:
    """The final query of the trained model (does not change the weights).

    Attributes
    ----------
    grid : str
        ``"pixels"``: every pixel of the bundle's reference image; ``"notebook"``:
        the public reconstruction notebook's ``rows x cols`` grid
        (``linspace(0, H-1, rows) x linspace(0, W-1, cols)``), bilinearly resized
        (corner-aligned) to the bundle's image size.
    rows, cols : int
        Size of the notebook grid (480 x 360).
    jitter : bool
        Add the training jitter (``train.jitter_px``) to the MLP's pixel inputs in
        reconstruction too, as the code does in every forward pass.
    """

    grid: str = "pixels"
    rows: int = 480
    cols: int = 360
    jitter: bool = False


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
    model, confidence, train, recon, runtime : the sections above.
    """

    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    confidence: ConfidenceConfig = field(default_factory=ConfidenceConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    recon: ReconConfig = field(default_factory=ReconConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    # ----------------------------------------------------------------- helpers
    def to_dict(self) -> dict:
        """Nested JSON-ready dict."""
        return dataclasses.asdict(self)

    def model_dict(self) -> dict:
        """Fields that determine the trained weights (checked on ``--resume``)."""
        d = self.to_dict()
        d.pop("runtime")
        d.pop("recon")
        d.pop("preset")
        d["train"].pop("epochs")  # a resumed run may be extended
        return d

    def validate(self) -> NeuralConfig:
        """Check every value; raise :class:`ConfigError` naming the first bad key."""
        _validate_model(self.model)
        _validate_confidence(self.confidence)
        _validate_train_loss(self.train)
        _validate_train_poses_and_lidar(self.train)
        _validate_recon(self.recon)
        _validate_runtime(self.runtime)
        return self

    @property
    def patch_margin(self) -> float:
        t = self.train
        return (t.patch_size - 1) / 2.0 if t.margin is None else float(t.margin)


# ---------------------------------------------------------------- section checks
def _validate_model(m: ModelConfig) -> None:
    """``model.*`` (the checks of every section run in a fixed order, so the first bad
    key is the one reported)."""
    _int(m.num_freqs, "model.num_freqs", 0, 20)
    _bool(m.include_input, "model.include_input")
    _bool(m.use_rgb, "model.use_rgb")
    _choice(m.rgb_source, "model.rgb_source", ("query", "reference"))
    _int(m.hidden_width, "model.hidden_width", 1, 8192)
    _int(m.hidden_layers, "model.hidden_layers", 0, 64)
    _bool(m.use_offsets, "model.use_offsets")
    _bool(m.pe_pi, "model.pe_pi")
    _choice(m.coord_norm, "model.coord_norm", ("wh", "code"))
    _choice(m.bias_init, "model.bias_init", ("zero", "default"))
    if not m.include_input and m.num_freqs == 0 and not m.use_rgb:
        raise ConfigError("model: the MLP has no input (num_freqs = 0, no raw input, no RGB)")


def _validate_confidence(c: ConfidenceConfig) -> None:
    """``confidence.*``."""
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
    _choice(c.median_padding, "confidence.median_padding", ("reflect", "zero"))
    _choice(c.sample, "confidence.sample", ("point", "patch"))
    _choice(c.init_borders, "confidence.init_borders", ("reflect", "valid"))
    _bool(c.pool_scaling, "confidence.pool_scaling")


def _validate_train_loss(t: TrainConfig) -> None:
    """``train.*`` of the schedule, the samples and the patch loss."""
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
    _choice(t.loss_weights, "train.loss_weights", ("gaussian", "uniform"))
    _choice(t.support, "train.support", ("fixed", "adaptive"))
    _choice(t.windows, "train.windows", ("centred", "shiftable"))
    _choice(t.robust, "train.robust", ("none", "cauchy"))
    _num(t.robust_scale, "train.robust_scale", 0.0, None, strict_low=True)
    if t.support_colour_scale is not None:
        _num(t.support_colour_scale, "train.support_colour_scale", 0.0, None,
             strict_low=True)
    _choice(t.out_of_bounds, "train.out_of_bounds", ("drop", "zero"))
    _choice(t.sample_region, "train.sample_region", ("inside", "code"))
    _choice(t.refined_intrinsics, "train.refined_intrinsics", ("own", "code"))


def _validate_train_poses_and_lidar(t: TrainConfig) -> None:
    """``train.*`` of pose refinement, rolling shutter, the scale gauge and the
    measured LiDAR weight."""
    _bool(t.refine_poses, "train.refine_poses")
    _num(t.pose_sigma_t_mm, "train.pose_sigma_t_mm", 0.0, None)
    _num(t.pose_sigma_t_frac, "train.pose_sigma_t_frac", 0.0, None)
    if t.pose_sigma_t_mm == 0 and t.pose_sigma_t_frac == 0:
        raise ConfigError("train.pose_sigma_t_mm: the translation prior needs a "
                          "positive sigma (pose_sigma_t_mm or pose_sigma_t_frac)")
    _num(t.pose_sigma_rot_deg, "train.pose_sigma_rot_deg", 0.0, None, strict_low=True)
    _num(t.pose_lr, "train.pose_lr", 0.0, 10.0, strict_low=True)
    _num(t.pose_noise_px, "train.pose_noise_px", 0.0, None, strict_low=True)
    _int(t.pose_warmup_epochs, "train.pose_warmup_epochs", 0, 100000)
    _bool(t.rolling_shutter, "train.rolling_shutter")
    _num(t.readout_ms, "train.readout_ms", 0.0, 1000.0)
    _choice(t.readout_axis, "train.readout_axis", ("u_desc", "u_asc", "v_asc", "v_desc"))
    _choice(t.pose_line, "train.pose_line", ("middle", "first"))
    _bool(t.pose_scale_gauge, "train.pose_scale_gauge")
    _choice(t.pose_gauge, "train.pose_gauge", ("scale", "scale_gamma"))
    _num(t.lidar_scale_sigma, "train.lidar_scale_sigma", 0.0, None, strict_low=True)
    _int(t.gauge_pixels, "train.gauge_pixels", 16, 10_000_000)
    _choice(t.lidar_weight, "train.lidar_weight", ("alpha", "measured"))
    _num(t.lidar_weight_start, "train.lidar_weight_start", 0.0, 1.0)
    _choice(t.lidar_floor, "train.lidar_floor", ("alpha", "blur_scaled"))
    _int(t.lidar_noise_trend_degree, "train.lidar_noise_trend_degree", 0, 2)
    if t.refine_poses and t.pose_scale_gauge and t.pose_sigma_t_frac == 0:
        raise ConfigError("train.pose_sigma_t_frac: the scale gauge weighs the stored "
                          "path's scale by it; it must be positive with pose_scale_gauge")


def _validate_recon(q: ReconConfig) -> None:
    """``recon.*``."""
    _choice(q.grid, "recon.grid", ("pixels", "notebook"))
    _int(q.rows, "recon.rows", 2, 1 << 15)
    _int(q.cols, "recon.cols", 2, 1 << 15)
    _bool(q.jitter, "recon.jitter")


def _validate_runtime(r: RuntimeConfig) -> None:
    """``runtime.*``."""
    _choice(r.device, "runtime.device", ("auto", "cpu", "cuda"))
    _int(r.recon_chunk, "runtime.recon_chunk", 1, 1 << 24)
    _int(r.checkpoint_every, "runtime.checkpoint_every", 1, 100000)
    _bool(r.log_csv, "runtime.log_csv")
    _bool(r.deterministic, "runtime.deterministic")
    _int(r.num_threads, "runtime.num_threads", 0, 256)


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
    """For tests and the demo: a few minutes on 2 CPU cores at 480x360 with 30 frames.

    Same model and step as ``paper``; 60 epochs (not 200) with a larger learning
    rate and faster decay (5e-4, 0.975 per epoch, i.e. 0.95 per 2 epochs). 60, not
    30: on the background side of every depth edge the patch cost rises only 1-7 %
    from the truth to the phone depth's blurred value (the foreground side's 10-57
    %; compare/scripts/edge_cost_landscape.py), and in 30 epochs the MLP did not move there at all (tabletop s11: median
    offset +0 of the +60-80 mm needed, although most samples' gradients pointed the
    right way); in 60 it moves half-way (docs/neural-solver.md, "Schedule"). Pose
    refinement is on (``train.refine_poses``, with its scale gauge): stored poses
    are never exact, and with realistic tracking error the stored path's scale
    error went straight into the depth without it (480x360, seed 11: relief 10.8,
    tabletop 16.4, motorcycle 14.7 mm against 1.4, 13.3, 9.7 mm with it; with exact
    poses it costs 3-12 %, docs/neural-solver.md). The patch loss uses adaptive
    support (``train.support``): the fixed patch moved depth edges outward onto the
    background, and adaptive support lowered the GT error on all ten of our
    480x360 bundles measured (2-13 %; +1.4 % on the independent renderer's sphere,
    docs/neural-solver.md). From mid-training on, the LiDAR term weighs its measured
    likelihood (``train.lidar_weight``): with the paper's ``alpha`` the MLP followed
    photometric noise where the images barely constrain the depth (millimetre
    relief at 480x360: 1.40 and 1.49 mm against Z_avg's 1.02 and 1.29; measured,
    1.02 and 1.00). At depth edges the weight's lower bound falls with the phone
    depth's blur variance (``train.lidar_floor``): the paper's ``alpha`` had held
    the depth at the blurred phone depth there (tabletop GT MAE 14-16 % lower
    without it, docs/neural-solver.md). The patch loss is robust (``train.robust``, the explicit
    solver's Cauchy loss and scale): a sample occluded in its query frame no longer
    pulls a background pixel to the foreground (tabletop mean error 1.3-1.8 mm
    closer to 0 on four bundles, GT MAE -5 % to +6 % over ten). Its windows are
    shiftable (``train.windows``): the lowest cost of the whole patch and its four
    halves, so a background pixel at an edge is matched on its own side (tabletop
    and motorcycle mean error 0.5-1.0 mm closer to 0, GT MAE 0 to -7 % over the
    bundles measured, docs/neural-solver.md). ``paper`` and ``official`` keep the
    paper's trusted poses, fixed centred patch weights, ``alpha`` and the plain
    patch MSE.
    """
    cfg = NeuralConfig(preset="quick")
    cfg.train.epochs = 60
    cfg.train.lr = 5e-4
    cfg.train.lr_decay = 0.975
    cfg.train.num_samples = 4096
    cfg.train.refine_poses = True
    cfg.train.support = "adaptive"
    cfg.train.windows = "shiftable"
    cfg.train.lidar_weight = "measured"
    cfg.train.lidar_floor = "blur_scaled"
    cfg.train.robust = "cauchy"
    return cfg


def official_config() -> NeuralConfig:
    """The public code (princeton-computational-imaging/HNDR), element by element.

    Its scalar hyperparameters are ``paper``'s (lr 5e-5, decay 0.985, 200 epochs,
    M = 4096, K = 11, alpha = 0.01, L = 6); the elements where the code differs
    from the paper's text (see ``docs/neural-solver.md``, the table with file:line
    references) are switched to the code's. The notebook's 480 x 360 reconstruction
    grid is ``recon.grid = "notebook"``; every pixel is queried by default so the
    result is comparable pixel for pixel.
    """
    cfg = NeuralConfig(preset="official")
    m, c, t, q = cfg.model, cfg.confidence, cfg.train, cfg.recon
    m.pe_pi = False
    m.coord_norm = "code"
    m.bias_init = "default"
    m.rgb_source = "reference"
    c.median_size = 11
    c.median_padding = "zero"
    c.sample = "patch"
    c.init_borders = "valid"
    c.pool_scaling = False
    t.loss_weights = "uniform"
    t.out_of_bounds = "zero"
    t.sample_region = "code"
    t.refined_intrinsics = "code"
    t.refine_poses = False
    q.jitter = True
    return cfg


PRESETS = {"paper": paper_config, "quick": quick_config, "official": official_config}

_SECTIONS = {"model": ModelConfig, "confidence": ConfidenceConfig,
             "train": TrainConfig, "recon": ReconConfig, "runtime": RuntimeConfig}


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
        ``"paper"`` (default), ``"quick"`` or ``"official"``.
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
    file_values: dict | None = None
    if config_path is not None:
        path = Path(config_path)
        raw = read_json(path, "config file")
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: expected a JSON object of config fields")
        file_values = raw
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
