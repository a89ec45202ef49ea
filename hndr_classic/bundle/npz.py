"""Low-level, safe access to the members of a ``.npz`` file.

``np.load`` on an ``.npz`` either refuses object arrays or unpickles them with full
trust. This reader parses each member's ``.npy`` header itself, so it can report
shapes and dtypes without loading data (cheap validation of a 1 GB bundle), load
plain arrays with ``allow_pickle=False``, and route object arrays through the
allow-list unpickler of :mod:`hndr_classic.bundle.safe_pickle`.
"""

from __future__ import annotations

import io
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hndr_classic.bundle.safe_pickle import MAX_PICKLE_BYTES, safe_loads
from hndr_classic.errors import BundleError, fmt_path

#: Largest member (uncompressed) the reader accepts: a full-resolution 1920x1440
#: float32 map is 11 MB, so this only stops crafted or runaway files.
MAX_MEMBER_BYTES = 256 << 20
#: Largest ``.npy`` header accepted (numpy writes under 200 bytes; its own limit is 10k).
MAX_HEADER_BYTES = 10_000


def _one_line(exc: BaseException) -> str:
    """First line of an exception message, for one-line errors.

    Object reprs lose their memory address (``<ast.Name object at 0x7f...>`` from
    numpy's header parser becomes ``<ast.Name object>``), so the same bad file gives
    the same message on every run.
    """
    text = str(exc).strip().splitlines()
    if not text:
        return type(exc).__name__
    return re.sub(r" at 0x[0-9a-fA-F]+>", ">", text[0])[:200]


def _check_declared_size(key: str, hdr: MemberHeader, data_bytes: int) -> tuple[int, int]:
    """Element count and byte size the header declares, refused when the member does
    not hold that many bytes (checked before allocating)."""
    count = 1
    for s in hdr.shape:
        count *= s  # Python ints: no wrap-around to 0 as with np.prod
    nbytes = count * hdr.dtype.itemsize
    if nbytes > data_bytes:
        raise BundleError(
            f"{key}: truncated or inconsistent member (header declares {nbytes} bytes "
            f"of data, the member holds {max(data_bytes, 0)})"
        )
    return count, nbytes


