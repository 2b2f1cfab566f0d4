"""The HTML page of ``btfcap validate``: one self-contained file (images embedded as PNG).

Sections: the metrics table, the per-view distance against view elevation, contact sheets
(ground truth next to each method for a few views that were not inputs) and pixel histograms of
those slices, as in Fig. 7 of the paper.
"""

from __future__ import annotations

import base64
import html
import io
from typing import Any

import cv2
import numpy as np

from processing.btf.measured import MeasuredSet
from processing.core.color import linear_to_srgb8

_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
_COLORS = {
    "ground truth": "#222222",
    "ours": "#d62728",
    "paper": "#ff7f0e",
    "top_view": "#1f77b4",
    "brdf_modulated": "#2ca02c",
    "direct_interp": "#9467bd",
}
_METRICS = (
    ("w1_pixel", "W1 pixels", "lower is better"),
    ("w1_subband", "W1 subbands", "relative to each band's RMS; lower is better"),
    ("rmse", "RMSE", "lower is better; sees position"),
    ("ssim", "SSIM", "higher is better; sees position"),
    ("hf_energy_ratio", "fine-detail energy / truth", "1 is right, < 1 detail lost"),
    ("detail_retention", "fine-band energy / target stats", "1 is right, < 1 is cross-fading"),
)
_RATIOS = ("hf_energy_ratio", "detail_retention")
_HIGHER_BETTER = ("ssim",)
_RING_METRICS = (
    ("w1_pixel", "W1 pixels"),
    ("w1_subband", "W1 subbands"),
    ("rmse", "RMSE"),
    ("ssim", "SSIM"),
)


def _png_data_uri(rgb8: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _thumb(image: np.ndarray, scale: float, px: int = 160) -> str:
    rgb8 = linear_to_srgb8(np.clip(image * scale, 0.0, 1.0))
    if rgb8.shape[0] < px:
        f = int(np.ceil(px / rgb8.shape[0]))
        rgb8 = np.repeat(np.repeat(rgb8, f, axis=0), f, axis=1)
    return _png_data_uri(rgb8)


def _figure_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _per_view_plot(result: dict[str, Any]) -> str | None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    per_view = result.get("per_view", {})
    if not any(per_view.values()):
        return None
    fig = Figure(figsize=(8, 3.2))
    axes = fig.subplots(1, 2)
    for ax, key, title in zip(
        axes, ("w1_pixel", "w1_subband"), ("W1 pixels", "W1 subbands"), strict=True
    ):
        for m, rows in per_view.items():
            if not rows:
                continue
            th = np.array([r["theta_v"] for r in rows])
            val = np.array([r[key] for r in rows])
            ut = np.unique(th)
            ax.plot(ut, [val[th == t].mean() for t in ut], "o-", label=m, color=_COLORS.get(m))
        ax.set_xlabel("view θ (degrees)")
        ax.set_title(f"{title}, mean over each ring")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _figure_uri(fig)


def _histogram_plot(images: dict[str, np.ndarray], title: str) -> str:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2, 2.8))
    ax = fig.subplots()
    lum = {k: (v.reshape(-1, 3) @ _LUMA) for k, v in images.items()}
    hi = float(np.percentile(lum["ground truth"], 99.8)) * 1.6 or 1.0
    bins = np.linspace(0.0, hi, 60)
    ymax = 0.0
    for k, y in lum.items():
        h, e = np.histogram(np.clip(y, 0, hi), bins=bins, density=True)
        c = 0.5 * (e[1:] + e[:-1])
        if k == "ground truth":
            ymax = float(h.max())
            ax.fill_between(c, h, color="#bbbbbb", label=k, step="mid")
        else:
            ax.step(c, h, where="mid", color=_COLORS.get(k), label=k, lw=1.3)
    # a method whose histogram is one spike (a flat texture) must not squash the others
    ax.set_ylim(0, 2.0 * ymax if ymax > 0 else None)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("luminance (BTF value)", fontsize=8)
    ax.set_yticks([])
    ax.legend(fontsize=6)
    return _figure_uri(fig)


