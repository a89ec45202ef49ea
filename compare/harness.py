"""Run depth methods on bundles and keep the results in ``DIR/results.json``.

Every (bundle, method, config) combination is a :class:`Job`. Each job runs in a
fresh ``multiprocessing`` *spawn* child, which

- gives an honest peak resident memory per method (``ru_maxrss`` of a process that
  did nothing else), and
- survives crashes: a method that segfaults, runs out of memory or raises is
  recorded as failed and the comparison carries on.

After every job ``results.json`` is rewritten atomically, and a re-run skips jobs
whose key (bundle fingerprint, method, request, and the solver's version: the
package version and a digest of the method's source, see :func:`solver_version`)
already finished, so long runs survive interruption and an upgraded solver re-runs
by itself; ``force=True`` re-runs everything. ``workers=N`` / ``scheduler=ADDRESS``
run the jobs on a Dask cluster instead (:mod:`compare.dask_runner`).

Layout of ``DIR``::

    results.json            runs keyed by job id (see :func:`run_record_fields`)
    results/<id>.npz        each run's DepthResult (hndr_classic.result.save_result)
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import re
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hndr_classic.atomic import write_json
from hndr_classic.errors import ConfigError, HndrError

RESULTS_VERSION = 1

#: Status of a run record.
OK, FAILED, UNSUPPORTED = "ok", "failed", "unsupported"

#: Methods that have no configuration: override-based ablations do not apply.
NO_CONFIG_METHODS = frozenset({"zavg"})


@dataclass(frozen=True)
class Job:
    """One method run on one bundle.

    Attributes
    ----------
    bundle : str
        Path of the bundle file.
    bundle_key : str
        Short unique name of the bundle (scene name or file stem).
    method : str
    target : str
        ``"module:function"`` of the run function (taken from the registry in the
        parent, so tests can register methods the child does not know about).
    frames : tuple of int, optional
        Query frames; ``None`` = all.
    preset : str, optional
    overrides : tuple of (str, value)
        Sorted config overrides (ablations).
    seed : int
    device : str, optional
    ablation : str, optional
        Which ablation this run belongs to (``None`` for the main comparison).
    variant : str, optional
        Human-readable ablation setting, e.g. ``"every 4th"`` or ``"K=5"``.
    gt_range_m : (float, float), optional
        True depths the GT metrics count (default 0.15-0.65 m). Not part of the
        cache key: it changes the scoring, not the result, so a cached run is
        re-scored (:meth:`Harness.run`), not re-run.
    """

    bundle: str
    bundle_key: str
    method: str
    target: str
    frames: tuple[int, ...] | None = None
    preset: str | None = None
    overrides: tuple = ()
    seed: int = 0
    device: str | None = None
    ablation: str | None = None
    variant: str | None = None
    gt_range_m: tuple[float, float] | None = None

    def request_dict(self) -> dict:
        """The parts of the request that change the result (the cache key)."""
        return {
            "frames": list(self.frames) if self.frames is not None else None,
            "preset": self.preset,
            "overrides": dict(self.overrides),
            "seed": self.seed,
            "device": self.device,
        }

    def key(self, fingerprint: str, version: str = "") -> str:
        """Cache key: bundle name, method and a hash of the bundle file, the request
        (config preset, overrides, frames, seed, device) and the solver version."""
        payload = json.dumps({"bundle": fingerprint, "method": self.method,
                              "target": self.target, "request": self.request_dict(),
                              "version": version},
                             sort_keys=True, default=str)
        digest = hashlib.sha1(payload.encode()).hexdigest()[:10]
        return f"{self.bundle_key}__{self.method}__{digest}"


def solver_version(target: str, sources: tuple[str, ...] | None = None) -> str:
    """Version of a method's code: the ``hndr`` package version and a digest of the
    source files its results depend on.

    Parameters
    ----------
    target : str
        ``"module:function"``.
    sources : tuple of str, optional
        Modules or packages (all ``.py`` files below them) to digest; default the
        target's module alone.

    Returns
    -------
    version : str
        ``"<package version>+<12 hex digits>"``; editing any of the sources (or
        installing a new release) changes it, so cached results are re-run.
    """
    import importlib.util
    from importlib import metadata

    try:
        pkg = metadata.version("hndr")
    except metadata.PackageNotFoundError:
        pkg = "0"
    h = hashlib.sha1()
    for name in sorted(sources or (target.split(":")[0],)):
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        if spec is None or spec.origin is None:
            h.update(f"{name}:missing".encode())
            continue
        if spec.submodule_search_locations:
            files = sorted(f for d in spec.submodule_search_locations for f in Path(d).rglob("*.py"))
        else:
            files = [Path(spec.origin)]
        for f in files:
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return f"{pkg}+{h.hexdigest()[:12]}"


def bundle_fingerprint(path) -> str:
    """Identity of a bundle file: resolved path, size and modification time.

    A re-rendered bundle gets a new fingerprint, so stale results are not reused.
    """
    p = Path(path).resolve()
    st = p.stat()
    return f"{p}:{st.st_size}:{st.st_mtime_ns}"


def bundle_keys(paths) -> list[str]:
    """Short unique, file-name-safe names for bundles (file stems, de-duplicated)."""
    keys: list[str] = []
    for p in paths:
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(p).stem) or "bundle"
        if stem == "frame_bundle":  # the capture app's name: use the folder instead
            stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(p).resolve().parent.name) or stem
        key, n = stem, 2
        while key in keys:
            key, n = f"{stem}-{n}", n + 1
        keys.append(key)
    return keys


def _peak_rss_mb() -> float:
    """Peak resident set size of this process's address space, MiB.

    Linux: ``VmHWM`` of ``/proc/self/status``. Not ``ru_maxrss``: that survives
    ``exec`` (the kernel keeps the maximum in the signal struct), so a spawn child
    would report the *parent's* peak at fork time.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)


