"""``hndr bench neural`` and the GPU check script run and report JSON."""

import json

import pytest

torch = pytest.importorskip("torch")


def test_bench_neural_lowres_json(capsys):
    from hndr_neural.bench import main

    assert main(["--frames", "3", "--no-full", "--json", "--threads", "1"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["lowres_shape"] == [480, 360]
    assert res["lowres_steps"] == 2 and res["lowres_epoch_s"] > 0


def test_bench_registered_in_cli():
    from compare.cli import build_parser

    args = build_parser().parse_args(["bench", "neural", "--frames", "3"])
    assert args.bench == "neural"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU report")
def test_gpu_check_without_cuda_prints_one_json_line(capsys):
    from hndr_neural.gpu_check import main

    assert main([]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    res = json.loads(lines[0])
    assert res["ok"] is False and res["cuda_available"] is False


def test_bench_compare_reports_interleaved_ratios(capsys):
    """``--compare``: one entry per preset, the first's ratio 1, the others' ratio
    their epoch estimate over the first's, and the epoch built from its parts."""
    from hndr_neural.bench import main

    assert main(["--compare", "paper,official", "--frames", "3", "--rounds", "1",
                 "--steps", "1", "--json", "--refine-poses"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(res["presets"]) == ["paper", "official"]
    p, o = res["presets"]["paper"], res["presets"]["official"]
    assert p["ratio"] == 1.0 and p["paired_ratio"] == 1.0
    assert o["ratio"] == pytest.approx(o["epoch_s"] / p["epoch_s"])
    # one round: its paired ratio is that round's, which is the medians' ratio
    assert o["paired_ratio"] == pytest.approx(o["ratio"])
    assert o["paired_ratio_iqr"] == pytest.approx([o["paired_ratio"]] * 2)
    for r in (p, o):
        assert r["step_s"] > 0 and r["epoch_pass_s"] > 0
        assert r["epoch_s"] == pytest.approx(2 * r["step_s"] + r["epoch_pass_s"])


def test_bench_compare_rejects_bad_arguments():
    from hndr_classic.errors import HndrError
    from hndr_neural.bench import main

    with pytest.raises(HndrError, match="compare"):
        main(["--compare", ",", "--frames", "3"])


def test_epoch_vs_commit_script_times_an_exported_commit(tmp_path, capsys):
    """compare/scripts/neural_epoch_vs_commit.py: the base commit's hndr_neural is
    exported, imported under another name (not today's module) and timed beside
    today's presets; the JSON holds both frame counts with the base's ratio 1."""
    import importlib.util
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    if shutil.which("git") is None or subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    spec = importlib.util.spec_from_file_location(
        "epoch_vs_commit", root / "compare" / "scripts" / "neural_epoch_vs_commit.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "evc.json"
    try:
        assert mod.main(["--base", "HEAD", "--rounds", "1", "--steps", "1",
                         "--presets", "paper", "--json", str(out)]) == 0
        base_mod = sys.modules["hndr_neural_base.train"]
        assert "hndr_neural_base" in base_mod.__file__ and "hndr_neural/" not in base_mod.__file__
    finally:
        for name in [m for m in sys.modules if m.startswith("hndr_neural_base")]:
            del sys.modules[name]
    res = json.loads(out.read_text())
    assert set(res["frames"]) == {"30", "120"}
    for rows in res["frames"].values():
        assert rows["HEAD:paper"]["ratio"] == 1.0
        assert rows["paper"]["step_s"] > 0 and rows["paper"]["ratio"] > 0
    assert "against HEAD:paper" in capsys.readouterr().out


def _load_script(name: str):
    """``compare/scripts/<name>.py`` as a module (the scripts are not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "compare" / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_step_variants_script_times_each_variant(tmp_path, capsys):
    """compare/scripts/neural_step_variants.py: one trainer per variant (its override
    in effect), a step time each, the first variant the baseline (ratio 1)."""
    from compare.tiny_scene import write_tiny_bundle

    mod = _load_script("neural_step_variants")
    assert mod.parse_variant("windows=shiftable, robust_scale=8,refine_poses=false") == {
        "windows": "shiftable", "robust_scale": 8, "refine_poses": False}
    with pytest.raises(SystemExit, match="key=value"):
        mod.parse_variant("windows")
    b = write_tiny_bundle(tmp_path / "tiny.npz", num_frames=4)
    assert mod.main([str(b), "--variant", "windows=centred", "--variant", "windows=shiftable",
                     "--rounds", "2", "--steps", "1", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if "ratio" in ln]
    assert len(lines) == 2 and "ratio 1.000" in lines[0] and "windows=shiftable" in lines[1]
    with pytest.raises(SystemExit, match="train.windows"):   # a bad override: one line
        mod.main([str(b), "--variant", "windows=sliding", "--rounds", "1", "--steps", "1"])


def test_edge_cost_landscape_script_prints_the_cost_curve(tmp_path, capsys):
    """compare/scripts/edge_cost_landscape.py on the tiny box scene (exact stored
    poses): one line per band and window kind, the cost 1 at the truth by
    construction, and on the box's foreground side the phone depth's blurred value
    costs more than the truth (the loss separates them there); a result without
    poses ends in one line."""
    import numpy as np

    from compare.tiny_scene import write_tiny_bundle

    mod = _load_script("edge_cost_landscape")
    b = write_tiny_bundle(tmp_path / "tiny.npz", num_frames=6)
    assert mod.main([str(b), "--samples", "200"]) == 0
    rows = [ln.split() for ln in capsys.readouterr().out.splitlines()[1:]]
    assert rows and all(len(r) == 4 + 7 for r in rows)   # side, band, n=, kind, 7 steps
    at_truth, at_zavg = list(mod.STEPS).index(0.0), list(mod.STEPS).index(1.0)
    assert all(float(r[4 + at_truth]) == 1.0 for r in rows)
    fg = [r for r in rows if r[0] == "foreground" and r[3] == "shiftable"]
    assert fg and max(float(r[4 + at_zavg]) for r in fg) > 1.05
    bad = tmp_path / "no_poses.npz"
    np.savez(bad, depth=np.zeros((4, 4), np.float32))
    with pytest.raises(SystemExit, match="no T_qry_from_ref"):
        mod.main([str(b), str(bad)])
