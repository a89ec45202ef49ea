"""Export a refined depth map into files other tools open: TIFF, 16-bit PNG, PLY, JSON.

``hndr export OUT.npz --bundle BUNDLE --out DIR`` (and ``hndr refine --export DIR``)
write, from a :func:`hndr_classic.result.save_result` file and its bundle:

========================  ===========================================================
``depth.tiff``            float32, metres (camera z), NaN = no depth; lossless
``depth.png``             uint16, ``depth = value * scale_m`` (default 1e-4 m, i.e.
                          0.1 mm per unit), 0 = no depth or beyond the 16-bit range
``confidence.tiff/png``   float32 in [0, 1] / uint16 ``value / 65535``
``depth_std.tiff/png``    only when the result holds a ``depth_std`` map (metres),
                          same encodings as depth
``normals.png``           uint16 RGB = camera-frame normal (x, y, z, OpenCV axes):
                          ``n = value / 65535 * 2 - 1``; (0, 0, 0) = undefined
``points.ply``            binary little-endian point cloud: x, y, z (metres), red,
                          green, blue (uchar), nx, ny, nz, confidence, sigma
``camera.json``           pinhole intrinsics (fx, fy, cx, cy, width, height, Open3D's
                          ``intrinsic_matrix``) and the reference pose (4x4)
``export.json``           what each file holds and how to decode it (the sidecar)
========================  ===========================================================

The formats are written by maintained libraries (tifffile, Pillow, OpenCV, plyfile);
every file is written atomically.

Frames: the point cloud and the normals are in the reference camera's OpenCV frame
(x right, y down, z forward) unless ``frame="world"``, which maps points and normals
into the bundle's ARKit world frame with ``T_world_from_cam = inv(T_cam_from_world[0])``
(the world axes are ARKit's; only camera axes are converted, see docs/conventions.md).
Pixel ``(u, v)`` is (column, row), integer coordinates at pixel centres, as in OpenCV
and Open3D, so the intrinsics need no half-pixel shift.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hndr_classic.atomic import atomic_path, write_json
from hndr_classic.bundle.npz import NpzReader
from hndr_classic.errors import HndrError
from hndr_classic.geometry.projection import pixel_grid, unproject

#: Every export format (files are written tiff, png, normals, ply, camera, then the
#: sidecar ``export.json``, whatever order a caller lists them in).
FORMATS = ("tiff", "png", "ply", "camera", "normals")
#: Default depth quantisation of the 16-bit PNGs: 0.1 mm per unit (max 6.5535 m).
DEFAULT_PNG_SCALE_M = 1e-4
PNG_MAX = 65535
FRAMES = ("camera", "world")


@dataclass
class ExportOptions:
    """What :func:`export_result` writes.

    Attributes
    ----------
    formats : tuple of str
        Subset of :data:`FORMATS`.
    png_scale_m : float
        Metres per unit of the depth (and depth_std) PNGs.
    frame : {"camera", "world"}
        Frame of the point cloud's points and normals.
    stride : int
        Keep every ``stride``-th pixel in u and v for the point cloud.
    min_confidence : float
        Drop points with a lower confidence.
    min_depth_m, max_depth_m : float, optional
        Drop points outside this depth range.
    """

    formats: tuple[str, ...] = FORMATS
    png_scale_m: float = DEFAULT_PNG_SCALE_M
    frame: str = "camera"
    stride: int = 1
    min_confidence: float = 0.0
    min_depth_m: float | None = None
    max_depth_m: float | None = None

    def __post_init__(self):
        self.formats = tuple(self.formats)
        bad = [f for f in self.formats if f not in FORMATS]
        if bad:
            raise HndrError(f"format: unknown '{bad[0]}' (choose from {', '.join(FORMATS)})")
        if not self.formats:
            raise HndrError("format: no format selected")
        if not (np.isfinite(self.png_scale_m) and self.png_scale_m > 0):
            raise HndrError(f"png_scale_m: must be a positive number, got {self.png_scale_m}")
        if self.frame not in FRAMES:
            raise HndrError(f"frame: unknown '{self.frame}' (choose from {', '.join(FRAMES)})")
        if int(self.stride) != self.stride or self.stride < 1:
            raise HndrError(f"stride: must be a positive integer, got {self.stride}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise HndrError(f"min_confidence: must be in [0, 1], got {self.min_confidence}")


@dataclass
class ExportInput:
    """The maps of a result file.

    Attributes
    ----------
    depth : (H, W) float32 array
        Metres; NaN where undefined.
    confidence : (H, W) float32 array or None
    depth_std : (H, W) float32 array or None
        Metres (1-sigma of the depth), when the method provides it.
    method : str
    """

    depth: np.ndarray
    confidence: np.ndarray | None = None
    depth_std: np.ndarray | None = None
    method: str = ""


def input_from_result(result) -> ExportInput:
    """The maps of an in-memory :class:`~hndr_classic.result.DepthResult`
    (``depth_std`` from its extras when it is a map of the depth's shape)."""
    std = result.extras.get("depth_std")
    if not (isinstance(std, np.ndarray) and std.shape == result.depth.shape):
        std = None
    return ExportInput(result.depth, result.confidence, std, result.method)


def load_export_input(path) -> ExportInput:
    """Read the maps of a ``refine`` output ``.npz`` (never unpickles).

    Raises
    ------
    HndrError
        If the file is missing, or ``depth`` / ``confidence`` / ``depth_std`` is
        absent or of the wrong shape.
    """
    path = Path(path)
    if not path.exists():
        raise HndrError(f"{path}: file not found")
    if path.suffix != ".npz":
        raise HndrError(f"{path}: expected a refine output .npz")
    with NpzReader(path) as r:
        if "depth" not in r:
            raise HndrError(f"depth: missing from {path.name}")
        depth = np.asarray(r.array("depth"), np.float32)
        if depth.ndim != 2:
            raise HndrError(f"depth: expected a 2-D array in {path.name}, got {depth.shape}")
        maps = {}
        for key in ("confidence", "depth_std"):
            if key in r:
                a = np.asarray(r.array(key), np.float32)
                if a.shape != depth.shape:
                    raise HndrError(f"{key}: shape {a.shape} != depth shape {depth.shape} "
                                    f"in {path.name}")
                maps[key] = a
        method = str(r.array("method")) if "method" in r else ""
    return ExportInput(depth, maps.get("confidence"), maps.get("depth_std"), method)


def quantise_depth_png(depth: np.ndarray, scale_m: float) -> tuple[np.ndarray, int]:
    """Depth in metres to 16-bit units of ``scale_m`` (0 = no depth).

    Parameters
    ----------
    depth : (H, W) array
        Metres; non-finite or non-positive = no depth.
    scale_m : float
        Metres per unit.

    Returns
    -------
    units : (H, W) uint16 array
        ``round(depth / scale_m)``; 0 where there is no depth or it is beyond
        ``65535 * scale_m`` (which also counts as no depth, never a clipped value).
    saturated : int
        How many finite pixels were beyond the range.
    """
    d = np.asarray(depth, np.float64)
    with np.errstate(invalid="ignore"):
        q = np.rint(d / scale_m)
        ok = np.isfinite(q) & (q >= 1)
        in_range = ok & (q <= PNG_MAX)
    units = np.where(in_range, q, 0).astype(np.uint16)
    return units, int((ok & ~in_range).sum())


def encode_normals_png(normals: np.ndarray) -> np.ndarray:
    """Unit normals to 16-bit RGB, ``value = round((n + 1) / 2 * 65535)``.

    Parameters
    ----------
    normals : (H, W, 3) array
        NaN where undefined.

    Returns
    -------
    rgb : (H, W, 3) uint16 array
        (0, 0, 0) where undefined: it decodes to (-1, -1, -1), not a unit vector,
        so it cannot be mistaken for a normal.
    """
    n = np.asarray(normals, np.float64)
    ok = np.all(np.isfinite(n), axis=-1)
    v = np.rint((np.clip(np.nan_to_num(n), -1, 1) + 1.0) * 0.5 * PNG_MAX)
    v[~ok] = 0
    return v.astype(np.uint16)


def world_from_cam(T_cam_from_world: np.ndarray) -> np.ndarray:
    """Camera-to-world pose, the exact inverse of the stored (4, 4) matrix.

    Not the rigid inverse ``[R^T | -R^T t]``: stored poses are float32 and only
    orthonormal to ~1e-7, and a user re-projecting world points with the bundle's own
    ``T_cam_from_world`` must land back on the pixel grid.
    """
    return np.linalg.inv(np.asarray(T_cam_from_world, np.float64))


def camera_json(K: np.ndarray, image_shape: tuple[int, int], T_cam_from_world: np.ndarray) -> dict:
    """Intrinsics and pose in the pinhole form Open3D and OpenCV read.

    Parameters
    ----------
    K : (3, 3) array
        Reference-image intrinsics (OpenCV; integer pixel coordinates at centres).
    image_shape : (H, W)
    T_cam_from_world : (4, 4) array
        Reference pose, OpenCV camera axes, ARKit world frame.

    Returns
    -------
    dict
        ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``, ``K`` (row-major 3x3),
        ``intrinsic_matrix`` (Open3D's ``PinholeCameraIntrinsic`` JSON: column-major
        9 values), ``T_world_from_cam`` (4x4 camera-to-world), ``T_cam_from_world``
        (4x4, Open3D's "extrinsic").
    """
    K = np.asarray(K, np.float64)
    T = np.asarray(T_cam_from_world, np.float64)
    H, W = image_shape
    return {
        "width": int(W), "height": int(H),
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "K": K.tolist(),
        "intrinsic_matrix": K.T.reshape(-1).tolist(),
        "T_world_from_cam": world_from_cam(T).tolist(),
        "T_cam_from_world": T.tolist(),
        "camera_axes": "OpenCV (x right, y down, z forward); depth = camera z",
        "world_frame": "ARKit world of the bundle (camera axes converted only)",
        "pixel_convention": "integer (u, v) = (column, row) at pixel centres",
    }


def point_mask(inp: ExportInput, options: ExportOptions) -> np.ndarray:
    """Pixels that become points: finite positive depth, the stride, the masks.

    Returns
    -------
    mask : (H, W) bool array
        Points are written in row-major order of ``mask``.
    """
    d = inp.depth
    with np.errstate(invalid="ignore"):
        m = np.isfinite(d) & (d > 0)
        if options.min_depth_m is not None:
            m &= d >= options.min_depth_m
        if options.max_depth_m is not None:
            m &= d <= options.max_depth_m
        if options.min_confidence > 0 and inp.confidence is not None:
            m &= inp.confidence >= options.min_confidence
    if options.stride > 1:
        keep = np.zeros_like(m)
        keep[::options.stride, ::options.stride] = True
        m &= keep
    return m


def point_cloud(inp: ExportInput, image: np.ndarray | None, K: np.ndarray,
                T_cam_from_world: np.ndarray, options: ExportOptions) -> np.ndarray:
    """The PLY vertex table.

    Parameters
    ----------
    inp : ExportInput
    image : (H, W, 3) uint8 array or None
        Reference image (colours); grey 128 when ``None``.
    K : (3, 3) array
    T_cam_from_world : (4, 4) array
    options : ExportOptions

    Returns
    -------
    vertices : (N,) structured array
        ``x, y, z`` (float32 in the camera frame; float64 in the world frame, whose
        coordinates can be metres from the origin, where float32 would cost up to
        ~1e-3 px on re-projection), ``red, green, blue`` (uint8), ``nx, ny, nz``
        (float32, 0 where undefined), ``confidence`` (float32, NaN if the result has
        none), ``sigma`` (float32 depth standard deviation in metres; only when the
        result has ``depth_std``).
    """
    from hndr_classic.viz import depth_normals

    mask = point_mask(inp, options)
    depth = inp.depth.astype(np.float64)
    pts = unproject(pixel_grid(depth.shape)[mask], depth[mask], K)
    normals = depth_normals(inp.depth, K)[mask].astype(np.float64)
    if options.frame == "world":
        T_world_from_cam = world_from_cam(T_cam_from_world)
        R, t = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
        pts = pts @ R.T + t
        normals = normals @ R.T
    normals = np.nan_to_num(normals)
    xyz = "f8" if options.frame == "world" else "f4"
    dtype = [("x", xyz), ("y", xyz), ("z", xyz), ("red", "u1"), ("green", "u1"),
             ("blue", "u1"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"), ("confidence", "f4")]
    if inp.depth_std is not None:
        dtype.append(("sigma", "f4"))
    v = np.empty(int(mask.sum()), dtype=dtype)
    v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rgb = np.full((len(v), 3), 128, np.uint8) if image is None else np.asarray(image)[mask]
    v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    v["nx"], v["ny"], v["nz"] = normals[:, 0], normals[:, 1], normals[:, 2]
    v["confidence"] = inp.confidence[mask] if inp.confidence is not None else np.nan
    if inp.depth_std is not None:
        v["sigma"] = inp.depth_std[mask]
    return v


def _write_tiff(path: Path, array: np.ndarray, description: str) -> None:
    import tifffile

    with atomic_path(path, suffix=".tiff") as tmp:
        tifffile.imwrite(tmp, np.ascontiguousarray(array, np.float32), description=description)


def _write_png16_grey(path: Path, units: np.ndarray, text: dict[str, str]) -> None:
    from PIL import Image, PngImagePlugin

    info = PngImagePlugin.PngInfo()
    for k, val in text.items():
        info.add_text(k, val)
    with atomic_path(path, suffix=".png") as tmp:
        Image.fromarray(np.ascontiguousarray(units, np.uint16)).save(tmp, format="PNG", pnginfo=info)


def _write_png16_rgb(path: Path, rgb: np.ndarray) -> None:
    import cv2

    # Pillow cannot write 16-bit RGB; OpenCV can (it expects BGR order).
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1])):
            raise HndrError(f"{path}: OpenCV could not write the PNG")


