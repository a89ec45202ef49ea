"""``refine_classic``: the explicit solver under the common method contract.

Pipeline (docs/explicit-solver.md), one named stage each:

1. :func:`_plan`: config, query frames, pyramid shapes, per-level frame subsets;
2. :func:`_load`: ``Z_avg`` and grey image pyramids of every selected frame
   (streamed from the bundle one frame at a time, uint16 R+G+B sums at full
   resolution);
3. :func:`_search`: the plane sweep near depth edges on the finest level at most
   ``search_max_width`` wide, giving the search-corrected baseline ``Z_s``;
4. :func:`_level_loop`: Levenberg-Marquardt with IRLS coarse to fine over all
   levels (offsets relative to ``Z_s``, ``z`` and ``c`` carried up the pyramid),
   with a pose step and the scale gauge (:func:`_pose_round`) after the depth
   iterations of each level of at most ``pose_max_level_pixels``, then a few
   depth iterations under the new poses (the depth comes first: a pose step
   against the blurred, biased LiDAR depth would fit the poses to its errors);
5. :func:`_output`: the :class:`DepthResult` with ``T_qry_from_ref``.
"""

from __future__ import annotations

import functools
import sys
import time
from typing import Any
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from hndr_classic.bundle.reader import Bundle
from hndr_classic.errors import HndrError
from hndr_classic.explicit.config import (ClassicConfig, lidar_trend_degree, load_config,
                                          uncertainty_level_sigma)
from hndr_classic.explicit import brightness
from hndr_classic.explicit import poses as pose_step
from hndr_classic.explicit.model import DataTerms, LevelProblem
from hndr_classic.explicit.solver import (
    LevelLog,
    LevelState,
    LevelWeights,
    plane_sweep,
    edge_weights,
    solve_level,
)
from hndr_classic.geometry.camera import scale_intrinsics
from hndr_classic.geometry.sampling import gaussian_blur
from hndr_classic.lidar import edge_blur_sigma_px, select_frames, upsample_depth, z_avg_lowres
from hndr_classic.result import DepthResult, RefineRequest

#: Width of the full-resolution portrait image, the unit of pixel areas.
FULL_WIDTH = 1440


def level_shapes(shape, cfg: ClassicConfig) -> list[tuple[int, int]]:
    """Pyramid shapes, finest (the image) first."""
    H, W = shape
    out = [(H, W)]
    while len(out) < cfg.max_levels:
        h, w = out[-1]
        h2, w2 = (h + 1) // 2, (w + 1) // 2
        if w2 < cfg.min_level_width or h2 < 8:
            break
        out.append((h2, w2))
    return out


def level_intrinsics(K: np.ndarray, shape, level_shape) -> np.ndarray:
    """Intrinsics of a pyramid level: ``K`` area-resized from ``shape`` (H, W) to
    ``level_shape`` (h, w), with separate row and column scales."""
    return scale_intrinsics(K, level_shape[1] / shape[1], level_shape[0] / shape[0])


def grey(img_uint8: np.ndarray) -> np.ndarray:
    """Mean of R, G, B in [0, 1] as float32 (the paper scales colours to [0, 1])."""
    return (img_uint8.astype(np.float32).sum(axis=2) * np.float32(1.0 / (3 * 255.0)))


class FrameCache:
    """Grey pyramids of the selected frames, read from the bundle once each.

    Level 0 (full resolution) is stored as uint16 grey in 1/(3*255) steps (the
    exact R+G+B sum, 2 bytes per pixel) and converted to float32 only while a
    frame is used; coarser levels are float32 (a quarter of the pixels each).
    """

    def __init__(self, bundle: Bundle, frames, shapes, bar=None):
        self.shapes = shapes
        self.store: dict[tuple[int, int], np.ndarray] = {}
        #: Frame index -> ``(gain, offset)`` applied by :meth:`get`.
        self.brightness: dict[int, tuple[float, float]] = {}
        for i in frames:
            rgb = bundle.image(i)
            s = rgb.astype(np.uint16).sum(axis=2, dtype=np.uint16)
            self.store[(i, 0)] = s
            g = s.astype(np.float32) * np.float32(1.0 / (3 * 255.0))
            prev = g
            for lv in range(1, len(shapes)):
                h, w = shapes[lv]
                prev = cv2.resize(prev, (w, h), interpolation=cv2.INTER_AREA)
                self.store[(i, lv)] = prev
            if bar is not None:
                bar.update(1)

    def raw(self, i: int, level: int) -> np.ndarray:
        """Frame ``i``'s grey image at ``level``, (h, w) float32, as recorded."""
        a = self.store[(i, level)]
        if level == 0:
            return a.astype(np.float32) * np.float32(1.0 / (3 * 255.0))
        return a

    def get(self, i: int, level: int) -> np.ndarray:
        """Frame ``i``'s grey image at ``level`` with its brightness correction
        ``gain * I + offset`` (:mod:`~.brightness`; none until estimated)."""
        gain, offset = self.brightness.get(i, (1.0, 0.0))
        if gain == 1.0 and offset == 0.0:
            return self.raw(i, level)
        a = self.store[(i, level)]
        scale = np.float32(gain / (3 * 255.0) if level == 0 else gain)
        return a.astype(np.float32) * scale + np.float32(offset)

    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.store.values())


def _iterations(cfg: ClassicConfig, n_levels: int) -> list[int]:
    # coarsest first: the coarsest level gets the first entry, the finest the last,
    # levels in between the entries in between (the last repeated if too few)
    it = list(cfg.iterations)
    if n_levels == 1:
        return [it[0]]
    mid = [it[min(k, len(it) - 2)] if len(it) > 2 else it[0] for k in range(1, n_levels - 1)]
    return [it[0]] + mid + [it[-1]]


def _resize(x: np.ndarray, shape) -> np.ndarray:
    return cv2.resize(np.asarray(x, np.float32), (shape[1], shape[0]),
                      interpolation=cv2.INTER_LINEAR).astype(np.float64)


def _resize_depth(z: np.ndarray, shape) -> np.ndarray:
    """Resize a depth map: area average down (keeps edges one pixel wide), bilinear up."""
    interp = cv2.INTER_AREA if shape[1] < z.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(np.asarray(z, np.float32), (shape[1], shape[0]),
                      interpolation=interp).astype(np.float64)


def _cache_image(cache: FrameCache, index: int, level: int) -> np.ndarray:
    return cache.get(index, level)


def _level_problem(cfg: ClassicConfig, cache, poses, lv: int, s, z_lidar, qry,
                   patch_size: int | None = None) -> LevelProblem:
    """The :class:`LevelProblem` of pyramid level ``lv`` (shape ``s``), its frames
    at the current poses of ``poses`` (a :class:`~.poses.PoseSet`), in ``qry`` order."""
    area = (FULL_WIDTH / s[1]) ** 2  # level pixel area in full-resolution pixels
    mask = np.zeros(s, bool)
    b = max(cfg.border_px, 1)
    mask[b:-b, b:-b] = True
    return LevelProblem(
        I_ref=cache.get(0, lv), z_lidar=z_lidar, frames=poses.geometries(qry, lv),
        get_image=functools.partial(_cache_image, cache, level=lv),
        patch_size=cfg.patch_size if patch_size is None else patch_size,
        patch_sigma=cfg.patch_sigma if patch_size is None else None, area=area,
        photo_mask=mask, robust=cfg.robust, robust_scale=cfg.robust_scale,
        exact_sampling=(s[0] * s[1] <= cfg.exact_sampling_max_pixels),
    )


@dataclass
class _Plan:
    """What a run will do (stage 1)."""

    cfg: ClassicConfig
    qry: list
    shapes: list
    iters: list
    level_idx: dict
    search_idx: list
    zavg_frames: list | None


