"""An allow-list unpickler for the ``info_i`` dicts of real HNDR bundles.

Real bundles store each frame's metadata as a pickled dict inside an object-dtype
``.npy`` member. ``np.load(allow_pickle=True)`` would run whatever a crafted file
asks for; this unpickler resolves only the handful of globals needed to rebuild
dicts of numbers, strings and numpy arrays/scalars, and rejects everything else
*before* anything is called.

Allowed names are not the real callables. Handing crafted arguments to numpy's C
code is unsafe even with an allow-list: ``ndarray.__setstate__`` given an object
array of shape (1000,) whose state holds one item reads past the list (a segfault).
So every numpy name resolves to a small Python stand-in that checks its arguments
(dtype from a short list of plain type codes, shape of non-negative ints whose
product times the item size equals the bytes given) and builds the array itself
with :func:`numpy.frombuffer`. The builtins are wrapped the same way (no
``bytes(10**9)``). After loading, the object graph is walked once as a *tree*, with
budgets on node visits, nesting depth and array elements, so a tuple DAG of shared
nodes that would expand to gigabytes under ``np.asarray`` is refused instead.

The pure-Python :class:`pickle._Unpickler` is used on purpose: the C unpickler sizes
its memo table by the largest memo index in the stream (``LONG_BINPUT 2**31`` alone
makes it allocate and zero gigabytes), the Python one keeps a dict.
"""

from __future__ import annotations

import io
import pickle
import re

import numpy as np

from hndr_classic.errors import BundleError

#: Largest pickle stream accepted (real ``info_i`` members are under 1 kB).
MAX_PICKLE_BYTES = 4 << 20
#: Budgets of the walk over the unpickled object (a tree walk: shared nodes count
#: once per reference, which is what ``np.asarray`` on the result would cost).
MAX_NODES = 100_000
MAX_DEPTH = 32
MAX_ELEMENTS = 4_000_000
#: Longest container or string a wrapped builtin will build.
_MAX_LEN = 1 << 20

#: Plain dtype codes an array or scalar may use (no objects, records or sub-arrays).
_DTYPE_SPEC = re.compile(r"^(b1|[iu][1248]|f[248]|c(8|16)|[US]\d{1,4}|O[48])$")


class _Refused(Exception):
    """A crafted or malformed construct; turned into a BundleError by safe_loads."""


# ----------------------------------------------------------------- stand-ins


class _NdarrayType:
    """Stands in for ``numpy.ndarray`` (only ever an argument of ``_reconstruct``)."""

    __slots__ = ()

    def __setstate__(self, state):
        raise _Refused("BUILD on numpy.ndarray")


_NDARRAY = _NdarrayType()


class _DType:
    """A dtype being unpickled: ``numpy.dtype(spec, align, copy)`` then BUILD."""

    def __init__(self, spec, align=False, copy=False, *rest):
        if rest or not isinstance(spec, str) or not _DTYPE_SPEC.match(spec):
            raise _Refused(f"dtype {spec!r} is not a plain numeric or string type")
        self.spec = spec
        self.byteorder = "="

    def __setstate__(self, state):
        if not isinstance(state, tuple) or not 6 <= len(state) <= 9:
            raise _Refused("malformed dtype state")
        byteorder = state[1]
        if byteorder not in ("<", ">", "|", "="):
            raise _Refused(f"dtype byte order {byteorder!r}")
        # names, fields and sub-array must be absent: only plain dtypes are allowed
        if len(state) >= 5 and any(s is not None for s in state[2:5]):
            raise _Refused("structured or sub-array dtype")
        self.byteorder = byteorder

    def resolve(self) -> np.dtype:
        prefix = self.byteorder if self.byteorder in "<>" else ""
        return np.dtype(prefix + self.spec)


def _as_dtype(d) -> np.dtype:
    if not isinstance(d, _DType):
        raise _Refused("array dtype is not a dtype")
    return d.resolve()


