"""``refine_classic``: the explicit solver under the common method contract.

Pipeline (docs/explicit-solver.md): load the config, compute ``Z_avg``, build grey
image pyramids of every selected frame (streamed from the bundle one frame at a
time, kept as uint16 R+G+B sums at full resolution), run the plane sweep near depth
edges on the finest level at most ``search_max_width`` wide (giving the search-
corrected baseline ``Z_s``), then Levenberg-Marquardt with IRLS coarse to fine over
all levels, offsets relative to ``Z_s``, carrying ``z`` and ``c`` up the pyramid.
"""

from __future__ import annotations

import sys
import time

import cv2
import numpy as np

from hndr_classic.bundle.reader import Bundle
from hndr_classic.errors import HndrError
from hndr_classic.explicit.config import ClassicConfig, load_config
from hndr_classic.explicit.model import FrameGeometry, LevelProblem
from hndr_classic.explicit.solver import (
    LevelLog,
    LevelState,
    LevelWeights,
    plane_sweep,
    edge_weights,
    solve_level,
)
from hndr_classic.geometry.camera import scale_intrinsics
from hndr_classic.lidar import select_frames, upsample_depth, z_avg_lowres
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

    def get(self, i: int, level: int) -> np.ndarray:
        a = self.store[(i, level)]
        if level == 0:
            return a.astype(np.float32) * np.float32(1.0 / (3 * 255.0))
        return a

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


def _level_problem(cfg: ClassicConfig, cache, geoms, lv: int, s, z_lidar,
                   patch_size: int | None = None) -> LevelProblem:
    """The :class:`LevelProblem` of pyramid level ``lv`` (shape ``s``)."""
    area = (FULL_WIDTH / s[1]) ** 2  # level pixel area in full-resolution pixels
    mask = np.zeros(s, bool)
    b = max(cfg.border_px, 1)
    mask[b:-b, b:-b] = True
    return LevelProblem(
        I_ref=cache.get(0, lv), z_lidar=z_lidar, frames=geoms[lv],
        get_image=(lambda i, lv=lv: cache.get(i, lv)),
        patch_size=cfg.patch_size if patch_size is None else patch_size,
        patch_sigma=cfg.patch_sigma if patch_size is None else None, area=area,
        photo_mask=mask, robust=cfg.robust, robust_scale=cfg.robust_scale,
        exact_sampling=(s[0] * s[1] <= cfg.exact_sampling_max_pixels),
    )


