"""Low-level, safe access to the members of a ``.npz`` file.

``np.load`` on an ``.npz`` either refuses object arrays or unpickles them with full
trust. This reader parses each member's ``.npy`` header itself, so it can report
shapes and dtypes without loading data (cheap validation of a 1 GB bundle), load
plain arrays with ``allow_pickle=False``, and route object arrays through the
allow-list unpickler of :mod:`hndr_classic.bundle.safe_pickle`.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hndr_classic.bundle.safe_pickle import safe_loads
from hndr_classic.errors import BundleError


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

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.exists():
            raise BundleError(f"{self.path}: file not found")
        if not self.path.is_file():
            raise BundleError(f"{self.path}: not a file")
        try:
            self._zip = zipfile.ZipFile(self.path, "r")
        except zipfile.BadZipFile:
            raise BundleError(
                f"{self.path}: not a valid .npz (not a zip archive, or truncated)"
            ) from None
        except OSError as exc:
            raise BundleError(f"{self.path}: cannot open ({exc})") from None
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

    def _open(self, key: str):
        if key not in self._names:
            raise BundleError(f"{key}: missing from {self.path.name}")
        try:
            return self._zip.open(self._names[key])
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise BundleError(f"{key}: unreadable member ({exc})") from None

    @staticmethod
    def _read_header(f, key: str) -> MemberHeader:
        try:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
        except Exception as exc:
            raise BundleError(f"{key}: not a valid .npy member ({exc})") from None
        return MemberHeader(tuple(int(s) for s in shape), np.dtype(dtype), bool(fortran))

    def header(self, key: str) -> MemberHeader:
        """Shape and dtype of member ``key`` without reading its data."""
        if key not in self._headers:
            with self._open(key) as f:
                self._headers[key] = self._read_header(f, key)
        return self._headers[key]

    def array(self, key: str) -> np.ndarray:
        """Load a plain (non-object) array member.

        Raises
        ------
        BundleError
            If the member holds objects, is truncated or corrupt.
        """
        try:
            with self._open(key) as f:
                hdr = self._read_header(f, key)
                if hdr.dtype.hasobject:
                    raise BundleError(f"{key}: holds Python objects, expected a numeric array")
                count = int(np.prod(hdr.shape, dtype=np.int64))
                nbytes = count * hdr.dtype.itemsize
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
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise BundleError(f"{key}: corrupt member ({exc})") from None
        arr = np.frombuffer(buf, dtype=hdr.dtype, count=count)
        order = "F" if hdr.fortran_order else "C"
        return arr.reshape(hdr.shape, order=order)

    def pickled_object(self, key: str) -> object:
        """Load an object-array member through the allow-list unpickler.

        Returns the array's single item for 0-d arrays (how ``info_i`` is stored),
        else the object array.
        """
        try:
            with self._open(key) as f:
                hdr = self._read_header(f, key)
                data = f.read()
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise BundleError(f"{key}: corrupt member ({exc})") from None
        if not hdr.dtype.hasobject:
            raise BundleError(f"{key}: expected a pickled object, found dtype {hdr.dtype}")
        obj = safe_loads(data, key)
        if isinstance(obj, np.ndarray):
            if obj.shape == ():
                return obj.item()
            return obj
        raise BundleError(f"{key}: pickled data is a {type(obj).__name__}, expected an array")