def _check_shape(shape) -> tuple[int, ...]:
    if not isinstance(shape, tuple) or len(shape) > 8:
        raise _Refused("array shape is not a short tuple")
    if not all(type(s) is int and 0 <= s <= MAX_ELEMENTS for s in shape):
        raise _Refused(f"array shape {shape!r} has a negative, huge or non-integer size")
    count = 1
    for s in shape:
        count *= s  # Python ints: no wrap-around
    if count > MAX_ELEMENTS:
        raise _Refused(f"array shape {shape!r} is too large")
    return shape


def _raw_bytes(data) -> bytes:
    if isinstance(data, (bytes, bytearray)):
        return bytes(data)
    if isinstance(data, str):  # Python 2 pickles read with encoding="latin1"
        return data.encode("latin1")
    if isinstance(data, pickle.PickleBuffer):
        return bytes(data.raw())
    raise _Refused(f"array data is a {type(data).__name__}, expected bytes")


def _plain_array(dtype: np.dtype, shape: tuple[int, ...], data, fortran: bool) -> np.ndarray:
    if dtype.hasobject:
        raise _Refused("object arrays are only allowed as the outer container")
    count = 1
    for s in shape:
        count *= s
    raw = _raw_bytes(data)
    if len(raw) != count * dtype.itemsize:
        raise _Refused(
            f"array data has {len(raw)} bytes, shape {shape} of {dtype} needs "
            f"{count * dtype.itemsize}"
        )
    arr = np.frombuffer(raw, dtype=dtype, count=count).copy()
    return arr.reshape(shape, order="F" if fortran else "C")


class _ArrayBuilder:
    """An array being unpickled: ``_reconstruct(ndarray, (0,), b'b')`` then BUILD
    with ``(version, shape, dtype, is_fortran, data)``."""

    def __init__(self) -> None:
        self.array: np.ndarray | None = None
        self.items: list | None = None  # object arrays: items still to be walked
        self.shape: tuple[int, ...] = ()

    def __setstate__(self, state):
        if self.array is not None or self.items is not None:
            raise _Refused("array state set twice")
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise _Refused("malformed array state")
        if len(state) == 5:
            state = state[1:]
        shape, dtype, fortran, data = state
        shape = _check_shape(shape)
        dtype = _as_dtype(dtype)
        if not isinstance(fortran, bool) and fortran not in (0, 1):
            raise _Refused("array order flag is not a bool")
        if dtype.hasobject:
            count = 1
            for s in shape:
                count *= s
            if not isinstance(data, list) or len(data) != count:
                raise _Refused(
                    f"object array of shape {shape} needs {count} item(s), state has "
                    f"{len(data) if isinstance(data, list) else type(data).__name__}"
                )
            self.items, self.shape = data, shape
        else:
            self.array = _plain_array(dtype, shape, data, bool(fortran))


def _reconstruct(subtype, shape, typecode, *rest):
    if subtype is not _NDARRAY or rest:
        raise _Refused("_reconstruct of something other than numpy.ndarray")
    return _ArrayBuilder()


def _scalar(dtype, data=None, *rest):
    dt = _as_dtype(dtype)
    if dt.hasobject or rest:
        raise _Refused("object scalar")
    raw = _raw_bytes(data)
    if len(raw) != dt.itemsize:
        raise _Refused(f"scalar of {dt} needs {dt.itemsize} bytes, got {len(raw)}")
    return np.frombuffer(raw, dtype=dt, count=1)[0]


def _frombuffer(buf, dtype, shape, order, *rest):
    if rest or order not in ("C", "F"):
        raise _Refused("malformed _frombuffer call")
    builder = _ArrayBuilder()
    builder.array = _plain_array(_as_dtype(dtype), _check_shape(shape), buf, order == "F")
    return builder


def _short(x, what: str):
    if isinstance(x, (str, bytes, bytearray, list, tuple, dict)) and len(x) > _MAX_LEN:
        raise _Refused(f"{what}: argument too long")
    return x


def _numeric_arg(x, what: str):
    if isinstance(x, str):
        if len(x) > 64:
            raise _Refused(f"{what}: numeric string too long")
        return x
    if isinstance(x, (bool, int, float, complex)):
        return x
    raise _Refused(f"{what}() of a {type(x).__name__}")


