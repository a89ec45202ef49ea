"""Run the code blocks of ``docs/tutorial-parallax.md`` in order, in one namespace.

The tutorial's blocks assert the numbers the text quotes, so running this checks the
page; it also (re)generates the page's figures::

    python docs/tutorial_parallax.py                  # figures into docs/figures/
    python docs/tutorial_parallax.py --fig-dir /tmp/f

``tests/test_capture_tutorial.py`` runs it with a temporary figure folder.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
PAGE = HERE / "tutorial-parallax.md"


def code_blocks(text: str) -> list[str]:
    """The ```python fenced blocks of a Markdown page, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def run(fig_dir: Path, page: Path = PAGE) -> dict:
    """Execute the page's blocks; returns the final namespace."""
    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    os.environ["HNDR_TUTORIAL_FIG_DIR"] = str(fig_dir)
    os.environ.setdefault("MPLBACKEND", "Agg")
    ns: dict = {"__name__": "tutorial_parallax"}
    for i, block in enumerate(code_blocks(page.read_text()), start=1):
        code = compile(block, f"{page.name}[block {i}]", "exec")
        exec(code, ns)  # noqa: S102 - our own documentation
    return ns


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fig-dir", default=str(HERE / "figures"))
    args = ap.parse_args(argv)
    run(Path(args.fig_dir))
    print(f"tutorial ran; figures in {args.fig_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