@dataclass
class _Run:
    """Everything the later stages share."""

    plan: _Plan
    bundle: Bundle
    zlow: np.ndarray
    cache: FrameCache
    poses: pose_step.PoseSet
    bar: Any
    timings: dict = field(default_factory=dict)
    pose_log: list = field(default_factory=list)
    z_search: np.ndarray | None = None
    search_lv: int | None = None
    search_accepted: np.ndarray | None = None
    #: Scale the gauge has applied to the path so far; the search's accepted
    #: hypotheses are photometric depths found under the stored poses, so they
    #: scale with it.
    search_scale: float = 1.0
    #: Inverse-depth offset (1/m) the gauge's rotation mode has applied since (after
    #: ``search_scale``).
    search_gamma: float = 0.0
    #: The search was repeated under refined poses on a finer level than the
    #: current one: the next level takes its winners as its starting depth there.
    reseed_pending: bool = False
    #: The rolling-shutter model was kept past the coarse levels' readout estimate
    #: (``None``: no decision was made).
    rolling_kept: bool | None = None
    #: The plane sweep's discrete-posterior moments (for ``depth_std``).
    search_stats: dict | None = None
    #: The sweep's depth-edge windows on its level (kept with or without depth_std).
    search_active: np.ndarray | None = None
    #: The last solved level: ``(problem, weights, data terms, frame count)``.
    last_level: tuple | None = None
    #: The finest solved level of at most ``uncertainty_max_pixels`` (same form).
    unc_level: tuple | None = None
    #: The phone depth's error variance (m^2) and the frames' score correlation,
    #: measured after the pose rounds (:func:`_lidar_likelihood`), before any solve
    #: under the LiDAR's likelihood; ``depth_std`` uses the same variance, because
    #: measured after those solves it shrinks with the depth's pull toward the
    #: phone depth. ``None``: not measured (yet).
    lidar_var: float | None = None
    lidar_rho: float = 0.0
    #: LiDAR weight of each level solved under the likelihood, by level.
    alpha_final: dict = field(default_factory=dict)

    def search_accepted_on(self, lv: int) -> np.ndarray:
        """The search's accepted pixels on level ``lv`` (bool)."""
        assert self.search_accepted is not None
        if lv == self.search_lv:
            return self.search_accepted
        return _resize(self.search_accepted.astype(np.float32), self.plan.shapes[lv]) > 0.5

    def search_depth(self, lv: int) -> np.ndarray | None:
        """``Z_s`` on level ``lv`` (its photometric pixels rescaled by the gauge)."""
        if self.z_search is None or self.search_accepted is None:
            return None
        zs = self.z_search * self.search_scale
        zs = zs / (1.0 + self.search_gamma * zs)
        z = np.where(self.search_accepted, zs, self.z_search)
        return z if lv == self.search_lv else _resize_depth(z, self.plan.shapes[lv])

    @property
    def cfg(self) -> ClassicConfig:
        return self.plan.cfg

    def z_lidar(self, lv: int) -> np.ndarray:
        s = self.plan.shapes[lv]
        if self.cfg.lidar_init == "constant_1m":
            return np.ones(s)
        return upsample_depth(self.zlow, s).astype(np.float64)

    def problem(self, lv: int, z_lidar, patch_size: int | None = None) -> LevelProblem:
        return _level_problem(self.cfg, self.cache, self.poses, lv, self.plan.shapes[lv],
                              z_lidar, self.plan.qry, patch_size)

    def pose_level(self, lv: int) -> bool:
        return self.cfg.refine_poses and lv == _pose_level(self.plan.shapes, self.cfg)


def _pose_level(shapes, cfg: ClassicConfig) -> int:
    """The finest pyramid level of at most ``pose_max_level_pixels`` (the coarsest
    if none is that small): registration bias is a fraction of a pixel at every
    level, so the finest affordable level gives the smallest pose error."""
    ok = [lv for lv, s in enumerate(shapes) if s[0] * s[1] <= cfg.pose_max_level_pixels]
    return ok[0] if ok else len(shapes) - 1


def _plan(bundle: Bundle, request: RefineRequest) -> _Plan:
    cfg = load_config(request.config_path, request.overrides)
    if request.preset not in (None, "default"):
        raise HndrError(f"preset: method 'classic' has no preset {request.preset!r} "
                        "(use --config FILE)")
    if not bundle.has_images:
        raise HndrError(f"{bundle.path.name}: pose-only bundle has no images")
    qry = select_frames(bundle, request.frames)
    if cfg.max_frames_per_pass is not None and len(qry) > cfg.max_frames_per_pass:
        pick = np.linspace(0, len(qry) - 1, cfg.max_frames_per_pass).round().astype(int)
        qry = [qry[k] for k in sorted(set(pick.tolist()))]
    from hndr_classic.bundle.reader import require_parallax

    require_parallax(bundle, [0] + qry)
    shapes = level_shapes(bundle.image_shape, cfg)
    n_q = len(qry)
    # query frames of each level's Gauss-Newton passes: all, except on levels
    # larger than fine_level_pixels (full resolution), where a pass over 120
    # frames costs ~45 s on this machine: the fine_max_frames largest baselines
    base_m = bundle.baselines_m()
    order = sorted(range(n_q), key=lambda k: (-base_m[qry[k]], qry[k]))
    level_idx = {}
    for lv, s in enumerate(shapes):
        big = s[0] * s[1] > cfg.fine_level_pixels
        if big and cfg.fine_max_frames is not None and n_q > cfg.fine_max_frames:
            level_idx[lv] = sorted(order[: cfg.fine_max_frames])
        else:
            level_idx[lv] = list(range(n_q))
    zavg_frames = None if request.frames is None else sorted(set(request.frames) | {0})
    # search frames: largest baselines first (deterministic)
    search_idx = sorted(order[: min(cfg.search_frames, n_q)])
    return _Plan(cfg, qry, shapes, _iterations(cfg, len(shapes)), level_idx, search_idx,
                 zavg_frames)


def _total_work(plan: _Plan) -> int:
    """Frame visits of the whole run, for the progress bar."""
    cfg, n_levels = plan.cfg, len(plan.shapes)
    total = len(plan.qry)
    for it, lv in zip(plan.iters, reversed(range(n_levels))):
        total += (it + 1) * len(plan.level_idx[lv])
        if cfg.refine_poses and lv == _pose_level(plan.shapes, cfg):
            total += cfg.pose_rounds * (cfg.pose_iterations + 1 + cfg.pose_refit_iterations
                                        + 1) * len(plan.level_idx[lv])
    pose_lv = _pose_level(plan.shapes, cfg)
    if cfg.search and cfg.use_offsets:
        searches = 2 if (cfg.refine_poses and cfg.pose_research) else 1
        total += searches * (cfg.search_candidates + 1) * min(cfg.search_frames, len(plan.qry))
        if searches == 2 and _search_level(plan) == pose_lv:
            # the repeated sweep's winners are refitted on the pose level itself
            total += (cfg.pose_refit_iterations + 1) * len(plan.level_idx[pose_lv])
    if _final_solve_on(cfg) and _pose_level(plan.shapes, cfg) == 0:
        total += (cfg.final_iterations + 1) * len(plan.level_idx[0])
    if cfg.brightness != "none":   # one pass before the sweep, one after the first solve
        total += (2 if cfg.refine_poses else 1) * len(plan.level_idx[pose_lv])
    return total


def _search_level(plan: _Plan) -> int:
    """The plane sweep's level: the finest at most ``search_max_width`` wide (the
    parallax of a depth edge is largest there), else the coarsest."""
    fits = [lv for lv, s in enumerate(plan.shapes) if s[1] <= plan.cfg.search_max_width]
    return fits[0] if fits else len(plan.shapes) - 1