def _reset_peak_rss() -> bool:
    """Reset the peak-RSS mark to the current RSS (Linux >= 4.0); ``False`` if not
    possible, in which case the peak includes everything since the process started."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def execute_job(job: Job, out_npz: str, eval_frames=None, show_progress: bool = False) -> dict:
    """Run one job in this process: load, refine, save, evaluate.

    Parameters
    ----------
    job : Job
    out_npz : str
        Where to save the :class:`~hndr_classic.result.DepthResult`.
    eval_frames : list of int, optional
        Frames for the photometric error (default all, whatever the job used, so
        that ablations are scored on the same footing).
    show_progress : bool
        Let the method draw its own progress bar (on the shared stderr).

    Returns
    -------
    record : dict
        ``status`` plus, on success, the metrics of :func:`run_record_fields`.
    """
    import importlib

    from compare.commands.bundle_tools import evaluate_depth
    from hndr_classic.bundle import load_bundle
    from hndr_classic.result import RefineRequest, save_result

    module, func = job.target.split(":")
    try:
        run = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        return {"status": FAILED, "error": f"cannot load {job.target}: {exc}"}
    bundle = load_bundle(job.bundle, warn=False)
    request = RefineRequest(
        frames=list(job.frames) if job.frames is not None else None,
        preset=job.preset, overrides=dict(job.overrides), seed=job.seed,
        device=job.device, progress=show_progress,
    )
    notes = []
    # The peak while the method runs (the loaded bundle and the interpreter included,
    # which every method needs): reset the mark after loading, read it before scoring.
    peak_reset = _reset_peak_rss()
    rss_before = _peak_rss_mb()
    t0 = time.perf_counter()
    try:
        try:
            result = run(bundle, request)
        except HndrError as exc:
            # Presets are per method: one without the requested preset runs its default
            # (errors name their key first, the project's convention).
            if request.preset is None or not str(exc).startswith("preset:"):
                raise
            notes.append(f"{exc}; ran the method's default config instead")
            request.preset = None
            t0 = time.perf_counter()
            result = run(bundle, request)
    except HndrError as exc:
        # An override the method does not know means the ablation does not apply to it.
        keys = [k for k, _ in job.overrides]
        if job.ablation is not None and (
                isinstance(exc, ConfigError) or any(str(exc).startswith(k) for k in keys)):
            return {"status": UNSUPPORTED, "error": str(exc)}
        raise
    wall = time.perf_counter() - t0
    peak = _peak_rss_mb()  # before evaluation, which is not the method's memory
    save_result(out_npz, result)
    metrics = evaluate_depth(bundle, result.depth, frames=eval_frames,
                             depth_std=getattr(result, "depth_std", None),
                             gt_range_m=job.gt_range_m)
    return {
        "status": OK,
        **metrics,
        "runtime_s": float(result.runtime_s),
        "wall_s": float(wall),
        "peak_rss_mb": float(peak),
        "rss_before_run_mb": float(rss_before),
        "peak_rss_since": "method start" if peak_reset else "process start",
        "config": json.loads(json.dumps(result.config, default=str)),
        "notes": notes,
    }


def _die_with_parent() -> None:
    """Linux: have the kernel kill this child when the parent dies (a killed
    ``hndr compare`` must not leave a solver running)."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def job_record(job: Job, out_npz: str, show_progress: bool = False,
               catch: type[BaseException] = BaseException) -> dict:
    """Run a job and return its record; a failure (any ``catch``) becomes a failed
    record with the reason (and a traceback for anything but an ``HndrError``)."""
    try:
        return execute_job(job, out_npz, show_progress=show_progress)
    except HndrError as exc:
        return {"status": FAILED, "error": str(exc)}
    except catch as exc:  # noqa: BLE001 - reported in the record, never lost
        return {"status": FAILED, "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=8)}


def _child_main(job: Job, out_npz: str, conn, show_progress: bool = False) -> None:
    _die_with_parent()
    conn.send(job_record(job, out_npz, show_progress=show_progress))
    conn.close()


def run_isolated(job: Job, out_npz: str, timeout_s: float | None = None,
                 show_progress: bool = False) -> dict:
    """Run a job in a fresh spawn child and return its record.

    A child that dies without answering (segfault, out-of-memory kill) or exceeds
    ``timeout_s`` gives a ``failed`` record with the reason.
    """
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(job, out_npz, send, show_progress), daemon=True)
    proc.start()
    send.close()
    rec = None
    try:
        if recv.poll(timeout_s):
            rec = recv.recv()
    except EOFError:
        rec = None
    finally:
        proc.join(5 if rec is not None else 0.1)
        if proc.is_alive():
            proc.terminate()
            proc.join(5)
    if rec is None:
        if proc.exitcode is None or proc.exitcode == -15:
            why = f"timed out after {timeout_s:.0f} s" if timeout_s else "did not finish"
        else:
            why = f"child process died (exit code {proc.exitcode})"
        rec = {"status": FAILED, "error": why}
    return rec


