"""Registry of depth methods under the common contract of
:mod:`hndr_classic.result`: ``run(bundle, RefineRequest) -> DepthResult``.

Methods are imported lazily so that a missing optional dependency (PyTorch for
``neural``) only disables that method, with a reason the user can act on.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from collections.abc import Callable

from hndr_classic.errors import HndrError


@dataclass(frozen=True)
class MethodSpec:
    """A depth method.

    Attributes
    ----------
    name : str
        CLI name (``--method NAME``).
    target : str
        ``"module:function"`` of the run function.
    description : str
    requires : tuple of str
        Importable modules the method needs (checked before running).
    sources : tuple of str, optional
        Modules / packages whose source the method's results depend on: their digest
        is part of the comparison cache key (:func:`compare.harness.solver_version`),
        so editing or upgrading them re-runs cached results. Default: the target's
        module.
    takes : tuple of str, optional
        The ``hndr refine`` options the method reads (of :data:`REFINE_OPTIONS`);
        ``None`` = all. Others are refused (:meth:`check_options`) rather than
        silently ignored.
    """

    name: str
    target: str
    description: str
    requires: tuple[str, ...] = ()
    takes: tuple[str, ...] | None = None
    sources: tuple[str, ...] | None = None

    def check_options(self, given) -> None:
        """Refuse request options the method does not read.

        Parameters
        ----------
        given : iterable of str
            Names from :data:`REFINE_OPTIONS` the user set.

        Raises
        ------
        HndrError
            One line naming the first refused option and what the method takes.
        """
        if self.takes is None:
            return
        for opt in given:
            if opt not in self.takes:
                takes = ", ".join(f"--{t.replace('_', '-')}" for t in self.takes) or "none"
                raise HndrError(f"--{opt.replace('_', '-')}: method '{self.name}' does not take "
                                f"this option (it takes: {takes})")

    def unavailable_reason(self) -> str | None:
        """``None`` if the method can run here, else why not."""
        for mod in self.requires:
            try:
                importlib.import_module(mod)
            except ImportError:
                return f"needs the '{mod}' package (pip install 'hndr[neural]')"
        module = self.target.split(":")[0]
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name and module.startswith(exc.name):
                return f"not built in this checkout ({module} missing)"
            raise
        return None

    def load(self) -> Callable:
        reason = self.unavailable_reason()
        if reason:
            raise HndrError(f"method '{self.name}' is unavailable: {reason}")
        module, func = self.target.split(":")
        return getattr(importlib.import_module(module), func)


#: Shared code every method's cached record depends on: bundle reading, geometry,
#: results, and the metrics and photometric error the record holds.
_SHARED = ("hndr_classic.bundle", "hndr_classic.geometry", "hndr_classic.result",
           "hndr_classic.lidar", "hndr_classic.metrics", "hndr_classic.photometric")

#: Request options of ``hndr refine`` a method may or may not read.
REFINE_OPTIONS = ("frames", "config", "preset", "device", "seed", "resume", "work_dir")

METHODS: dict[str, MethodSpec] = {
    spec.name: spec
    for spec in [
        MethodSpec("zavg", "hndr_classic.lidar:refine_zavg",
                   "LiDAR baseline: all phone depth maps reprojected, averaged, upsampled",
                   takes=("frames",), sources=_SHARED),
        MethodSpec("classic", "hndr_classic.explicit.api:refine_classic",
                   "explicit depth-offset + confidence fields, regularised least squares",
                   takes=("frames", "config", "preset"),
                   sources=_SHARED + ("hndr_classic.explicit",)),
        MethodSpec("neural", "hndr_neural.api:refine_neural",
                   "the paper's implicit coordinate MLP (PyTorch)", requires=("torch",),
                   sources=_SHARED + ("hndr_neural",)),
    ]
}


def get_method(name: str) -> MethodSpec:
    """Look up a method by name, with a clear error listing the known ones."""
    if name not in METHODS:
        raise HndrError(f"method: unknown '{name}' (choose from {', '.join(METHODS)})")
    return METHODS[name]


def available_methods() -> dict[str, str | None]:
    """Every method name mapped to ``None`` (available) or the reason it is not."""
    return {name: spec.unavailable_reason() for name, spec in METHODS.items()}
