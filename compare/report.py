"""``DIR/report.html``: a self-contained page with figures beside it in ``DIR/figures/``.

Per bundle: the reference image and every method's depth in one shared colour scale,
surface normals, the solvers' confidence maps, absolute differences (solver vs
solver, each method vs the truth), error histograms, and an automatically computed
summary of where the implicit and the explicit solver disagree:

- *textured* pixels are those whose reference-image gradient magnitude (grey levels
  per pixel, Sobel on the mean of RGB after a Gaussian blur of sigma 1 px) is at
  least :data:`TEXTURE_THRESHOLD`; the rest are *textureless*;
- *near depth edges* are pixels within :func:`edge_radius_px` of a depth jump of
  more than :data:`EDGE_REL_JUMP` (relative, between neighbouring pixels) in the
  ground truth, or in ``Z_avg`` when the bundle has none.

Then one table and one plot per ablation that was run.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from compare.harness import OK, main_record
from compare.tables import gt_range_m
from hndr_classic.atomic import atomic_open, atomic_path

#: Reference-image gradient magnitude (grey levels / px) from which a pixel is textured.
TEXTURE_THRESHOLD = 3.0
#: Relative depth change between neighbouring pixels that counts as a depth edge.
EDGE_REL_JUMP = 0.01

#: Display names and fixed colours, so a method looks the same in every figure.
METHOD_LABELS = {"zavg": "Z_avg (LiDAR)", "classic": "classic (explicit)",
                 "neural": "neural (implicit MLP)", "gt": "ground truth"}
METHOD_COLOURS = {"zavg": "#7f7f7f", "classic": "#1f77b4", "neural": "#d62728",
                  "gt": "#2ca02c"}
_EXTRA_COLOURS = ["#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"]


def _label(m: str) -> str:
    return METHOD_LABELS.get(m, m)


def _colour(m: str, i: int = 0) -> str:
    return METHOD_COLOURS.get(m, _EXTRA_COLOURS[i % len(_EXTRA_COLOURS)])


# ----------------------------------------------------------------- analysis
def texture_mask(image: np.ndarray, threshold: float = TEXTURE_THRESHOLD) -> np.ndarray:
    """Textured pixels of an RGB image.

    Parameters
    ----------
    image : (H, W, 3) uint8 array
    threshold : float
        Gradient magnitude in grey levels per pixel.

    Returns
    -------
    textured : (H, W) bool array
    """
    import cv2

    gray = image.astype(np.float32).mean(axis=2)
    gray = cv2.GaussianBlur(gray, (0, 0), 1.0)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0  # Sobel sums 8x the slope
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return np.hypot(gx, gy) >= threshold


def edge_radius_px(image_shape) -> int:
    """Half-width of the near-edge band: 1/120 of the image width, at least 2 px."""
    return max(2, int(round(image_shape[1] / 120)))


def depth_edge_mask(depth: np.ndarray, rel_jump: float = EDGE_REL_JUMP,
                    radius: int | None = None) -> np.ndarray:
    """Pixels near depth discontinuities.

    Parameters
    ----------
    depth : (H, W) array
        Metres.
    rel_jump : float
        Relative change to a 4-neighbour that marks an edge.
    radius : int, optional
        Dilation radius in pixels (default :func:`edge_radius_px`).

    Returns
    -------
    near_edge : (H, W) bool array
    """
    import cv2

    from hndr_classic.metrics import depth_jumps

    d = np.asarray(depth, dtype=np.float64)
    jump = depth_jumps(d, rel_jump)
    r = edge_radius_px(d.shape) if radius is None else radius
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(jump.astype(np.uint8), kernel).astype(bool)


def region_stats(maps: dict[str, np.ndarray], regions: dict[str, np.ndarray]) -> dict:
    """Mean of each absolute-error map (mm) inside each region.

    Returns
    -------
    stats : dict
        ``{map_name: {region: mean or None}}`` plus ``"_fraction"``: each region's
        share of the valid pixels.
    """
    out: dict = {}
    first = next(iter(regions.values()))
    # Regions come in complementary pairs; the first pair's union is the valid set.
    valid_all = first | list(regions.values())[1] if len(regions) > 1 else first
    for name, m in maps.items():
        out[name] = {}
        for rname, mask in regions.items():
            sel = mask & np.isfinite(m)
            out[name][rname] = float(np.mean(m[sel])) if sel.any() else None
    out["_fraction"] = {r: float(mask.sum() / max(1, valid_all.sum()))
                        for r, mask in regions.items()}
    return out


def solver_pair(methods: list[str]) -> tuple[str, str] | None:
    """The two methods whose disagreement is summarised: implicit vs explicit when
    both ran, else the first two non-baseline methods, else a method vs ``zavg``."""
    if "neural" in methods and "classic" in methods:
        return ("neural", "classic")
    solvers = [m for m in methods if m != "zavg"]
    if len(solvers) >= 2:
        return solvers[0], solvers[1]
    if solvers and "zavg" in methods:
        return solvers[0], "zavg"
    return None


def disagreement_sentences(stats: dict, pair: tuple[str, str], has_gt: bool) -> list[str]:
    """Plain-language findings from :func:`region_stats` (automatically computed)."""
    a, b = pair
    key = f"|{a} - {b}|"
    s = stats.get(key, {})
    out = []

    def cmp(r1, r2, what):
        v1, v2 = s.get(r1), s.get(r2)
        if v1 is None or v2 is None:
            return
        ratio = v1 / v2 if v2 > 0 else math.inf
        if ratio > 1.25:
            out.append(f"{_label(a)} and {_label(b)} disagree more on {what[0]} pixels "
                       f"({v1:.2f} mm mean absolute difference) than on {what[1]} ones "
                       f"({v2:.2f} mm).")
        elif ratio < 0.8:
            out.append(f"{_label(a)} and {_label(b)} disagree more on {what[1]} pixels "
                       f"({v2:.2f} mm) than on {what[0]} ones ({v1:.2f} mm).")
        else:
            out.append(f"Their disagreement is similar on {what[0]} ({v1:.2f} mm) and "
                       f"{what[1]} ({v2:.2f} mm) pixels.")

    cmp("textureless", "textured", ("textureless", "textured"))
    cmp("near edges", "away from edges", ("near-edge", "interior"))
    if has_gt:
        for region in ("textured", "textureless", "near edges"):
            ea = stats.get(f"|{a} - gt|", {}).get(region)
            eb = stats.get(f"|{b} - gt|", {}).get(region)
            if ea is None or eb is None:
                continue
            better = a if ea < eb else b
            out.append(f"On {region} pixels {_label(better)} is closer to the truth "
                       f"({min(ea, eb):.2f} vs {max(ea, eb):.2f} mm).")
    return out


# ----------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "figure.dpi": 100})
    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


def _panel_grid(n: int, shape, max_cols: int = 5, panel_in: float = 2.6):
    plt = _plt()
    cols = min(n, max_cols)
    rows = int(math.ceil(n / cols))
    aspect = shape[0] / shape[1]
    fig, axes = plt.subplots(rows, cols, figsize=(panel_in * cols + 1.0,
                                                  panel_in * aspect * rows + 0.6),
                             squeeze=False, layout="constrained")
    axes = axes.ravel()
    for ax in axes[n:]:
        ax.axis("off")
    return fig, axes[:n]


def _image_axes(ax, title):
    ax.set_title(title)
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")


def fig_depths(path, image, depths: dict, vrange) -> Path:
    """Reference image plus every depth map in one shared colour scale."""
    from hndr_classic.viz import DEPTH_CMAP

    fig, axes = _panel_grid(len(depths) + 1, image.shape)
    axes[0].imshow(image)
    _image_axes(axes[0], "reference image (frame 0)")
    im = None
    for ax, (m, d) in zip(axes[1:], depths.items()):
        im = ax.imshow(d, cmap=DEPTH_CMAP, vmin=vrange[0], vmax=vrange[1])
        _image_axes(ax, _label(m))
    cb = fig.colorbar(im, ax=list(axes[1:]), shrink=0.8)
    cb.set_label("depth z [m] (shared scale)")
    return _save(fig, path)


def fig_normals(path, normals: dict, shape) -> Path:
    from hndr_classic.viz import normals_to_rgb

    fig, axes = _panel_grid(len(normals), shape)
    for ax, (m, n) in zip(axes, normals.items()):
        ax.imshow(normals_to_rgb(n))
        _image_axes(ax, f"normals: {_label(m)}")
    fig.suptitle("surface normals, camera frame: RGB = (x right, y up, towards camera)")
    return _save(fig, path)


def fig_maps(path, maps: dict, shape, cmap, vrange, cbar_label, title_fmt="{}",
             extend="neither") -> Path:
    fig, axes = _panel_grid(len(maps), shape)
    im = None
    for ax, (name, m) in zip(axes, maps.items()):
        im = ax.imshow(m, cmap=cmap, vmin=vrange[0], vmax=vrange[1])
        _image_axes(ax, title_fmt.format(name))
    cb = fig.colorbar(im, ax=list(axes), shrink=0.8, extend=extend)
    cb.set_label(cbar_label)
    return _save(fig, path)


def fig_regions(path, image, textured, near_edge, edge_source) -> Path:
    fig, axes = _panel_grid(2, image.shape, panel_in=2.4)
    gray = image.mean(axis=2) / 255.0
    for ax, mask, title, colour in ((axes[0], textured, "textured pixels", (1.0, 0.6, 0.0)),
                                    (axes[1], near_edge, f"near depth edges ({edge_source})",
                                     (0.0, 0.8, 1.0))):
        rgb = np.repeat(gray[..., None], 3, axis=2) * 0.6
        rgb[mask] = 0.4 * rgb[mask] + 0.6 * np.array(colour)
        ax.imshow(np.clip(rgb, 0, 1))
        _image_axes(ax, f"{title}: {100 * mask.mean():.0f}%")
    return _save(fig, path)


def _has_edge_pixels(profiles: dict) -> bool:
    """Whether any :func:`hndr_classic.metrics.edge_side_profile` counted a pixel."""
    return any(sum(p["background_pixels"]) + sum(p["foreground_pixels"])
               for p in profiles.values())


def fig_edge_profile(path, profiles: dict) -> Path | None:
    """Mean signed error against the distance from the true depth edges, background
    side to the left, foreground side to the right, one line per method
    (:func:`hndr_classic.metrics.edge_side_profile`); ``None`` without edges."""
    if not _has_edge_pixels(profiles):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.2), layout="constrained")
    for i, (m, p) in enumerate(profiles.items()):
        e = np.asarray(p["bins_px"], np.float64)
        c = 0.5 * (e[:-1] + e[1:])
        x = np.concatenate([-c[::-1], c])
        y = np.concatenate([np.asarray(p["background_mm"], float)[::-1],
                            np.asarray(p["foreground_mm"], float)])
        ax.plot(x, y, "o-", ms=3, lw=1.4, color=_colour(m, i), label=_label(m))
    ax.axhline(0, color="k", lw=0.6)
    ax.axvline(0, color="k", lw=0.6, ls=":")
    ax.set_xlabel("distance from the true depth edge [px] (background side < 0 < foreground side)")
    ax.set_ylabel("mean z - z_gt [mm]")
    ax.set_title("error across depth edges")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def fig_histograms(path, errors: dict, xlabel: str, title: str) -> Path:
    """Histograms of signed errors (mm), one outline per method, shared bins."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.2), layout="constrained")
    finite: np.ndarray | list = np.concatenate([e[np.isfinite(e)] for e in errors.values()]) if errors else []
    if len(finite):
        # A robust range: edge outliers would squeeze the bulk into one bin.
        lim = float(1.5 * np.percentile(np.abs(finite), 95)) or 1.0
        bins = np.linspace(-lim, lim, 81)
        for i, (m, e) in enumerate(errors.items()):
            e = e[np.isfinite(e)]
            w = np.full(e.shape, 100.0 / max(1, e.size))
            ax.hist(np.clip(e, -lim + 1e-9, lim - 1e-9), bins=bins, weights=w, histtype="step", lw=1.6,
                    color=_colour(m, i), label=f"{_label(m)} (MAE {np.mean(np.abs(e)):.2f} mm)")
        ax.axvline(0, color="k", lw=0.6)
        ax.legend(fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("pixels [%]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig_ablation(path, name: str, rows: list[dict], has_gt: bool) -> Path | None:
    """Quality per variant: runtime on x for frames, K for patch, bars otherwise."""
    from compare.ablations import ABLATIONS

    plt = _plt()
    ok = [r for r in rows if r["record"].get("status") == OK]
    if not ok:
        return None
    metrics = [("pe_mae", "photometric MAE [0-255]")]
    if has_gt and any("gt_mae_mm" in r["record"] for r in ok):
        metrics.append(("gt_mae_mm", "ground-truth MAE [mm]"))
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 3.4),
                             squeeze=False, layout="constrained")
    series: dict[tuple[str, str], list[dict]] = {}
    for r in ok:
        series.setdefault((r["bundle"], r["method"]), []).append(r)
    labels = [v.label for v in ABLATIONS[name].variants]
    for ax, (key, ylabel) in zip(axes[0], metrics):
        for i, ((bundle, method), rs) in enumerate(series.items()):
            lab = f"{_label(method)}" + (f" · {bundle}" if len({b for b, _ in series}) > 1 else "")
            colour = _colour(method, i)
            if name == "frames":
                xs = [r["record"]["runtime_s"] for r in rs]
                ys = [r["record"].get(key, np.nan) for r in rs]
                ax.plot(xs, ys, "o-", color=colour, label=lab)
                for x, y, r in zip(xs, ys, rs):
                    ax.annotate(r["variant"], (x, y), fontsize=7, xytext=(3, 3),
                                textcoords="offset points")
                ax.set_xlabel("runtime [s]")
            elif name == "patch":
                rs = sorted(rs, key=lambda r: labels.index(r["variant"]))
                xs = [ABLATIONS[name].variants[labels.index(r["variant"])].x for r in rs]
                ax.plot(xs, [r["record"].get(key, np.nan) for r in rs], "o-", color=colour,
                        label=lab)
                ax.set_xlabel("patch size K [px]")
                ax.set_xticks([1, 5, 11, 21])
            else:
                n = len(series)
                width = 0.8 / n
                xs = [labels.index(r["variant"]) + (i - (n - 1) / 2) * width for r in rs]
                ax.bar(xs, [r["record"].get(key, np.nan) for r in rs], width=width,
                       color=colour, label=lab)
                ax.set_xticks(range(len(labels)), labels)
                ax.set_xlabel("variant")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(ABLATIONS[name].title)
    return _save(fig, path)


