"""``refine_neural``: the paper's implicit model under the common method contract
(``hndr refine BUNDLE --method neural``)."""

from __future__ import annotations

import time

import numpy as np

from hndr_classic.bundle.reader import Bundle, require_parallax
from hndr_classic.errors import HndrError
from hndr_classic.lidar import select_frames, z_avg
from hndr_classic.result import DepthResult, RefineRequest
from hndr_neural.config import NeuralConfig, load_config
from hndr_neural.data import build_frame_data
from hndr_neural.train import Trainer, refined_poses, resolve_device


def bundle_fingerprint(bundle: Bundle, frames: list[int], cfg: NeuralConfig) -> dict:
    """What a checkpoint must match to be resumed on this bundle."""
    assert bundle.image_shape is not None and bundle.K is not None  # a frame bundle
    return {
        "bundle": bundle.path.name,
        "num_frames": int(bundle.num_frames),
        "image_shape": list(bundle.image_shape),
        "frames": [int(i) for i in frames],
        "K0": [float(x) for x in bundle.K[0].ravel()],
        "T1": [float(x) for x in bundle.T_cam_from_world[min(1, bundle.num_frames - 1)].ravel()],
    }


def prepare_trainer(bundle: Bundle, request: RefineRequest, cfg: NeuralConfig | None = None):
    """Config, device, frames and a ready :class:`Trainer` for a request.

    Returns
    -------
    trainer : Trainer
    frames : list of int
        Query frames used.
    """
    if not bundle.has_images:
        raise HndrError(f"{bundle.path.name}: pose-only bundle has no images to refine from")
    if cfg is None:
        cfg = load_config(request.preset, request.config_path, request.overrides)
    device = resolve_device(request.device or cfg.runtime.device)
    frames = select_frames(bundle, request.frames)
    require_parallax(bundle, frames)
    data = build_frame_data(bundle, frames, cfg.train.downscale, device)
    if cfg.train.rolling_shutter:
        from hndr_neural.rolling import rolling_data

        t = cfg.train
        data.rolling = rolling_data(bundle, data.frame_ids, data.shape, t.readout_ms,
                                    t.readout_axis, t.pose_line, device, data.K.dtype)
    z_lidar = None
    # the scale gauge's LiDAR depth; the measured LiDAR weight's Z_avg
    if ((cfg.train.refine_poses and cfg.train.pose_scale_gauge)
            or cfg.train.lidar_weight == "measured"):
        z_lidar = z_avg(bundle, sorted(set(frames) | {0}))
    trainer = Trainer(data, cfg, seed=request.seed, work_dir=request.work_dir,
                      resume=request.resume, progress=request.progress,
                      fingerprint=bundle_fingerprint(bundle, frames, cfg), z_lidar=z_lidar)
    return trainer, frames


def refine_neural(bundle: Bundle, request: RefineRequest | None = None) -> DepthResult:
    """Train the offset MLP and confidence map on a bundle and reconstruct the
    reference depth at image resolution.

    Parameters
    ----------
    bundle : Bundle
    request : RefineRequest, optional
        ``preset`` (``paper`` default, ``quick``), ``config_path``, ``overrides``,
        ``device`` (``cpu``/``cuda``; default auto), ``seed``, ``resume`` +
        ``work_dir`` (checkpoints, ``losses.csv``), ``frames``, ``progress``.

    Returns
    -------
    DepthResult
        ``depth`` (H, W) metres, ``confidence`` = normalised ``relu(C)``,
        ``method="neural"``; ``config`` the resolved config plus the run's facts
        (device, epochs run, final losses, ``lidar_likelihood``: the measured LiDAR
        weight's inputs as
        :meth:`hndr_neural.lidar_likelihood.LidarLikelihood.state`, or None);
        ``extras`` holds the offset map, ``z_avg`` and, with
        ``train.refine_poses``, ``DepthResult.T_qry_from_ref``: (num_frames, 4, 4) float64,
        OpenCV axes, every bundle frame's relative pose to the reference as used
        (the learned ``exp(xi) @ T`` for the trained frames, the stored pose for
        frames not trained on, identity at the reference).
    """
    request = request or RefineRequest()
    t0 = time.perf_counter()
    cfg = load_config(request.preset, request.config_path, request.overrides)
    trainer, frames = prepare_trainer(bundle, request, cfg)
    history = trainer.train()
    if cfg.train.lidar_init == "constant_1m":   # no-LiDAR ablation: Z = 1 m
        assert bundle.image_shape is not None  # the trainer was built from its frames
        z0 = np.ones(bundle.image_shape, np.float32)
    elif trainer.z_lidar is not None:   # computed for the gauge or the LiDAR weight
        z0 = trainer.z_lidar
    else:
        z0 = z_avg(bundle, sorted(set(frames) | {0}))
    depth, conf, offset = trainer.reconstruct(z0)
    runtime = time.perf_counter() - t0
    last = history[-1] if history else {}
    config = cfg.to_dict()
    config.update({
        "device": str(trainer.device),
        "frames_used": len(frames) + 1,
        "epochs_run": trainer.epoch,
        "seed": request.seed,
        "final_photometric_loss": last.get("photometric"),
        "final_lidar_loss": last.get("lidar"),
        # what train.lidar_weight = "measured" measured (sigma_L, alpha', rho, ...),
        # so an output file says which LiDAR weight made it; None: alpha throughout
        "lidar_likelihood": (None if trainer.lidar_likelihood is None
                             else trainer.lidar_likelihood.state()),
    })
    extras = {"offset": offset, "z_avg": z0}
    T_out = None
    if cfg.train.refine_poses:
        ref = trainer.data.frame_ids[0]
        T_all = np.stack([bundle.T_qry_from_ref(i, ref) for i in range(bundle.num_frames)])
        learned = refined_poses(trainer.model, trainer.data,
                                T_stored=T_all[list(trainer.data.frame_ids)])
        for row, i in enumerate(trainer.data.frame_ids):
            T_all[i] = learned[row]
        T_out = T_all.astype(np.float64)
    return DepthResult(depth, conf, "neural", runtime, config=config, extras=extras,
                       T_qry_from_ref=T_out)