def _load(bundle: Bundle, plan: _Plan, request: RefineRequest) -> _Run:
    from tqdm.auto import tqdm

    cfg = plan.cfg
    t0 = time.perf_counter()
    zlow, _ = z_avg_lowres(bundle, plan.zavg_frames)
    t_zavg = time.perf_counter() - t0
    bar = tqdm(total=_total_work(plan), desc="classic", unit="frame", file=sys.stderr,
               dynamic_ncols=True, leave=False, disable=not request.progress)
    bar.set_postfix_str("loading frames")
    t0 = time.perf_counter()
    cache = FrameCache(bundle, [0] + plan.qry, plan.shapes, bar=None)
    bar.update(len(plan.qry))
    t_load = time.perf_counter() - t0
    shape = bundle.image_shape
    assert bundle.K is not None  # a bundle with images has intrinsics
    K_ref = [level_intrinsics(bundle.K[0], shape, s) for s in plan.shapes]
    K_qry = {i: [level_intrinsics(bundle.K[i], shape, s) for s in plan.shapes]
             for i in plan.qry}
    base_m = bundle.baselines_m()
    poses = pose_step.make_pose_set(
        {i: bundle.T_qry_from_ref(i) for i in plan.qry}, {i: float(base_m[i]) for i in plan.qry},
        K_ref, K_qry, cfg.pose_sigma_rot_deg, cfg.pose_sigma_abs_mm, cfg.pose_sigma_rel,
        cfg.pose_robust_k, shared_reference=cfg.pose_prior_structure == "shared_reference")
    run = _Run(plan, bundle, zlow, cache, poses, bar)
    if cfg.rolling_shutter:
        poses.rolling = _rolling_state(run)
    run.timings.update(zavg_seconds=t_zavg, load_seconds=t_load, pose_seconds=0.0)
    return run


def _rolling_state(run: _Run):
    """The rolling-shutter state (``hndr_classic/explicit/rolling.py``) of a run."""
    from hndr_classic.explicit.rolling import RollingState

    cfg, bundle = run.cfg, run.bundle
    assert bundle.image_shape is not None
    state = RollingState(
        cfg.readout_ms * 1e-3, cfg.readout_ms * 1e-3, cfg.readout_sigma_ms * 1e-3,
        cfg.estimate_readout, bundle.image_shape, cfg.readout_axis, cfg.pose_line,
        np.asarray(bundle.timestamps, np.float64),
        {i: bundle.T_qry_from_ref(i) for i in range(bundle.num_frames)})
    # the query pixel's line is looked up at the phone depth (module docstring)
    state.depth_hints = {lv: run.z_lidar(lv).astype(np.float32)
                         for lv in range(len(run.plan.shapes))}
    state.velocity_window = cfg.velocity_window
    state.velocity_source = cfg.velocity_source
    state.correction_sigma = np.array([np.radians(cfg.velocity_sigma_deg_s)] * 3
                                      + [cfg.velocity_sigma_mm_s * 1e-3] * 3)
    return state


def _readout_round(run: _Run, pp: LevelProblem, lv: int, z: np.ndarray, var: float,
                   indices, velocities: bool = False) -> None:
    """After a pose round (fixed depth and poses): Gauss-Newton steps on every query
    frame's velocity correction (``velocities``), then on the readout time."""
    from hndr_classic.explicit.rolling import (readout_step, readout_tilt_mode,
                                               refine_frame_velocity)

    state = run.poses.rolling
    if state is None:
        return
    frames = [run.plan.qry[k] for k in indices]
    if velocities and run.cfg.velocity_iterations > 0:
        run.poses.geometries(frames, lv)     # velocities from the poses just refined
        for i in frames:
            refine_frame_velocity(pp, run.poses, i, lv, z, var, run.cfg.velocity_iterations,
                                  run.cfg.max_step_px)
    if not state.estimate or run.cfg.readout_iterations == 0:
        return
    tilt = (readout_tilt_mode(pp.shape, run.cfg.readout_axis)
            if run.cfg.readout_profile_tilt else None)
    readout_step(pp, lambda: run.poses.geometries(frames, lv), z, var, state,
                 run.cfg.readout_iterations,
                 profile=(run.poses, lv) if run.cfg.readout_profile_poses and velocities
                 else None, tilt=tilt)


def _pose_problem(problem: LevelProblem, blur_px: float, highpass_frac: float = 0.0
                  ) -> LevelProblem:
    """The level problem the pose step uses: both images Gaussian-blurred and, with
    ``highpass_frac > 0``, high-passed.

    Registration by bilinear interpolation is biased toward integer-pixel shifts
    ("pixel locking") on images with content near the sampling limit; measured on
    a point-sampled synthetic relief at 480x360 with the true depth, the pose
    step drifted 0.051 mm RMS from the true poses unblurred and 0.019 mm with a
    1 px blur. Band-limiting both images removes most of that bias and costs
    little precision at the pose step's scale. The high-pass (each image minus its
    blur of ``highpass_frac`` times the level width, plus its mean, so the frames'
    brightness gains and offsets keep their meaning) removes what varies over the
    whole image, such as vignetting: a pattern fixed to the camera is matched best
    by a pose that holds the images still, and on weak texture the pose step
    followed it (``ClassicConfig.pose_highpass_frac``).
    """
    import dataclasses

    sigma_hp = highpass_frac * problem.I_ref.shape[1]
    if blur_px <= 0 and sigma_hp <= 0:
        return problem

    def prepare(image: np.ndarray) -> np.ndarray:
        out = gaussian_blur(image, blur_px)
        if sigma_hp > 0:
            out = out - gaussian_blur(image, sigma_hp) + np.float32(np.mean(image))
        return out

    get = problem.get_image
    return dataclasses.replace(problem, I_ref=prepare(problem.I_ref),
                               get_image=lambda i: prepare(get(i)), s2=None)


def _pose_round(run: _Run, problem: LevelProblem, lv: int, z: np.ndarray, indices) -> None:
    """Pose step of every frame of a level at depth ``z``, keeping the path scale.

    The per-frame steps correct each frame's own error; the common scale of the
    path is left to the scale gauge (:func:`_gauge`), so the steps' net change of
    it is undone (on a scene dominated by a plane, a translation scale and a
    rotation move the plane's image alike, and the per-frame steps were measured
    to drift the path scale back toward the stored one). Updates
    ``problem.frames``.
    """
    cfg = run.cfg
    t0 = time.perf_counter()
    pp = _pose_problem(problem, cfg.pose_blur_px, cfg.pose_highpass_frac)
    pp.calibrate_scale(z, [problem.frames[k] for k in indices])
    var = pose_step.residual_variance(pp)
    run.bar.set_postfix_str(f"level {lv} poses")
    scale_before = run.poses.path_scale()
    for k in indices:
        i = run.plan.qry[k]
        pose_step.refine_frame_pose(pp, run.poses, i, lv, z, var, cfg.pose_iterations,
                                    cfg.max_step_px)
        pp._rays.clear()
        run.bar.update(cfg.pose_iterations + 1)
    run.poses.renormalise_path_scale(scale_before)
    run.poses.update_shared_correction()
    _readout_round(run, pp, lv, z, var, indices, velocities=True)
    _refresh_frames(run, problem, lv)
    run.pose_log.append({"level": lv, "shape": list(problem.shape),
                         "seconds": time.perf_counter() - t0})
    run.timings["pose_seconds"] += time.perf_counter() - t0