def run_record_fields() -> tuple[str, ...]:
    """Fields every successful run record carries (besides the GT metrics)."""
    return ("bundle", "method", "status", "pe_mae", "pe_mse", "runtime_s", "peak_rss_mb",
            "config", "request", "depth_path")


@dataclass
class CompareOptions:
    """What ``hndr compare`` does.

    Attributes
    ----------
    methods : list of str
        Requested methods; unavailable ones are reported, not run.
    preset : str, optional
        Preset passed to every method (``quick`` or ``paper``).
    frames : list of int, optional
        Query frames of the main comparison (``None`` = all).
    seed : int
    device : str, optional
    force : bool
        Re-run finished jobs.
    isolate : bool
        Run each job in a spawn child (honest peak RSS, crash-proof). ``False`` runs
        in-process (peak RSS is then the whole process's high-water mark).
    timeout_s : float, optional
        Per-job limit (isolated runs only).
    progress : bool
    method_overrides : dict
        Per-method config overrides for every run of that method, e.g.
        ``{"neural": {"epochs": 2}}`` (ablations add theirs on top).
    workers : int, optional
        Run the jobs on a Dask LocalCluster of this many worker processes.
    scheduler : str, optional
        Run the jobs on the Dask cluster of this scheduler address.
    gt_range_m : (float, float), optional
        True depths (m) the GT metrics, tables and report count (default 0.15-0.65 m,
        the synthetic scenes' range; ``hndr compare --gt-range``).
    """

    methods: list[str] = field(default_factory=lambda: ["zavg", "classic", "neural"])
    preset: str | None = None
    frames: list[int] | None = None
    seed: int = 0
    device: str | None = None
    force: bool = False
    isolate: bool = True
    timeout_s: float | None = None
    progress: bool = True
    method_overrides: dict = field(default_factory=dict)
    workers: int | None = None
    scheduler: str | None = None
    gt_range_m: tuple[float, float] | None = None


def resolve_methods(names) -> tuple[dict[str, str], dict[str, str]]:
    """Split requested method names into runnable and missing ones.

    Returns
    -------
    runnable : dict
        name -> ``"module:function"`` target.
    missing : dict
        name -> reason it cannot run here.

    Raises
    ------
    HndrError
        For a name that is not in the registry at all.
    """
    from compare import methods as registry

    runnable, missing = {}, {}
    for name in names:
        spec = registry.get_method(name)
        reason = spec.unavailable_reason()
        if reason:
            missing[name] = reason
        else:
            runnable[name] = spec.target
    return runnable, missing


