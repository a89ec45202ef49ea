"""``hndr compare`` and ``hndr demo``."""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

from compare.ablations import parse_ablations, run_ablation
from compare.harness import CompareOptions, Harness, main_jobs, resolve_methods
from hndr_classic.errors import HndrError

DEFAULT_METHODS = "zavg,classic,neural"


def run_compare(bundles, out_dir, options: CompareOptions, ablations=(),
                report: bool = True) -> dict:
    """Run the comparison, write ``results.json``, ``table.md`` and ``report.html``.

    Parameters
    ----------
    bundles : list of path-like
    out_dir : path-like
    options : CompareOptions
    ablations : list of str
        Names from :data:`compare.ablations.ABLATIONS`.
    report : bool
        Also write the HTML report (figures take a few seconds per bundle).

    Returns
    -------
    results : dict
        The content of ``results.json``, plus ``"paths"`` of what was written.
    """
    bundles = [Path(b) for b in bundles]
    for b in bundles:
        if not b.exists():
            raise HndrError(f"{b}: file not found")
    targets, missing = resolve_methods(options.methods)
    for name, why in missing.items():
        warnings.warn(f"method '{name}' skipped: {why}", stacklevel=2)
    if not targets:
        raise HndrError("methods: none of the requested methods can run here ("
                        + "; ".join(f"{m}: {w}" for m, w in missing.items()) + ")")
    harness = Harness(out_dir, options)
    # A bundle that fails validation is recorded as failed; the others still run.
    bundles, keys, failed = harness.add_valid_bundles(bundles)
    for key, rec in failed.items():
        warnings.warn(f"bundle {key} skipped: {rec['error']}", stacklevel=2)
    if not keys:
        harness.save()
        first = next(iter(failed.values()))
        raise HndrError(f"no valid bundle to compare ({first['error']})")
    harness.results["methods"] = list(targets) + [m for m in missing if m not in targets]
    from compare.methods import available_methods

    availability = available_methods()
    # Requested methods that cannot run, and every registered one that cannot either.
    harness.results["missing_methods"] = {
        **missing, **{m: why for m, why in availability.items() if why and m not in missing}}
    harness.results["method_availability"] = {
        m: ("available" if why is None else why) for m, why in availability.items()}
    jobs = main_jobs(bundles, keys, targets, options)
    ids = harness.run(jobs)
    main = harness.results["main"]
    for job, rid in zip(jobs, ids):
        main.setdefault(job.bundle_key, {})[job.method] = rid
    harness.save()
    for name in ablations:
        run_ablation(harness, name, jobs)
    # Runs of other methods from earlier invocations are shown too: score them on
    # this invocation's range of true depths like the rest.
    if any([harness.rescore(rid) for rid in {rid for k in keys for rid in main[k].values()}]):
        harness.save()
    # Only the bundles and ablations of this invocation are shown.
    view = dict(harness.results)
    view["main"] = {k: main[k] for k in keys}
    view["bundles"] = {k: harness.results["bundles"][k] for k in keys}
    view["failed_bundles"] = failed
    view["ablations"] = {a: {k: v for k, v in harness.results["ablations"][a].items()
                             if k in keys} for a in ablations}
    from compare.tables import write_table_md

    paths = {"results": str(Path(out_dir) / "results.json"),
             "table": str(write_table_md(out_dir, view))}
    if report:
        from compare.report import write_report

        paths["report"] = str(write_report(out_dir, view, progress=options.progress))
    view["paths"] = paths
    return view


def _methods_arg(text: str) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    if not names:
        raise HndrError("--methods: empty list")
    return names


def _cmd_compare(args) -> int:
    from compare.harness import describe_bundles_isolated
    from hndr_classic.lidar import parse_frame_spec

    frames = None
    if args.frames:
        # the frame count comes from the first bundle that validates, checked in a
        # child process (a crafted bundle must not take this process down)
        infos = [i for i in describe_bundles_isolated(args.bundles) if isinstance(i, dict)]
        if not infos:
            raise HndrError("no valid bundle to compare (see the errors above)")
        frames = parse_frame_spec(args.frames, infos[0]["num_frames"])
    if args.workers is not None and args.scheduler is not None:
        raise HndrError("--workers/--scheduler: give one, not both")
    if args.in_process and (args.workers is not None or args.scheduler is not None):
        raise HndrError("--in-process: cannot be combined with --workers/--scheduler")
    options = CompareOptions(
        methods=_methods_arg(args.methods), preset=args.preset, frames=frames,
        seed=args.seed, device=args.device, force=args.force,
        isolate=not args.in_process, timeout_s=args.timeout, progress=not args.quiet,
        workers=args.workers, scheduler=args.scheduler,
        gt_range_m=tuple(args.gt_range) if args.gt_range is not None else None,
    )
    t0 = time.perf_counter()
    res = run_compare(args.bundles, args.out, options, parse_ablations(args.ablate),
                      report=not args.no_report)
    _print_summary(res, time.perf_counter() - t0)
    return 0


