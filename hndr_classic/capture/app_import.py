"""Import of the capture app's raw recordings (``image*.bin``, ``depth*.bin``,
``conf*.bin``; ``info*.bin`` for pose-only bundles) into ``frame_bundle.npz`` /
``info_bundle.npz`` (``shared/docs/bundle-format.md``, "Raw binaries of the capture
app").

Layout of one frame, all landscape (the sensor's native orientation):

* ``image<k>.bin``: the YUV 4:2:0 bi-planar camera buffer, no header: a 1920 x 1440
  luma plane (1440 rows of 1920 bytes) followed by a 960 x 720 plane of interleaved
  ``U, V`` bytes (720 rows of 960 pairs). 4 147 200 bytes.
* ``depth<k>.bin``: a 1024-byte text header (the frame's metadata, see
  :func:`parse_header`) then 192 x 256 little-endian float32 (192 rows of 256).
  197 632 bytes. The header of the depth file is the only per-frame metadata of a
  frame bundle.
* ``conf<k>.bin``: 192 x 256 uint8, no header. 49 152 bytes.
* ``info<k>.bin`` (pose-only bundles, folder name contains ``-poses``): the header
  alone (``<ENDHEADER>`` within the first 1024 bytes).

Every plane is turned portrait with ``np.flip(X.T, 1)``; U and V are upsampled to
full size by pixel replication (each chroma sample covers its 2 x 2 luma block) and
converted to RGB with BT.709 full-range coefficients, rounded to the nearest level
(the authors' converter truncates instead, which darkens every channel by half a
level on average; rounding is the unbiased choice).

Conversion streams: one frame is decoded, handed to
:func:`hndr_classic.bundle.write_bundle` and dropped, so memory stays at a few
frames' worth (about 100 MB) whatever the bundle length.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Iterator

import numpy as np

from hndr_classic.atomic import refuse_inside
from hndr_classic.bundle import Frame, parse_info, write_bundle
from hndr_classic.bundle.reader import MAX_DEPTH_M
from hndr_classic.errors import BundleError, HndrError, fmt_path
from hndr_classic.progress import progress_bar

#: Landscape luma plane (rows, cols) of ``image*.bin``.
LUMA_SHAPE_LANDSCAPE = (1440, 1920)
#: Landscape interleaved chroma plane (rows, cols) of ``image*.bin``; 2 bytes each.
CHROMA_SHAPE_LANDSCAPE = (720, 960)
#: Landscape depth / confidence grid (rows, cols).
DEPTH_SHAPE_LANDSCAPE = (192, 256)
#: Size of the text header of ``depth*.bin`` (and the most ``info*.bin`` may hold).
HEADER_BYTES = 1024
END_HEADER = b"<ENDHEADER>"

IMAGE_BYTES = LUMA_SHAPE_LANDSCAPE[0] * LUMA_SHAPE_LANDSCAPE[1] + (
    CHROMA_SHAPE_LANDSCAPE[0] * CHROMA_SHAPE_LANDSCAPE[1] * 2
)
DEPTH_BYTES = HEADER_BYTES + DEPTH_SHAPE_LANDSCAPE[0] * DEPTH_SHAPE_LANDSCAPE[1] * 4
CONF_BYTES = DEPTH_SHAPE_LANDSCAPE[0] * DEPTH_SHAPE_LANDSCAPE[1]

# BT.709 (Kr = 0.2126, Kb = 0.0722) with U, V centred at 128, as bundle-format.md.
KR, KB = 0.2126, 0.0722
KG = 1.0 - KR - KB  # 0.7152
V_TO_R = 1.5748  # 2 (1 - Kr)
U_TO_B = 1.8556  # 2 (1 - Kb)

# A number as Swift prints a Float: 1.0, -0.25, 1.2e-05, nan, inf.
_NUMBER = r"[-+]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|nan|inf)"
_FIELDS = {
    # name in the header -> (regex capturing the numbers' text, count)
    "Time": (r"Time:\s*(" + _NUMBER + r")", 1),
    "EulerAngles": (r"EulerAngles:\s*SIMD3<Float>\(([^)]*)\)", 3),
    "WorldPose": (r"WorldPose:\s*(?:Optional\()?simd_float4x4\(([^)]*)\)", 16),
    "Intrinsics": (r"Intrinsics:\s*(?:Optional\()?simd_float3x3\(([^)]*)\)", 9),
    "WorldToCamera": (r"WorldToCamera:\s*(?:Optional\()?simd_float4x4\(([^)]*)\)", 16),
}


# --------------------------------------------------------------------------- header
def parse_header(data: bytes, name: str) -> dict:
    """Parse the app's text header into an ``info_i`` dict (absolute timestamp).

    The header looks like ``Time:<s>,EulerAngles:SIMD3<Float>(a, b, c),
    WorldPose:simd_float4x4([[..], [..], [..], [..]]),Intrinsics:Optional(
    simd_float3x3([[..], [..], [..]])),WorldToCamera:Optional(simd_float4x4(..))
    <ENDHEADER>`` followed by padding. simd matrices print column by column, so the
    numbers read in order fill the matrix row-wise and are transposed.

    Parameters
    ----------
    data : bytes
        The header bytes (at least up to ``<ENDHEADER>``; anything after is padding).
    name : str
        File named in error messages.

    Returns
    -------
    info : dict
        ``timestamp`` (float, seconds as recorded), ``euler_angles`` (3,),
        ``world_pose`` (4, 4), ``intrinsics`` (3, 3), ``world_to_camera`` (4, 4),
        all float32 arrays, validated by :func:`hndr_classic.bundle.parse_info`.

    Raises
    ------
    BundleError
        Naming ``name`` and the field, for a missing ``<ENDHEADER>``, a missing or
        unparsable field, a wrong count of numbers, non-finite values, a non-rigid
        ``WorldToCamera`` or a non-positive focal length.
    """
    end = data.find(END_HEADER, 0, HEADER_BYTES + len(END_HEADER))
    if end < 0 or end + len(END_HEADER) > HEADER_BYTES:
        raise BundleError(f"{name}: header has no {END_HEADER.decode()} in its first "
                          f"{HEADER_BYTES} bytes")
    try:
        text = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise BundleError(f"{name}: header is not ASCII text") from None
    values = {}
    for key, (pattern, count) in _FIELDS.items():
        m = re.search(pattern, text)
        if m is None:
            raise BundleError(f"{name}: header field '{key}' is missing or malformed")
        nums = re.findall(_NUMBER, m.group(1))
        if len(nums) != count:
            raise BundleError(
                f"{name}: header field '{key}' has {len(nums)} numbers, expected {count}"
            )
        arr = np.array([float(x) for x in nums], dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise BundleError(f"{name}: header field '{key}' has non-finite values")
        values[key] = arr
    info = {
        "timestamp": float(values["Time"][0]),
        "euler_angles": values["EulerAngles"].astype(np.float32),
        # Column-major in the text: read row-wise, then transpose.
        "world_pose": values["WorldPose"].reshape(4, 4).T.astype(np.float32),
        "intrinsics": values["Intrinsics"].reshape(3, 3).T.astype(np.float32),
        "world_to_camera": values["WorldToCamera"].reshape(4, 4).T.astype(np.float32),
    }
    try:
        parse_info(info, name)
    except HndrError as exc:
        raise BundleError(str(exc)) from None
    return info


def format_header(info: dict) -> bytes:
    """Write an ``info`` dict as the app's 1024-byte header (inverse of
    :func:`parse_header`; used by tests and by simulators of the app).

    Parameters
    ----------
    info : dict
        ``timestamp``, ``euler_angles`` (3,), ``world_pose`` (4, 4), ``intrinsics``
        (3, 3), ``world_to_camera`` (4, 4).

    Returns
    -------
    header : bytes
        Exactly 1024 bytes, padded with NUL bytes after ``<ENDHEADER>``.
    """

    def num(x) -> str:
        # repr of the float32 value as a Python float round-trips exactly.
        return repr(float(np.float32(x)))

    def mat(m) -> str:
        m = np.asarray(m)
        cols = ", ".join("[" + ", ".join(num(x) for x in m[:, j]) + "]" for j in range(m.shape[1]))
        return f"[{cols}]"

    e = np.asarray(info["euler_angles"]).reshape(3)
    text = (
        f"Time:{float(info['timestamp'])!r},"
        f"EulerAngles:SIMD3<Float>({', '.join(num(x) for x in e)}),"
        f"WorldPose:simd_float4x4({mat(info['world_pose'])}),"
        f"Intrinsics:Optional(simd_float3x3({mat(info['intrinsics'])})),"
        f"WorldToCamera:Optional(simd_float4x4({mat(info['world_to_camera'])}))"
    ).encode("ascii") + END_HEADER
    if len(text) > HEADER_BYTES:
        raise HndrError(f"header: {len(text)} bytes do not fit in {HEADER_BYTES}")
    return text.ljust(HEADER_BYTES, b"\0")


# --------------------------------------------------------------------------- planes
def to_portrait(landscape: np.ndarray) -> np.ndarray:
    """Rotate a landscape plane to portrait, ``np.flip(X.T, 1)`` (bundle-format.md).

    Parameters
    ----------
    landscape : (h_l, w_l, ...) array

    Returns
    -------
    portrait : (w_l, h_l, ...) array
        ``portrait[v, u] = landscape[h_l - 1 - u, v]``.
    """
    axes = (1, 0) + tuple(range(2, landscape.ndim))
    return np.flip(np.transpose(landscape, axes), 1)


def to_landscape(portrait: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_portrait`.

    Parameters
    ----------
    portrait : (H, W, ...) array

    Returns
    -------
    landscape : (W, H, ...) array
    """
    axes = (1, 0) + tuple(range(2, portrait.ndim))
    return np.transpose(np.flip(portrait, 1), axes)


