"""``DIR/table.md``: the paper's Table 1 layout and friends, from ``results.json``.

1. Photometric error (Table 1 of the paper): rows = scenes, columns = methods, each
   cell ``MAE/MSE`` in 0-255 units, the lowest of each in bold.
2. Ground-truth depth error (synthetic bundles only), same layout, each cell
   ``MAE/RMSE`` in mm.
3. Runtime and peak memory.
4. One long-format table per ablation that was run.
"""

from __future__ import annotations

import math
from pathlib import Path

from compare.harness import OK, main_record, view_record
from hndr_classic.atomic import atomic_open

MISSING = "–"


def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return MISSING
    if abs(x) >= 10 ** digits:
        return f"{x:.0f}"
    if abs(x) >= 10:
        return f"{x:.{max(0, digits - 1 - int(math.log10(abs(x))))}f}"
    return f"{x:.{digits - 1}f}" if abs(x) >= 1 else f"{x:.{digits}f}"


def _bold_best(values: list[float | None]) -> list[str]:
    """Format values, the minimum (or ties) in bold."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    best = min(finite) if finite else None
    out = []
    for v in values:
        s = _fmt(v)
        if best is not None and v is not None and s != MISSING and _fmt(v) == _fmt(best) \
                and len(finite) > 1:
            s = f"**{s}**"
        out.append(s)
    return out


def methods_in(results: dict) -> list[str]:
    """Methods of the main comparison, in the order they were requested."""
    order = results.get("methods") or []
    seen = [m for m in order if any(m in per for per in results.get("main", {}).values())]
    return seen


def _status_cell(rec: dict | None) -> str:
    if rec is None:
        return MISSING
    if rec.get("status") == OK:
        return ""
    return "not supported" if rec.get("status") == "unsupported" else "failed"


def _pair_table(results: dict, methods: list[str], key_a: str, key_b: str,
                only_gt: bool = False) -> list[str]:
    lines = ["| scene | " + " | ".join(methods) + " |",
             "|---|" + "---|" * len(methods)]
    rows = 0
    for bundle, info in results["bundles"].items():
        if bundle not in results.get("main", {}) or (only_gt and not info.get("has_gt")):
            continue
        recs = [main_record(results, bundle, m) for m in methods]
        vals_a = [r.get(key_a) if r and r.get("status") == OK else None for r in recs]
        vals_b = [r.get(key_b) if r and r.get("status") == OK else None for r in recs]
        a, b = _bold_best(vals_a), _bold_best(vals_b)
        cells = [f"{x}/{y}" if not _status_cell(r) else _status_cell(r)
                 for x, y, r in zip(a, b, recs)]
        lines.append(f"| {bundle} | " + " | ".join(cells) + " |")
        rows += 1
    return lines if rows else []


def pe_table(results: dict) -> list[str]:
    """Table 1 layout: ``PE MAE/MSE`` per scene and method (markdown lines)."""
    return _pair_table(results, methods_in(results), "pe_mae", "pe_mse")


def gt_table(results: dict) -> list[str]:
    """Ground-truth ``MAE/RMSE`` in mm, same layout; empty without GT bundles."""
    return _pair_table(results, methods_in(results), "gt_mae_mm", "gt_rmse_mm", only_gt=True)


def runtime_table(results: dict) -> list[str]:
    methods = methods_in(results)
    lines = ["| scene | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for bundle in results.get("main", {}):
        cells = []
        for m in methods:
            r = main_record(results, bundle, m)
            if r is None or r.get("status") != OK:
                cells.append(_status_cell(r) or MISSING)
            else:
                cells.append(f"{_fmt(r['runtime_s'])} s / {r['peak_rss_mb']:.0f} MB")
        lines.append(f"| {bundle} | " + " | ".join(cells) + " |")
    return lines


def ablation_rows(results: dict, name: str) -> list[dict]:
    """Flat rows of one ablation: bundle, method, variant and the run record."""
    rows = []
    for bundle, per_bundle in results.get("ablations", {}).get(name, {}).items():
        for method, per_method in per_bundle.items():
            for variant, rid in per_method.items():
                rows.append({"bundle": bundle, "method": method, "variant": variant,
                             "record": view_record(results, rid) or {}})
    return rows


def ablation_table(results: dict, name: str) -> list[str]:
    lines = ["| scene | method | variant | query frames | PE MAE | PE MSE | GT MAE mm | "
             "runtime s |", "|---|---|---|---|---|---|---|---|"]
    rows = ablation_rows(results, name)
    for _i, row in enumerate(rows):
        rec = row["record"]
        head = f"| {row['bundle']} | {row['method']} | {row['variant']} |"
        if rec.get("status") != OK:
            why = "not supported" if rec.get("status") == "unsupported" else "failed"
            detail = rec.get("error", "").replace("|", "/")
            same = [r for r in rows if r["bundle"] == row["bundle"]
                    and r["method"] == row["method"]]
            if all(r["record"].get("error") == rec.get("error") for r in same):
                # One line for a method that every variant rejects for the same reason.
                if same[0] is row:
                    lines.append(f"| {row['bundle']} | {row['method']} | (all) | "
                                 f"{why}: {detail} | | | | |")
                continue
            lines.append(f"{head} {why}: {detail} | | | | |")
            continue
        frames = rec["request"]["frames"]
        nq = results["bundles"][row["bundle"]]["num_frames"] - 1 if frames is None \
            else len([f for f in frames if f != 0])
        # Four significant digits: ablation variants often differ in the third.
        lines.append(f"{head} {nq} | {_fmt(rec['pe_mae'], 4)} | {_fmt(rec['pe_mse'], 4)} | "
                     f"{_fmt(rec.get('gt_mae_mm'), 4)} | {_fmt(rec['runtime_s'])} |")
    return lines


def render_table_md(results: dict) -> str:
    """The whole ``table.md`` as a string."""
    from compare.ablations import ABLATIONS

    out = ["# Comparison", ""]
    missing = results.get("missing_methods") or {}
    if missing:
        out.append("Methods not run here: " + "; ".join(
            f"`{m}` ({why})" for m, why in missing.items()) + ".")
        out.append("")
    out += ["## Photometric error (paper Table 1 layout)", "",
            "Each cell is mean absolute / mean squared photometric error over all frames, "
            "RGB in 0-255 units (lower is better; best in bold).", ""]
    out += pe_table(results) or ["(no finished runs)"]
    gt = gt_table(results)
    if gt:
        out += ["", "## Ground-truth depth error", "",
                "Each cell is mean absolute / root mean squared depth error in mm against "
                "the bundle's `gt_depth` (0.15-0.65 m, 16 px border excluded; best in bold).",
                ""] + gt
    out += ["", "## Runtime", "", "Method wall time (excluding bundle loading) / peak "
            "resident memory of the process that ran it.", ""] + runtime_table(results)
    for name in results.get("ablations", {}):
        if name not in ABLATIONS:
            continue
        a = ABLATIONS[name]
        out += ["", f"## Ablation: {a.title}", "", a.expectation, ""]
        out += ablation_table(results, name)
    bad = results.get("failed_bundles") or {}
    if bad:
        out += ["", "## Bundles that failed validation", ""]
        out += [f"- {k} ({rec.get('path')}): {rec.get('error')}" for k, rec in bad.items()]
    failed = [r for r in results["runs"].values() if r.get("status") == "failed"]
    if failed:
        out += ["", "## Failed runs", ""]
        out += [f"- {r.get('bundle')} / {r.get('method')}: {r.get('error')}" for r in failed]
    return "\n".join(out) + "\n"


def write_table_md(out_dir, results: dict) -> Path:
    """Write ``DIR/table.md`` atomically and return its path."""
    path = Path(out_dir) / "table.md"
    with atomic_open(path) as f:
        f.write(render_table_md(results))
    return path
