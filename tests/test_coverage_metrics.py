"""Metrics that cannot be gamed (issue 13): coverage, missing pixels counted, table
digits and bold, the coverage flag."""

from __future__ import annotations

import json

import numpy as np
import pytest

from compare.cli import main as cli_main
from compare.tables import _bold_best, distinct_digits, gt_table, pe_table, render_table_md
from compare.tiny_scene import write_tiny_bundle
from hndr_classic.bundle import load_bundle
from hndr_classic.lidar import z_avg
from hndr_classic.metrics import evaluation_mask


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return write_tiny_bundle(tmp_path_factory.mktemp("b") / "tiny.npz", num_frames=6)


def _evaluate(capsys, bundle, depth, tmp_path, name):
    path = tmp_path / f"{name}.npy"
    np.save(path, depth.astype(np.float32))
    assert cli_main(["evaluate", str(bundle), str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_nan_map_with_a_true_patch_does_not_win(bundle, tmp_path, capsys):
    with load_bundle(bundle) as b:
        gt = b.gt_depth.astype(np.float32)
        za = z_avg(b)
    patch = np.full(gt.shape, np.nan, np.float32)
    patch[50:60, 40:50] = gt[50:60, 40:50]
    ev_gt = _evaluate(capsys, bundle, gt, tmp_path, "gt")
    ev_z = _evaluate(capsys, bundle, za, tmp_path, "z")
    ev_p = _evaluate(capsys, bundle, patch, tmp_path, "patch")
    assert ev_gt["pe_coverage"] == 1.0 and ev_gt["gt_coverage"] == 1.0
    assert ev_p["pe_coverage"] == pytest.approx(100 / gt.size)
    assert 0 < ev_p["gt_coverage"] < 0.05
    # Holes are Z_avg, counted: the patch map scores Z_avg's error outside the patch.
    m = evaluation_mask(gt)
    own = np.where(np.isfinite(patch), 0.0, np.abs(za.astype(np.float64) - gt))[m] * 1000
    assert ev_p["gt_mae_mm"] == pytest.approx(own.mean(), rel=1e-6)
    assert ev_p["gt_pixels"] == m.sum() and ev_p["gt_mae_mm"] > 0.5 * ev_z["gt_mae_mm"] > 0
    assert ev_p["gt_mae_mm_covered"] == pytest.approx(0.0, abs=1e-6)
    assert ev_p["pe_mae"] > ev_gt["pe_mae"]
    assert ev_p["pe_mae"] == pytest.approx(ev_z["pe_mae"], rel=0.05)


def test_distinct_digits_and_real_winner():
    # Three significant digits would print both as 2.83: more digits separate them.
    assert distinct_digits([2.8312, 2.8346]) == 4
    cells = _bold_best([2.8312, 2.8346, 3.5])
    assert cells == ["**2.831**", "2.835", "3.500"]
    # A tie even at six digits: nobody is bold.
    tie = _bold_best([1.0, 1.0, 2.0])
    assert not any(c.startswith("**") for c in tie)
    # The lowest value is not bold when flagged (low coverage), and the next is not a
    # winner either: a (flagged) method is lower.
    flagged = _bold_best([1.0, 2.0, 3.0], eligible=[False, True, True])
    assert not any(c.startswith("**") for c in flagged)
    assert _bold_best([None, 2.0]) == ["–", "2.00"]


def _results(recs: dict) -> dict:
    runs, main = {}, {"s": {}}
    for m, rec in recs.items():
        runs[m] = {"status": "ok", "runtime_s": 1.0, "peak_rss_mb": 10.0, **rec}
        main["s"][m] = m
    return {"bundles": {"s": {"has_gt": True, "num_frames": 3}}, "main": main,
            "methods": list(recs), "runs": runs, "ablations": {}}


ZAVG = {"pe_mae": 2.8312, "pe_mse": 14.101, "gt_mae_mm": 3.0, "gt_rmse_mm": 4.0,
        "pe_coverage": 1.0, "gt_coverage": 1.0}
CLASSIC = {"pe_mae": 2.8346, "pe_mse": 14.099, "gt_mae_mm": 2.0, "gt_rmse_mm": 3.0,
           "pe_coverage": 1.0, "gt_coverage": 1.0}


def _cells(lines):
    row = [ln for ln in lines if ln.startswith("| s |")][0]
    return [c.strip() for c in row.strip("|").split("|")][1:]


def test_table1_digits_separate_methods_and_bold_the_winner():
    res = _results({"zavg": ZAVG, "classic": CLASSIC})
    assert _cells(pe_table(res)) == ["**2.831**/14.101", "2.835/**14.099**"]
    assert _cells(gt_table(res)) == ["3.00/4.00", "**2.00**/**3.00**"]


def test_tables_flag_low_coverage_and_never_bold_it():
    gamed = {"pe_mae": 1.0, "pe_mse": 2.0, "gt_mae_mm": 0.5, "gt_rmse_mm": 0.6,
             "pe_coverage": 0.5, "gt_coverage": 0.4}
    res = _results({"zavg": ZAVG, "classic": CLASSIC, "gamed": gamed})
    pe = pe_table(res)
    cells = _cells(pe)
    assert cells[2] == "1.000/2.0000 † 50.0 %"
    assert not any("**" in c for c in cells)  # the lowest is flagged: no winner
    assert any(ln.startswith("† coverage below 99 %") for ln in pe)
    gcells = _cells(gt_table(res))
    assert gcells[2] == "0.500/0.600 † 40.0 %" and not any("**" in c for c in gcells)
    text = render_table_md(res)
    assert "## Coverage" in text and "50.0 % / 40.0 % †" in text
    assert "100.0 % / 100.0 % |" in text


def _strip_ground_truth(src, dst):
    """A copy of a bundle without gt_* members, like a real phone capture."""
    import zipfile

    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for item in zi.infolist():
            if not item.filename.startswith("gt_"):
                zo.writestr(item, zi.read(item.filename))
    return dst


def test_bench_classic_without_ground_truth(bundle, tmp_path, capsys):
    from hndr_classic.explicit.bench import main as bench_main

    phone = _strip_ground_truth(bundle, tmp_path / "phone.npz")
    with load_bundle(phone) as b:
        assert b.gt_depth is None
    out = tmp_path / "bench.json"
    assert bench_main([str(phone), "--work-dir", str(tmp_path / "w"), "--threads", "1",
                       "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "mae n/a (no ground truth)" in text
    row = json.loads(out.read_text())["rows"][0]
    assert row["zavg_pe_mse"] > 0 and row["classic_pe_mse"] > 0 and row["wall_s"] > 0
    assert "gt_pe_mse" not in row and row["meets_mae"] is None
    assert row["meets_pe"] in (True, False)


def test_bench_classic_checks_variants_before_synthesising(tmp_path):
    from hndr_classic.explicit.bench import main as bench_main

    work = tmp_path / "w"
    with pytest.raises(SystemExit, match="--variants: choose from"):
        bench_main(["--scenes", "relief", "--work-dir", str(work), "--variants", "refind"])
    assert not list(work.glob("*.npz"))


def test_uncertainty_table_only_for_methods_with_depth_std():
    from compare.tables import uncertainty_table

    res = _results({"zavg": ZAVG, "classic": CLASSIC})
    assert uncertainty_table(res) == [] and "## Uncertainty" not in render_table_md(res)
    with_std = dict(CLASSIC, gt_within_1sigma=0.7012, gt_within_2sigma=0.9461,
                    gt_ause_mm=0.4321, gt_mae_drop20_pct=35.4)
    res = _results({"zavg": ZAVG, "classic": with_std})
    assert _cells(uncertainty_table(res)) == ["\u2013", "0.70 / 0.95 / 0.43 / 35 %"]
    assert "## Uncertainty (`depth_std`)" in render_table_md(res)


def test_bench_evaluate_counts_the_gt_range(bundle, tmp_path):
    """``hndr bench classic --gt-range``: the GT figures are those of the given range."""
    from hndr_classic.explicit.bench import evaluate

    with load_bundle(bundle) as b:
        gt = b.gt_depth.astype(np.float64)
        za = z_avg(b)
    est = tmp_path / "c.npy"
    np.save(est, (gt + 0.002).astype(np.float32))   # 2 mm everywhere
    np.save(str(est) + ".zavg.npy", za)
    inner = evaluation_mask(gt, 0.0, np.inf)
    lo, hi = (float(q) for q in np.quantile(gt[inner], [0.3, 0.9]))
    ev = evaluate(bundle, est, gt_range_m=(lo, hi))
    m = evaluation_mask(gt, lo, hi)
    assert 0 < m.sum() < inner.sum()
    assert ev["classic_gt_mae_mm"] == pytest.approx(2.0, rel=1e-4)
    assert ev["zavg_gt_mae_mm"] == pytest.approx(np.abs(za - gt)[m].mean() * 1e3, rel=1e-6)
    assert (ev["gt_min_depth_m"], ev["gt_max_depth_m"]) == (lo, hi)
    assert ev["zavg_gt_mae_mm"] != pytest.approx(evaluate(bundle, est)["zavg_gt_mae_mm"])