def _write_ply(path: Path, vertices: np.ndarray, comments: list[str]) -> None:
    from plyfile import PlyData, PlyElement

    el = PlyElement.describe(vertices, "vertex")
    with atomic_path(path, suffix=".ply") as tmp:
        PlyData([el], text=False, byte_order="<", comments=comments).write(str(tmp))


def _image_maps(inp: ExportInput) -> dict[str, np.ndarray]:
    """The maps written as TIFF and PNG, keyed by file stem.

    Returns
    -------
    maps : dict of str to (H, W) array
        ``depth``, then ``confidence`` and ``depth_std`` where the result has them;
        this order is the order of the files and of their sidecar entries.
    """
    maps: dict[str, np.ndarray] = {"depth": inp.depth}
    for key, a in (("confidence", inp.confidence), ("depth_std", inp.depth_std)):
        if a is not None:
            maps[key] = a
    return maps


def _write_tiffs(out: Path, maps: dict[str, np.ndarray]) -> dict[str, dict]:
    """Write ``<name>.tiff`` (float32, lossless) for each map.

    Parameters
    ----------
    out : Path
        Output folder.
    maps : dict of str to (H, W) array
        From :func:`_image_maps`; confidence in [0, 1], the others in metres.

    Returns
    -------
    files : dict
        The sidecar entries, ``<name>_tiff``.
    """
    files: dict[str, dict] = {}
    for name, a in maps.items():
        unit = "[0, 1]" if name == "confidence" else "metres"
        _write_tiff(out / f"{name}.tiff", a, f"hndr {name}, float32 {unit}, NaN = none")
        files[f"{name}_tiff"] = {"file": f"{name}.tiff", "dtype": "float32",
                                 "unit": unit, "invalid": "NaN"}
    return files


