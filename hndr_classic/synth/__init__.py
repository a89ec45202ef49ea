"""Synthetic hand-shake bundles with ground truth (see ``docs/synthetic-bundles.md``).

``render_bundle(SynthConfig(scene="relief", scale=4))`` ray casts every frame of a
bundle from its true pose and writes it in the capture app's ``frame_bundle.npz``
format, plus the ground-truth extension keys, so that solvers can be scored.
"""

from hndr_classic.synth.bundle import BundlePlan, plan_bundle, render_bundle, render_true_view
from hndr_classic.synth.config import SynthConfig
from hndr_classic.synth.scenes import get_scene, list_scenes

__all__ = ["SynthConfig", "render_bundle", "list_scenes", "plan_bundle", "BundlePlan",
           "render_true_view", "get_scene"]