def load_results(out_dir) -> dict:
    """``DIR/results.json`` or a fresh empty structure."""
    path = Path(out_dir) / "results.json"
    if path.exists():
        try:
            data = json.loads(path.read_text())
            if data.get("version") == RESULTS_VERSION and isinstance(data.get("runs"), dict):
                return data
        except (ValueError, AttributeError, RecursionError, OSError):
            # corrupt, not UTF-8 (UnicodeDecodeError is a ValueError), or unreadable:
            # start afresh rather than crash; the file is rewritten atomically
            pass
    return {"version": RESULTS_VERSION, "bundles": {}, "runs": {}, "missing_methods": {}}


def describe_bundle(path) -> dict:
    """The bundle facts the tables and the report need."""
    from hndr_classic.bundle import load_bundle

    with load_bundle(path, warn=False) as b:
        return {
            "path": str(Path(path).resolve()),
            "fingerprint": bundle_fingerprint(path),
            "scene_name": b.scene_name,
            "num_frames": b.num_frames,
            "image_shape": list(b.image_shape),
            "has_gt": b.gt_depth is not None,
            "max_baseline_mm": float(b.baselines_m().max() * 1000.0),
            # the default GT range gives way to the bundle's own where it keeps under
            # half of its true depths (None: the default holds, or no ground truth)
            "gt_range_m": _own_gt_range(b.gt_depth),
        }


def _own_gt_range(gt_depth) -> list[float] | None:
    from hndr_classic.metrics import resolve_gt_range

    if gt_depth is None:
        return None
    lo, hi, own = resolve_gt_range(gt_depth)
    return [lo, hi] if own else None


def _describe_child(paths: list[str], conn) -> None:
    _die_with_parent()
    for p in paths:
        try:
            conn.send(("ok", describe_bundle(p)))
        except HndrError as exc:
            conn.send(("failed", str(exc)))
        except BaseException as exc:  # noqa: BLE001 - reported, never lost
            msg = (str(exc).strip().splitlines() or [""])[0][:200]
            conn.send(("failed", f"{type(exc).__name__}: {msg}"))
    conn.close()


def describe_bundles_isolated(paths, timeout_s: float | None = None) -> list[dict | str]:
    """:func:`describe_bundle` of every path in a spawn child process.

    Validation parses untrusted files; if it crashes (a segfault in a library,
    an out-of-memory kill) only the child dies. The crashing bundle is recorded and
    a fresh child validates the rest.

    Returns
    -------
    outcomes : list of dict or str
        Per path, the bundle info, or the one-line reason it failed validation.
    """
    ctx = mp.get_context("spawn")
    todo = [str(p) for p in paths]
    out: list[dict | str] = []
    while todo:
        recv, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_describe_child, args=(todo, send), daemon=True)
        proc.start()
        send.close()
        got = 0
        try:
            while got < len(todo) and recv.poll(timeout_s):
                status, value = recv.recv()
                out.append(value if status == "ok" else str(value))
                got += 1
        except EOFError:
            pass
        finally:
            proc.join(5 if got == len(todo) else 0.1)
            if proc.is_alive():
                proc.terminate()
                proc.join(5)
        if got < len(todo):  # the child died (or hung) on todo[got]
            code = proc.exitcode
            why = ("timed out" if code in (None, -15) else f"exit code {code}")
            out.append(f"validation crashed ({why})")
            got += 1
        todo = todo[got:]
    return out