def _confidence_units(confidence: np.ndarray) -> np.ndarray:
    """Confidence in [0, 1] to (H, W) uint16 ``round(c * 65535)``; NaN becomes 0.

    Confidence has no invalid code: 0 is simply zero confidence.
    """
    return np.rint(np.clip(np.nan_to_num(confidence.astype(np.float64)), 0, 1)
                   * PNG_MAX).astype(np.uint16)


def _write_pngs(out: Path, maps: dict[str, np.ndarray], scale_m: float) -> dict[str, dict]:
    """Write ``<name>.png`` (16-bit grey, scale in its text chunks) for each map.

    Parameters
    ----------
    out : Path
        Output folder.
    maps : dict of str to (H, W) array
        From :func:`_image_maps`.
    scale_m : float
        Metres per unit of the depth and depth_std PNGs (confidence: 1 / 65535).

    Returns
    -------
    files : dict
        The sidecar entries, ``<name>_png``.
    """
    files: dict[str, dict] = {}
    for name, a in maps.items():
        if name == "confidence":
            scale = 1.0 / PNG_MAX
            units, sat, invalid, unit = _confidence_units(a), 0, None, "confidence"
        else:
            scale = scale_m
            units, sat = quantise_depth_png(a, scale)
            invalid, unit = 0, "m"
            if sat:
                # stacklevel 3: blame the caller of export_result, not this helper
                warnings.warn(f"{name}: {sat} pixels beyond {PNG_MAX * scale:.4g} m "
                              f"written as 0 (no depth) in {name}.png; use a larger "
                              "--png-scale", stacklevel=3)
        text = {"hndr:quantity": name, "hndr:scale": repr(scale), "hndr:unit": unit,
                "hndr:decode": f"{name} = value * scale" +
                               ("" if invalid is None else "; 0 = none")}
        _write_png16_grey(out / f"{name}.png", units, text)
        files[f"{name}_png"] = {"file": f"{name}.png", "dtype": "uint16", "scale": scale,
                                "unit": unit, "invalid": invalid,
                                "max_error": scale / 2, "saturated_pixels": sat}
    return files