def _gauge(run: _Run, problem: LevelProblem, lv: int, state: LevelState) -> LevelState:
    """The scale gauge: translations and the photometric share of the depth divided
    by the LiDAR/stored-path scale factor ``g`` (:func:`~.poses.fix_scale`)."""
    cfg = run.cfg
    share = state.c0 if state.c0 is not None else np.ones_like(state.dz)
    z = state.depth()
    # against the phone depth itself (Z_avg), not the LiDAR target Z_s: near depth
    # edges Z_s holds the plane sweep's photometric winners, found under the
    # stored poses and so carrying their path-scale error
    g, dgamma = pose_step.fix_scale(run.poses, z, run.z_lidar(lv), share,
                                    cfg.lidar_scale_sigma, cfg.pose_sigma_rel,
                                    gamma_mode=cfg.pose_gauge == "scale_gamma")
    # the photometric share c0 of each pixel's depth scales with the path;
    # textureless pixels stay with the LiDAR term, which is not scale-invariant
    # (rescaling them too left a large low-texture table 2.5 % off the LiDAR)
    z_new = z * (1.0 + share * (1.0 / g - 1.0))
    if dgamma:
        # the rotation mode's photometric twin: an inverse-depth offset
        z_new = z_new + share * (z_new / (1.0 + dgamma * z_new) - z_new)
    if run.z_search is not None and cfg.use_offsets:
        run.search_scale /= g
        run.search_gamma = run.search_gamma * g + dgamma
        base = run.search_depth(lv)
        assert base is not None
        if problem.z_lidar is state.base:  # lidar_target "search": the same array
            problem.z_lidar = base
        state.base = base
    state.dz = (z_new - state.base) / state.c
    _refresh_frames(run, problem, lv)
    return state


def search_radius_px(cfg: ClassicConfig, zlow: np.ndarray, level_width: int) -> float:
    """The plane sweep's window radius on a level ``level_width`` pixels wide.

    ``cfg.search_window_px`` (full-resolution pixels) if set, else
    ``search_window_sigmas`` x the phone depth's measured edge blur
    (:func:`~hndr_classic.lidar.edge_blur_sigma_px`, depth-grid pixels), scaled from
    the depth grid to the level.
    """
    if cfg.search_window_px is not None:
        return cfg.search_window_px * level_width / FULL_WIDTH
    sigma = edge_blur_sigma_px(zlow)
    sigma = 2.0 if sigma is None else sigma
    return cfg.search_window_sigmas * sigma * level_width / zlow.shape[1]


def _search(run: _Run) -> float:
    """The plane sweep (stage 3), into ``run.z_search`` / ``search_lv`` /
    ``search_accepted``; returns the accepted fraction."""
    cfg, plan = run.cfg, run.plan
    if not (cfg.search and cfg.use_offsets):
        return 0.0
    # the search runs first, on the finest level at most search_max_width wide:
    # the parallax of a depth edge is largest there, and the coarse levels
    # then start from a baseline whose edges are already sharp
    t0 = time.perf_counter()
    search_lv = _search_level(plan)
    s = plan.shapes[search_lv]
    run.bar.set_postfix_str(f"level {search_lv} depth search")
    z_lidar = run.z_lidar(search_lv)
    sp = run.problem(search_lv, z_lidar, patch_size=cfg.search_patch_size)
    sframes = [sp.frames[k] for k in plan.search_idx]
    sp.calibrate_scale(z_lidar, sframes)
    lo = hi = None
    if cfg.lidar_init == "constant_1m":
        lo, hi = 0.15, 1.2
    radius = search_radius_px(cfg, run.zlow, s[1])
    run.timings["search_radius_px"] = radius
    # the sweep's edge windows are kept whether or not depth_std is asked for: the
    # phone depth's error is measured outside them (_lidar_noise), and without them
    # an uncertainty=false run weighed the LiDAR differently (tabletop seed 11:
    # 8.814 against 8.880 mm); the cost curves only for depth_std
    stats: dict = {}
    z_search, acc = plane_sweep(
        sp, z_lidar, sframes, cfg.search_candidates, radius, cfg.search_margin_m,
        cfg.search_shift_px, cfg.search_accept, cfg.search_min_range_m,
        cfg.alpha if cfg.search_alpha is None else cfg.search_alpha,
        lo=lo, hi=hi, progress=lambda: run.bar.update(cfg.search_candidates + 1),
        stats=stats, min_range_rel=cfg.search_min_range_rel,
        best_frames=cfg.search_best_frames)
    run.timings["search_seconds"] = run.timings.get("search_seconds", 0.0) + time.perf_counter() - t0
    run.search_active = stats["active"]
    run.search_stats = stats if cfg.uncertainty else None
    if run.search_stats is not None:
        run.timings["uncertainty_sweep_seconds"] = (run.timings.get("uncertainty_sweep_seconds", 0.0)
                                                    + run.search_stats["seconds"])
    run.z_search, run.search_lv, run.search_accepted = z_search, search_lv, acc
    run.search_scale = 1.0  # these winners are found under the current poses
    run.search_gamma = 0.0
    return float(acc.mean())


def _brightness(run: _Run, problem: LevelProblem, lv: int, z: np.ndarray) -> None:
    """Per-frame gain (and offset) of ``brightness`` from the frames'
    warped samples at depth ``z`` and the problem's poses; every later
    ``get_image`` of the cache applies them."""
    if run.cfg.brightness == "none":
        return
    t0 = time.perf_counter()
    est = brightness.estimate_brightness(problem, z, functools.partial(run.cache.raw, level=lv),
                                         run.cfg.brightness)
    run.cache.brightness.update(est)
    run.bar.update(len(problem.frames))
    gains = np.array([a for a, _ in est.values()]) if est else np.ones(1)
    run.timings["brightness_seconds"] = (run.timings.get("brightness_seconds", 0.0)
                                         + time.perf_counter() - t0)
    run.timings["brightness_gain_range"] = [float(gains.min()), float(gains.max())]


def _initial_brightness(run: _Run) -> None:
    """The first brightness estimate, before the plane sweep: on the pose level
    (the finest of at most ``pose_max_level_pixels``), at the LiDAR depth and the
    stored poses (a pixel or so off, which moment matching tolerates)."""
    if run.cfg.brightness == "none":
        return
    lv = _pose_level(run.plan.shapes, run.cfg)
    z_lidar = run.z_lidar(lv)
    _brightness(run, run.problem(lv, z_lidar), lv, z_lidar)


def _level_weights(cfg: ClassicConfig, problem: LevelProblem) -> LevelWeights:
    wx, wy = edge_weights(problem.I_ref, cfg.smooth_edge_tau, cfg.smooth_min_weight)
    return LevelWeights(
        alpha=cfg.alpha, beta=cfg.conf_prior_weight, lam=cfg.smooth_weight,
        kappa=cfg.conf_kappa, conf_min=cfg.conf_min,
        update_c=cfg.update_confidence and cfg.use_offsets,
        max_step_px=cfg.max_step_px, lm_damping=cfg.lm_damping,
        linear_solver=cfg.linear_solver, cg_tol=cfg.cg_tol, cg_maxiter=cfg.cg_maxiter,
        depth_min=cfg.depth_min_m, wx=wx, wy=wy,
    )


def _level_start(run: _Run, lv: int, state, z_lidar):
    """Baseline, LiDAR target and initial state of level ``lv``."""
    cfg = run.cfg
    s = run.plan.shapes[lv]
    if not cfg.use_offsets:
        base = (np.full(s, float(np.median(z_lidar))) if state is None
                else _resize(state.base, s))
    elif run.z_search is not None:
        # offsets are relative to the search-corrected baseline: smoothing
        # offsets to the blurred Z_avg would spread its edge blur sideways
        zs = run.search_depth(lv)
        assert zs is not None  # _search set it along with run.z_search
        base = zs
    else:
        base = z_lidar.copy()
    target = base if (run.z_search is not None and cfg.lidar_target == "search") else z_lidar
    update_c = cfg.update_confidence and cfg.use_offsets
    init_c = None
    if state is None:
        state = LevelState(dz=np.zeros(s), c=np.ones(s), base=base)
        init_c = np.zeros(s, bool) if update_c else None
    else:
        z_up = _resize(state.depth(), s)
        c_up = np.clip(_resize(state.c, s), cfg.conf_min, 1.0) if update_c else np.ones(s)
        state = LevelState(dz=(z_up - base) / c_up, c=c_up, base=base)
    return state, target, init_c