# ----------------------------------------------------------------- page
CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;background:#f4f5f7;
color:#1d1f23;line-height:1.45}
header{background:#1d2a3a;color:#fff;padding:18px 32px}
header h1{margin:0;font-size:22px} header p{margin:4px 0 0;color:#c9d3df;font-size:13px}
main{max-width:1320px;margin:0 auto;padding:16px 32px 48px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.12);
padding:16px 22px;margin:18px 0}
h2{font-size:19px;margin:4px 0 10px;border-bottom:2px solid #e3e6ea;padding-bottom:6px}
h3{font-size:15px;margin:18px 0 6px;color:#2f4a66}
table{border-collapse:collapse;font-size:13px;margin:6px 0 10px}
th,td{border:1px solid #d5d9de;padding:4px 9px;text-align:right}
th{background:#eef1f5} td:first-child,th:first-child{text-align:left}
figure{margin:8px 0} figure img{max-width:100%;border:1px solid #e3e6ea}
figcaption{font-size:12px;color:#555}
.note{font-size:13px;color:#555} .missing{color:#a33}
ul.findings li{margin:3px 0}
details{margin-top:12px;font-size:13px} summary{cursor:pointer;color:#2f4a66}
pre{background:#f6f8fa;padding:8px;overflow:auto;max-height:320px;font-size:12px}
"""


def md_table_to_html(lines: list[str]) -> str:
    """Convert this module's own markdown table lines to an HTML table."""
    if not lines:
        return ""
    # Lines after the table that do not start with "|" are its notes (footnotes).
    notes = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith("|")]
    lines = [ln for ln in lines if ln.lstrip().startswith("|")]
    rows = [ln.strip().strip("|").split("|") for ln in lines if not set(ln) <= set("|-: ")]
    out = ["<table>"]
    for i, cells in enumerate(rows):
        tag = "th" if i == 0 else "td"
        cells_html = []
        for c in cells:
            c = html.escape(c.strip())
            while c.count("**") >= 2:
                c = c.replace("**", "<b>", 1).replace("**", "</b>", 1)
            cells_html.append(f"<{tag}>{c}</{tag}>")
        out.append("<tr>" + "".join(cells_html) + "</tr>")
    out.append("</table>")
    out += [f"<p class='note'>{html.escape(n)}</p>" for n in notes]
    return "\n".join(out)


def _figure(rel: str, caption: str) -> str:
    return (f'<figure><img src="{html.escape(rel)}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _stats_table(stats: dict) -> str:
    regions = list(stats["_fraction"])
    head = "<tr><th>mean |Δz| [mm]</th>" + "".join(
        f"<th>{html.escape(r)} ({100 * stats['_fraction'][r]:.0f}%)</th>" for r in regions) + "</tr>"
    body = []
    for name, vals in stats.items():
        if name.startswith("_"):
            continue
        cells = "".join(f"<td>{'–' if vals[r] is None else f'{vals[r]:.2f}'}</td>"
                        for r in regions)
        body.append(f"<tr><td>{html.escape(name)}</td>{cells}</tr>")
    return "<table>" + head + "".join(body) + "</table>"


def fig_sigma_error(path, sigma_mm: np.ndarray, err_mm: np.ndarray, valid: np.ndarray) -> Path:
    """``depth_std`` beside the absolute error against the truth, one scale (mm)."""
    from hndr_classic.viz import ERROR_CMAP

    v = np.concatenate([sigma_mm[valid], err_mm[valid]])
    vmax = max(float(np.percentile(v, 95)) if v.size else 1.0, 1e-3)
    fig, axes = _panel_grid(2, sigma_mm.shape)
    im = None
    for ax, (name, m) in zip(axes, (("sigma (depth_std)", sigma_mm), ("|z - gt|", err_mm))):
        im = ax.imshow(np.where(valid, m, np.nan), cmap=ERROR_CMAP, vmin=0.0, vmax=vmax)
        _image_axes(ax, name)
    cb = fig.colorbar(im, ax=list(axes), shrink=0.8, extend="max")
    cb.set_label("[mm] (shared scale)")
    return _save(fig, path)


def fig_reliability(path, curves: dict) -> Path:
    """Observed vs expected coverage of the Gaussian intervals ``|err| <= k sigma``.

    ``curves``: name -> (expected (m,), observed (m,)).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(3.6, 3.4), layout="constrained")
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    for i, (name, (exp, obs)) in enumerate(curves.items()):
        ax.plot(exp, obs, marker=".", color=f"C{i}", label=name)
    ax.set_xlabel("expected coverage (Gaussian)")
    ax.set_ylabel("observed fraction of pixels")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("reliability of depth_std")
    return _save(fig, path)


def fig_sparsification(path, unc: dict) -> Path:
    """MAE of the kept pixels as the largest-sigma ones are dropped, and the oracle."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.2, 3.2), layout="constrained")
    f = np.asarray(unc["sparsification_fractions"]) * 100
    ax.plot(f, unc["sparsification_mae_mm"], marker=".", label="by depth_std")
    ax.plot(f, unc["sparsification_oracle_mm"], marker=".", color="0.4", label="oracle (by error)")
    ax.set_xlabel("pixels removed [%]")
    ax.set_ylabel("MAE of the rest [mm]")
    ax.set_title(f"sparsification, AUSE {unc['gt_ause_mm']:.3g} mm")
    ax.legend(fontsize=8)
    return _save(fig, path)


#: Expected coverages of the reliability diagram.
RELIABILITY_LEVELS = np.linspace(0.05, 0.95, 19)


def reliability_curve(err: np.ndarray, sigma: np.ndarray, levels=RELIABILITY_LEVELS):
    """Expected vs observed coverage of central Gaussian intervals.

    Returns
    -------
    expected, observed : (m,) arrays
    """
    from scipy.stats import norm

    k = norm.ppf(0.5 + levels / 2)
    r = np.abs(err) / np.maximum(sigma, 1e-12)
    return levels, np.array([float(np.mean(r <= kk)) for kk in k])


def uncertainty_section(figs_dir: Path, bundle: str, depth: np.ndarray, sigma: np.ndarray,
                        gt: np.ndarray, label: str,
                        gt_range: tuple[float, float] | None = None) -> tuple[list[str], list[str]]:
    """HTML parts and figures (relative paths) of one method's ``depth_std``; the
    pixels counted are those of ``evaluation_mask(gt, *gt_range)`` (default range)."""
    from hndr_classic.metrics import (evaluation_mask, evaluation_range, near_depth_edge,
                                      uncertainty_metrics)

    counted = evaluation_mask(gt, *evaluation_range(gt_range))
    valid = counted & np.isfinite(depth) & (sigma > 0)
    unc = uncertainty_metrics(depth, sigma, gt, mask=counted)
    err = depth - gt
    near = near_depth_edge(gt)
    parts = [f"<h3>Uncertainty ({html.escape(label)})</h3>",
             "<p class='note'>" + html.escape(
                 f"within 1/2/3 sigma: {unc['gt_within_1sigma']:.3f} / {unc['gt_within_2sigma']:.3f}"
                 f" / {unc['gt_within_3sigma']:.3f} (Gaussian 0.683 / 0.954 / 0.997); near depth "
                 f"edges {unc['gt_within_1sigma_near_edge']:.3f} / {unc['gt_within_2sigma_near_edge']:.3f}"
                 f", elsewhere {unc['gt_within_1sigma_elsewhere']:.3f} / "
                 f"{unc['gt_within_2sigma_elsewhere']:.3f}; NLL {unc['gt_nll']:.3f}; AUSE "
                 f"{unc['gt_ause_mm']:.3g} mm; dropping the 20 % largest sigma lowers the MAE "
                 f"by {unc['gt_mae_drop20_pct']:.1f} %.") + "</p>"]
    figs = []
    for name, fn, args, caption in (
        ("sigma", fig_sigma_error, (sigma * 1000, np.abs(err) * 1000, valid),
         "depth_std beside the absolute error against the truth (one scale, 95th percentile)."),
        ("reliability", fig_reliability,
         ({"all": reliability_curve(err[valid], sigma[valid]),
           "near edges": reliability_curve(err[valid & near], sigma[valid & near]),
           "elsewhere": reliability_curve(err[valid & ~near], sigma[valid & ~near])},),
         "Observed fraction of pixels inside the central Gaussian interval of each "
         "expected coverage; on the diagonal the error bars are calibrated."),
        ("sparsification", fig_sparsification, (unc,),
         "MAE of the remaining pixels as the largest-sigma pixels are removed, and the "
         "oracle that removes the largest errors first; AUSE is the area between them."),
    ):
        rel = f"figures/{bundle}_{label}_{name}.png"
        fn(figs_dir / f"{bundle}_{label}_{name}.png", *args)
        figs.append(rel)
        parts.append(_figure(rel, caption))
    return parts, figs


@dataclass
class _Section:
    """HTML parts and figures (paths relative to DIR) of one bundle, in page order."""

    figs_dir: Path
    bundle: str
    parts: list[str]
    figs: list[str] = field(default_factory=list)

    def add(self, name: str, fn, *args, caption: str) -> None:
        """Draw ``fn(path, *args)`` as ``figures/BUNDLE_NAME.png``; a figure function
        that returns ``None`` had nothing to draw and leaves no trace on the page."""
        rel = f"figures/{self.bundle}_{name}.png"
        if fn(self.figs_dir / f"{self.bundle}_{name}.png", *args) is not None:
            self.figs.append(rel)
            self.parts.append(_figure(rel, caption))

    def to_html(self) -> str:
        return "\n".join(self.parts)


@dataclass
class _Maps:
    """The reference view of a bundle and the saved maps of each method that finished."""

    image: np.ndarray
    K: np.ndarray
    gt: np.ndarray | None
    depths: dict[str, np.ndarray] = field(default_factory=dict)
    confs: dict[str, np.ndarray] = field(default_factory=dict)
    sigmas: dict[str, np.ndarray] = field(default_factory=dict)


def bundle_section(out_dir: Path, results: dict, bundle: str, methods: list[str]) -> tuple[str, list[str]]:
    """Figures and HTML of one bundle; returns (html, figure paths relative to DIR)."""
    info = results["bundles"][bundle]
    sec = _Section(out_dir / "figures", bundle, _scene_header(bundle, info))
    maps = _load_maps(out_dir, results, bundle, methods)
    if not maps.depths:
        sec.parts.append('<p class="missing">No method finished on this bundle.</p></section>')
        return sec.to_html(), sec.figs
    _depth_figures(sec, maps)
    _confidence_figure(sec, maps)
    valid = _evaluation_pixels(results, bundle, maps)
    pair = solver_pair(list(maps.depths))
    diffs = _difference_maps(maps, pair)
    _differences_figure(sec, diffs, valid, maps.image.shape)
    _error_histograms(sec, maps, valid)
    _uncertainty_sections(sec, results, maps)
    _disagreement_section(sec, results, maps, pair, diffs, valid)
    sec.parts.append(_config_details(results, bundle, methods))
    sec.parts.append("</section>")
    return sec.to_html(), sec.figs


def _scene_header(bundle: str, info: dict) -> list[str]:
    """The section's opening tag, title and one-line description of the bundle."""
    return [f'<section id="bundle-{html.escape(bundle)}"><h2>Scene: {html.escape(bundle)}</h2>',
            f'<p class="note">{info["num_frames"]} frames, image {info["image_shape"][1]}×'
            f'{info["image_shape"][0]} px, max baseline {info["max_baseline_mm"]:.2f} mm'
            f'{", with ground truth" if info["has_gt"] else ", no ground truth"}.</p>']


def _load_maps(out_dir: Path, results: dict, bundle: str, methods: list[str]) -> _Maps:
    """Reference image, intrinsics and truth of ``bundle``, plus depth, confidence
    and (where saved) ``depth_std`` of every method whose main run succeeded."""
    from hndr_classic.bundle import load_bundle
    from hndr_classic.bundle.npz import NpzReader
    from hndr_classic.result import load_depth_file, load_depth_std

    with load_bundle(results["bundles"][bundle]["path"], warn=False) as b:
        maps = _Maps(b.image(0), b.K[0], b.gt_depth)
    for m in methods:
        rec = main_record(results, bundle, m)
        if rec is None or rec.get("status") != OK:
            continue
        npz = out_dir / rec["depth_path"]
        maps.depths[m] = load_depth_file(npz)
        with NpzReader(npz) as r:
            maps.confs[m] = r.array("confidence")
        std = load_depth_std(npz, maps.depths[m].shape)
        if std is not None:
            maps.sigmas[m] = std
    return maps


def _depth_figures(sec: _Section, maps: _Maps) -> None:
    """Every depth map (the truth first) in one colour scale, then their normals."""
    from hndr_classic.viz import depth_normals

    gt, depths, image = maps.gt, maps.depths, maps.image
    shown = dict(depths)
    if gt is not None:
        shown = {"gt": gt, **depths}
    # The truth, else Z_avg, sets the scale, so that it does not depend on the solvers.
    base = gt if gt is not None else depths.get("zavg", next(iter(depths.values())))
    finite = base[np.isfinite(base)]
    vrange = (float(np.percentile(finite, 1)), float(np.percentile(finite, 99)))
    sec.parts.append("<h3>Depth</h3>")
    sec.add("depth", fig_depths, image, shown, vrange,
            caption="Reference image and depth of every method in one shared colour scale "
                    f"({vrange[0]:.3f}–{vrange[1]:.3f} m).")
    sec.parts.append("<h3>Surface normals</h3>")
    sec.add("normals", fig_normals, {m: depth_normals(d, maps.K) for m, d in shown.items()},
            image.shape, caption="Normals from each depth map's 3-D points; they make "
                                 "mm–cm scale structure visible.")


def _confidence_figure(sec: _Section, maps: _Maps) -> None:
    """The solvers' confidence maps."""
    from hndr_classic.viz import CONF_CMAP

    # Z_avg's map is reprojection coverage, not a solver's confidence: shown only alone.
    conf_maps = {_label(m): c for m, c in maps.confs.items() if m != "zavg"} or \
        {_label(m): c for m, c in maps.confs.items()}
    sec.parts.append("<h3>Confidence</h3>")
    sec.add("confidence", fig_maps, conf_maps, maps.image.shape, CONF_CMAP, (0.0, 1.0),
            "confidence [0–1]", caption="Confidence maps of the solvers (Z_avg: reprojection "
                                        "coverage, shown only when no solver ran).")


def _evaluation_pixels(results: dict, bundle: str, maps: _Maps) -> np.ndarray:
    """The pixels every statistic of the section uses.

    Those of the ground-truth metrics, so that the tables agree with the figures;
    without ground truth, everything but the same image border.
    """
    from hndr_classic.metrics import GT_BORDER_PX, evaluation_mask

    if maps.gt is not None:
        return evaluation_mask(maps.gt, *gt_range_m(results, bundle))
    valid = np.zeros(maps.image.shape[:2], bool)
    valid[GT_BORDER_PX:-GT_BORDER_PX, GT_BORDER_PX:-GT_BORDER_PX] = True
    return valid


def _difference_maps(maps: _Maps, pair: tuple[str, str] | None) -> dict[str, np.ndarray]:
    """Absolute depth differences in mm: the solver pair's, and each method's to the truth."""
    diffs = {}
    if pair:
        diffs[f"|{pair[0]} - {pair[1]}|"] = np.abs(maps.depths[pair[0]] - maps.depths[pair[1]]) * 1000
    if maps.gt is not None:
        for m, d in maps.depths.items():
            diffs[f"|{m} - gt|"] = np.abs(d - maps.gt) * 1000
    return diffs


def _differences_figure(sec: _Section, diffs: dict[str, np.ndarray], valid: np.ndarray, shape) -> None:
    """All difference maps in one colour scale (nothing when there are none)."""
    from hndr_classic.viz import ERROR_CMAP

    if not diffs:
        return
    allv = np.concatenate([v[valid & np.isfinite(v)].ravel() for v in diffs.values()])
    # Edge errors are 10-100x the interior ones: a 95th-percentile scale keeps the
    # interior visible (brighter values saturate, marked by the colour bar's arrow).
    vmax = float(np.percentile(allv, 95)) if allv.size else 1.0
    sec.parts.append("<h3>Absolute differences</h3>")
    sec.add("differences", fig_maps, diffs, shape, ERROR_CMAP, (0.0, max(vmax, 1e-3)),
            "|Δz| [mm] (shared scale)", "{}", "max",
            caption="Absolute depth differences between the two solvers and against the "
                    f"truth, one scale 0–{vmax:.1f} mm (95th percentile; above saturates).")


def _error_histograms(sec: _Section, maps: _Maps, valid: np.ndarray) -> None:
    """Signed errors against the truth; without it, each solver's change to Z_avg."""
    depths = maps.depths
    if maps.gt is not None:
        _gt_error_figures(sec, depths, maps.gt, valid)
    elif "zavg" in depths and len(depths) > 1:
        errs = {m: ((d - depths["zavg"]) * 1000)[valid] for m, d in depths.items()
                if m != "zavg"}
        sec.parts.append("<h3>Change to Z_avg</h3>")
        sec.add("histograms", fig_histograms, errs, "z - z_avg [mm]",
                "refinement relative to Z_avg (no ground truth)",
                caption="Histograms of each solver's change to the LiDAR baseline.")


def _gt_error_figures(sec: _Section, depths: dict[str, np.ndarray], gt: np.ndarray,
                      valid: np.ndarray) -> None:
    """Histograms of the signed error, and its profile across the true depth edges."""
    from hndr_classic.metrics import edge_side_profile

    errs = {m: ((d - gt) * 1000)[valid] for m, d in depths.items()}
    sec.parts.append("<h3>Error histograms</h3>")
    sec.add("histograms", fig_histograms, errs, "signed depth error z - z_gt [mm]",
            "error against ground truth",
            caption="Histograms of the signed depth error over the pixels of the "
                    "ground-truth metrics; values beyond the axis are counted in the end bins.")
    profiles = {m: edge_side_profile(d, gt, valid) for m, d in depths.items()}
    # The heading and the figure share one emptiness test (the figure returns None).
    if _has_edge_pixels(profiles):
        sec.parts.append("<h3>Across depth edges</h3>")
    sec.add("edge_profile", fig_edge_profile, profiles,
            caption="Mean signed error by distance from the true depth edges (jumps of "
                    "over 5 % between neighbours), each side separately. A window that "
                    "reaches across an edge pulls background pixels to the foreground "
                    "(negative on the left, \"foreground fattening\"); the blurred phone "
                    "depth errs on both sides alike.")


def _uncertainty_sections(sec: _Section, results: dict, maps: _Maps) -> None:
    """One uncertainty section per method that gave error bars.

    Only with ground truth: without it nothing can check them.
    """
    if maps.gt is None:
        return
    for m, sig in maps.sigmas.items():
        p_, f_ = uncertainty_section(sec.figs_dir, sec.bundle, maps.depths[m], sig, maps.gt, m,
                                     gt_range_m(results, sec.bundle))
        sec.parts.extend(p_)
        sec.figs.extend(f_)


def _disagreement_section(sec: _Section, results: dict, maps: _Maps, pair: tuple[str, str] | None,
                          diffs: dict[str, np.ndarray], valid: np.ndarray) -> None:
    """Where the methods disagree: the region masks, the findings and the region table.

    The region statistics are also kept in ``results["_region_stats"][bundle]``.
    """
    gt, depths, image = maps.gt, maps.depths, maps.image
    textured = texture_mask(image)
    edge_src = "ground truth" if gt is not None else "Z_avg" if "zavg" in depths else pair[0] if pair else next(iter(depths))
    edge_depth = gt if gt is not None else depths.get("zavg", next(iter(depths.values())))
    near = depth_edge_mask(edge_depth)
    sec.parts.append("<h3>Where the methods disagree</h3>")
    sec.add("regions", fig_regions, image, textured, near, edge_src,
            caption=f"Region definitions: textured = reference-image gradient ≥ "
                    f"{TEXTURE_THRESHOLD:g} grey levels/px; near edges = within "
                    f"{edge_radius_px(image.shape)} px of a depth jump > {100 * EDGE_REL_JUMP:g}% "
                    f"in the {edge_src}.")
    regions = {"textured": textured & valid, "textureless": ~textured & valid,
               "near edges": near & valid, "away from edges": ~near & valid}
    if not diffs:
        return
    stats = region_stats(diffs, regions)
    if pair:
        sec.parts.append("<ul class='findings'>" + "".join(
            f"<li>{html.escape(s)}</li>" for s in disagreement_sentences(
                stats, pair, gt is not None)) + "</ul>")
    sec.parts.append(_stats_table(stats))
    results.setdefault("_region_stats", {})[sec.bundle] = stats


def _config_details(results: dict, bundle: str, methods: list[str]) -> str:
    """A collapsed block with each run's request and the config the method used."""
    import json

    items = []
    for m in methods:
        rec = main_record(results, bundle, m)
        if rec is None:
            continue
        body = {"status": rec.get("status"), "request": rec.get("request"),
                "config": rec.get("config"), "notes": rec.get("notes") or None,
                "error": rec.get("error")}
        body = {k: v for k, v in body.items() if v is not None}
        items.append(f"<h4>{html.escape(_label(m))}</h4><pre>"
                     f"{html.escape(json.dumps(body, indent=1, default=str))}</pre>")
    if not items:
        return ""
    return ("<details><summary>Configurations used (from results.json)</summary>"
            + "".join(items) + "</details>")


def _bundle_regions(results: dict, bundle: str, cache: dict):
    """(gt, regions) of a bundle with ground truth, for region-wise GT errors."""
    if bundle not in cache:
        from hndr_classic.bundle import load_bundle
        from hndr_classic.metrics import evaluation_mask

        with load_bundle(results["bundles"][bundle]["path"], warn=False) as b:
            gt, image = b.gt_depth, b.image(0)
        if gt is None:
            cache[bundle] = None
        else:
            valid = evaluation_mask(gt, *gt_range_m(results, bundle))
            tex, near = texture_mask(image), depth_edge_mask(gt)
            cache[bundle] = (gt, {"textured": tex & valid, "textureless": ~tex & valid,
                                  "near edges": near & valid})
    return cache[bundle]


def ablation_region_table(out_dir: Path, results: dict, rows: list[dict]) -> str:
    """HTML table of each variant's GT MAE (mm) in textured / textureless / near-edge
    pixels: the no-LiDAR ablation should fail in textureless regions only."""
    from hndr_classic.result import load_depth_file

    cache: dict = {}
    body = []
    for r in rows:
        rec = r["record"]
        if rec.get("status") != OK:
            continue
        ctx = _bundle_regions(results, r["bundle"], cache)
        if ctx is None:
            continue
        gt, regions = ctx
        err = np.abs(load_depth_file(out_dir / rec["depth_path"]) - gt) * 1000
        cells = []
        for mask in regions.values():
            sel = mask & np.isfinite(err)
            cells.append(f"<td>{np.mean(err[sel]):.2f}</td>" if sel.any() else "<td>–</td>")
        body.append(f"<tr><td>{html.escape(r['bundle'])}</td><td>{html.escape(r['method'])}"
                    f"</td><td>{html.escape(r['variant'])}</td>{''.join(cells)}</tr>")
    if not body:
        return ""
    head = ("<tr><th>scene</th><th>method</th><th>variant</th><th>GT MAE textured [mm]</th>"
            "<th>GT MAE textureless [mm]</th><th>GT MAE near edges [mm]</th></tr>")
    return "<h3>Ground-truth error by region</h3><table>" + head + "".join(body) + "</table>"


def ablation_section(out_dir: Path, results: dict, name: str) -> tuple[str, list[str]]:
    from compare.ablations import ABLATIONS
    from compare.tables import ablation_rows, ablation_table

    a = ABLATIONS[name]
    rows = ablation_rows(results, name)
    has_gt = any(results["bundles"][r["bundle"]].get("has_gt") for r in rows)
    parts = [f'<section id="ablation-{name}"><h2>Ablation: {html.escape(a.title)}</h2>',
             f'<p class="note">{html.escape(a.expectation)}</p>',
             md_table_to_html(ablation_table(results, name))]
    figs = []
    rel = f"figures/ablation_{name}.png"
    if fig_ablation(out_dir / rel, name, rows, has_gt) is not None:
        figs.append(rel)
        parts.append(_figure(rel, f"{a.title}: each solver's quality per variant."))
    parts.append(ablation_region_table(out_dir, results, rows))
    unsupported = sorted({(r["method"], r["record"].get("error", "")) for r in rows
                          if r["record"].get("status") == "unsupported"})
    if unsupported:
        parts.append("<p class='note'>Not supported: " + "; ".join(
            f"{html.escape(m)} ({html.escape(e)})" for m, e in unsupported) + "</p>")
    parts.append("</section>")
    return "\n".join(parts), figs


def render_report(out_dir, results: dict, progress: bool = False) -> tuple[str, list[str]]:
    """Make every figure and return (page HTML, figure paths relative to DIR)."""
    from compare.tables import coverage_table, gt_table, methods_in, pe_table, runtime_table
    from hndr_classic.progress import progress_bar

    out_dir = Path(out_dir)
    methods = methods_in(results)
    figs: list[str] = []
    missing = results.get("missing_methods") or {}
    body = ["<section><h2>Summary</h2>"]
    if missing:
        body.append("<p class='missing'>Not run here: " + "; ".join(
            f"<b>{html.escape(m)}</b> ({html.escape(w)})" for m, w in missing.items()) + "</p>")
    bad = results.get("failed_bundles") or {}
    if bad:
        body.append("<p class='missing'>Bundles that failed validation (not compared): "
                    + "; ".join(f"<b>{html.escape(k)}</b> ({html.escape(str(r.get('error')))})"
                                for k, r in bad.items()) + "</p>")
    body += ["<h3>Photometric error (paper Table 1 layout): MAE/MSE, 0–255</h3>",
             md_table_to_html(pe_table(results))]
    gt = gt_table(results)
    if gt:
        body += ["<h3>Ground-truth depth error: MAE/RMSE [mm]</h3>", md_table_to_html(gt)]
    body += ["<h3>Coverage: share of pixels each method defined, PE / GT</h3>",
             md_table_to_html(coverage_table(results)),
             "<p class='note'>Headline PE and GT figures cover every reference pixel and "
             "every valid ground-truth pixel: undefined predictions are filled with Z_avg "
             "and counted; † marks coverage below 99 %.</p>"]
    body += ["<h3>Runtime / peak memory</h3>", md_table_to_html(runtime_table(results)),
             "<p class='note'>Photometric error alone cannot rank methods on synthetic "
             "bundles with pose noise (a shared pose error is absorbed into depth): read it "
             "beside the ground-truth error.</p></section>"]
    for bundle in progress_bar(list(results.get("main", {})), desc="report", unit="scene",
                               enable=progress):
        h, f = bundle_section(out_dir, results, bundle, methods)
        body.append(h)
        figs += f
    for name in results.get("ablations", {}):
        h, f = ablation_section(out_dir, results, name)
        body.append(h)
        figs += f
    nav = " · ".join(f'<a href="#bundle-{html.escape(b)}" style="color:#cfe3ff">'
                     f"{html.escape(b)}</a>" for b in results.get("main", {}))
    page = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            "<title>HNDR comparison</title>"
            f"<style>{CSS}</style></head><body><header><h1>HNDR comparison: "
            "implicit (MLP) vs explicit (least squares) depth refinement</h1>"
            f"<p>Methods: {html.escape(', '.join(methods) or 'none')} · scenes: {nav}</p>"
            "</header><main>" + "\n".join(body) + "</main></body></html>\n")
    return page, figs


def write_report(out_dir, results: dict, progress: bool = False) -> Path:
    """Write ``DIR/report.html`` (figures in ``DIR/figures/``) atomically."""
    out_dir = Path(out_dir)
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    page, _ = render_report(out_dir, results, progress)
    path = out_dir / "report.html"
    with atomic_open(path) as f:
        f.write(page)
    return path