def _container_arg(args, what: str):
    if len(args) > 1:
        raise _Refused(f"{what}() with {len(args)} arguments")
    if args and not isinstance(args[0], (list, tuple, dict, str)):
        raise _Refused(f"{what}() of a {type(args[0]).__name__}")
    return [_short(a, what) for a in args]


def _w_dict(*args):
    return dict(*_container_arg(args, "dict"))


def _w_list(*args):
    return list(*_container_arg(args, "list"))


def _w_tuple(*args):
    return tuple(*_container_arg(args, "tuple"))


def _w_float(x=0.0):
    return float(_numeric_arg(x, "float"))


def _w_int(x=0, *base):
    if base and not (len(base) == 1 and type(base[0]) is int and 0 <= base[0] <= 36):
        raise _Refused("int() base")
    if isinstance(x, complex):
        raise _Refused("int() of a complex")
    return int(_numeric_arg(x, "int"), *base) if base else int(_numeric_arg(x, "int"))


def _w_complex(real=0.0, imag=0.0):
    return complex(_numeric_arg(real, "complex"), _numeric_arg(imag, "complex"))


def _w_bool(x=False):
    return bool(_numeric_arg(x, "bool"))


def _text_codec(encoding) -> str:
    if encoding not in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        raise _Refused(f"text encoding {encoding!r}")
    return encoding


def _w_str(x="", encoding=None, *rest):
    if rest:
        raise _Refused("str() with extra arguments")
    if encoding is None:
        if not isinstance(x, str):
            raise _Refused(f"str() of a {type(x).__name__}")
        return str(_short(x, "str"))
    if not isinstance(x, (bytes, bytearray)):
        raise _Refused("str(x, encoding) of a non-bytes value")
    return str(_short(x, "str"), _text_codec(encoding))


def _w_bytes(x=b"", encoding=None, *rest):
    if rest:
        raise _Refused("bytes() with extra arguments")
    if isinstance(x, str):
        return bytes(_short(x, "bytes"), _text_codec(encoding or "latin1"))
    if isinstance(x, (bytes, bytearray)) or (isinstance(x, list) and encoding is None):
        return bytes(_short(x, "bytes"))
    # bytes(int) would allocate that many zero bytes
    raise _Refused(f"bytes() of a {type(x).__name__}")


def _w_encode(obj, encoding="utf-8", errors="strict"):
    if not isinstance(obj, str) or errors != "strict":
        raise _Refused("_codecs.encode of a non-string")
    return _short(obj, "encode").encode(_text_codec(encoding))


#: (module, name) -> the stand-in the unpickler resolves it to. numpy 1.x pickles
#: name ``numpy.core``; numpy 2.x names ``numpy._core``.
_ALLOWED_GLOBALS: dict[tuple[str, str], object] = {}
for _mod in ("builtins", "__builtin__"):
    _ALLOWED_GLOBALS.update({
        (_mod, "dict"): _w_dict, (_mod, "list"): _w_list, (_mod, "tuple"): _w_tuple,
        (_mod, "float"): _w_float, (_mod, "int"): _w_int, (_mod, "str"): _w_str,
        (_mod, "bytes"): _w_bytes, (_mod, "bool"): _w_bool, (_mod, "complex"): _w_complex,
    })
_ALLOWED_GLOBALS[("_codecs", "encode")] = _w_encode
_ALLOWED_GLOBALS[("numpy", "ndarray")] = _NDARRAY
_ALLOWED_GLOBALS[("numpy", "dtype")] = _DType
for _core in ("numpy.core", "numpy._core"):
    _ALLOWED_GLOBALS[(f"{_core}.multiarray", "_reconstruct")] = _reconstruct
    _ALLOWED_GLOBALS[(f"{_core}.multiarray", "scalar")] = _scalar
    _ALLOWED_GLOBALS[(f"{_core}.numeric", "_frombuffer")] = _frombuffer


class _Callable:
    """Wraps a stand-in so that a crafted BUILD cannot set attributes on it (a plain
    function's ``__defaults__`` would be writable and shared by later loads)."""

    __slots__ = ("fn",)

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args):
        return self.fn(*args)

    def __setstate__(self, state):
        raise _Refused("BUILD on a callable")