def _write_normals(out: Path, depth: np.ndarray, K: np.ndarray) -> dict:
    """Write ``normals.png`` (16-bit RGB, reference camera frame) from the depth.

    Parameters
    ----------
    out : Path
    depth : (H, W) array
        Metres.
    K : (3, 3) array

    Returns
    -------
    entry : dict
        Its sidecar entry.
    """
    from hndr_classic.viz import depth_normals

    _write_png16_rgb(out / "normals.png", encode_normals_png(depth_normals(depth, K)))
    return {"file": "normals.png", "dtype": "uint16 RGB",
            "frame": "reference camera, OpenCV axes",
            "decode": "n = value / 65535 * 2 - 1", "invalid": [0, 0, 0]}


def _write_points(out: Path, inp: ExportInput, image: np.ndarray | None, K: np.ndarray,
                  T_cam_from_world: np.ndarray, options: ExportOptions) -> dict:
    """Write ``points.ply`` (see :func:`point_cloud` for the arguments).

    Returns
    -------
    entry : dict
        Its sidecar entry: point count, frame, the filters applied, the properties.
    """
    verts = point_cloud(inp, image, K, T_cam_from_world, options)
    frame = ("reference camera, OpenCV axes (x right, y down, z forward)"
             if options.frame == "camera" else "ARKit world frame of the bundle")
    _write_ply(out / "points.ply", verts,
               [f"hndr point cloud from {inp.method or 'depth'}", f"frame: {frame}",
                "units: metres; confidence in [0, 1]; sigma = depth std in metres"])
    return {
        "file": "points.ply", "points": int(len(verts)), "frame": options.frame,
        "frame_description": frame, "stride": int(options.stride),
        "min_confidence": options.min_confidence, "min_depth_m": options.min_depth_m,
        "max_depth_m": options.max_depth_m, "properties": list(verts.dtype.names or ()),
        "order": "row-major over the kept pixels"}