def _reseed(run: _Run, problem: LevelProblem, lv: int, state: LevelState) -> LevelState:
    """Take the (repeated) search's winners as the depth where it accepted one.

    The refinement moves depth by at most ``max_step_px`` per step, so a winner
    centimetres away (a depth edge the first search, under the stored poses, placed
    wrongly) is set directly, as on the first level, with ``c = 1`` there.
    """
    cfg = run.cfg
    base = run.search_depth(lv)
    assert base is not None
    acc = run.search_accepted_on(lv)
    z = np.where(acc, base, state.depth())
    c = np.where(acc, 1.0, state.c) if (cfg.update_confidence and cfg.use_offsets) else state.c
    if cfg.lidar_target == "search":
        problem.z_lidar = base
    return LevelState(dz=(z - base) / c, c=c, base=base, c0=state.c0)


def _rolling_shutter_decision(run: _Run, estimated: bool) -> None:
    """Keep the rolling-shutter model for the pose level and finer, or drop it.

    Called once the readout time has been estimated: after the pose level's first
    pose round (``rolling_shutter_decision = "after_pose_round"``, velocities from
    refined poses), else before the pose level, from the coarser levels. An estimate
    below ``rolling_shutter_min_readout_ms`` (half the lower end of phone sensors'
    10-30 ms) says the bundle is global-shutter, or moves too little during a readout
    for the lines' poses to differ, and the per-line warps (1.6-2x the solve time)
    would buy nothing; the rest of the run is then global-shutter. A plan with no
    level coarser than the pose level (``estimated=False``: a small image) has had
    no chance to estimate it, and runs global-shutter rather than trust the prior's
    20 ms on poses whose velocities may be pure tracking noise. Recorded in
    ``run.timings["rolling_shutter_readout_ms_at_decision"]`` (NaN: not estimated)
    and ``run.rolling_kept``.
    """
    cfg, state = run.cfg, run.poses.rolling
    if state is None or not cfg.estimate_readout or cfg.rolling_shutter_min_readout_ms <= 0:
        return
    readout_ms = state.readout_s * 1e3 if estimated else float("nan")
    # after a pose round, the larger of it and the coarse levels' estimate: each is
    # biased low by its own confound (the stored path's velocity noise before the
    # round, pose corrections that absorb part of the line distortion after it:
    # a 15 ms motorcycle read 10.4 ms before and 6.6 ms after), and nothing biases a
    # global-shutter bundle's estimate up (0.0-3.8 ms either way on our renders)
    readout_ms = max(readout_ms, run.timings.get("rolling_shutter_readout_ms_coarse", 0.0))
    run.timings["rolling_shutter_readout_ms_at_decision"] = readout_ms
    run.rolling_kept = bool(estimated and readout_ms >= cfg.rolling_shutter_min_readout_ms)
    if not run.rolling_kept:
        run.poses.rolling = None


#: The coarse levels' readout estimate (stored-path velocities) was measured as low as
#: 0.39 of the true readout (5.9 of 15 ms, full resolution): below this fraction of
#: ``rolling_shutter_min_readout_ms`` a bundle is taken for global-shutter at once.
_COARSE_READOUT_ATTENUATION = 0.4


def _rolling_decision_point(run: _Run, lv: int, step: int) -> bool:
    """At the pose level, make the rolling-shutter decision now, or return True to
    make it after the first pose round (``rolling_shutter_decision =
    "after_pose_round"``): only where the coarse estimate is ambiguous, between
    ``_COARSE_READOUT_ATTENUATION`` times the switch and the switch. A clear
    estimate is decided at once: running the first pose round with a ~1 ms model on
    a global-shutter bundle cost 2-4 % (480x360 seed 11 relief 1.216 -> 1.242 mm,
    motorcycle 6.923 -> 7.181)."""
    cfg = run.cfg
    if lv != _pose_level(run.plan.shapes, cfg):
        return False
    state, switch = run.poses.rolling, cfg.rolling_shutter_min_readout_ms
    if (state is not None and step > 0 and run.pose_level(lv) and cfg.estimate_readout
            and cfg.rolling_shutter_decision == "after_pose_round" and switch > 0
            and _COARSE_READOUT_ATTENUATION * switch <= state.readout_s * 1e3 < switch):
        run.timings["rolling_shutter_readout_ms_coarse"] = state.readout_s * 1e3
        return True
    _rolling_shutter_decision(run, estimated=step > 0)
    return False


def _level_loop(run: _Run):
    """Coarse-to-fine depth (and pose) refinement (stage 4), one
    :func:`_refine_level` per pyramid level, coarsest first.

    Returns
    -------
    state : LevelState
        The finest level's unknowns, (H, W) arrays at image resolution.
    logs : list of LevelLog
        One per level, coarsest first.
    """
    logs: list[LevelLog] = []
    state = None
    for step, lv in enumerate(reversed(range(len(run.plan.shapes)))):
        # only the finest level's system is read (by _uncertainty): release the
        # coarser one before this level builds its own (at full resolution the
        # 960x720 problem was kept alive through the 1920x1440 solve)
        run.last_level = None
        state, log = _refine_level(run, step, lv, state)
        logs.append(log)
    return state, logs


def _refine_level(run: _Run, step: int, lv: int, state: LevelState | None
                  ) -> tuple[LevelState, LevelLog]:
    """One level of :func:`_level_loop`: its depth solve, the readout step (coarser
    than the pose level), the pose stage (:func:`_pose_stage`, on the pose level) and
    the solve under the LiDAR's likelihood (:func:`_lidar_likelihood`).

    Parameters
    ----------
    step : int
        The level's place in the loop, 0 the coarsest (indexes ``plan.iters``).
    lv : int
        Pyramid level, 0 the finest.
    state : LevelState or None
        The coarser level's unknowns, on its shape; ``None`` on the coarsest.

    Returns
    -------
    state : LevelState
        This level's unknowns, ``plan.shapes[lv]`` (h, w) arrays.
    log : LevelLog
        Every solve of the level.
    """
    cfg, plan = run.cfg, run.plan
    defer = _rolling_decision_point(run, lv, step)
    problem, wts, state, init_c = _level_setup(run, lv, state)
    idx = plan.level_idx[lv]
    state, d, log = solve_level(problem, state, wts, plan.iters[step], level=lv,
                                frames=[problem.frames[k] for k in idx], bar=run.bar,
                                init_c=init_c)
    if run.poses.rolling is not None and lv > _pose_level(plan.shapes, cfg):
        _coarse_readout_round(run, problem, lv, state)
    if run.pose_level(lv):
        state, d, log = _pose_stage(run, problem, wts, lv, state, d, log, defer)
    if lv == _pose_level(plan.shapes, cfg) and _final_solve_on(cfg):
        state, d, log, wts = _lidar_likelihood(run, problem, wts, d, idx, state, log, lv)
    if not wts.update_c:
        state.c0 = state.c0 if state.c0 is not None else np.ones(plan.shapes[lv])
    _keep_level_system(run, problem, wts, d, lv, state)
    return state, log