def yuv_to_rgb(y: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """BT.709 full-range YUV to RGB, as bundle-format.md specifies.

    Parameters
    ----------
    y, u, v : (H, W) arrays
        Luma and chroma (chroma centred at 128), same size.

    Returns
    -------
    rgb : (H, W, 3) uint8 array
        ``R = Y + 1.5748 V'``, ``B = Y + 1.8556 U'``,
        ``G = (Y - 0.2126 R - 0.0722 B) / 0.7152`` with ``U' = U - 128``,
        ``V' = V - 128``, rounded to the nearest integer and clipped to 0..255.
    """
    yf = np.asarray(y, dtype=np.float32)
    uf = np.asarray(u, dtype=np.float32) - 128.0
    vf = np.asarray(v, dtype=np.float32) - 128.0
    rgb = np.empty(yf.shape + (3,), dtype=np.float32)
    rgb[..., 0] = yf + V_TO_R * vf
    rgb[..., 2] = yf + U_TO_B * uf
    rgb[..., 1] = (yf - KR * rgb[..., 0] - KB * rgb[..., 2]) / KG
    np.rint(rgb, out=rgb)
    np.clip(rgb, 0.0, 255.0, out=rgb)
    return rgb.astype(np.uint8)


def rgb_to_yuv(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`yuv_to_rgb` before rounding (full resolution, float).

    Parameters
    ----------
    rgb : (H, W, 3) array, 0..255

    Returns
    -------
    y, u, v : (H, W) float64 arrays
        Chroma centred at 128.
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    y = KR * rgb[..., 0] + KG * rgb[..., 1] + KB * rgb[..., 2]
    u = (rgb[..., 2] - y) / U_TO_B + 128.0
    v = (rgb[..., 0] - y) / V_TO_R + 128.0
    return y, u, v


def decode_image(data: bytes | np.ndarray, name: str = "image") -> np.ndarray:
    """Decode one ``image*.bin`` buffer to a portrait RGB image.

    Parameters
    ----------
    data : bytes or (4147200,) uint8 array
    name : str
        File named in error messages.

    Returns
    -------
    image : (1920, 1440, 3) uint8 array
    """
    raw = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray)) else data
    if raw.size != IMAGE_BYTES:
        raise BundleError(f"{name}: {raw.size} bytes, expected {IMAGE_BYTES} "
                          "(1920x1440 luma + 960x720 interleaved UV)")
    n_luma = LUMA_SHAPE_LANDSCAPE[0] * LUMA_SHAPE_LANDSCAPE[1]
    y = to_portrait(raw[:n_luma].reshape(LUMA_SHAPE_LANDSCAPE))
    uv = to_portrait(raw[n_luma:].reshape(*CHROMA_SHAPE_LANDSCAPE, 2))
    # Each chroma sample covers a 2x2 luma block; replication commutes with rotation.
    u = np.repeat(np.repeat(uv[..., 0], 2, axis=0), 2, axis=1)
    v = np.repeat(np.repeat(uv[..., 1], 2, axis=0), 2, axis=1)
    return yuv_to_rgb(y, u, v)