def export_result(inp: ExportInput, bundle, out_dir, options: ExportOptions | None = None) -> dict:
    """Write the export files of a result into ``out_dir``.

    Parameters
    ----------
    inp : ExportInput
        Depth (and confidence, depth_std) of the bundle's reference frame at image
        resolution (see :func:`load_export_input`).
    bundle : hndr_classic.bundle.Bundle
        Supplies ``K[0]``, ``T_cam_from_world[0]`` and the reference image.
    out_dir : path-like
        Output folder (created).
    options : ExportOptions, optional

    Returns
    -------
    sidecar : dict
        The content of ``export.json``: per file, its name and how to decode it.

    Raises
    ------
    HndrError
        If the depth map does not have the bundle's image shape.
    """
    options = options or ExportOptions()
    if bundle.image_shape is None or tuple(inp.depth.shape) != tuple(bundle.image_shape):
        raise HndrError(f"depth: shape {inp.depth.shape} does not match the bundle's image "
                        f"shape {bundle.image_shape}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    K = np.asarray(bundle.K[0], np.float64)
    T = np.asarray(bundle.T_cam_from_world[0], np.float64)
    H, W = inp.depth.shape
    files: dict[str, dict] = {}
    sidecar = {"source_method": inp.method, "bundle": str(bundle.path), "width": W, "height": H,
               "files": files}
    # A fixed file order, whatever order options.formats lists: the sidecar's keys follow it.
    maps = _image_maps(inp)
    if "tiff" in options.formats:
        files.update(_write_tiffs(out, maps))
    if "png" in options.formats:
        files.update(_write_pngs(out, maps, options.png_scale_m))
    if "normals" in options.formats:
        files["normals_png"] = _write_normals(out, inp.depth, K)
    if "ply" in options.formats:
        image = bundle.image(0) if bundle.has_images else None
        files["points_ply"] = _write_points(out, inp, image, K, T, options)
    if "camera" in options.formats:
        write_json(out / "camera.json", camera_json(K, (H, W), T))
        files["camera_json"] = {"file": "camera.json"}
    # Last, so that export.json is only written once every file it lists is.
    write_json(out / "export.json", sidecar)
    return sidecar


def parse_formats(text: str | None) -> tuple[str, ...]:
    """``"tiff,ply"`` -> ``("tiff", "ply")``; ``None`` or ``"all"`` -> every format."""
    if text is None or text == "all":
        return FORMATS
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    ExportOptions(formats=names)  # validates
    return names


def describe(sidecar: dict) -> str:
    """One line per file written (for the CLI)."""
    return "\n".join(f"{f['file']}" for f in sidecar["files"].values()) + "\nexport.json"


__all__ = ["FORMATS", "DEFAULT_PNG_SCALE_M", "ExportOptions", "ExportInput", "input_from_result", "load_export_input",
           "quantise_depth_png", "encode_normals_png", "camera_json", "point_mask",
           "point_cloud", "export_result", "parse_formats", "describe"]
