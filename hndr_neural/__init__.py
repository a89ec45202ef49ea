"""hndr_neural: the paper's implicit (coordinate MLP) depth refinement in PyTorch.

Entry point: :func:`hndr_neural.api.refine_neural` (``hndr refine --method neural``).
Configuration: :mod:`hndr_neural.config`; the training step: :mod:`hndr_neural.train`.
"""