def _level_setup(run: _Run, lv: int, state: LevelState | None
                 ) -> tuple[LevelProblem, LevelWeights, LevelState, np.ndarray | None]:
    """Problem, weights and starting state of level ``lv``, before its first solve.

    Returns
    -------
    problem : LevelProblem
        The level's frames at the current poses; ``z_lidar`` its LiDAR target.
    wts : LevelWeights
        At the LiDAR's likelihood once ``run.lidar_var`` is measured.
    state : LevelState
        ``state`` carried up to ``plan.shapes[lv]`` (:func:`_level_start`), or the
        first level's; reseeded where a repeated sweep is pending (:func:`_reseed`).
    init_c : (h, w) bool array or None
        :func:`~.solver.solve_level`'s ``init_c`` (first level only).
    """
    z_lidar = run.z_lidar(lv)
    problem = run.problem(lv, z_lidar)
    wts = _level_weights(run.cfg, problem)
    state, problem.z_lidar, init_c = _level_start(run, lv, state, z_lidar)
    if run.reseed_pending:
        state = _reseed(run, problem, lv, state)
        run.reseed_pending = False
    if run.lidar_var is not None:   # a level finer than the one it was measured on
        wts = _likelihood_weights(run, problem, wts, lv, state, run.plan.level_idx[lv])
    return problem, wts, state, init_c


def _refresh_frames(run: _Run, problem: LevelProblem, lv: int) -> None:
    """Re-read ``problem.frames`` from ``run.poses`` after its poses or its
    rolling-shutter model changed."""
    problem.frames = run.poses.geometries(run.plan.qry, lv)
    problem._rays.clear()  # the rays K_q R K_r^-1 x depend on the rotations


def _coarse_readout_round(run: _Run, problem: LevelProblem, lv: int, state: LevelState) -> None:
    """The readout-time step (:func:`_readout_round`) on a level coarser than the pose
    level, at the level's solved depth and stored poses."""
    # the readout time on the coarser levels too: each level's depth then
    # adapts to it before the next estimate (at the pose level alone, the
    # alternation with a depth fitted under the prior's value was slow)
    _readout_round(run, problem, lv, state.depth().astype(np.float32),
                   pose_step.residual_variance(problem), run.plan.level_idx[lv])
    _refresh_frames(run, problem, lv)


def _pose_stage(run: _Run, problem: LevelProblem, wts: LevelWeights, lv: int,
                state: LevelState, d: DataTerms, log: LevelLog, defer: bool
                ) -> tuple[LevelState, DataTerms, LevelLog]:
    """The pose level after its depth solve: brightness, the scale gauge,
    ``pose_rounds`` rounds of :func:`_pose_depth_round`, then the plane sweep again
    under the refined poses (:func:`_research`).

    ``defer``: the rolling-shutter decision waits for the first pose round
    (:func:`_rolling_decision_point`). Returns ``(state, d, log)`` as
    :func:`~.solver.solve_level` does, at the level's shape.
    """
    cfg = run.cfg
    # with this level's depth the warp registers to a fraction of a pixel
    # (the first estimate was at the LiDAR depth); the pose rounds' depth
    # refits then see the new gains (estimates after the rounds were
    # measured not to move toward the true gains, relief 480x360)
    _brightness(run, problem, lv, state.depth())
    # the depth under the stored poses shows their path scale against the
    # LiDAR; then alternate per-frame poses, depth, and the gauge
    state = _gauge(run, problem, lv, state)
    for round_ in range(cfg.pose_rounds):
        state, d, log = _pose_depth_round(run, problem, wts, lv, state, log,
                                          decide=defer and round_ == 0)
    if cfg.pose_research and run.z_search is not None:
        state, d, log = _research(run, problem, wts, lv, state, d, log)
    return state, d, log


def _pose_depth_round(run: _Run, problem: LevelProblem, wts: LevelWeights, lv: int,
                      state: LevelState, log: LevelLog, decide: bool
                      ) -> tuple[LevelState, DataTerms, LevelLog]:
    """One round of the pose stage: per-frame poses at the current depth
    (:func:`_pose_round`), the depth refit under them, then the scale gauge.
    ``decide``: make the deferred rolling-shutter decision before the refit, so the
    refit already runs under the kept (or dropped) model."""
    _pose_round(run, problem, lv, state.depth().astype(np.float32), run.plan.level_idx[lv])
    if decide:
        _rolling_shutter_decision(run, estimated=True)
        _refresh_frames(run, problem, lv)
    state, d, log = _refit(run, problem, wts, lv, state, log)
    return _gauge(run, problem, lv, state), d, log


def _refit(run: _Run, problem: LevelProblem, wts: LevelWeights, lv: int, state: LevelState,
           log: LevelLog) -> tuple[LevelState, DataTerms, LevelLog]:
    """``pose_refit_iterations`` depth passes of level ``lv`` under changed poses or a
    reseeded depth, recorded in ``log``; as :func:`~.solver.solve_level`."""
    idx = run.plan.level_idx[lv]
    return solve_level(problem, state, wts, run.cfg.pose_refit_iterations, level=lv,
                       frames=[problem.frames[k] for k in idx], bar=run.bar, log=log)


def _research(run: _Run, problem: LevelProblem, wts: LevelWeights, lv: int,
              state: LevelState, d: DataTerms, log: LevelLog
              ) -> tuple[LevelState, DataTerms, LevelLog]:
    """The plane sweep again (:func:`_search`), under the pose level's refined poses:
    per-frame pose error misregisters the sweep's frames at depth edges. Its winners
    reseed this level and are refitted where the sweep ran on it; else the next,
    finer level takes them (``run.reseed_pending``)."""
    _search(run)
    if run.search_lv == lv:
        state = _reseed(run, problem, lv, state)
        state, d, log = _refit(run, problem, wts, lv, state, log)
    else:
        run.reseed_pending = True
    return state, d, log


def _keep_level_system(run: _Run, problem: LevelProblem, wts: LevelWeights, d: DataTerms,
                       lv: int, state: LevelState) -> None:
    """Keep the solved level's system for ``depth_std`` (:func:`_uncertainty`): as
    ``run.last_level``, and as ``run.unc_level`` if at most
    ``uncertainty_max_pixels``: ``(problem, wts, d, frame count, c)``, ``c`` a copy of
    the level's (h, w) confidence."""
    cfg, s = run.cfg, run.plan.shapes[lv]
    if not cfg.uncertainty:
        return
    run.last_level = (problem, wts, d, len(run.plan.level_idx[lv]), state.c.copy())
    if s[0] * s[1] <= cfg.uncertainty_max_pixels:
        run.unc_level = run.last_level


def _final_solve_on(cfg: ClassicConfig) -> bool:
    return (cfg.lidar_weight_final == "measured" and cfg.final_iterations > 0
            and cfg.use_offsets and cfg.lidar_init == "zavg")


def _active_on(run: _Run, lv: int) -> np.ndarray | None:
    """The sweep's depth-edge windows on level ``lv`` (``None`` without a sweep)."""
    active = run.search_active
    if active is None or run.search_lv is None:
        return None
    if run.search_lv == lv:
        return active
    return _resize(active.astype(np.float32), run.plan.shapes[lv]) > 0.5


def _phone_depth_blur_px(run: _Run) -> float:
    """The phone depth's measured edge blur on its own grid
    (:func:`~hndr_classic.lidar.edge_blur_sigma_px`; 2 depth pixels where it has no
    depth edge to measure it on)."""
    blur = edge_blur_sigma_px(run.zlow)
    return 2.0 if blur is None else blur


def _footprint_pixels(run: _Run, level_pixels: int) -> float:
    """Pixels of a level of ``level_pixels`` that share one phone-depth error: its blur
    footprint, ``2 pi sigma_b^2`` depth cells (``sigma_b`` the measured edge blur)."""
    return 2.0 * np.pi * _phone_depth_blur_px(run) ** 2 * level_pixels / run.zlow.size