def _metrics_table(table: dict[str, dict[str, float]], methods: list[str]) -> str:
    esc = html.escape
    parts = ["<table><tr><th class='l'>method</th>"]
    parts += [
        f"<th>{esc(name)}<br><span class='note'>{esc(h)}</span></th>" for _, name, h in _METRICS
    ]
    parts.append("<th>slices</th></tr>")
    best = {}
    for key, _, _ in _METRICS:
        vals: dict[str, float] = {
            m: float(table[m][key]) for m in methods if table[m].get(key) is not None
        }
        if vals:
            if key in _RATIOS:
                best[key] = min(vals, key=lambda m: abs(np.log(max(vals[m], 1e-12))))
            elif key in _HIGHER_BETTER:
                best[key] = max(vals, key=lambda m: vals[m])
            else:
                best[key] = min(vals, key=lambda m: vals[m])
    for m in methods:
        row = [f"<tr><td class='l'>{esc(m)}</td>"]
        for key, _, _ in _METRICS:
            v = table[m].get(key)
            cls = " class='best'" if best.get(key) == m else ""
            row.append(f"<td{cls}>{'–' if v is None else f'{v:.4g}'}</td>")
        row.append(f"<td>{table[m].get('slices', '')}</td>")
        parts.append("".join(row) + "</tr>")
    parts.append("</table>")
    return "".join(parts)


def _ring_table(rings: dict[str, list[dict[str, Any]]], name: str, symbol: str) -> str:
    """One row per ring of ``name`` (theta_v or theta_i), one column per method and metric."""
    esc = html.escape
    methods = [m for m, rows in rings.items() if rows]
    if not methods:
        return ""
    thetas = sorted({r[name] for m in methods for r in rings[m]})
    by = {m: {r[name]: r for r in rings[m]} for m in methods}
    parts = [f"<table><tr><th class='l' rowspan='2'>{symbol}</th>"]
    parts += [f"<th colspan='{len(methods)}'>{esc(t)}</th>" for _, t in _RING_METRICS]
    parts.append("<th rowspan='2'>slices</th></tr><tr>")
    parts += [f"<th>{esc(m)}</th>" for _ in _RING_METRICS for m in methods]
    parts.append("</tr>")
    for t in thetas:
        row = [f"<tr><td class='l'>{t:g}°</td>"]
        for key, _ in _RING_METRICS:
            vals = {m: by[m][t].get(key) for m in methods if t in by[m]}
            known = {m: v for m, v in vals.items() if v is not None}
            pick = max if key in _HIGHER_BETTER else min
            best = pick(known, key=lambda m: known[m]) if known else None
            for m in methods:
                v = vals.get(m)
                cls = " class='best'" if m == best else ""
                row.append(f"<td{cls}>{'–' if v is None else f'{v:.4g}'}</td>")
        first = next(by[m][t] for m in methods if t in by[m])
        row.append(f"<td>{first.get('slices', '')}</td></tr>")
        parts.append("".join(row))
    parts.append("</table>")
    return "".join(parts)