def encode_image(rgb: np.ndarray) -> bytes:
    """Encode a portrait RGB image as the app's ``image*.bin`` buffer (tests,
    simulators). Chroma is the mean of each 2 x 2 block; values are rounded.

    Parameters
    ----------
    rgb : (1920, 1440, 3) array

    Returns
    -------
    data : bytes
        4 147 200 bytes.
    """
    rgb = np.asarray(rgb)
    H, W = LUMA_SHAPE_LANDSCAPE[1], LUMA_SHAPE_LANDSCAPE[0]
    if rgb.shape != (H, W, 3):
        raise HndrError(f"rgb: expected ({H}, {W}, 3), got {rgb.shape}")
    y, u, v = rgb_to_yuv(rgb)

    def sub(c):
        return c.reshape(H // 2, 2, W // 2, 2).mean(axis=(1, 3))

    def q(c):
        return np.clip(np.rint(c), 0, 255).astype(np.uint8)

    y_l = to_landscape(q(y))
    uv_l = to_landscape(np.stack([q(sub(u)), q(sub(v))], axis=-1))
    return np.ascontiguousarray(y_l).tobytes() + np.ascontiguousarray(uv_l).tobytes()


def decode_depth(data: bytes, name: str = "depth") -> tuple[dict, np.ndarray]:
    """Decode one ``depth*.bin``: header and portrait depth.

    Returns
    -------
    info : dict
        As :func:`parse_header` (absolute timestamp).
    depth : (256, 192) float32 array
        Metres.
    """
    if len(data) != DEPTH_BYTES:
        raise BundleError(f"{name}: {len(data)} bytes, expected {DEPTH_BYTES} "
                          f"({HEADER_BYTES}-byte header + 192x256 float32)")
    info = parse_header(data[:HEADER_BYTES], name)
    d = np.frombuffer(data, dtype="<f4", offset=HEADER_BYTES).reshape(DEPTH_SHAPE_LANDSCAPE)
    return info, np.ascontiguousarray(to_portrait(d)).astype(np.float32)


def encode_depth(info: dict, depth: np.ndarray) -> bytes:
    """Encode a header and a portrait (256, 192) depth map as ``depth*.bin``."""
    depth = np.asarray(depth)
    if depth.shape != DEPTH_SHAPE_LANDSCAPE[::-1]:
        raise HndrError(f"depth: expected {DEPTH_SHAPE_LANDSCAPE[::-1]}, got {depth.shape}")
    body = np.ascontiguousarray(to_landscape(depth)).astype("<f4").tobytes()
    return format_header(info) + body


def decode_conf(data: bytes, name: str = "conf") -> np.ndarray:
    """Decode one ``conf*.bin`` to a portrait (256, 192) uint8 map."""
    if len(data) != CONF_BYTES:
        raise BundleError(f"{name}: {len(data)} bytes, expected {CONF_BYTES} (192x256 uint8)")
    c = np.frombuffer(data, dtype=np.uint8).reshape(DEPTH_SHAPE_LANDSCAPE)
    return np.ascontiguousarray(to_portrait(c))


def encode_conf(conf: np.ndarray) -> bytes:
    """Encode a portrait (256, 192) confidence map as ``conf*.bin``."""
    conf = np.asarray(conf)
    if conf.shape != DEPTH_SHAPE_LANDSCAPE[::-1]:
        raise HndrError(f"conf: expected {DEPTH_SHAPE_LANDSCAPE[::-1]}, got {conf.shape}")
    return np.ascontiguousarray(to_landscape(conf)).astype(np.uint8).tobytes()


# --------------------------------------------------------------------------- folders
def natural_key(name: str) -> list:
    """Sort key that orders ``image2`` before ``image10``."""
    # ASCII digits only: '²'.isdigit() is True but int('²') raises
    return [int(p) if p.isascii() and p.isdigit() else p.lower()
            for p in re.split(r"([0-9]+)", name)]


def safe_folder_name(name: str) -> str:
    """An output folder name derived from an input folder's name: one path component,
    never ``.``/``..``, no separators, NUL or control characters."""
    cleaned = "".join(c if c.isprintable() and c not in '/\\\0' else "_" for c in name)
    cleaned = cleaned.strip()
    if cleaned in ("", ".", "..") or set(cleaned) == {"."}:
        return "bundle"
    return cleaned[:200]


def _frame_files(folder: Path, prefix: str) -> dict[str, Path]:
    """``{suffix: path}`` of ``<prefix><suffix>.bin`` in ``folder``."""
    out = {}
    for p in folder.iterdir():
        if p.is_file() and p.name.startswith(prefix) and p.name.endswith(".bin"):
            out[p.name[len(prefix):-4]] = p
    return out


@dataclass
class RawBundle:
    """One recording folder of the app.

    Attributes
    ----------
    name : str
        Folder name (the output subfolder).
    folder : Path
    pose_only : bool
        ``-poses`` in the name: only ``info*.bin``.
    frames : list of dict
        Per frame, in natural order, the paths ``{"image", "depth", "conf"}`` or
        ``{"info"}``.
    """

    name: str
    folder: Path
    pose_only: bool
    frames: list[dict] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return len(self.frames)


def scan_bundle(folder) -> RawBundle:
    """List and match the frame files of one recording folder.

    Raises
    ------
    BundleError
        If the folder has no frames, or a frame lacks one of its files.
    """
    folder = Path(folder)
    pose_only = "-poses" in folder.name
    kinds = ("info",) if pose_only else ("image", "depth", "conf")
    files = {k: _frame_files(folder, k) for k in kinds}
    keys = sorted(set().union(*files.values()), key=natural_key)
    if not keys:
        want = "info*.bin" if pose_only else "image*.bin, depth*.bin and conf*.bin"
        raise BundleError(f"{folder}: no {want} files")
    frames = []
    for key in keys:
        for k in kinds:
            if key not in files[k]:
                have = [files[o][key].name for o in kinds if key in files[o]]
                raise BundleError(
                    f"{folder / (k + key + '.bin')}: missing (but {', '.join(have)} exist)"
                )
        frames.append({k: files[k][key] for k in kinds})
    return RawBundle(folder.name, folder, pose_only, frames)


def _has_frames(folder: Path) -> bool:
    return any(
        p.suffix == ".bin" and p.name.startswith(("image", "depth", "conf", "info"))
        for p in folder.iterdir()
    )


def discover_bundles(root) -> list[RawBundle]:
    """Find the recording folders under ``root``.

    ``root`` is either one recording folder (it holds ``*.bin`` frames itself) or a
    folder of recording folders (the app's export). Subfolders without frame files
    are skipped with a warning.

    Returns
    -------
    bundles : list of RawBundle
        In natural order of folder names.
    """
    # resolve: 'ROOT/sub/..' must be named after the folder it is, not '..'
    root = Path(root)
    if root.exists():
        root = root.resolve()
    if not root.exists():
        raise FileNotFoundError(2, "No such file or directory", str(root))
    if not root.is_dir():
        raise HndrError(f"{root}: not a folder of app recordings")
    if _has_frames(root):
        return [scan_bundle(root)]
    subs = sorted((p for p in root.iterdir() if p.is_dir()), key=lambda p: natural_key(p.name))
    out = []
    for sub in subs:
        if _has_frames(sub):
            out.append(scan_bundle(sub))
        else:
            warnings.warn(f"{sub}: no frame files, skipped", stacklevel=2)
    if not out:
        raise HndrError(f"{root}: no recording folders with image*/depth*/conf*/info*.bin")
    return out


def _read_exact(path: Path, expected: int) -> bytes:
    data = path.read_bytes()
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "too long"
        raise BundleError(f"{path}: {what}: {len(data)} bytes, expected {expected}")
    return data


def _read_header_file(path: Path) -> dict:
    with open(path, "rb") as f:
        data = f.read(HEADER_BYTES + 1)
    return parse_header(data, str(path))


def validate_raw_bundle(raw: RawBundle) -> list[dict]:
    """Check every file's size and parse every header before converting anything.

    Returns
    -------
    infos : list of dict
        Per-frame ``info`` dicts with absolute timestamps.

    Raises
    ------
    BundleError
        Naming the first truncated/oversized file or malformed header.
    """
    infos = []
    for fr in raw.frames:
        if raw.pose_only:
            infos.append(_read_header_file(fr["info"]))
            continue
        for k, size in (("image", IMAGE_BYTES), ("depth", DEPTH_BYTES), ("conf", CONF_BYTES)):
            n = fr[k].stat().st_size
            if n != size:
                what = "truncated" if n < size else "too long"
                raise BundleError(f"{fr[k]}: {what}: {n} bytes, expected {size}")
        infos.append(_read_header_file(fr["depth"]))
    ts = np.array([i["timestamp"] for i in infos])
    if np.any(np.diff(ts) < 0):
        j = int(np.argmax(np.diff(ts) < 0)) + 1
        name = raw.frames[j]["info" if raw.pose_only else "depth"]
        raise BundleError(f"{name}: timestamp {ts[j]} is earlier than the previous frame's")
    return infos


@dataclass
class ImportedBundle:
    """What :func:`import_bundle` wrote."""

    name: str
    kind: str
    num_frames: int
    path: Path
    preview: Path | None
    duration_s: float

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind, "num_frames": self.num_frames,
                "path": str(self.path), "preview": str(self.preview) if self.preview else None,
                "duration_s": self.duration_s}


