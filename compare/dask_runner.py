"""Run ``hndr compare`` jobs on a Dask cluster (``--workers N`` / ``--scheduler ADDRESS``).

The engine is ``dask.distributed``: a :class:`distributed.LocalCluster` of ``N``
single-threaded worker processes, or an existing cluster (``dask scheduler`` /
``dask worker``, dask-jobqueue on Slurm; see docs/comparison.md). Each job still runs
in a fresh process of its own, started by the worker (``python -m
compare.dask_runner``), so that

- its peak RSS is its own, as in the serial harness;
- its output goes to a per-job log, ``DIR/logs/<run id>.log``;
- a method that crashes is a failed record (with its exit code), not a dead worker.

A *worker* that dies mid-job (killed, out of memory) costs only that job: the
scheduler reports it (``KilledWorker``), the job is submitted once more, and a second
death records it as failed with the reason. For this to mean exactly one retry the
scheduler must not retry on its own: the LocalCluster is started with
``distributed.scheduler.allowed-failures = 0``; start an external scheduler with
``DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES=0`` too (with dask's default of 3 it
retries that many times itself before this module's one retry).

Results are collected as jobs finish and ``results.json`` is rewritten after each, so
an interrupted run resumes where it stopped (the harness skips finished keys). The
output folder and the bundles must be on a filesystem the workers see.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from hndr_classic.atomic import write_json
from hndr_classic.errors import HndrError

#: Status of a job whose worker died twice.
FAILED = "failed"


def job_to_dict(job) -> dict:
    """A JSON-ready form of a :class:`compare.harness.Job`."""
    d = asdict(job)
    d["frames"] = list(job.frames) if job.frames is not None else None
    d["overrides"] = [list(kv) for kv in job.overrides]
    return d


def job_from_dict(d: dict):
    """Inverse of :func:`job_to_dict`."""
    from compare.harness import Job

    d = dict(d)
    d["frames"] = tuple(d["frames"]) if d["frames"] is not None else None
    d["overrides"] = tuple(tuple(kv) for kv in d["overrides"])
    if d.get("gt_range_m") is not None:
        d["gt_range_m"] = tuple(d["gt_range_m"])
    return Job(**d)


def _child_env() -> dict:
    """The worker's environment, with its ``sys.path`` on ``PYTHONPATH`` so the job
    process imports the same modules (as a multiprocessing spawn child would)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    env.setdefault("MPLBACKEND", "Agg")
    return env


def run_job_process(job_dict: dict, out_npz: str, log_path: str,
                    timeout_s: float | None = None) -> dict:
    """Run one job in a fresh Python process; return its run record.

    This is the Dask task (it runs inside a worker). The process writes its record
    to ``<out_npz>.record.json``; stdout and stderr go to ``log_path`` (appended, one
    section per attempt).

    Returns
    -------
    record : dict
        ``status`` ``ok`` / ``unsupported`` / ``failed`` and the metrics of
        :func:`compare.harness.execute_job`, plus ``worker_pid`` and ``log_path``.
    """
    rec_path = Path(out_npz + ".record.json")
    rec_path.unlink(missing_ok=True)
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "compare.dask_runner", "--_job", json.dumps(job_dict),
           out_npz, str(rec_path)]
    with open(log_path, "a") as log:
        log.write(f"=== {time.strftime('%Y-%m-%dT%H:%M:%S')} worker pid {os.getpid()}: "
                  f"{job_dict['bundle_key']} / {job_dict['method']}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_child_env(),
                                stdin=subprocess.DEVNULL)
        try:
            code = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return {"status": FAILED, "error": f"timed out after {timeout_s:.0f} s",
                    "worker_pid": os.getpid()}
    rec = None
    if rec_path.exists():
        try:
            rec = json.loads(rec_path.read_text())
        except json.JSONDecodeError:
            rec = None
        rec_path.unlink(missing_ok=True)
    if rec is None:
        rec = {"status": FAILED, "error": f"job process died (exit code {code})"}
    rec["worker_pid"] = os.getpid()
    return rec


def _job_main(job_json: str, out_npz: str, rec_path: str) -> int:
    """Entry point of the job process: run, write the record atomically."""
    from compare.harness import _die_with_parent, job_record

    _die_with_parent()  # a killed worker must not leave its solver running
    job = job_from_dict(json.loads(job_json))
    write_json(rec_path, job_record(job, out_npz, catch=Exception))
    return 0


