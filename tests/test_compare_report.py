"""The report: region analysis, tables, ablations, and a real browser rendering."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from compare import methods as registry
from compare.ablations import ABLATIONS, parse_ablations
from compare.commands.compare_cmd import run_compare
from compare.harness import CompareOptions
from compare.methods import MethodSpec
from compare.report import depth_edge_mask, disagreement_sentences, region_stats, texture_mask
from compare.tables import _bold_best, ablation_rows
from compare.tiny_scene import write_tiny_bundle
from hndr_classic.errors import HndrError

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def ablated(tmp_path_factory):
    """zavg + the fake solver with the patch and no-lidar ablations."""
    mp = pytest.MonkeyPatch()
    methods = dict(registry.METHODS)
    methods["fake"] = MethodSpec("fake", "compare_fakes:fake_solver", "test double")
    mp.setattr(registry, "METHODS", methods)
    root = tmp_path_factory.mktemp("abl")
    bundle = write_tiny_bundle(root / "tiny.npz", num_frames=9)
    try:
        # In-process keeps this test fast; isolation is covered in test_compare_harness.
        res = run_compare([bundle], root / "out", CompareOptions(
            methods=["zavg", "fake"], isolate=False, progress=False),
            ablations=["patch", "no-lidar", "frames"])
    finally:
        mp.undo()
    return root / "out", res


def test_texture_mask_separates_flat_from_textured():
    rng = np.random.default_rng(0)
    img = np.full((40, 60, 3), 128, np.uint8)
    xx = np.arange(30)
    img[:, 30:] = (128 + 60 * np.sin(xx / 2.0))[None, :, None].astype(np.uint8)
    img = np.clip(img + rng.normal(0, 0.5, img.shape), 0, 255).astype(np.uint8)
    m = texture_mask(img)
    assert m[:, 34:56].mean() > 0.9
    assert m[:, :26].mean() < 0.01


def test_depth_edge_mask_marks_a_step_only():
    d = np.full((50, 50), 0.4)
    d[:, 25:] = 0.3
    d += np.linspace(0, 0.002, 50)[None, :]  # a gentle slant is not an edge
    m = depth_edge_mask(d, radius=2)
    assert m[:, 23:27].all()
    assert not m[:, :20].any() and not m[:, 30:].any()


def test_region_stats_and_sentences():
    diff = np.ones((10, 10))
    diff[:, :5] = 5.0
    textured = np.zeros((10, 10), bool)
    textured[:, 5:] = True
    near = np.zeros((10, 10), bool)
    st = region_stats({"|a - b|": diff}, {"textured": textured, "textureless": ~textured,
                                          "near edges": near, "away from edges": ~near})
    assert st["|a - b|"]["textureless"] == 5.0 and st["|a - b|"]["textured"] == 1.0
    assert st["|a - b|"]["near edges"] is None
    assert st["_fraction"]["textured"] == 0.5
    text = " ".join(disagreement_sentences(st, ("a", "b"), has_gt=False))
    assert "disagree more on textureless" in text


def test_bold_best_and_parse_ablations():
    assert _bold_best([2.0, 1.0, None]) == ["2.00", "**1.00**", "–"]
    assert _bold_best([1.0]) == ["1.00"]  # a single method is not "best"
    assert parse_ablations(["frames,patch", "patch"]) == ["frames", "patch"]
    assert parse_ablations(["all"]) == list(ABLATIONS)
    with pytest.raises(HndrError, match="unknown 'x'"):
        parse_ablations(["x"])


def test_ablations_report_unsupported_instead_of_crashing(ablated):
    out, res = ablated
    rows = {(r["method"], r["variant"]): r["record"] for r in ablation_rows(res, "no-lidar")}
    assert rows[("fake", "with LiDAR")]["status"] == "ok"
    assert rows[("fake", "no LiDAR")]["status"] == "unsupported"
    assert rows[("zavg", "no LiDAR")]["status"] == "unsupported"
    patch = {r["variant"]: r["record"] for r in ablation_rows(res, "patch")
             if r["method"] == "fake"}
    assert set(patch) == {"K=1", "K=5", "K=11", "K=21"}
    assert all(r["status"] == "ok" for r in patch.values())
    assert patch["K=1"]["gt_mae_mm"] > patch["K=11"]["gt_mae_mm"]  # the fake's K=1 is worse
    frames = {(r["method"], r["variant"]): r["record"] for r in ablation_rows(res, "frames")}
    assert frames[("zavg", "every 8th")]["request"]["frames"] == [0, 8]
    assert frames[("fake", "all")]["request"]["frames"] is None
    # PE is scored on all frames whatever a variant used, so variants are comparable.
    assert {r["pe_frames"] for r in frames.values()} == {8}
    table = (out / "table.md").read_text()
    assert "## Ablation: Patch size K" in table and "not supported" in table
    assert "| tiny | zavg | (all) | not supported: zavg has no configuration" in table
    html = (out / "report.html").read_text()
    assert "Ground-truth error by region" in html
    for name in ("patch", "no-lidar", "frames"):
        assert f'src="figures/ablation_{name}.png"' in html
        assert (out / "figures" / f"ablation_{name}.png").exists()


def test_report_in_headless_chromium(ablated, tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not installed (apt-get install -y chromium) - "
                    "report not checked in a real browser")
    out, _ = ablated
    shot = tmp_path / "report.png"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
           f"--screenshot={shot}", "--window-size=1400,3000",
           (out / "report.html").resolve().as_uri()]
    subprocess.run(cmd, check=True, timeout=90, capture_output=True)
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    assert img.shape[:2] == (3000, 1400)
    rgb = img[..., :3]
    # Not blank: many distinct colours (figures) and the page is not one flat colour.
    assert rgb.std() > 0.05
    colours = np.unique((rgb[::7, ::7] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 200