class Harness:
    """Runs jobs into one output folder, caching finished ones.

    Parameters
    ----------
    out_dir : path-like
    options : CompareOptions
    """

    def __init__(self, out_dir, options: CompareOptions):
        self.out_dir = Path(out_dir)
        self.options = options
        self.results = load_results(self.out_dir)
        (self.out_dir / "results").mkdir(parents=True, exist_ok=True)
        self._fingerprints: dict[str, str] = {}
        self._versions: dict[str, str] = {}  # target -> solver_version
        self._ran: set[str] = set()  # ids run in this session (--force runs each once)
        self.results.setdefault("main", {})
        self.results.setdefault("ablations", {})
        from hndr_classic.metrics import evaluation_range

        # the report's maps and region tables count the pixels the records' metrics do
        self.results["gt_range_m"] = list(evaluation_range(options.gt_range_m))
        self.results["gt_range_explicit"] = options.gt_range_m is not None

    def save(self) -> None:
        write_json(self.out_dir / "results.json", self.results)

    def add_bundles(self, paths) -> list[str]:
        """Register bundles (validated by loading) and return their keys.

        Raises :class:`HndrError` on the first invalid bundle; see
        :meth:`add_valid_bundles` for a comparison that goes on without it.
        """
        keys = bundle_keys(paths)
        for key, p in zip(keys, paths):
            info = describe_bundle(p)
            self.results["bundles"][key] = info
            self._fingerprints[key] = info["fingerprint"]
        return keys

    def add_valid_bundles(self, paths) -> tuple[list, list[str], dict[str, dict]]:
        """Validate bundles (in a child process when ``options.isolate``), register
        the valid ones and record the others in ``results["failed_bundles"]``.

        Returns
        -------
        paths, keys : lists
            The valid bundles and their keys.
        failed : dict
            ``{key: {"path", "error"}}`` of the bundles that failed validation.
        """
        paths = list(paths)
        keys = bundle_keys(paths)
        if self.options.isolate:
            outcomes = describe_bundles_isolated(paths, self.options.timeout_s)
        else:
            outcomes = []
            for p in paths:
                try:
                    outcomes.append(describe_bundle(p))
                except HndrError as exc:
                    outcomes.append(str(exc))
        failed_all = self.results.setdefault("failed_bundles", {})
        ok_paths, ok_keys, failed = [], [], {}
        for key, p, res in zip(keys, paths, outcomes):
            if isinstance(res, dict):
                self.results["bundles"][key] = res
                self._fingerprints[key] = res["fingerprint"]
                failed_all.pop(key, None)
                ok_paths.append(p)
                ok_keys.append(key)
            else:
                failed[key] = {"path": str(p), "status": FAILED, "error": res}
                failed_all[key] = failed[key]
        return ok_paths, ok_keys, failed

    def version(self, job: Job) -> str:
        """The solver version of a job's method (computed once per target)."""
        if job.target not in self._versions:
            from compare.methods import METHODS

            spec = METHODS.get(job.method)
            sources = spec.sources if spec is not None and spec.target == job.target else None
            self._versions[job.target] = solver_version(job.target, sources)
        return self._versions[job.target]

    def job_id(self, job: Job) -> str:
        return job.key(self._fingerprints[job.bundle_key], self.version(job))

    def is_done(self, job: Job) -> bool:
        rec = self.results["runs"].get(self.job_id(job))
        if rec is None or rec.get("status") not in (OK, UNSUPPORTED):
            return False
        if rec.get("status") == OK and not (self.out_dir / rec["depth_path"]).exists():
            return False
        return True

    def run(self, jobs: list[Job]) -> list[str]:
        """Run (or reuse) every job; return their run ids in order."""
        from hndr_classic.progress import progress_bar

        todo, seen, rescored = [], set(), False
        for j in jobs:  # identical requests (e.g. ablation "all frames" = main) run once
            jid = self.job_id(j)
            if jid in seen:
                continue
            seen.add(jid)
            if (self.options.force and jid not in self._ran) or not self.is_done(j):
                todo.append(j)
            else:
                rescored |= self.rescore(jid)
        if rescored:
            self.save()
        if self.options.workers is not None or self.options.scheduler is not None:
            self._run_dask(todo)
            return [self.job_id(j) for j in jobs]
        bar: Any = progress_bar(todo, desc="compare", unit="run", enable=self.options.progress)
        for k, job in enumerate(bar):
            if hasattr(bar, "set_postfix_str"):
                label = f"{job.bundle_key}: {job.method}"
                if job.variant:
                    label += f" ({job.ablation} {job.variant})"
                bar.set_postfix_str(label)
                # The method's own bar (children share stderr) replaces this line while
                # it runs, so say once, above it, what is running.
                bar.write(f"compare [{k + 1}/{len(todo)}] {label}", file=sys.stderr)
            self._run_one(job)
            self._ran.add(self.job_id(job))
        return [self.job_id(j) for j in jobs]

    def rescore(self, run_id: str) -> bool:
        """Re-score a cached run whose GT metrics counted another range of true
        depths than ``options.gt_range_m`` (the depth file is kept, so only the GT
        metrics are recomputed, not the PE). Runs without GT metrics are left alone.
        Returns whether the record changed (the caller saves ``results.json``)."""
        from compare.commands.bundle_tools import gt_depth_metrics
        from compare.tables import gt_range_m
        from hndr_classic.bundle import load_bundle
        from hndr_classic.metrics import evaluation_range
        from hndr_classic.result import load_depth_file, load_depth_std

        rec = self.results["runs"].get(run_id)
        if rec is None or rec.get("status") != OK or "gt_mae_mm" not in rec:
            return False
        bundle_info = self.results["bundles"].get(rec.get("bundle"))
        if bundle_info is None:
            return False
        # the range asked for, or the default, or the bundle's own where the default
        # keeps under half: what the tables and the report count
        want = gt_range_m(self.results, rec["bundle"])
        had = ((rec["gt_min_depth_m"], rec["gt_max_depth_m"]) if "gt_min_depth_m" in rec
               else evaluation_range(None))   # records written before the range was kept
        if tuple(map(float, had)) == want:
            return False
        depth_path = self.out_dir / rec["depth_path"]
        depth = load_depth_file(depth_path)
        depth_std = load_depth_std(depth_path, depth.shape)
        with load_bundle(bundle_info["path"], warn=False) as bundle:
            rec.update(gt_depth_metrics(bundle, depth, depth_std=depth_std,
                                        gt_range_m=self.options.gt_range_m))
        rec["rescored_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        return True

    def _run_dask(self, todo: list[Job]) -> None:
        from compare import dask_runner

        if not todo:
            return
        client = dask_runner.make_client(self.options.workers, self.options.scheduler)
        try:
            dask_runner.run_jobs(self, todo, client, progress=self.options.progress)
        finally:
            dask_runner.close_client(client)

    def note_retry(self, job: Job, reason: str) -> None:
        """Remember that a job's worker died once (kept in its final record)."""
        self._retries = getattr(self, "_retries", {})
        self._retries[self.job_id(job)] = reason

    def record(self, job: Job, rec: dict, wall_s: float, isolated: bool) -> dict:
        """Store one finished job's record and rewrite ``results.json``."""
        jid = self.job_id(job)
        retry = getattr(self, "_retries", {}).pop(jid, None)
        if retry is not None:
            rec["retried_after"] = retry
        rec.update({
            "bundle": job.bundle_key, "method": job.method, "request": job.request_dict(),
            "solver_version": self.version(job),
            "depth_path": f"results/{jid}.npz" if rec.get("status") == OK else None,
            "isolated": isolated,
            "job_wall_s": wall_s,
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        })
        self.results["runs"][jid] = rec
        self._ran.add(jid)
        self.save()  # after every job: an interrupted run keeps what it finished
        return rec

    def _run_one(self, job: Job) -> dict:
        jid = self.job_id(job)
        out_npz = str(self.out_dir / f"results/{jid}.npz")
        t0 = time.perf_counter()
        if self.options.isolate:
            rec = run_isolated(job, out_npz, self.options.timeout_s,
                               show_progress=self.options.progress)
        else:
            try:
                rec = execute_job(job, out_npz, show_progress=self.options.progress)
            except HndrError as exc:
                rec = {"status": FAILED, "error": str(exc)}
        return self.record(job, rec, time.perf_counter() - t0, self.options.isolate)


def main_jobs(bundle_paths, keys, targets: dict[str, str], options: CompareOptions) -> list[Job]:
    """The main comparison: every runnable method on every bundle."""
    frames = tuple(options.frames) if options.frames is not None else None
    return [
        Job(str(p), k, m, t, frames=frames, preset=options.preset, seed=options.seed,
            device=options.device, gt_range_m=options.gt_range_m,
            overrides=tuple(sorted(options.method_overrides.get(m, {}).items())))
        for p, k in zip(bundle_paths, keys) for m, t in targets.items()
    ]


def view_record(results: dict, run_id: str | None) -> dict | None:
    """The run record a view entry points to (``None`` if absent)."""
    if run_id is None:
        return None
    return results["runs"].get(run_id)


def main_record(results: dict, bundle: str, method: str) -> dict | None:
    """The main-comparison record of ``method`` on ``bundle``, or ``None``."""
    return view_record(results, results.get("main", {}).get(bundle, {}).get(method))
