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
    assert p["ratio"] == 1.0
    assert o["ratio"] == pytest.approx(o["epoch_s"] / p["epoch_s"])
    for r in (p, o):
        assert r["step_s"] > 0 and r["epoch_pass_s"] > 0
        assert r["epoch_s"] == pytest.approx(2 * r["step_s"] + r["epoch_pass_s"])


def test_bench_compare_rejects_bad_arguments():
    from hndr_classic.errors import HndrError
    from hndr_neural.bench import main

    with pytest.raises(HndrError, match="compare"):
        main(["--compare", ",", "--frames", "3"])
