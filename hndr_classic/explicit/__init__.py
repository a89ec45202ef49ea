"""The explicit solver (issue 3): per-pixel depth-offset and confidence fields by
regularised nonlinear least squares, coarse to fine (``hndr refine --method classic``).

Modules: :mod:`.config` (``ClassicConfig``), :mod:`.model` (per-level data term),
:mod:`.solver` (search, Levenberg-Marquardt / IRLS, sparse solves), :mod:`.api`
(``refine_classic``), :mod:`.casadi_ref` (symbolic residuals and the IPOPT reference
path), :mod:`.bench` (``hndr bench classic``), :mod:`.toy` (tiny test bundles).
"""
