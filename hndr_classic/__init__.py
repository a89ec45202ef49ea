"""hndr_classic: shared geometry, bundle I/O, the LiDAR baseline, metrics, synthetic
bundles, and the explicit (least-squares) depth refinement solver.

Conventions used everywhere in this package (see ``docs/conventions.md``):

* Images are portrait, ``(H, W, 3)`` uint8, rows first; pixel ``(u, v)`` means column
  ``u``, row ``v``; integer coordinates are pixel *centres* (OpenCV ``remap``).
* Cameras are OpenCV style: x right, y down, z forward; depth is the z coordinate.
* Poses are 4x4 rigid transforms named ``T_<to>_from_<from>``; points carry their
  frame in the name (``points_ref``, ``points_qry``).
"""

from hndr_classic.errors import BundleError, ConfigError, HndrError

__all__ = ["BundleError", "ConfigError", "HndrError"]
__version__ = "0.1.0"
