"""``hndr compare --workers N``: jobs on a real dask.distributed LocalCluster, a worker
killed mid-job, per-job logs, the result cache (resume, solver version in the key)."""

from __future__ import annotations

import json

import pytest

from compare import harness as harness_mod
from compare import methods as registry
from compare.cli import main as cli_main
from compare.commands.compare_cmd import run_compare
from compare.harness import CompareOptions, main_record, solver_version
from compare.methods import MethodSpec
from compare.tiny_scene import write_tiny_bundle
from hndr_classic.result import load_depth_file

pytest.importorskip("distributed")

KILLER = MethodSpec("killer", "compare_fakes:worker_killer", "kills its worker")
KILLONCE = MethodSpec("killonce", "compare_fakes:worker_killer_once", "kills its worker once")
FAKE = MethodSpec("fake", "compare_fakes:fake_solver", "test double of a solver")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return write_tiny_bundle(tmp_path_factory.mktemp("b") / "tiny.npz", num_frames=4,
                             image_shape=(64, 48), depth_shape=(32, 24))


@pytest.fixture
def fakes(monkeypatch, tmp_path):
    methods = dict(registry.METHODS)
    for spec in (KILLER, KILLONCE, FAKE):
        methods[spec.name] = spec
    monkeypatch.setattr(registry, "METHODS", methods)
    (tmp_path / "markers").mkdir()
    monkeypatch.setenv("HNDR_TEST_MARKER_DIR", str(tmp_path / "markers"))
    return methods


def test_two_workers_survive_a_killed_worker(bundle, tmp_path, fakes, capsys):
    out = tmp_path / "cmp"
    rc = cli_main(["compare", str(bundle), "--methods", "zavg,killer,killonce", "--workers", "2",
                   "--out", str(out), "--no-report", "--quiet", "--timeout", "120"])
    assert rc == 0, capsys.readouterr().err
    data = json.loads((out / "results.json").read_text())
    z = main_record(data, "tiny", "zavg")
    assert z["status"] == "ok" and z["attempts"] == 1
    assert load_depth_file(out / z["depth_path"]).shape == (64, 48)
    # Killed on its first attempt, retried once on a fresh worker, then fine.
    once = main_record(data, "tiny", "killonce")
    assert once["status"] == "ok" and once["attempts"] == 2
    assert "KilledWorker" in once["retried_after"]
    assert once["pe_mae"] == pytest.approx(z["pe_mae"], rel=1e-9)  # the same Z_avg
    # Killed twice: recorded as failed with the reason; the others finished.
    k = main_record(data, "tiny", "killer")
    assert k["status"] == "failed" and k["attempts"] == 2
    assert "worker died twice" in k["error"] and "KilledWorker" in k["error"]
    # Per-job logs in the output folder: one section per attempt (dask may also
    # recompute a finished job whose result died with its worker before it was fetched).
    for rec, attempts in ((z, 1), (once, 2), (k, 2)):
        log = (out / rec["log_path"]).read_text()
        assert log.count("=== ") >= attempts and f"tiny / {rec['method']}" in log, log
    assert "failed" in (out / "table.md").read_text()


def test_cache_resumes_and_reruns_on_solver_change(bundle, tmp_path, fakes, monkeypatch):
    opts = CompareOptions(methods=["zavg", "fake"], progress=False, workers=2)
    run_compare([bundle], tmp_path, opts, report=False)
    first = json.loads((tmp_path / "results.json").read_text())
    runs = first["runs"]
    assert {r["status"] for r in runs.values()} == {"ok"} and len(runs) == 2
    assert all(r["solver_version"] for r in runs.values())
    # An interrupted run: the fake's record never made it to results.json.
    fake_id = first["main"]["tiny"]["fake"]
    zavg_id = first["main"]["tiny"]["zavg"]
    del first["runs"][fake_id]
    (tmp_path / "results.json").write_text(json.dumps(first))
    run_compare([bundle], tmp_path, opts, report=False)
    second = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert second[zavg_id]["finished_at"] == runs[zavg_id]["finished_at"]
    assert second[zavg_id]["job_wall_s"] == runs[zavg_id]["job_wall_s"]  # not re-run
    assert second[fake_id]["status"] == "ok"
    # A new solver version is a new key: only that method re-runs (serially here).
    real = solver_version
    monkeypatch.setattr(harness_mod, "solver_version",
                        lambda target, sources=None: real(target, sources)
                        + ("-new" if "fake" in target else ""))
    opts.workers = None
    res = run_compare([bundle], tmp_path, opts, report=False)
    third = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert res["main"]["tiny"]["zavg"] == zavg_id
    new_fake = res["main"]["tiny"]["fake"]
    assert new_fake != fake_id and third[new_fake]["solver_version"].endswith("-new")
    assert third[zavg_id]["job_wall_s"] == runs[zavg_id]["job_wall_s"]


def test_solver_version_follows_the_source(tmp_path, monkeypatch):
    pkg = tmp_path / "fakepkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "solve.py").write_text("def run(b, r):\n    return 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    v1 = solver_version("fakepkg.solve:run", ("fakepkg",))
    assert v1 == solver_version("fakepkg.solve:run", ("fakepkg",))
    (pkg / "solve.py").write_text("def run(b, r):\n    return 2\n")
    v2 = solver_version("fakepkg.solve:run", ("fakepkg",))
    assert v1 != v2 and v1.split("+")[0] == v2.split("+")[0]


def test_cli_flag_errors(bundle, tmp_path, capsys):
    base = ["compare", str(bundle), "--methods", "zavg", "--out", str(tmp_path), "--quiet"]
    assert cli_main(base + ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "give one, not both" in capsys.readouterr().err
    assert cli_main(base + ["--workers", "2", "--in-process"]) == 2
    assert "--in-process" in capsys.readouterr().err
    assert cli_main(base + ["--workers", "0"]) == 2
    assert "--workers: must be at least 1" in capsys.readouterr().err