@dataclass(frozen=True)
class MemberHeader:
    """Shape and dtype of one ``.npy`` member, read from its header only."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool


class NpzReader:
    """Read members of an ``.npz`` lazily and without trusting pickles.

    Parameters
    ----------
    path : path-like
        The ``.npz`` file.

    Raises
    ------
    BundleError
        If the file does not exist, is not a zip archive, or is truncated.
    """

    def __init__(self, path) -> None:
        self.path = Path(path)
        name = fmt_path(self.path)
        try:
            exists, is_file = self.path.exists(), self.path.is_file()
        except (OSError, ValueError) as exc:  # name too long, NUL byte, ...
            raise BundleError(f"{name}: cannot access ({_one_line(exc)})") from None
        if not exists:
            raise BundleError(f"{name}: file not found")
        if not is_file:
            raise BundleError(f"{name}: not a file")
        try:
            self._zip = zipfile.ZipFile(self.path, "r")
        except zipfile.BadZipFile:
            raise BundleError(
                f"{name}: not a valid .npz (not a zip archive, or truncated)"
            ) from None
        except OSError as exc:
            raise BundleError(f"{name}: cannot open ({exc.strerror or _one_line(exc)})") from None
        except Exception as exc:  # crafted central directory: ValueError, struct.error...
            raise BundleError(f"{name}: corrupt zip directory ({_one_line(exc)})") from None
        self._names = {}
        for name in self._zip.namelist():
            key = name[:-4] if name.endswith(".npy") else name
            self._names[key] = name
        self._headers: dict[str, MemberHeader] = {}

    def close(self) -> None:
        self._zip.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def keys(self) -> list[str]:
        """Member names without the ``.npy`` suffix."""
        return list(self._names)

    def __contains__(self, key: str) -> bool:
        return key in self._names

    def _info(self, key: str) -> zipfile.ZipInfo:
        if key not in self._names:
            raise BundleError(f"{key}: missing from {self.path.name!r}")
        info = self._zip.getinfo(self._names[key])
        if info.flag_bits & 0x1:
            raise BundleError(f"{key}: encrypted zip member (not supported)")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise BundleError(
                f"{key}: unsupported zip compression method {info.compress_type} "
                "(only stored and deflated)"
            )
        if info.file_size > MAX_MEMBER_BYTES:
            raise BundleError(
                f"{key}: member of {info.file_size} bytes exceeds the limit of "
                f"{MAX_MEMBER_BYTES} bytes"
            )
        return info

    def _open(self, key: str):
        info = self._info(key)
        try:
            return self._zip.open(info)
        except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError,
                RuntimeError) as exc:
            raise BundleError(f"{key}: unreadable member ({_one_line(exc)})") from None

    def _read_header(self, f, key: str) -> tuple[MemberHeader, int]:
        """Parse the ``.npy`` header of an open member; return it and the number of
        data bytes the member holds after it.

        Sizes are checked before anything is allocated: the header length against
        :data:`MAX_HEADER_BYTES` and the member's size, the declared array size
        (computed with Python integers, so it cannot wrap) against the bytes that
        follow the header.
        """
        file_size = self._info(key).file_size
        prefix = f.read(8)
        if len(prefix) < 8 or prefix[:6] != b"\x93NUMPY":
            raise BundleError(f"{key}: not a valid .npy member (bad magic bytes)")
        major = prefix[6]
        if major not in (1, 2, 3):
            raise BundleError(f"{key}: unsupported .npy version {major}.{prefix[7]}")
        len_bytes = f.read(2 if major == 1 else 4)
        if len(len_bytes) != (2 if major == 1 else 4):
            raise BundleError(f"{key}: truncated .npy header")
        hlen = int.from_bytes(len_bytes, "little")
        start = 8 + len(len_bytes)
        if hlen > MAX_HEADER_BYTES or start + hlen > file_size:
            raise BundleError(
                f"{key}: .npy header length {hlen} is implausible for a member of "
                f"{file_size} bytes"
            )
        text = f.read(hlen)
        if len(text) != hlen:
            raise BundleError(f"{key}: truncated .npy header")
        try:
            fp = io.BytesIO(prefix + len_bytes + text)
            version = np.lib.format.read_magic(fp)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(
                    fp, max_header_size=MAX_HEADER_BYTES)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(
                    fp, max_header_size=MAX_HEADER_BYTES)
        except Exception as exc:
            # numpy's messages run over several lines (one advises allow_pickle=True);
            # keep the first sentence.
            raise BundleError(f"{key}: not a valid .npy header ({_one_line(exc)})") from None
        if not isinstance(shape, tuple) or len(shape) > 8:
            raise BundleError(f"{key}: .npy shape {shape!r} is not a short tuple")
        if not all(type(s) is int for s in shape) or any(s < 0 for s in shape):
            raise BundleError(f"{key}: .npy shape {shape!r} has negative or non-integer sizes")
        if any(s > MAX_MEMBER_BYTES for s in shape):
            # no member holds more elements than bytes; also keeps a (0, 2**64) shape
            # (zero bytes, so it passes the size check) away from numpy's reshape
            raise BundleError(f"{key}: .npy shape {shape!r} has an implausible size")
        dtype = np.dtype(dtype)
        if dtype.names is not None or dtype.subdtype is not None or dtype.kind not in "biufcSUO":
            raise BundleError(f"{key}: unsupported dtype {dtype} (structured or not numeric)")
        hdr = MemberHeader(tuple(shape), dtype, bool(fortran))
        return hdr, file_size - start - hlen

    def header(self, key: str) -> MemberHeader:
        """Shape and dtype of member ``key`` without reading its data."""
        if key not in self._headers:
            with self._open(key) as f:
                hdr, data_bytes = self._read_header(f, key)
                if not hdr.dtype.hasobject:
                    _check_declared_size(key, hdr, data_bytes)
                self._headers[key] = hdr
        return self._headers[key]

    def array(self, key: str) -> np.ndarray:
        """Load a plain (non-object) array member.

        Raises
        ------
        BundleError
            If the member holds objects, declares more data than it holds, is
            truncated or corrupt.
        """
        try:
            with self._open(key) as f:
                hdr, data_bytes = self._read_header(f, key)
                if hdr.dtype.hasobject:
                    raise BundleError(f"{key}: holds Python objects, expected a numeric array")
                count, nbytes = _check_declared_size(key, hdr, data_bytes)
                buf = bytearray(nbytes)
                view = memoryview(buf)
                got = 0
                while got < nbytes:
                    n = f.readinto(view[got:])
                    if not n:
                        break
                    got += n
                if got != nbytes:
                    raise BundleError(
                        f"{key}: truncated data ({got} of {nbytes} bytes)"
                    )
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
            raise BundleError(f"{key}: corrupt member ({_one_line(exc)})") from None
        except MemoryError:
            raise BundleError(f"{key}: not enough memory to load the member") from None
        arr = np.frombuffer(buf, dtype=hdr.dtype, count=count)
        return arr.reshape(hdr.shape, order="F" if hdr.fortran_order else "C")

    def pickled_object(self, key: str) -> object:
        """Load an object-array member through the allow-list unpickler.

        Returns the array's single item for 0-d arrays (how ``info_i`` is stored),
        else the object array.
        """
        try:
            with self._open(key) as f:
                hdr, _ = self._read_header(f, key)
                if not hdr.dtype.hasobject:
                    raise BundleError(
                        f"{key}: expected a pickled object, found dtype {hdr.dtype}")
                # never read more than the unpickler accepts (a small pickle can be
                # followed by gigabytes of padding)
                data = f.read(MAX_PICKLE_BYTES + 1)
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
            raise BundleError(f"{key}: corrupt member ({_one_line(exc)})") from None
        obj = safe_loads(data, key)
        if isinstance(obj, np.ndarray):
            if obj.shape == ():
                return obj.item()
            return obj
        raise BundleError(f"{key}: pickled data is a {type(obj).__name__}, expected an array")