def render_report(
    result: dict[str, Any],
    thumbs: dict[tuple, dict[str, np.ndarray]],
    measured: MeasuredSet | None = None,
) -> str:
    """The report page as one HTML string (no external resources)."""
    methods = list(result["methods"])
    esc = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>btfcap validation: {esc(str(result.get('ground_truth', '')))}</title>",
        "<style>body{font-family:sans-serif;margin:24px;color:#222;max-width:1150px}"
        "table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:4px 8px;"
        "text-align:right}th{background:#f3f3f3}td.l,th.l{text-align:left}.best{font-weight:bold;"
        "background:#e8f5e9}.sheet td{border:none;padding:2px;text-align:center;font-size:11px}"
        ".sheet img{image-rendering:pixelated;width:160px;height:160px}.note{color:#555;"
        "font-size:13px}.hist img{margin:4px}</style></head><body>",
        "<h1>Reconstruction against ground truth</h1>",
        f"<p>Ground truth <b>{esc(str(result.get('ground_truth', '')))}</b>: "
        f"{result['pairs']} slices at {result['size']}&times;{result['size']} px. Inputs: "
        f"{len(result['input_views'])} views with {esc(str(result['lights_per_view']))} lights "
        f"each; distances over the {result['evaluated_views']} views that were not inputs. "
        f"{result['seconds']} s.</p>",
    ]
    # metrics tables
    parts.append("<h2>Distances to the ground truth, views that were not inputs</h2>")
    parts.append(_metrics_table(result["methods"], methods))
    held = result.get("held_out_lights") or {}
    if held:
        parts.append(
            "<h2>Input views at the lights that were not inputs</h2><p class='note'>Only the "
            "light interpolation acts here: blending differently lit images (direct_interp) "
            "averages shadows and highlights away, a detail retention below 1.</p>"
        )
        parts.append(_metrics_table(held, [m for m in methods if m in held]))
    if result.get("ours_vs"):
        items = ", ".join(
            f"{esc(m)}: {r['w1_pixel']:.2f}&times; (pixels), {r['w1_subband']:.2f}&times; "
            f"(subbands), {r['rmse']:.2f}&times; (RMSE)"
            for m, r in result["ours_vs"].items()
            if r.get("w1_pixel") and r.get("w1_subband") and r.get("rmse")
        )
        parts.append(f"<p class='note'>Other methods' distances relative to ours: {items}.</p>")
    for key, name, title, symbol in (
        ("per_theta_v", "theta_v", "By ring of view elevation, views that were not inputs", "θ_v"),
        ("per_theta_i", "theta_i", "By ring of light elevation, views that were not inputs", "θ_i"),
        ("held_out_per_theta_i", "theta_i", "By ring of light elevation, held-out lights", "θ_i"),
    ):
        table = _ring_table(result.get(key) or {}, name, symbol)
        if table:
            parts.append(f"<h2>{esc(title)}</h2>{table}")
    plot = _per_view_plot(result)
    if plot:
        parts.append(f"<img src='{plot}' alt='distance against view elevation'>")
    # contact sheets
    if thumbs:
        cols = ["ground truth"] + methods
        parts.append("<h2>Contact sheets (views that were not inputs)</h2>")
        parts.append(
            "<p class='note'>Each row shares one exposure, set from the ground truth; "
            "sRGB display of linear BTF values.</p><table class='sheet'><tr>"
        )
        parts += [f"<td><b>{esc(c)}</b></td>" for c in cols]
        parts.append("</tr>")
        for (light, view), imgs in thumbs.items():
            gt = imgs["ground truth"]
            scale = 0.85 / max(float(np.percentile(gt.reshape(-1, 3) @ _LUMA, 99.5)), 1e-6)
            parts.append("<tr>")
            for c in cols:
                if c in imgs:
                    parts.append(f"<td><img src='{_thumb(imgs[c], scale)}' alt='{esc(c)}'></td>")
            parts.append(
                f"<td class='l'>light ({light[0]:g}°, {light[1]:g}°)<br>"
                f"view ({view[0]:g}°, {view[1]:g}°)</td></tr>"
            )
        parts.append("</table>")
        parts.append("<h2>Pixel histograms (as Fig. 7)</h2><div class='hist'>")
        for (light, view), imgs in list(thumbs.items())[:6]:
            title = f"light ({light[0]:g}°, {light[1]:g}°), view ({view[0]:g}°, {view[1]:g}°)"
            parts.append(f"<img src='{_histogram_plot(imgs, title)}' alt='{esc(title)}'>")
        parts.append("</div>")
    parts.append(
        "<p class='note'>W1: Wasserstein-1 distance between value distributions (per channel; "
        "subbands: the high-pass and every oriented band of a 4-orientation steerable pyramid, "
        "each relative to the ground-truth band's RMS, averaged). Fine-detail energy: "
        "spectral energy above 1/4 cycle per pixel, summed over the slices, relative to the "
        "ground truth's. Fine-band energy: the high-pass and finest oriented subbands of the "
        "result, relative to what the blended target statistics give them (cross-fading of "
        "differently lit images lowers it). RMSE and SSIM compare pixel by pixel, so they see "
        "parallax and misplaced shadows that the distributions' W1 does not; SSIM: Gaussian "
        "window of 1.5 px, L = 1, per channel.</p>"
    )
    parts.append("</body></html>\n")
    return "".join(parts)