def _frames(raw: RawBundle, t0: float, keep: dict) -> Iterator[Frame]:
    last = raw.num_frames - 1
    for i, fr in enumerate(raw.frames):
        if raw.pose_only:
            info = _read_header_file(fr["info"])
            img = depth = conf = None
        else:
            img = decode_image(np.fromfile(fr["image"], dtype=np.uint8), str(fr["image"]))
            info, depth = decode_depth(_read_exact(fr["depth"], DEPTH_BYTES), str(fr["depth"]))
            conf = decode_conf(_read_exact(fr["conf"], CONF_BYTES), str(fr["conf"]))
            with np.errstate(invalid="ignore"):
                ok = np.isfinite(depth) & (depth > 0) & (depth <= MAX_DEPTH_M)
            if not ok.any():
                # load_bundle would refuse the result: refuse before writing it
                raise BundleError(
                    f"{fmt_path(fr['depth'])}: no valid depth value (all NaN, inf, <= 0 "
                    f"or > {MAX_DEPTH_M:g} m)"
                )
            if i in (0, last):
                # Keep a small copy for the preview; the full frame is dropped.
                keep[i] = (img[::4, ::4].copy(), depth.copy(), conf.copy())
        info["timestamp"] = float(info["timestamp"] - t0)
        # pose-only: write_bundle(info_only=True) never reads the None arrays
        # (writer.Frame types them as required arrays; the real fix is Optional fields there)
        yield Frame(image=img, depth=depth, conf=conf, info=info)  # type: ignore[arg-type]