for _key, _fn in list(_ALLOWED_GLOBALS.items()):
    if _fn is not _NDARRAY:
        _ALLOWED_GLOBALS[_key] = _Callable(_fn)


class _AllowListUnpickler(pickle._Unpickler):  # type: ignore[name-defined,misc]
    def __init__(self, file, *, what: str):
        super().__init__(file, encoding="latin1")
        self._what = what

    def find_class(self, module: str, name: str):
        stand_in = _ALLOWED_GLOBALS.get((module, name))
        if stand_in is None:
            raise BundleError(
                f"{self._what}: refusing to unpickle '{module}.{name}' "
                "(only dicts of numbers, strings and numpy arrays are allowed)"
            )
        return stand_in

    def persistent_load(self, pid):
        raise BundleError(f"{self._what}: refusing pickle persistent id")


# ----------------------------------------------------------------- the walk


class _Walk:
    """Convert stand-ins into arrays while counting what ``np.asarray`` would see."""

    def __init__(self):
        self.nodes = 0
        self.elements = 0

    def visit(self, obj, depth: int, top: bool = False):
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise _Refused(f"more than {MAX_NODES} values (shared or nested containers)")
        if depth > MAX_DEPTH:
            raise _Refused(f"nested deeper than {MAX_DEPTH} levels")
        if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes, np.generic)):
            return obj
        if isinstance(obj, _DType):
            return obj.resolve()
        if isinstance(obj, _ArrayBuilder):
            if obj.items is not None:
                if not top:
                    raise _Refused("object array inside the pickled value")
                out = np.empty(obj.shape, dtype=object)
                flat = [self.visit(x, depth + 1) for x in obj.items]
                for k, x in enumerate(flat):
                    out.flat[k] = x
                return out
            if obj.array is None:
                raise _Refused("array without state")
            self.elements += obj.array.size
            if self.elements > MAX_ELEMENTS:
                raise _Refused(f"more than {MAX_ELEMENTS} array elements in total")
            return obj.array
        if isinstance(obj, (list, tuple)):
            vals = [self.visit(x, depth + 1) for x in obj]
            return vals if isinstance(obj, list) else tuple(vals)
        if isinstance(obj, dict):
            out_d = {}
            for k, v in obj.items():
                if not (k is None or isinstance(k, (bool, int, float, str, bytes))):
                    raise _Refused(f"dict key of type {type(k).__name__}")
                out_d[k] = self.visit(v, depth + 1)
            return out_d
        raise _Refused(f"unexpected {type(obj).__name__} in the pickled value")


def safe_loads(data: bytes, what: str) -> object:
    """Unpickle ``data`` with the allow-list.

    Parameters
    ----------
    data : bytes
        A pickle stream, at most :data:`MAX_PICKLE_BYTES` long.
    what : str
        Name of the key being read, used in error messages.

    Returns
    -------
    obj : object
        Built from dicts, lists, tuples, numbers, strings, bytes, numpy scalars and
        plain (non-object) numpy arrays; an object array only as the outer value.

    Raises
    ------
    BundleError
        If the pickle references any global outside the allow-list, passes a stand-in
        arguments it refuses, exceeds a size budget, or is corrupt.
    """
    if len(data) > MAX_PICKLE_BYTES:
        raise BundleError(
            f"{what}: pickled data of {len(data)} bytes exceeds {MAX_PICKLE_BYTES}"
        )
    try:
        obj = _AllowListUnpickler(io.BytesIO(data), what=what).load()
        return _Walk().visit(obj, 0, top=True)
    except BundleError:
        raise
    except _Refused as exc:
        raise BundleError(f"{what}: refusing pickled data ({exc})") from None
    except MemoryError:
        raise BundleError(f"{what}: pickled data needs too much memory") from None
    except Exception as exc:  # corrupt stream: EOFError, UnpicklingError, ...
        msg = " ".join(str(exc).split())[:200]
        raise BundleError(f"{what}: corrupt pickled data ({type(exc).__name__}: {msg})") from None