def _lidar_noise(run: _Run, z: np.ndarray, share: np.ndarray, lv: int) -> float | None:
    """The phone depth's measured error variance on level ``lv`` (m^2; ``None`` where
    too few pixels are photometric, :func:`~.uncertainty.lidar_noise_var`)."""
    from hndr_classic.explicit import uncertainty as unc

    return unc.lidar_noise_var(z, run.z_lidar(lv), share, _active_on(run, lv),
                               trend_degree=lidar_trend_degree(run.cfg))


def _alpha_likelihood(run: _Run, noise_var: float, n_frames: int, level_pixels: int,
                      area: float) -> float:
    """The LiDAR weight on a level, :func:`~.uncertainty.likelihood_alpha` with the
    phone-depth error and frame correlation measured after the pose rounds, never
    below ``alpha``."""
    from hndr_classic.explicit import uncertainty as unc

    assert run.lidar_var is not None
    a = unc.likelihood_alpha(noise_var, n_frames, run.lidar_rho, run.lidar_var,
                             _footprint_pixels(run, level_pixels), area)
    return max(a, run.cfg.alpha)


def _likelihood_weights(run: _Run, problem: LevelProblem, wts: LevelWeights, lv: int,
                        state: LevelState, idx) -> LevelWeights:
    """Level weights with the LiDAR term at its likelihood (never below ``alpha``),
    the photometric noise measured on this level: its median patch energy at the
    level's starting depth, the robust scale's own calibration (the one the level's
    first pass would make)."""
    if problem.s2 is None:
        problem.calibrate_scale(state.depth(), [problem.frames[k] for k in idx])
    alpha = _alpha_likelihood(run, pose_step.residual_variance(problem), len(idx),
                              int(np.prod(problem.shape)), problem.area)
    run.alpha_final[lv] = alpha
    return replace(wts, alpha=alpha)


def _lidar_likelihood(run: _Run, problem: LevelProblem, wts: LevelWeights, d, idx, state,
                      log, lv: int):
    """The LiDAR term from here on at its likelihood (stage 4b,
    ``lidar_weight_final = "measured"``).

    ``alpha`` is a regularisation weight; against the measured photometric noise it
    would mean a phone-depth error of ~10 cm. Read as a negative log-likelihood the
    objective's LiDAR term is ``alpha' = tau / (a sigma_L^2 n)``
    (:func:`~.uncertainty.likelihood_alpha`): ``tau = a sigma_e^2 / Q_eff`` the
    measured photometric temperature, ``sigma_L^2`` the phone depth's error measured
    where the depth is photometric and ``n`` the pixels of its blur footprint, which
    share one error. Where the images hardly constrain the depth (millimetre relief
    at 480x360) the depth then stays with the phone depth instead of following
    photometric noise. Measured after the pose rounds (on the pose level): during
    them the scale gauge reads the path scale from how far the depth has followed
    the photometry, and a depth pinned to the phone depth hides it (tried:
    ``alpha'`` at every level took a relief bundle from 1.0 to 2.2 mm). The finer
    levels use it (:func:`_likelihood_weights`); where the pose level is the finest,
    it is solved once more (``final_iterations``). ``alpha`` stays a floor: the
    measurement may only strengthen the paper's pull."""
    from hndr_classic.explicit import uncertainty as unc

    cfg = run.cfg
    z = state.depth()
    share = state.c0 if state.c0 is not None else np.ones_like(z)
    var = _lidar_noise(run, z, share, lv)
    source = "photometric"
    if var is None:
        # no pixel's depth is mostly photometric (a path too short for the images
        # to set the depth against its tracking error): the phone depth's error
        # cannot be read off the images, and at `alpha` the depth followed
        # photometric noise (a 0.58 mm path: 9.2 mm against Z_avg's 2.8 mm). Its
        # frame-to-frame scatter is the part of that error the bundle shows, a
        # lower bound, so the LiDAR term is at least this strong.
        from hndr_classic.lidar import phone_depth_frame_scatter

        sigma = phone_depth_frame_scatter(run.bundle, [0] + list(run.plan.qry))
        if sigma is None or not sigma > 0:
            return state, d, log, wts
        var, source = sigma ** 2, "frame_scatter"
    run.timings["final_lidar_sigma_source"] = source
    frames = [problem.frames[k] for k in idx]
    run.lidar_rho = unc.frame_residual_correlation(problem, z.astype(np.float32), frames)
    run.lidar_var = var
    run.timings["final_lidar_sigma_mm"] = float(np.sqrt(var) * 1e3)
    if lv != 0:   # the finer levels take the weight in their own solves
        return state, d, log, wts
    # the noise of the solved level, as depth_std measures it
    noise = unc.measured_noise_var(d.H, d.raw_energy, problem.mask)
    alpha = _alpha_likelihood(run, noise, len(idx), z.size, problem.area)
    run.alpha_final[lv] = alpha
    wts = replace(wts, alpha=alpha)
    state, d, log = solve_level(problem, state, wts, cfg.final_iterations, level=lv,
                                frames=frames, bar=run.bar, log=log)
    return state, d, log, wts


def _output(run: _Run, state, logs, accepted_frac: float, t_start: float) -> DepthResult:
    """The result (stage 5): depth, confidence, poses and diagnostics."""
    cfg, plan, bundle = run.cfg, run.plan, run.bundle
    depth = state.depth().astype(np.float32)
    conf = state.c if cfg.use_offsets else state.c0
    T_all = np.stack([np.eye(4)] + [bundle.T_qry_from_ref(i) for i in range(1, bundle.num_frames)])
    for i, fp in run.poses.frames.items():
        T_all[i] = fp.T
    extras = {
        "level_shapes": [list(plan.shapes[lg.level]) for lg in logs],
        "level_seconds": [lg.seconds for lg in logs],
        "level_iterations": [lg.iterations for lg in logs],
        "level_rejected": [lg.rejected for lg in logs],
        "level_objective_start": [lg.objective[0] for lg in logs],
        "level_objective_end": [lg.objective[-1] for lg in logs],
        "search_accepted_fraction": accepted_frac,
        "search_seconds": run.timings.get("search_seconds", 0.0),
        "frames_used": len(plan.qry),
        "level_frames": [len(plan.level_idx[lg.level]) for lg in logs],
        "cache_mb": run.cache.nbytes() / 1e6,
        "poses_refined": bool(cfg.refine_poses),
        "pose_rounds": run.pose_log,
        "pose_scale_history": run.poses.scale_history,
        "pose_steps_accepted": sum(fp.steps for fp in run.poses.frames.values()),
        "pose_steps_rejected": sum(fp.rejected for fp in run.poses.frames.values()),
        **{k: v for k, v in run.timings.items() if k != "search_seconds"},
    }
    depth_std = None
    if cfg.uncertainty:
        t0 = time.perf_counter()
        unc = _uncertainty(run, state)
        depth_std = unc.std.astype(np.float32)
        # the sweep's share (its posterior moments) was timed where it ran
        extras.update(uncertainty_seconds=time.perf_counter() - t0
                      + run.timings.get("uncertainty_sweep_seconds", 0.0),
                      uncertainty_noise_var=unc.noise_var,
                      uncertainty_log_scale_sigma=unc.log_scale_sigma)
    if run.alpha_final:
        extras["final_alpha"] = run.alpha_final[min(run.alpha_final)]
        extras["final_alpha_by_level"] = {int(k): float(v) for k, v in run.alpha_final.items()}
    if run.rolling_kept is not None:
        extras["rolling_shutter_kept"] = run.rolling_kept
    if run.poses.rolling is not None:
        extras["readout_ms"] = run.poses.rolling.readout_s * 1e3
        extras["readout_history"] = run.poses.rolling.history
        extras["velocity_corrections"] = {
            int(i): [float(x) for x in d] for i, d in run.poses.rolling.corrections.items()}
    out_cfg = cfg.to_dict()
    out_cfg["frames_used"] = len(plan.qry)
    return DepthResult(depth, conf.astype(np.float32), "classic",
                       time.perf_counter() - t_start, config=out_cfg, extras=extras,
                       T_qry_from_ref=T_all, depth_std=depth_std)


