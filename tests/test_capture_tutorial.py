"""The parallax tutorial's code blocks run and check the numbers the page quotes."""

from __future__ import annotations

import importlib.util
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _runner():
    spec = importlib.util.spec_from_file_location("tutorial_parallax", DOCS / "tutorial_parallax.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_tutorial_blocks_run_and_make_the_figures(tmp_path):
    runner = _runner()
    page = (DOCS / "tutorial-parallax.md").read_text()
    blocks = runner.code_blocks(page)
    assert len(blocks) >= 10
    ns = runner.run(tmp_path)
    # Numbers the text states.
    assert abs(ns["one_mm"][0] - 0.0377) < 1e-3
    assert 0.38 < ns["delta_50"] < 0.39
    assert abs(ns["from_lidar"][-1] - ns["z_true"]) < 3e-4
    # Every figure the page links is produced by the page itself.
    linked = {line.split("(figures/")[1].split(")")[0]
              for line in page.splitlines() if "](figures/" in line}
    assert linked == {"tutorial_px_per_mm.png", "tutorial_costs.png", "tutorial_gauss_newton.png"}
    for name in linked:
        assert (tmp_path / name).stat().st_size > 5000
        assert (DOCS / "figures" / name).exists(), f"docs/figures/{name} not committed"
