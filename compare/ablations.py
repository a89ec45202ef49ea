"""The paper's ablations as ``hndr compare --ablate NAME`` (and a few more).

Each ablation is a list of variants; a variant changes either the query frames or
config fields of the method (``RefineRequest.overrides``). A method that rejects an
override (raises :class:`~hndr_classic.errors.ConfigError`) is reported as
*not supported* for that ablation instead of stopping the comparison; the
configuration-free ``zavg`` baseline only takes part in the frame ablation.

============  =====================================================================
``frames``    all frames, every 2nd, 4th, 8th: quality vs runtime per method
``no-lidar``  Z = 1 m constant and alpha = 0 (expect failure in textureless regions)
``offsets``   depth offsets to the phone depth (paper) vs direct depth
``patch``     photometric patch size K in {1, 5, 11, 21}
``presets``   the neural solver's ``official`` (public code), ``paper`` (text), ``quick``
``poses``     stored poses vs learned pose corrections (``refine_poses``)
``brightness`` per-frame brightness gain and offset vs brightness constancy (classic)
``lidar-weight`` the paper's LiDAR weight throughout vs the LiDAR's measured likelihood
              (classic: a final solve, ``lidar_weight_final``; neural: from mid-training
              on, ``lidar_weight``)
============  =====================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from compare.harness import NO_CONFIG_METHODS, UNSUPPORTED, Harness, Job
from hndr_classic.errors import HndrError


@dataclass(frozen=True)
class Variant:
    """One setting of an ablation.

    Attributes
    ----------
    label : str
        Shown in tables and plots.
    stride : int, optional
        Use every ``stride``-th frame (frame ablation); ``None`` keeps the main
        comparison's frames.
    overrides : tuple of (str, value)
        Config overrides.
    x : float, optional
        Position on the plot's x axis (patch size); frame ablations plot runtime.
    preset : str, optional
        Method preset of this variant; ``None`` keeps the main comparison's.
    per_method : tuple of (method, overrides)
        Config overrides for one method only (the same idea under each solver's own
        key), applied after ``overrides``.
    """

    label: str
    stride: int | None = None
    overrides: tuple = ()
    x: float | None = None
    preset: str | None = None
    per_method: tuple = ()


@dataclass(frozen=True)
class Ablation:
    name: str
    title: str
    variants: tuple[Variant, ...]
    uses_config: bool
    expectation: str


ABLATIONS: dict[str, Ablation] = {
    a.name: a
    for a in [
        Ablation(
            "frames", "Frame count: quality vs runtime",
            (Variant("all", 1, x=1), Variant("every 2nd", 2, x=2),
             Variant("every 4th", 4, x=4), Variant("every 8th", 8, x=8)),
            uses_config=False,
            expectation="The paper: skipping every other frame keeps most detail.",
        ),
        Ablation(
            "no-lidar", "No LiDAR: Z = 1 m constant, alpha = 0",
            (Variant("with LiDAR"),
             Variant("no LiDAR", overrides=(("alpha", 0.0), ("lidar_init", "constant_1m")))),
            uses_config=True,
            expectation="The paper: textureless regions fail, textured ones survive.",
        ),
        Ablation(
            "offsets", "Depth offsets vs direct depth",
            (Variant("offsets"), Variant("direct depth", overrides=(("use_offsets", False),))),
            uses_config=True,
            expectation="The paper: direct depth falls into false matches on repetitive texture.",
        ),
        Ablation(
            "patch", "Patch size K",
            tuple(Variant(f"K={k}", overrides=(("patch_size", k),), x=k) for k in (1, 5, 11, 21)),
            uses_config=True,
            expectation="Larger patches trade detail for robustness in weak texture.",
        ),
        Ablation(
            "presets", "Neural presets: public code vs paper text vs quick",
            tuple(Variant(name, preset=name) for name in ("official", "paper", "quick")),
            uses_config=True,
            expectation="official = the public code element by element; paper = the text "
                        "where they differ; quick = a short schedule (docs/neural-solver.md).",
        ),
        Ablation(
            "poses", "Stored poses vs refined poses",
            # explicit on both sides: refine_poses is on by default for classic
            # and off for the neural presets
            (Variant("stored poses", overrides=(("refine_poses", False),)),
             Variant("refined poses", overrides=(("refine_poses", True),))),
            uses_config=True,
            expectation="With tracking error, refined (classic) or learned (neural) pose "
                        "corrections should lower the ground-truth error; with exact poses "
                        "they should change little.",
        ),
        Ablation(
            "brightness", "Per-frame brightness vs brightness constancy",
            # the explicit solver's `brightness` model; the MLP has none and is
            # reported as not supported
            (Variant("brightness constancy", overrides=(("brightness", "none"),)),
             Variant("per-frame gain and offset", overrides=(("brightness", "affine"),))),
            uses_config=True,
            expectation="Frames at one exposure: the two should agree to a percent or so; "
                        "frames whose exposure differs (auto-exposure, flicker) break "
                        "brightness constancy's pose steps (docs/explicit-solver.md).",
        ),
        Ablation(
            "support", "Fixed patch weights vs adaptive support",
            # the MLP's patch loss; the explicit solver has no such key and is
            # reported as not supported
            (Variant("fixed", overrides=(("support", "fixed"),)),
             Variant("adaptive", overrides=(("support", "adaptive"),))),
            uses_config=True,
            expectation="Fixed patches centred on a background pixel beside a textured "
                        "foreground match at the foreground's disparity, so edges move "
                        "outward (negative error on the background side); adaptive support "
                        "weights the pixels that look like the centre (docs/neural-solver.md).",
        ),
        Ablation(
            "windows", "Centred vs shiftable patch windows",
            # the MLP's patch loss (train.windows); the explicit solver's plane sweep
            # has the same choice as the size of its minimum filter over patch centres
            (Variant("centred",
                     per_method=(("classic", (("search_shift_px", 1),)),
                                 ("neural", (("windows", "centred"),)))),
             Variant("shiftable",
                     per_method=(("classic", (("search_shift_px", 3),)),
                                 ("neural", (("windows", "shiftable"),))))),
            uses_config=True,
            expectation="A background pixel beside a depth edge takes the foreground's "
                        "depth when its patch reaches across the edge; a window shifted "
                        "to its own side does not, so the background side's error and "
                        "the mean error fall (docs/neural-solver.md).",
        ),
        Ablation(
            "lidar-weight", "Paper's LiDAR weight vs the LiDAR's measured likelihood",
            # each solver under its own key: the explicit solver's final stage, the
            # MLP's per-sample weight from mid-training on
            (Variant("alpha throughout",
                     per_method=(("classic", (("lidar_weight_final", "alpha"),)),
                                 ("neural", (("lidar_weight", "alpha"),)))),
             Variant("measured likelihood",
                     per_method=(("classic", (("lidar_weight_final", "measured"),)),
                                 ("neural", (("lidar_weight", "measured"),))))),
            uses_config=True,
            expectation="Where the images resolve the depth (depth edges, full resolution) "
                        "the two agree; where they barely do (millimetre relief at 480x360) "
                        "the measured weight keeps the depth with the phone depth instead of "
                        "photometric noise (docs/explicit-solver.md).",
        ),
    ]
}


def parse_ablations(values) -> list[str]:
    """``--ablate`` values (repeatable, comma-separated, or ``all``) -> names."""
    names: list[str] = []
    for v in values or []:
        for part in str(v).split(","):
            part = part.strip()
            if not part:
                continue
            if part == "all":
                names.extend(n for n in ABLATIONS if n not in names)
                continue
            if part not in ABLATIONS:
                raise HndrError(
                    f"--ablate: unknown '{part}' (choose from {', '.join(ABLATIONS)}, all)"
                )
            if part not in names:
                names.append(part)
    return names


def variant_job(base: Job, ablation: Ablation, variant: Variant, num_frames: int) -> Job:
    """The job of one variant, derived from the main comparison's job."""
    frames = base.frames
    if variant.stride is not None:
        frames = None if variant.stride == 1 else tuple(range(0, num_frames, variant.stride))
    own = dict(dict(variant.per_method).get(base.method, ()))
    overrides = tuple(sorted((dict(base.overrides) | dict(variant.overrides) | own).items()))
    preset = variant.preset if variant.preset is not None else base.preset
    return replace(base, frames=frames, overrides=overrides, ablation=ablation.name,
                   variant=variant.label, preset=preset)


def run_ablation(harness: Harness, name: str, main_jobs: list[Job]) -> None:
    """Run one ablation for every (bundle, method) of the main comparison and record
    its view ``results["ablations"][name][bundle][method][variant] = run id``."""
    ablation = ABLATIONS[name]
    view = harness.results["ablations"].setdefault(name, {})
    jobs, slots = [], []
    for base in main_jobs:
        n = harness.results["bundles"][base.bundle_key]["num_frames"]
        per_method = view.setdefault(base.bundle_key, {}).setdefault(base.method, {})
        for variant in ablation.variants:
            if ablation.uses_config and base.method in NO_CONFIG_METHODS:
                rid = f"{base.bundle_key}__{base.method}__noconfig"
                harness.results["runs"][rid] = {
                    "bundle": base.bundle_key, "method": base.method, "status": UNSUPPORTED,
                    "error": f"{base.method} has no configuration to ablate",
                }
                per_method[variant.label] = rid
                continue
            jobs.append(variant_job(base, ablation, variant, n))
            slots.append((per_method, variant.label))
    ids = harness.run(jobs)
    for (per_method, label), rid in zip(slots, ids):
        per_method[label] = rid
    harness.save()