def _uncertainty(run: _Run, state: LevelState):
    """``depth_std`` of the finest level (:mod:`~.uncertainty`)."""
    from hndr_classic.explicit import uncertainty as unc

    cfg = run.cfg

    def system(entry) -> unc.LevelSystem:
        problem, wts, d, n_frames, c = entry
        lv = run.plan.shapes.index(problem.shape)
        frames = [problem.frames[k] for k in run.plan.level_idx[lv]]
        z = state.depth() if problem.shape == state.c.shape else None
        rho = unc.frame_residual_correlation(problem, z, frames) if z is not None else 0.0
        run.timings["uncertainty_frame_rho"] = rho
        return unc.LevelSystem(H=d.H, c=c, raw_energy=d.raw_energy, photo_mask=problem.mask,
                               alpha=wts.alpha, area=problem.area, lam=wts.lam, wx=wts.wx,
                               wy=wts.wy, n_frames=n_frames, rho=rho)

    assert run.last_level is not None
    lv = 0
    z = state.depth()
    fine = system(run.last_level)
    coarse = None
    if run.unc_level is not None and run.unc_level[0] is not run.last_level[0]:
        coarse = system(run.unc_level)
        coarse.rho = fine.rho  # measured where the final depth lives
    st = run.search_stats or {}
    swept = bool(st) and run.search_lv is not None
    shape = run.plan.shapes[lv]
    active = _active_on(run, lv)
    share = state.c0 if state.c0 is not None else np.ones_like(z)
    lidar_var = None
    if cfg.use_offsets and cfg.lidar_init == "zavg":
        # measured before the final LiDAR-weighted solve where that ran
        lidar_var = run.lidar_var if run.alpha_final else _lidar_noise(run, z, share, lv)
    blur = _phone_depth_blur_px(run)
    tie = None
    if swept:
        assert active is not None
        m1, m2 = _sweep_moments(run, st, lidar_var, blur)
        if run.search_lv != lv:
            m1, m2 = _resize(m1, shape), _resize(m2, shape)
        tie = (m1, m2, active, run.search_scale)
    for s_ in (fine, coarse):
        if s_ is not None:
            s_.lidar_var = lidar_var
            # one LiDAR error is shared by the pixels of its blur footprint
            s_.pixels_per_cell = _footprint_pixels(run, s_.H.size)
    if cfg.refine_poses and run.poses.scale_history:
        # the share of the stored path's scale error the gauge left in the depth level
        path_weight = run.poses.scale_history[-1]["path_share"]
    else:
        path_weight = 1.0
    return unc.estimate_depth_uncertainty(
        z=z, c0=state.c0, fine=fine, coarse=coarse, samples=cfg.uncertainty_samples,
        tol=cfg.cg_tol, maxiter=cfg.cg_maxiter, z_lidar=run.z_lidar(lv),
        lidar_cells=int(run.zlow.size), path_weight=path_weight, path_sigma=cfg.pose_sigma_rel,
        lidar_calib_sigma=uncertainty_level_sigma(cfg), tie=tie,
        mode=_mode_uncertainty(run, z, share))


def _sweep_moments(run: _Run, st: dict, lidar_var: float | None,
                   blur_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Moments of the sweep's discrete posterior on its own grid
    (:func:`~.uncertainty.hypothesis_moments`), with the phone depth's likelihood:
    its measured noise plus what its blur can leave it off by where the depth
    varies within its footprint (:func:`~.uncertainty.lidar_local_variance`).
    Without that likelihood the posterior spreads over every hypothesis the search
    patch cannot tell apart, also on smooth surfaces where the phone depth is right
    to a millimetre (there the spread had a median of 10-23 mm against errors of
    0.5-1.6 mm). Hypotheses and phone depth compare at the gauge's scale since the
    sweep ``s``: ``s z_k`` against ``Z_L``."""
    from hndr_classic.explicit import uncertainty as unc

    costs, lo, hi = st["costs"], st["lo"], st["hi"]
    n = costs.shape[0]
    hyp = [lo + (hi - lo) * (k / (n - 1)) for k in range(n)]
    if not (run.cfg.use_offsets and run.cfg.lidar_init == "zavg"):
        return unc.hypothesis_moments(costs, hyp, st["temperature"])
    z_l = np.asarray(st["z_lidar"], np.float64)
    sigma = max(blur_px * z_l.shape[1] / run.zlow.shape[1], 0.5)
    s = float(run.search_scale)
    var_l = np.maximum(unc.lidar_local_variance(z_l, sigma) + (lidar_var or 0.0), 1e-12)
    return unc.hypothesis_moments(costs, hyp, st["temperature"], prior=(z_l / s, var_l / (s * s)))


def _mode_uncertainty(run: _Run, z: np.ndarray, share: np.ndarray) -> tuple[float, float] | None:
    """Reference depth and width of the inverse-depth / rotation mode left to the
    priors once the LiDAR pins the depth level (:func:`~.uncertainty.mode_shape_variance`):
    ``(path_sigma^-2 + a_sigma^-2)^-1/2``, ``a_sigma`` the rotation priors' width along
    the mode (:func:`~.poses.gamma_state`) at the reference depth. ``None`` without
    pose refinement."""
    cfg = run.cfg
    if not (cfg.refine_poses and run.poses.frames):
        return None
    z_ref = pose_step.mode_reference_depth(z, share)
    _, sigma_gamma = pose_step.gamma_state(run.poses)
    a_sigma = sigma_gamma * z_ref
    w = cfg.pose_sigma_rel ** -2 + (a_sigma ** -2 if np.isfinite(a_sigma) and a_sigma > 0 else 0.0)
    return z_ref, float(w ** -0.5)


def refine_classic(bundle: Bundle, request: RefineRequest | None = None) -> DepthResult:
    """Refine the reference depth (and the query poses) with the explicit solver.

    Parameters
    ----------
    bundle : Bundle
        A frame bundle (images and phone depth).
    request : RefineRequest
        ``frames`` (query subset), ``config_path`` (JSON of
        :class:`~hndr_classic.explicit.config.ClassicConfig` fields), ``overrides``
        (applied last), ``progress``.

    Returns
    -------
    DepthResult
        ``method="classic"``, ``depth`` and ``confidence`` (the field ``c``) at
        image resolution, ``T_qry_from_ref`` (N, 4, 4): the refined relative poses
        of the query frames used (the stored ones for the others, and all of them
        with ``refine_poses=false``); ``extras`` has per-level timings,
        objectives and the scale gauge's history.
    """
    request = request or RefineRequest()
    plan = _plan(bundle, request)
    t_start = time.perf_counter()
    run = _load(bundle, plan, request)
    # the first plane sweep runs before any level has estimated the readout time:
    # under the prior's 20 ms a global-shutter bundle's edges were misplaced (full
    # resolution tabletop 6.88 -> 7.27 mm), so it sees a global shutter; the sweep
    # repeated at the pose level (pose_research) uses the model if it was kept
    rolling, run.poses.rolling = run.poses.rolling, None
    _initial_brightness(run)
    accepted = _search(run)
    run.poses.rolling = rolling
    state, logs = _level_loop(run)
    run.bar.close()
    return _output(run, state, logs, accepted, t_start)
