"""An allow-list unpickler for the ``info_i`` dicts of real HNDR bundles.

Real bundles store each frame's metadata as a pickled dict inside an object-dtype
``.npy`` member. ``np.load(allow_pickle=True)`` would run whatever a crafted file
asks for; this unpickler resolves only the handful of globals needed to rebuild
dicts of numbers, strings and numpy arrays/scalars, and rejects everything else
*before* anything is called.
"""

from __future__ import annotations

import io
import pickle

from hndr_classic.errors import BundleError

#: (module, name) pairs a benign info dict may reference. numpy 1.x pickles name
#: ``numpy.core``; numpy 2.x names ``numpy._core``.
_ALLOWED_GLOBALS = frozenset(
    [
        ("builtins", "dict"),
        ("builtins", "list"),
        ("builtins", "tuple"),
        ("builtins", "float"),
        ("builtins", "int"),
        ("builtins", "str"),
        ("builtins", "bytes"),
        ("builtins", "bool"),
        ("builtins", "complex"),
        ("__builtin__", "dict"),
        ("__builtin__", "float"),
        ("__builtin__", "int"),
        ("__builtin__", "str"),
        ("_codecs", "encode"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
    ]
)


class _AllowListUnpickler(pickle.Unpickler):
    def __init__(self, file, *, what: str):
        super().__init__(file, encoding="latin1")
        self._what = what

    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED_GLOBALS:
            raise BundleError(
                f"{self._what}: refusing to unpickle '{module}.{name}' "
                "(only dicts of numbers, strings and numpy arrays are allowed)"
            )
        return super().find_class(module, name)

    def persistent_load(self, pid):
        raise BundleError(f"{self._what}: refusing pickle persistent id {pid!r}")


def safe_loads(data: bytes, what: str) -> object:
    """Unpickle ``data`` with the allow-list.

    Parameters
    ----------
    data : bytes
        A pickle stream.
    what : str
        Name of the key being read, used in error messages.

    Raises
    ------
    BundleError
        If the pickle references any global outside the allow-list, or is corrupt.
    """
    try:
        return _AllowListUnpickler(io.BytesIO(data), what=what).load()
    except BundleError:
        raise
    except Exception as exc:  # corrupt stream: EOFError, UnpicklingError, ...
        raise BundleError(f"{what}: corrupt pickled data ({type(exc).__name__}: {exc})") from None