def _print_summary(res: dict, wall: float) -> None:
    from compare.tables import pe_table

    print("\n".join(pe_table(res)))
    for name, why in (res.get("missing_methods") or {}).items():
        print(f"not run: {name} ({why})")
    for key, path in res["paths"].items():
        print(f"{key}: {path}")
    print(f"done in {wall:.1f} s", file=sys.stderr)


def default_demo_bundle(path, progress: bool = True) -> Path:
    """Render the built-in demo scene (the synthetic tabletop at 1/4 scale).

    Falls back to the small analytic scene of :mod:`compare.tiny_scene` in a checkout
    without the renderer.
    """
    path = Path(path)
    try:
        from hndr_classic.synth import SynthConfig, render_bundle
    except ImportError:
        from compare.tiny_scene import write_tiny_bundle

        warnings.warn("hndr_classic.synth is not available: using the small analytic scene", stacklevel=2)
        return write_tiny_bundle(path, num_frames=16, image_shape=(480, 360),
                                 depth_shape=(256, 192))
    from tqdm.auto import tqdm

    cfg = SynthConfig(scene="tabletop", num_frames=30, scale=4, seed=0)
    with tqdm(total=cfg.num_frames, desc="render", unit="frame", file=sys.stderr,
              leave=False, disable=not progress) as bar:
        render_bundle(cfg, path, progress=lambda i: bar.update(1))
    return path


def _cmd_demo(args) -> int:
    t0 = time.perf_counter()
    out = Path(args.out)
    bundle = out / "tabletop.npz"
    if not bundle.exists() or args.force:
        print(f"demo: rendering the default bundle to {bundle}", file=sys.stderr)
        default_demo_bundle(bundle, progress=not args.quiet)
    available, missing = resolve_methods(["zavg", "classic", "neural"])
    options = CompareOptions(methods=list(available) or ["zavg"], preset="quick",
                             force=args.force, progress=not args.quiet)
    res = run_compare([bundle], out, options)
    res["missing_methods"] = {**missing, **res.get("missing_methods", {})}
    _print_summary(res, time.perf_counter() - t0)
    print(Path(res["paths"]["report"]).resolve())
    return 0


def register(sub) -> None:
    p = sub.add_parser("compare", help="run methods side by side: tables, report, ablations")
    p.add_argument("bundles", nargs="+", metavar="BUNDLE", help="frame_bundle .npz files")
    p.add_argument("--methods", default=DEFAULT_METHODS,
                   help=f"comma-separated methods (default {DEFAULT_METHODS}); "
                        "unavailable ones are reported and skipped")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--force", action="store_true", help="re-run finished entries")
    p.add_argument("--ablate", action="append", default=[], metavar="NAME",
                   help="frames, no-lidar, offsets, patch, presets, poses or all "
                        "(repeatable, or comma-separated)")
    p.add_argument("--preset", default=None, help="method preset: quick, paper or official (neural)")
    p.add_argument("--frames", default=None,
                   help="query frames of the main comparison: all, stride:K, A:B, 1,2,3")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu or cuda (neural)")
    p.add_argument("--timeout", type=float, default=None, help="per-run limit in seconds")
    p.add_argument("--gt-range", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="true depths (m) the ground-truth metrics and the report count "
                        "(default 0.15 0.65); cached runs are re-scored, not re-run")
    p.add_argument("--in-process", action="store_true",
                   help="run methods in this process (faster start; peak RSS less exact)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run the jobs on a Dask LocalCluster of N worker processes "
                        "(per-job logs in OUT/logs)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the jobs on an existing Dask cluster, e.g. tcp://host:8786")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("demo", help="render the default synthetic bundle and compare all methods")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    p.add_argument("--force", action="store_true", help="re-render and re-run")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_demo)
