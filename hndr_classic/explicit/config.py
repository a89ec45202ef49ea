"""Typed configuration of the explicit solver (``hndr refine --method classic``).

Every weight of the objective (docs/explicit-solver.md) and every solver knob lives
in :class:`ClassicConfig` with a documented default. A JSON file (``--config FILE``)
holds any subset of the fields; unknown keys, wrong types and out-of-range values are
rejected with a :class:`~hndr_classic.errors.ConfigError` naming the key.
``RefineRequest.overrides`` are applied last (the comparison harness uses them for
ablations).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path

from hndr_classic.errors import ConfigError
from hndr_classic.jsonfile import read_json


@dataclass
class ClassicConfig:
    """All settings of the explicit solver.

    Units: photometric residuals are grey values in [0, 1] (mean of R, G, B, as
    the paper's loss uses colours scaled to [0, 1]), patch energies are Gaussian-
    weighted mean squares of those (weights sum to one, the paper's patch MSE) and
    are averaged over query frames; depths and offsets are metres. So ``alpha`` has
    the paper's meaning: loss = photometric MSE + alpha * (depth offset in m)^2.

    Attributes
    ----------
    patch_size : int
        Side ``K`` of the Gaussian-weighted patch (paper: 11). Odd.
    patch_sigma : float or None
        Gaussian standard deviation in pixels; ``None`` = ``K / 5`` (paper's code).
    alpha : float
        Weight of the LiDAR term ``alpha * (z - Z_lidar)^2`` (paper: 0.01).
    robust : str
        Robust loss on each per-frame patch energy: ``"cauchy"`` (default),
        ``"huber"`` or ``"none"``.
    robust_scale : float
        Scale of the robust loss relative to the median patch energy of the level
        at its start: ``s^2 = robust_scale * median(P)``.
    smooth_weight : float
        Weight ``lambda_s`` of the edge-aware smoothness of ``dz``
        (per neighbour pair, per full-resolution pixel area; 1/m^2).
    smooth_edge_tau : float
        Grey-value difference (in [0, 1]) at which the smoothness weight of a pixel
        pair has dropped to ``1/e`` (``w = exp(-|dI| / tau)``).
    smooth_min_weight : float
        Floor of the edge-aware weight, so that every pixel stays connected.
    conf_prior_weight : float
        Weight ``beta`` of the prior ``beta * (c - c0)^2`` pulling the confidence
        toward its texture-derived initialisation ``c0``.
    conf_kappa : float
        ``c0 = H / (H + kappa)`` where ``H`` is the photometric depth information
        (Gauss-Newton curvature, 1/m^2): textureless pixels get ``c0 -> 0``.
    conf_min : float
        Lower bound of ``c`` (keeps ``dz`` well defined).
    update_confidence : bool
        Optimise ``c`` (alternating with ``dz``); ``False`` keeps ``c = c0``.
    use_offsets : bool
        ``True``: unknowns are offsets to the LiDAR depth, ``z = Z_lidar + c dz``.
        ``False`` (ablation "direct depth"): ``z = z_const + dz`` with ``c = 1``,
        initialised at a constant depth (the median of ``Z_lidar``), no search.
    lidar_target : str
        What the LiDAR term pulls toward: ``"search"`` (default) the LiDAR depth
        with the discrete search's accepted edge hypotheses (identical to
        ``Z_avg`` away from depth edges), or ``"zavg"`` (the paper's term as is,
        which near silhouettes pulls toward the blurred mixture of both sides).
    lidar_init : str
        ``"zavg"`` (the paper's Z_avg) or ``"constant_1m"`` (ablation "no LiDAR":
        Z_lidar = 1 m everywhere; combine with ``alpha = 0``).
    min_level_width : int
        The coarsest pyramid level is the first whose width is below twice this.
    max_levels : int
        At most this many pyramid levels.
    iterations : list of int
        Gauss-Newton iterations per level, coarsest first; with fewer levels the
        last entries are used (the finest level always gets the last entry).
    max_step_px : float
        Trust region: a step moves no pixel by more than this in any query image.
    lm_damping : float
        Initial Levenberg-Marquardt damping (relative to the diagonal).
    cg_tol : float
        Relative residual tolerance of the sparse linear solves.
    cg_maxiter : int
        Iteration cap of the sparse linear solves.
    linear_solver : str
        ``"cg"`` (Jacobi-preconditioned conjugate gradients), ``"amg"`` (pyamg
        smoothed aggregation as CG preconditioner) or ``"direct"`` (SuperLU).
    search : bool
        Run the discrete depth search before the continuous refinement.
    search_max_width : int
        The search runs on the finest pyramid level at most this wide (parallax
        of a depth step shrinks with resolution, so coarse levels cannot see it);
        the continuous refinement then starts at that level.
    search_candidates : int
        Number of depth hypotheses per pixel.
    search_window_px : float or None
        Radius (full-resolution pixels) of the min/max filter of ``Z_lidar`` that
        spans the hypothesis range. ``None`` (default): derived from the data,
        ``search_window_sigmas`` times the phone depth's own edge blur measured by
        :func:`hndr_classic.lidar.edge_blur_sigma_px` (a pixel's true depth lies
        within about three blur sigmas on its own side of an edge), or 2 depth-grid
        pixels of blur when the depth has no measurable edge (then there is little
        for the search to find).
    search_window_sigmas : float
        Multiple of the measured edge blur used for ``search_window_px = None``.
    search_margin_m : float
        Range widened by this much on each side (metres), plus 2 % of depth.
    search_frames : int
        Query frames used by the search (largest baselines first).
    search_best_frames : float
        In ``(0, 1]``: per pixel and hypothesis, the search averages only this
        fraction of its frames, those with the lowest patch costs ("temporal
        selection", :func:`~.solver.plane_sweep`). A background pixel beside a
        foreground edge is hidden in the frames whose baseline moves the edge over
        it; for a straight edge and baselines spread around the reference that is at
        most half of them, hence 0.5 (the geometry, not a fit). 1 averages all
        frames (the sweep before this option). Measured: better on every 480x360
        bundle checked, mixed at full resolution (better with a global shutter,
        worse with a rolling shutter; docs/explicit-solver.md, "Temporal
        selection").
    search_accept : float
        A hypothesis replaces the LiDAR depth only if it lowers the pixel's cost
        by more than ``search_accept * s^2`` (``s^2`` of the search level).
    search_alpha : float or None
        Weight of the LiDAR term inside the search cost (default 0; ``None`` =
        ``alpha``; measured tabletop 0.62 -> 0.53, motorcycle 0.51 -> 0.46 x Z_avg
        going from ``alpha`` = 0.01 to 0).
        Near a silhouette ``Z_avg`` is a mixture of both sides, so this term
        penalises exactly the hypotheses the search is for.
    search_patch_size : int
        Patch side of the search cost (odd). Smaller than ``patch_size``: a patch
        straddling a depth edge matches neither side (measured on tabletop at
        480x360: 5 / 7 / 11 px gave 29 / 31 / 38 mm mean winner error near edges
        without shifting, 7 with shifting was best overall).
    search_shift_px : int
        Size of the minimum filter over the aggregated cost ("shiftable
        windows"); 0 or 1 = off. Measured at 480x360 (mean GT error):
        tabletop 9.36 / 9.38 mm and motorcycle 6.33 / 5.93 mm with 5 / 3, the
        textureless-region excess over Z_avg +0.22 / -0.22 mm on tabletop.
    search_min_range_rel : float
        Only pixels whose LiDAR window spans more than this fraction of its nearest
        depth (a depth edge nearby) may take a search hypothesis. Relative, so
        that the choice does not depend on the scene's scale (images are
        unchanged when depths and baselines scale together); 5 % is the previous
        metric default (2 cm) at the 0.4 m median depth of the scenes it was
        chosen on.
    search_min_range_m : float
        An additional metric floor on the same span (0: none, the default; it was
        the only test, at 2 cm, before ``search_min_range_rel``).
    max_frames_per_pass : int or None
        Cap on query frames in each Gauss-Newton pass (``None`` = all).
    fine_max_frames : int or None
        On levels with more than ``fine_level_pixels`` pixels the Gauss-Newton
        passes use only this many query frames (largest baselines); ``None`` = all.
        At 1920x1440 x 120 frames one pass over all frames took ~47 s here.
    fine_level_pixels : int
        Levels larger than this count as "fine" for ``fine_max_frames`` (default
        0.5 M: the 960x720 and 1920x1440 levels; 480x360 uses all frames).
    border_px : int
        Pixels nearer than this to the image edge get no photometric term
        (their patches leave the image).
    exact_sampling_max_pixels : int
        Levels with at most this many pixels use exact float bilinear sampling;
        larger ones use ``cv2.remap`` (faster; exact on float32 in the OpenCV used here, 1/32 px quantised in older builds).
    depth_min_m : float
        Clamp of the refined depth (the paper's code clamps at 0.05 m).
    refine_poses : bool
        Estimate a 6-DoF correction of every query frame's relative pose jointly
        with the depth (alternating pose and depth steps, coarse to fine;
        ``hndr_classic/explicit/poses.py``). ``False`` trusts the stored poses
        (the paper's behaviour, and this solver's before pose refinement).
    pose_sigma_rot_deg : float
        Prior standard deviation of each rotation component of a correction.
        A phone MEMS gyroscope's angle random walk (0.1-0.3 deg/sqrt(h)) integrates
        to under 0.01 deg over a 2 s burst, so visual-inertial orientation is the
        most reliable part of a stored pose; the prior keeps the rotation from
        absorbing what translation or depth should explain (for a near-planar
        scene a rotation and a translation move the image almost alike).
    pose_sigma_abs_mm : float
        Prior translation standard deviation independent of the path (per-frame
        tracking noise of frame ``q`` and frame 0 combined, plus drift).
    pose_sigma_rel : float
        Prior translation standard deviation proportional to the stored baseline:
        the path-scale error of monocular-inertial tracking (a few percent over a
        few millimetres). Also the stored path's weight in the scale gauge.
    pose_robust_k : float
        Cauchy scale of the prior's Mahalanobis norm: corrections beyond about
        ``k`` sigma are penalised only logarithmically (badly tracked frames).
    pose_prior_structure : str
        ``"independent"`` (default): every relative pose's prior on its own.
        ``"shared_reference"``: the rotation and ``pose_sigma_abs_mm`` parts split
        in equal variance halves, frame ``q``'s own and frame 0's, the latter
        shared by every relative pose (:func:`~.poses.shared_correction`; each
        frame's marginal prior unchanged): the independent prior charges a
        correction of frame 0's error once per frame. Measured (stop 29, 480x360
        relief seeds 11 13 23 37 53 61 89 97, 30 frames, realistic tracking error):
        four better, three worse, one equal, GT MAE summed 17.62 -> 16.57 mm (seed
        89 4.97 -> 4.27, seed 13 1.67 -> 1.91); tabletop and motorcycle 89 / 97
        within 2 %; so not the default (docs/explicit-solver.md).
    pose_iterations : int
        Gauss-Newton iterations per frame in each pose step.
    pose_max_level_pixels : int
        Pose steps run on the finest pyramid level with at most this many pixels
        (default: 480x360; a pose step costs ~3 warps per frame, and registration
        bias is a fraction of a pixel at any level, so finer is better).
    pose_rounds : int
        Alternations (pose step, scale gauge, depth iterations) on that level.
    pose_blur_px : float
        Gaussian blur (pixels of the level) of both images in the pose step only,
        against the pixel-locking bias of bilinear registration (0 = off).
    pose_highpass_frac : float
        The pose step (and the readout steps beside it) registers high-passed
        images: each blurred image minus its Gaussian blur of ``pose_highpass_frac``
        times the level's width (8 px at 360), plus its mean (0 = off). A pattern
        fixed to the camera (vignetting, lens shading) varies over the whole image;
        its gradient, which a pose step fits by holding the images still, is removed,
        while texture finer than ~2 pi sigma (50 px at 360) is kept. Measured on a
        weakly textured, 30 %-vignetted plane (docs/explicit-solver.md, "A known
        failure"): 5.54 -> 2.47 mm; on 16 bundles with ordinary texture -7 .. +4 %.
    pose_refit_iterations : int
        Gauss-Newton depth iterations after each level's pose step.
    pose_research : bool
        Repeat the plane sweep under the refined poses (after the pose level) and
        restart the depth from its winners where it accepts one: the first sweep
        ran under the stored poses, whose per-frame error misregisters its frames
        at depth edges (at 960x720, 0.15 mm is ~0.25 px).
    brightness : str
        ``"affine"``: a brightness gain and offset per query frame (exposure,
        sensor gain, light flicker; black level or flare), matching the mean and
        standard deviation of the frame's warped samples to the reference's;
        ``"gain"``: a gain only, the ratio of the means (the physical model of an
        exposure change; measured alike on bundles with one exposure);
        ``"none"``: frames are compared as recorded (the paper's
        brightness constancy). Estimated before the plane sweep (at the LiDAR
        depth and the stored poses) and, with ``refine_poses``, again at the
        pose level after its first depth solve
        (:mod:`~hndr_classic.explicit.brightness`).
    lidar_weight_final : str
        ``"measured"``: after the pose rounds the LiDAR term is weighted by its
        likelihood, ``alpha' = sigma_e^2 / (Q_eff sigma_L^2 n)`` from the measured
        photometric noise, the measured phone-depth error and its blur footprint
        (never below ``alpha``), so that where the images barely constrain the depth
        it stays with the phone depth: the pose level is solved once more if it is
        the finest, finer levels use the weight in their own solves
        (``hndr_classic.explicit.api._lidar_likelihood``). ``"alpha"``: ``alpha``
        throughout (the behaviour before; the paper's weight).
    final_iterations : int
        Gauss-Newton iterations of that extra solve (0 turns the stage off, as
        ``"alpha"``).
    lidar_noise_trend_degree : int or None
        ``sigma_L`` is the spread of ``z - Z_avg`` about its robust polynomial
        trend over the image of this degree (0, 1 or 2; 0 is the median, the
        behaviour before stop 29). ``None`` (default): 2 with ``refine_poses``, 0
        without. A smooth field in ``z - Z_avg`` is the photometric depth's
        imprint of the pose error or a low-order error of the phone depth, and
        the difference cannot tell which. With uncertain poses it is taken for the
        former (a rotation's flow, and the inverse-depth change that absorbs it,
        is quadratic in the image coordinates; the pose priors allow imprints of
        several mm, and on bundles whose phone depth has a smooth bias of its
        own it was measured better on 21 of 31, docs/explicit-solver.md); with
        the stored poses trusted the solver's own model has no such imprint, so the
        field is the phone depth's error and counts in ``sigma_L``
        (:func:`~hndr_classic.explicit.uncertainty.lidar_noise_var`).
    lidar_scale_sigma : float
        Relative standard deviation of the phone depth's global level (the scale
        gauge weighs it against ``pose_sigma_rel``, the stored path's). Nothing in a
        bundle measures it; 0.3 % is a decision under a stated range, not a fit: a
        direct time-of-flight sensor has no scale error of its own (a clock error is
        ppm), its level error is a ranging offset, taken as 0.4-4 mm at tabletop range
        (0.1-1 % at 0.4 m). The gauge keeps the share ``w = sigma_L^2 / (sigma_L^2 +
        sigma_P^2)`` of the stored path's error, and the geometric mean of the range
        (0.32 %) minimises the worst excess of the level's mean squared error over the
        best weight across it: at most 1.09 x, where 1 % (the default before stop 31)
        costs 9.8 x when the LiDAR is at 0.1 % (docs/explicit-solver.md, "The LiDAR's
        weight in the gauge"). Set it to a device's figure where one is known.
    pose_gauge : str
        ``"scale_gamma"``: the gauge splits the LiDAR's disagreement between the
        path scale and the inverse-depth / rotation mode
        (:func:`~hndr_classic.explicit.poses.split_gauge`), each held by its prior
        (``pose_sigma_rel``, and ``pose_sigma_rot_deg`` over the frames'
        baselines); ``"scale"``: the path scale takes all of it.
    uncertainty : bool
        Compute ``depth_std``, the per-pixel posterior standard deviation of the
        depth (``hndr_classic/explicit/uncertainty.py``; docs/explicit-solver.md,
        "Uncertainty"). ``False`` skips it (the result has no ``depth_std``).
    uncertainty_samples : int
        Gaussian samples of the level posterior used to estimate the coupling part
        of the diagonal of its inverse system matrix (one batched CG solve).
    uncertainty_max_pixels : int
        The samples are drawn on the finest level with at most this many pixels
        (480x360), their coupling part upsampled to finer levels: on 1920x1440 they
        would cost more than the solve.
    uncertainty_lidar_scale_sigma : float or None
        Relative error of the phone depth's own level in ``depth_std``
        (depth-proportional; the gauge's LiDAR share of the level carries it).
        ``None`` (default since stop 31): ``lidar_scale_sigma``, the figure the scale
        gauge itself assumes, so the error bar states the level error the depth was
        given (0.3 %: 1.1 mm at 0.38 m). Nothing in a bundle can measure it; 0 gives
        the behaviour before, ``depth_std`` without the LiDAR's level error (the
        statistical error of pinning the scale to the LiDAR only).
    rolling_shutter : bool
        Model the rolling shutter (``hndr_classic/explicit/rolling.py``): every line
        of every frame, the reference included, is projected from its own pose, the
        frame's pose moved along its velocity for the line's time. On by default
        (every phone camera reads its lines out over time); a bundle whose coarse
        readout estimate is below ``rolling_shutter_min_readout_ms`` continues with
        a global shutter. ``False`` is a global shutter throughout (every pixel at
        the stored pose).
    readout_ms : float
        Readout time (first line to last, ms): the start and the prior mean when it
        is estimated, the value used when it is not.
    readout_sigma_ms : float
        Prior standard deviation of the readout time (ms); iPhone-class sensors read
        out in roughly 10-30 ms (the default prior, 20 +- 10 ms, spans that at one
        sigma, weak enough for the data to pull a global-shutter bundle to 0).
    estimate_readout : bool
        Estimate the readout time from the data (one unknown per bundle, after each
        pose round); ``False`` fixes it at ``readout_ms``.
    readout_iterations : int
        Gauss-Newton steps on the readout time per pose round.
    velocity_window : int
        Frames on each side of the least-squares cubic whose slope is a frame's
        velocity (the refined pose path's derivative).
    velocity_source : str
        ``refined``: every frame's velocity from the current refined pose path
        (refreshed after each pose step); ``stored``: from the stored path, once.
    velocity_iterations : int
        Gauss-Newton steps per pose round on each query frame's velocity correction
        (added to the velocity of the refined pose path; 0, the default: velocities
        from the path only). Measured on the 480x360 relief benchmark bundle (seed
        11, 15 ms): one step per round took the error from 1.98 to 3.79 mm: at fixed
        depth the corrections absorb the depth's residual error (the velocity
        Jacobian is a column ramp of the pose Jacobian, which a smooth depth error
        also produces).
    velocity_sigma_deg_s, velocity_sigma_mm_s : float
        Prior standard deviation of each component of a velocity correction: the
        path velocity's error from per-frame pose noise (0.05 mm / 0.003 degrees per
        frame give about 3 mm/s and 0.2 deg/s).
    readout_axis : str
        Line direction in the images
        (:data:`hndr_classic.geometry.rolling_shutter.READOUT_AXES`); ``u_desc``
        (portrait columns from ``u = W - 1`` down, a portrait phone) by default.
    pose_line : str
        Line the stored pose refers to: ``middle`` (default) or ``first``.
    rolling_shutter_min_readout_ms : float
        With ``rolling_shutter`` and ``estimate_readout``: when the coarse levels'
        readout estimate is below this (ms), the pose level and the finer ones run
        with a global shutter (the bundle shows no rolling shutter; the per-line
        warps would cost 1.6-2x the time for nothing). 5 ms is half the lower end
        of phone sensors' 10-30 ms; 0 keeps the model on throughout.
    rolling_shutter_decision : str
        When that test is made. ``"after_pose_round"``: before the pose level
        where the coarse levels' estimate is clear, else (between 0.4x the switch
        and the switch) after the pose level's first pose round, on the larger of
        the two estimates (one from the stored path's velocities, biased low by
        their noise: full-resolution 15 ms renders read 5.9-7.3 ms after the one
        coarse level; one from refined poses). ``"coarse"``: always before the
        pose level. Without pose refinement, or without a level coarser than the
        pose level, it is made before the pose level.
    readout_profile_poses : bool
        At the pose level, take each readout step with every frame's pose
        correction profiled out (a Schur complement of the frame's pose-and-readout
        Gauss-Newton system, ``rolling._readout_terms_profiled``): a frame's pose
        takes up part of its line distortion, and a step at fixed poses sees only
        the rest (480x360 15 ms motorcycle: 10.0 ms with fixed poses, 13.7 ms
        profiled). ``False``: fixed poses. The coarse levels always use fixed
        poses: their estimate decides the rolling-shutter switch, and profiled it
        was noisier on a global-shutter render (5.2 ms instead of 3.6 ms).
    readout_profile_tilt : bool
        Take each readout step with a relative depth tilt along the readout axis
        profiled out (``rolling.readout_tilt_mode``): when each frame's velocity is
        nearly proportional to its baseline (a smooth drift), a readout's line
        distortion is the flow of such a tilt on any scene, and at fixed depth the
        step reads the depth's tilt as a readout. ``False`` (default): the depth
        held fixed. Measured (stop 28, docs/explicit-solver.md "Rolling shutter"):
        a smooth-motion global-shutter relief's decision estimate 5.94 -> 2.14 ms
        (model dropped), but a 15 ms relief's 11.50 -> 5.17 ms, near the switch.
    """

    patch_size: int = 11
    patch_sigma: float | None = None
    alpha: float = 0.01
    robust: str = "cauchy"
    robust_scale: float = 4.0
    smooth_weight: float = 100.0
    smooth_edge_tau: float = 0.05
    smooth_min_weight: float = 0.05
    conf_prior_weight: float = 1e-3
    conf_kappa: float = 0.01
    conf_min: float = 0.01
    update_confidence: bool = True
    use_offsets: bool = True
    lidar_init: str = "zavg"
    lidar_target: str = "search"
    min_level_width: int = 90
    max_levels: int = 4
    iterations: list = field(default_factory=lambda: [8, 5, 3, 2])
    max_step_px: float = 0.5
    lm_damping: float = 1e-3
    cg_tol: float = 1e-3
    cg_maxiter: int = 200
    linear_solver: str = "cg"
    search: bool = True
    search_max_width: int = 720
    search_candidates: int = 24
    search_window_px: float | None = None
    search_window_sigmas: float = 3.0
    search_margin_m: float = 0.003
    search_frames: int = 12
    search_best_frames: float = 0.5
    search_accept: float = 0.02
    search_alpha: float | None = 0.0
    search_patch_size: int = 7
    search_shift_px: int = 3
    search_min_range_rel: float = 0.05
    search_min_range_m: float = 0.0
    max_frames_per_pass: int | None = None
    fine_max_frames: int | None = 30
    fine_level_pixels: int = 500_000
    border_px: int = 0
    exact_sampling_max_pixels: int = 400_000
    depth_min_m: float = 0.05
    refine_poses: bool = True
    pose_sigma_rot_deg: float = 0.01
    pose_sigma_abs_mm: float = 0.2
    pose_sigma_rel: float = 0.03
    pose_robust_k: float = 3.0
    pose_iterations: int = 2
    pose_max_level_pixels: int = 200_000
    pose_refit_iterations: int = 2
    pose_rounds: int = 2
    pose_blur_px: float = 2.0
    pose_highpass_frac: float = 0.022
    pose_research: bool = True
    brightness: str = "affine"
    lidar_weight_final: str = "measured"
    final_iterations: int = 2
    lidar_scale_sigma: float = 0.003
    pose_gauge: str = "scale_gamma"
    uncertainty: bool = True
    uncertainty_samples: int = 32
    uncertainty_max_pixels: int = 200_000
    uncertainty_lidar_scale_sigma: float | None = None
    rolling_shutter: bool = True
    readout_ms: float = 20.0
    readout_sigma_ms: float = 10.0
    estimate_readout: bool = True
    readout_iterations: int = 2
    velocity_window: int = 2
    velocity_source: str = "refined"
    velocity_iterations: int = 0
    velocity_sigma_deg_s: float = 0.2
    velocity_sigma_mm_s: float = 3.0
    readout_axis: str = "u_desc"
    pose_line: str = "middle"
    rolling_shutter_min_readout_ms: float = 5.0
    rolling_shutter_decision: str = "after_pose_round"
    readout_profile_poses: bool = True
    readout_profile_tilt: bool = False
    pose_prior_structure: str = "independent"
    lidar_noise_trend_degree: int | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_CHOICES = {
    "robust": ("cauchy", "huber", "none"),
    "lidar_init": ("zavg", "constant_1m"),
    "lidar_target": ("search", "zavg"),
    "linear_solver": ("cg", "amg", "direct"),
    "readout_axis": ("u_desc", "u_asc", "v_asc", "v_desc"),
    "pose_line": ("middle", "first"),
    "velocity_source": ("refined", "stored"),
    "pose_gauge": ("scale", "scale_gamma"),
    "rolling_shutter_decision": ("after_pose_round", "coarse"),
    "brightness": ("affine", "gain", "none"),
    "lidar_weight_final": ("measured", "alpha"),
    "pose_prior_structure": ("independent", "shared_reference"),
}
_POSITIVE = {"robust_scale", "smooth_edge_tau", "conf_kappa", "max_step_px",
             "cg_tol", "depth_min_m", "pose_sigma_rot_deg", "pose_sigma_abs_mm",
             "pose_sigma_rel", "pose_robust_k", "lidar_scale_sigma", "search_window_sigmas",
             "readout_sigma_ms", "velocity_sigma_deg_s", "velocity_sigma_mm_s",
             "search_best_frames"}
_NONNEG = {"alpha", "smooth_weight", "smooth_min_weight", "conf_prior_weight",
           "lm_damping", "search_margin_m", "search_window_px", "search_accept",
           "search_min_range_m", "search_min_range_rel", "pose_blur_px", "pose_highpass_frac", "uncertainty_lidar_scale_sigma",
           "readout_ms", "rolling_shutter_min_readout_ms"}
_MIN_INT = {"min_level_width": 8, "search_max_width": 8, "max_levels": 1, "cg_maxiter": 1,
            "search_candidates": 3, "search_frames": 1, "border_px": 0, "search_shift_px": 0,
            "exact_sampling_max_pixels": 0, "fine_level_pixels": 0, "pose_iterations": 1,
            "pose_max_level_pixels": 0, "pose_refit_iterations": 0,
            "pose_rounds": 1, "uncertainty_samples": 1, "final_iterations": 0, "uncertainty_max_pixels": 64,
            "readout_iterations": 0, "velocity_iterations": 0, "velocity_window": 1}

#: Upper bounds: beyond them a value is a typo or an attack (iterations 1e9, a patch
#: of 10^6 pixels, weights of 1e308), which would run for days or exhaust memory.
_MAX = {"patch_size": 63, "search_patch_size": 63, "patch_sigma": 100.0,
        "alpha": 1e6, "robust_scale": 1e6, "smooth_weight": 1e9, "smooth_edge_tau": 10.0,
        "smooth_min_weight": 1.0, "conf_prior_weight": 1e6, "conf_kappa": 1e6,
        "min_level_width": 100_000, "max_levels": 16, "max_step_px": 1000.0,
        "lm_damping": 1e9, "cg_tol": 1.0, "cg_maxiter": 100_000,
        "search_max_width": 100_000, "search_candidates": 1024,
        "search_window_px": 10_000.0, "search_margin_m": 10.0, "search_frames": 10_000,
        "search_accept": 1e6, "search_alpha": 1e6, "search_shift_px": 64,
        "search_best_frames": 1.0,
        "search_min_range_m": 100.0, "search_min_range_rel": 10.0, "max_frames_per_pass": 100_000,
        "fine_max_frames": 100_000, "fine_level_pixels": 1_000_000_000, "border_px": 10_000,
        "exact_sampling_max_pixels": 1_000_000_000, "depth_min_m": 100.0,
        "pose_sigma_rot_deg": 10.0, "pose_sigma_abs_mm": 100.0, "pose_sigma_rel": 1.0,
        "pose_robust_k": 1e6, "pose_iterations": 100, "pose_max_level_pixels": 1_000_000_000,
        "pose_refit_iterations": 1000, "pose_rounds": 20, "final_iterations": 1000, "pose_blur_px": 20.0,
        "pose_highpass_frac": 1.0,
        "search_window_sigmas": 100.0,
        "lidar_scale_sigma": 1.0, "uncertainty_samples": 4096,
        "uncertainty_max_pixels": 1_000_000_000,
        "uncertainty_lidar_scale_sigma": 1.0, "readout_ms": 1000.0, "readout_sigma_ms": 1000.0,
        "readout_iterations": 100, "velocity_iterations": 100, "velocity_window": 60,
        "velocity_sigma_deg_s": 1000.0, "velocity_sigma_mm_s": 10000.0,
        "rolling_shutter_min_readout_ms": 1000.0}
#: Most entries of ``iterations`` and largest entry.
_MAX_ITER_LEVELS, _MAX_ITERATIONS = 16, 1000


def _type_name(f) -> str:
    return str(f.type)


def _coerce(name: str, value, default):
    """Check one field's type; returns the (possibly converted) value."""
    if name == "patch_sigma":
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number or null, got {value!r}")
        return float(value)
    if name in ("search_alpha", "search_window_px", "uncertainty_lidar_scale_sigma"):
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number or null, got {value!r}")
        return float(value)
    if name in ("max_frames_per_pass", "fine_max_frames", "lidar_noise_trend_degree"):
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer or null, got {value!r}")
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, (list, tuple)) or not value or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value
        ):
            raise ConfigError(f"{name}: expected a non-empty list of integers >= 0, got {value!r}")
        return list(value)
    return value


def lidar_trend_degree(cfg: ClassicConfig) -> int:
    """``cfg.lidar_noise_trend_degree``, its ``None`` resolved: 2 with pose
    refinement (a smooth field in ``z - Z_avg`` is then taken for the pose
    error's imprint on the photometric depth), 0 with the stored poses trusted."""
    if cfg.lidar_noise_trend_degree is not None:
        return cfg.lidar_noise_trend_degree
    return 2 if cfg.refine_poses else 0


def uncertainty_level_sigma(cfg: ClassicConfig) -> float:
    """``cfg.uncertainty_lidar_scale_sigma``, its ``None`` resolved to the scale
    gauge's own ``lidar_scale_sigma``."""
    if cfg.uncertainty_lidar_scale_sigma is not None:
        return cfg.uncertainty_lidar_scale_sigma
    return cfg.lidar_scale_sigma


def validate(cfg: ClassicConfig) -> ClassicConfig:
    """Range checks of every field; raises :class:`ConfigError` naming the key."""
    defaults = ClassicConfig()
    for f in fields(cfg):
        setattr(cfg, f.name, _coerce(f.name, getattr(cfg, f.name), getattr(defaults, f.name)))
    if cfg.patch_size < 1 or cfg.patch_size % 2 != 1:
        raise ConfigError(f"patch_size: must be a positive odd integer, got {cfg.patch_size}")
    if cfg.search_patch_size < 1 or cfg.search_patch_size % 2 != 1:
        raise ConfigError(
            f"search_patch_size: must be a positive odd integer, got {cfg.search_patch_size}")
    if cfg.patch_sigma is not None and not cfg.patch_sigma > 0:
        raise ConfigError(f"patch_sigma: must be positive, got {cfg.patch_sigma}")
    for key, choices in _CHOICES.items():
        if getattr(cfg, key) not in choices:
            raise ConfigError(
                f"{key}: must be one of {', '.join(choices)}, got {getattr(cfg, key)!r}"
            )
    for key in _POSITIVE:
        v = getattr(cfg, key)
        if not (v > 0 and v == v and v != float("inf")):
            raise ConfigError(f"{key}: must be a positive finite number, got {v}")
    for key in _NONNEG:
        v = getattr(cfg, key)
        if v is None and key in ("search_window_px", "uncertainty_lidar_scale_sigma"):
            continue
        if not (v >= 0 and v != float("inf")):
            raise ConfigError(f"{key}: must be a finite number >= 0, got {v}")
    for key, lo in _MIN_INT.items():
        if getattr(cfg, key) < lo:
            raise ConfigError(f"{key}: must be >= {lo}, got {getattr(cfg, key)}")
    for key, hi in _MAX.items():
        v = getattr(cfg, key, None)
        if v is not None and v > hi:
            raise ConfigError(f"{key}: must be <= {hi:g}, got {v:.6g}")
    its = getattr(cfg, "iterations", None)
    if its is not None and (len(its) > _MAX_ITER_LEVELS or max(its) > _MAX_ITERATIONS):
        raise ConfigError(
            f"iterations: at most {_MAX_ITER_LEVELS} levels of at most {_MAX_ITERATIONS} "
            f"each, got {len(its)} levels, max {max(its):.6g}"
        )
    if not 0 < cfg.conf_min <= 1:
        raise ConfigError(f"conf_min: must be in (0, 1], got {cfg.conf_min}")
    if cfg.search_alpha is not None and not 0 <= cfg.search_alpha < float("inf"):
        raise ConfigError(f"search_alpha: must be a finite number >= 0 or null, "
                          f"got {cfg.search_alpha}")
    if cfg.lidar_noise_trend_degree not in (None, 0, 1, 2):
        raise ConfigError(f"lidar_noise_trend_degree: must be 0, 1, 2 or null, got "
                          f"{cfg.lidar_noise_trend_degree}")
    if cfg.fine_max_frames is not None and cfg.fine_max_frames < 1:
        raise ConfigError(f"fine_max_frames: must be >= 1 or null, got {cfg.fine_max_frames}")
    if cfg.max_frames_per_pass is not None and cfg.max_frames_per_pass < 1:
        raise ConfigError(f"max_frames_per_pass: must be >= 1 or null, got {cfg.max_frames_per_pass}")
    if cfg.smooth_min_weight > 1:
        raise ConfigError(f"smooth_min_weight: must be <= 1, got {cfg.smooth_min_weight}")
    return cfg


def apply_fields(cfg: ClassicConfig, values: dict, source: str) -> ClassicConfig:
    """Set fields from a mapping, rejecting unknown keys.

    Parameters
    ----------
    cfg : ClassicConfig
    values : dict
    source : str
        Where the values come from, named in error messages.
    """
    if not isinstance(values, dict):
        raise ConfigError(f"{source}: expected a JSON object of config fields")
    known = {f.name for f in fields(ClassicConfig)}
    for key, value in values.items():
        if key not in known:
            close = [k for k in known if k.split("_")[0] == str(key).split("_")[0]]
            hint = f" (did you mean {', '.join(sorted(close))}?)" if close else ""
            raise ConfigError(f"{key}: unknown config field in {source}{hint}")
        setattr(cfg, key, value)
    return validate(cfg)


def load_config(path=None, overrides: dict | None = None) -> ClassicConfig:
    """Defaults, then a JSON file, then overrides; validated.

    Parameters
    ----------
    path : path-like, optional
        JSON file holding an object of :class:`ClassicConfig` fields.
    overrides : dict, optional

    Returns
    -------
    ClassicConfig
    """
    cfg = ClassicConfig()
    if path is not None:
        p = Path(path)
        values = read_json(p, "config file")
        if not isinstance(values, dict):
            raise ConfigError(f"{p.name}: expected a JSON object of config fields")
        cfg = apply_fields(cfg, values, str(p.name))
    if overrides:
        cfg = apply_fields(cfg, dict(overrides), "overrides")
    return validate(cfg)
