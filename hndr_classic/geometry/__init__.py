"""Shared camera geometry: intrinsics and axis conventions, rigid poses, projection,
image sampling, and casadi versions of the projection chain."""