def save_preview(path, first, last, names=("first frame", "last frame")) -> Path:
    """Preview PNG: image, confidence and depth of the first and the last frame.

    Parameters
    ----------
    path : path-like
    first, last : tuple of (image (H, W, 3) uint8, depth (h, w), conf (h, w))
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hndr_classic.atomic import atomic_path

    fig, axes = plt.subplots(2, 3, figsize=(9, 8), constrained_layout=True)
    dmax = float(np.nanpercentile(np.concatenate([first[1].ravel(), last[1].ravel()]), 99))
    for row, (label, (img, depth, conf)) in enumerate(zip(names, (first, last))):
        axes[row, 0].imshow(img)
        axes[row, 0].set_title(f"{label}: image")
        axes[row, 1].imshow(conf, cmap="gray", vmin=0, vmax=2)
        axes[row, 1].set_title("confidence (0 low .. 2 high)")
        im = axes[row, 2].imshow(depth, cmap="turbo", vmin=0.0, vmax=max(dmax, 1e-3))
        axes[row, 2].set_title("phone depth")
        fig.colorbar(im, ax=axes[row, 2], label="depth [m]")
        for ax in axes[row]:
            ax.axis("off")
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=60)
    plt.close(fig)
    return path


def import_bundle(raw: RawBundle, out_dir, *, progress: bool = True,
                  preview: bool = True) -> ImportedBundle:
    """Convert one recording folder to ``out_dir/<name>/frame_bundle.npz`` (or
    ``info_bundle.npz`` for pose-only bundles), streaming frame by frame.

    Parameters
    ----------
    raw : RawBundle
        From :func:`scan_bundle` / :func:`discover_bundles`.
    out_dir : path-like
    progress : bool
        Show a tqdm bar on stderr.
    preview : bool
        Also write ``preview.png`` (first and last frame) for frame bundles.

    Returns
    -------
    ImportedBundle
    """
    infos = validate_raw_bundle(raw)
    t0 = infos[0]["timestamp"]
    dest = refuse_inside(out_dir, Path(out_dir) / safe_folder_name(raw.name))
    dest.mkdir(parents=True, exist_ok=True)
    path = dest / ("info_bundle.npz" if raw.pose_only else "frame_bundle.npz")
    keep: dict = {}
    frames = progress_bar(_frames(raw, t0, keep), desc=f"import {raw.name}", unit="frame",
                          enable=progress, total=raw.num_frames)
    n = write_bundle(path, frames, info_only=raw.pose_only)
    preview_path = None
    if preview and not raw.pose_only:
        preview_path = save_preview(dest / "preview.png", keep[0], keep[n - 1],
                                    ("frame 0", f"frame {n - 1}"))
    return ImportedBundle(raw.name, "pose_only" if raw.pose_only else "frame_bundle", n, path,
                          preview_path, float(infos[-1]["timestamp"] - t0))


def import_app(root, out_dir, *, progress: bool = True, preview: bool = True) -> list[ImportedBundle]:
    """Convert every recording folder under ``root`` (see :func:`discover_bundles`).

    All folders are scanned (file matching) first, so a missing file anywhere fails
    before any conversion; each bundle's sizes and headers are validated before its
    conversion starts.

    Returns
    -------
    imported : list of ImportedBundle
    """
    raws = discover_bundles(root)
    return [import_bundle(r, out_dir, progress=progress, preview=preview) for r in raws]