def refine_classic(bundle: Bundle, request: RefineRequest | None = None) -> DepthResult:
    """Refine the reference depth with the explicit offset + confidence fields.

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
        image resolution; ``extras`` has per-level timings and objectives.
    """
    request = request or RefineRequest()
    cfg = load_config(request.config_path, request.overrides)
    if request.preset not in (None, "default"):
        raise HndrError(f"preset: method 'classic' has no preset {request.preset!r} "
                        "(use --config FILE)")
    if not bundle.has_images:
        raise HndrError(f"{bundle.path.name}: pose-only bundle has no images")
    t_start = time.perf_counter()
    qry = select_frames(bundle, request.frames)
    if cfg.max_frames_per_pass is not None and len(qry) > cfg.max_frames_per_pass:
        pick = np.linspace(0, len(qry) - 1, cfg.max_frames_per_pass).round().astype(int)
        qry = [qry[k] for k in sorted(set(pick.tolist()))]
    from hndr_classic.bundle.reader import require_parallax

    require_parallax(bundle, [0] + qry)

    shape = bundle.image_shape
    shapes = level_shapes(shape, cfg)
    n_levels = len(shapes)
    iters = _iterations(cfg, n_levels)

    t0 = time.perf_counter()
    zavg_frames = None if request.frames is None else sorted(set(request.frames) | {0})
    zlow, _ = z_avg_lowres(bundle, zavg_frames)
    t_zavg = time.perf_counter() - t0

    n_q = len(qry)
    # query frames of each level's Gauss-Newton passes: all, except on levels
    # larger than fine_level_pixels (full resolution), where a pass over 120
    # frames costs ~45 s on this machine: the fine_max_frames largest baselines
    base_mm = bundle.baselines_m()
    order = sorted(range(n_q), key=lambda k: (-base_mm[qry[k]], qry[k]))
    level_idx = {}
    for lv, s in enumerate(shapes):
        big = s[0] * s[1] > cfg.fine_level_pixels
        if big and cfg.fine_max_frames is not None and n_q > cfg.fine_max_frames:
            level_idx[lv] = sorted(order[: cfg.fine_max_frames])
        else:
            level_idx[lv] = list(range(n_q))
    total = n_q + sum((it + 1) * len(level_idx[lv])
                      for it, lv in zip(iters, reversed(range(n_levels))))
    if cfg.search and cfg.use_offsets:
        total += (cfg.search_candidates + 1) * min(cfg.search_frames, n_q)
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc="classic", unit="frame", file=sys.stderr,
               dynamic_ncols=True, leave=False, disable=not request.progress)
    bar.set_postfix_str("loading frames")
    t0 = time.perf_counter()
    cache = FrameCache(bundle, [0] + qry, shapes, bar=None)
    bar.update(n_q)
    t_load = time.perf_counter() - t0

    K0 = bundle.K[0]
    geoms = {lv: [] for lv in range(n_levels)}
    for i in qry:
        T = bundle.T_qry_from_ref(i)
        for lv, s in enumerate(shapes):
            geoms[lv].append(FrameGeometry.from_pose(
                i, level_intrinsics(K0, shape, s), T, level_intrinsics(bundle.K[i], shape, s)))

    # search frames: largest baselines first (deterministic)
    search_idx = sorted(order[: min(cfg.search_frames, n_q)])

    logs: list[LevelLog] = []
    state = None
    accepted_frac = 0.0
    use_search = cfg.search and cfg.use_offsets
    t_search = 0.0
    z_search = None  # LiDAR depth with the search's edge hypotheses, on level `search_lv`
    search_lv = None
    if use_search:
        # the search runs first, on the finest level at most search_max_width wide:
        # the parallax of a depth edge is largest there, and the coarse levels
        # then start from a baseline whose edges are already sharp
        t0 = time.perf_counter()
        fits = [lv for lv, s in enumerate(shapes) if s[1] <= cfg.search_max_width]
        search_lv = fits[0] if fits else n_levels - 1
        s = shapes[search_lv]
        bar.set_postfix_str(f"level {search_lv} depth search")
        z_lidar = (np.ones(s) if cfg.lidar_init == "constant_1m"
                   else upsample_depth(zlow, s).astype(np.float64))
        sp = _level_problem(cfg, cache, geoms, search_lv, s, z_lidar,
                            patch_size=cfg.search_patch_size)
        sframes = [geoms[search_lv][k] for k in search_idx]
        sp.calibrate_scale(z_lidar, sframes)
        lo = hi = None
        if cfg.lidar_init == "constant_1m":
            lo, hi = 0.15, 1.2
        radius = cfg.search_window_px * s[1] / FULL_WIDTH
        z_search, acc = plane_sweep(
            sp, z_lidar, sframes, cfg.search_candidates, radius, cfg.search_margin_m,
            cfg.search_shift_px, cfg.search_accept, cfg.search_min_range_m,
            cfg.alpha if cfg.search_alpha is None else cfg.search_alpha,
            lo=lo, hi=hi, progress=lambda: bar.update(cfg.search_candidates + 1))
        accepted_frac = float(acc.mean())
        t_search = time.perf_counter() - t0
    for step, lv in enumerate(reversed(range(n_levels))):
        s = shapes[lv]
        if cfg.lidar_init == "constant_1m":
            z_lidar = np.ones(s)
        else:
            z_lidar = upsample_depth(zlow, s).astype(np.float64)
        problem = _level_problem(cfg, cache, geoms, lv, s, z_lidar)
        wx, wy = edge_weights(problem.I_ref, cfg.smooth_edge_tau, cfg.smooth_min_weight)
        wts = LevelWeights(
            alpha=cfg.alpha, beta=cfg.conf_prior_weight, lam=cfg.smooth_weight,
            kappa=cfg.conf_kappa, conf_min=cfg.conf_min,
            update_c=cfg.update_confidence and cfg.use_offsets,
            max_step_px=cfg.max_step_px, lm_damping=cfg.lm_damping,
            linear_solver=cfg.linear_solver, cg_tol=cfg.cg_tol, cg_maxiter=cfg.cg_maxiter,
            depth_min=cfg.depth_min_m, wx=wx, wy=wy,
        )
        if not cfg.use_offsets:
            base = (np.full(s, float(np.median(z_lidar))) if state is None
                    else _resize(state.base, s))
        elif z_search is not None:
            # offsets are relative to the search-corrected baseline: smoothing
            # offsets to the blurred Z_avg would spread its edge blur sideways
            base = z_search if lv == search_lv else _resize_depth(z_search, s)
        else:
            base = z_lidar.copy()
        if z_search is not None and cfg.lidar_target == "search":
            # the LiDAR term pulls toward the search-corrected LiDAR depth: at a
            # silhouette Z_avg is a foreground/background mixture, not a measurement
            problem.z_lidar = base
        init_c = None
        if state is None:
            state = LevelState(dz=np.zeros(s), c=np.ones(s), base=base)
            init_c = np.zeros(s, bool) if wts.update_c else None
        else:
            z_up = _resize(state.depth(), s)
            c_up = np.clip(_resize(state.c, s), cfg.conf_min, 1.0)
            if not wts.update_c:
                c_up = np.ones(s)
            state = LevelState(dz=(z_up - base) / c_up, c=c_up, base=base)
        lv_frames = [geoms[lv][k] for k in level_idx[lv]]
        state, d, log = solve_level(problem, state, wts, iters[step], level=lv,
                                    frames=lv_frames,
                                    bar=bar, init_c=init_c)
        if not wts.update_c:
            state.c0 = state.c0 if state.c0 is not None else np.ones(s)
        logs.append(log)
    bar.close()

    depth = state.depth().astype(np.float32)
    conf = state.c if cfg.use_offsets else state.c0
    runtime = time.perf_counter() - t_start
    extras = {
        "level_shapes": [list(shapes[lg.level]) for lg in logs],
        "level_seconds": [lg.seconds for lg in logs],
        "level_iterations": [lg.iterations for lg in logs],
        "level_rejected": [lg.rejected for lg in logs],
        "level_objective_start": [lg.objective[0] for lg in logs],
        "level_objective_end": [lg.objective[-1] for lg in logs],
        "zavg_seconds": t_zavg,
        "load_seconds": t_load,
        "search_accepted_fraction": accepted_frac,
        "search_seconds": t_search,
        "frames_used": len(qry),
        "level_frames": [len(level_idx[lg.level]) for lg in logs],
        "cache_mb": cache.nbytes() / 1e6,
    }
    out_cfg = cfg.to_dict()
    out_cfg["frames_used"] = len(qry)
    return DepthResult(depth, conf.astype(np.float32), "classic", runtime,
                       config=out_cfg, extras=extras)