def make_client(workers: int | None = None, scheduler: str | None = None):
    """A ``distributed.Client`` on a new LocalCluster or an existing scheduler.

    Parameters
    ----------
    workers : int, optional
        Start a LocalCluster of this many single-threaded worker processes.
    scheduler : str, optional
        Address of a running scheduler, e.g. ``tcp://10.0.0.5:8786``.

    Raises
    ------
    HndrError
        If dask.distributed is not installed, both or neither are given, or the
        scheduler cannot be reached.
    """
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError:
        raise HndrError("--workers/--scheduler: needs dask.distributed "
                        "(pip install 'hndr[cluster]')") from None
    if (workers is None) == (scheduler is None):
        raise HndrError("--workers/--scheduler: give exactly one")
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise HndrError(f"--scheduler: cannot connect to {scheduler} ({exc})") from None
    if workers is None or workers < 1:
        raise HndrError(f"--workers: must be at least 1, got {workers}")
    # One retry is ours (see the module docstring); the scheduler must not retry.
    # Saturation 1.0: a worker holds only the job it runs, so a worker's death costs
    # that job alone (a queued job lost with it would be counted as killed too).
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
    return Client(cluster)


def close_client(client) -> None:
    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


def run_jobs(harness, jobs: list, client, progress: bool = True) -> None:
    """Run ``jobs`` (not yet finished ones only) on ``client``, recording each.

    Parameters
    ----------
    harness : compare.harness.Harness
        Keeps ``results.json``; its ``record`` method stores one finished job.
    jobs : list of Job
    client : distributed.Client
    progress : bool
        A progress bar over jobs with done / running / failed counts.
    """
    from distributed import wait
    from distributed.client import FutureCancelledError

    from hndr_classic.progress import progress_bar

    out_dir = Path(harness.out_dir)
    timeout_s = harness.options.timeout_s
    pending: dict = {}  # future -> (job, attempt, t0)

    def submit(job, attempt: int) -> None:
        jid = harness.job_id(job)
        fut = client.submit(run_job_process, job_to_dict(job), str(out_dir / f"results/{jid}.npz"),
                            str(out_dir / "logs" / f"{jid}.log"), timeout_s,
                            key=f"hndr-{jid}-try{attempt}-{time.time_ns()}", pure=False)
        pending[fut] = (job, attempt, time.perf_counter())

    for job in jobs:
        submit(job, 1)
    bar: Any = progress_bar(iter(()), desc="compare", unit="job", enable=progress,
                            total=len(jobs))
    done = failed = 0
    try:
        while pending:
            try:
                finished, _ = wait(list(pending), timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:  # nothing finished in this half second
                finished = set()
            for fut in finished:
                job, attempt, t0 = pending.pop(fut)
                try:
                    rec = fut.result()
                except (FutureCancelledError, Exception) as exc:  # noqa: BLE001
                    reason = f"{type(exc).__name__}: {exc}"
                    if attempt == 1:
                        # The worker died (or the task was lost): try once more.
                        submit(job, 2)
                        harness.note_retry(job, reason)
                        continue
                    rec = {"status": FAILED,
                           "error": f"worker died twice (last: {reason})"}
                rec["attempts"] = attempt
                rec["log_path"] = f"logs/{harness.job_id(job)}.log"
                harness.record(job, rec, time.perf_counter() - t0, isolated=True)
                done += 1
                failed += rec.get("status") == FAILED
                if hasattr(bar, "update"):
                    bar.update(1)
            if hasattr(bar, "set_postfix_str"):
                try:
                    running = sum(len(v) for v in client.processing().values())
                except Exception:  # noqa: BLE001 - the count is cosmetic
                    running = len(pending)
                bar.set_postfix_str(f"done {done}, running {running}, failed {failed}")
    finally:
        for fut in pending:
            fut.cancel()
        if hasattr(bar, "close"):
            bar.close()


def main(argv: list[str]) -> int:
    if argv and argv[0] == "--_job":
        return _job_main(*argv[1:4])
    print("usage: python -m compare.dask_runner --_job JOB_JSON OUT_NPZ RECORD_JSON",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
