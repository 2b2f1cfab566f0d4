"""``report.html`` of an export bundle: one page a user can read, keep and send.

Sections: the capture (shots kept, rejected, flagged; slices and views), calibration quality,
light coverage per view (the measured light directions on the unit disk beside the bonn81
directions, with the share of bonn81 directions within 15° of a measurement), QA flags with their
reasons, the preview renders, and the files with their sizes (the full BTF beside the stats BTF).
The renders are linked relative to the page (they sit in the bundle); the small coverage plots
are embedded as PNG data.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.derived_records import Lights, read_qa
from processing.btf.measured import MeasuredSet
from processing.core.directions import BONN81, to_vector
from processing.core.errors import BtfcapError
from processing.store.durable import DurableFile

COVERAGE_RADIUS_DEG = 15.0

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:24px auto;
max-width:1100px;color:#1d2330;background:#fafbfc;line-height:1.45}
h1{font-size:26px;margin:0 0 4px} h2{font-size:19px;margin:28px 0 8px;border-bottom:1px solid
#d8dde6;padding-bottom:4px} .sub{color:#5b6577} table{border-collapse:collapse;margin:6px 0}
td,th{padding:4px 10px;border-bottom:1px solid #e3e7ee;text-align:left;font-size:14px}
th{background:#eef1f6} td.n{text-align:right;font-variant-numeric:tabular-nums}
.cards{display:flex;flex-wrap:wrap;gap:12px} .card{background:#fff;border:1px solid #dde2ea;
border-radius:6px;padding:10px 14px;min-width:150px} .card b{display:block;font-size:22px}
.good{color:#1a7f37} .warn{color:#b26b00} .bad{color:#c62828}
.renders{display:flex;gap:16px;flex-wrap:wrap} figure{margin:0} figcaption{font-size:13px;
color:#5b6577} .cov{display:flex;flex-wrap:wrap;gap:10px} .cov figure{background:#fff;
border:1px solid #dde2ea;border-radius:6px;padding:6px}
"""


def _esc(x: Any) -> str:
    return html.escape(str(x))


def format_bytes(n: int) -> str:
    """A file size for people: ``"512 B"``, ``"1.5 KB"``, ``"3.2 GB"`` (units of 1024)."""
    v = float(n)
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if v < 1024 or unit == "TB":
            return f"{v:.0f} {unit}" if unit == "B" else f"{v:.1f} {unit}"
        v /= 1024
    return f"{n} B"


def _png_uri(bgr: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise BtfcapError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode()


def coverage_fraction(lights_deg: np.ndarray, radius_deg: float = COVERAGE_RADIUS_DEG) -> float:
    """Share of the 81 bonn81 directions within ``radius_deg`` of at least one measured light."""
    if len(lights_deg) == 0:
        return 0.0
    a = to_vector(BONN81[:, 0], BONN81[:, 1])
    b = to_vector(np.asarray(lights_deg)[:, 0], np.asarray(lights_deg)[:, 1])
    cos = np.clip(a @ b.T, -1.0, 1.0)
    return float(np.mean(np.degrees(np.arccos(cos.max(axis=1))) <= radius_deg))


def coverage_plot(lights_deg: np.ndarray, view_deg: tuple[float, float], px: int = 180) -> str:
    """A unit-disk plot (data URI): bonn81 directions as rings, measured lights as dots, the
    view as a cross; θ = 90° at the rim, φ = 0 to the right, 90° up."""
    img = np.full((px, px, 3), 255, np.uint8)
    c, r = px / 2.0, px / 2.0 - 8

    def at(t: float, p: float) -> tuple[int, int]:
        x, y = (
            np.sin(np.radians(t)) * np.cos(np.radians(p)),
            np.sin(np.radians(t)) * np.sin(np.radians(p)),
        )
        return int(round(c + r * x)), int(round(c - r * y))

    cv2.circle(img, (int(c), int(c)), int(r), (170, 170, 170), 1, cv2.LINE_AA)
    for t in (30, 60):
        cv2.circle(img, (int(c), int(c)), int(r * np.sin(np.radians(t))), (225, 225, 225), 1)
    for t, p in BONN81:
        cv2.circle(img, at(t, p), 3, (200, 200, 200), 1, cv2.LINE_AA)
    for t, p in np.asarray(lights_deg).reshape(-1, 2):
        cv2.circle(img, at(t, p), 3, (40, 110, 230), -1, cv2.LINE_AA)  # BGR: orange-ish blue
    x, y = at(*view_deg)
    cv2.drawMarker(img, (x, y), (40, 40, 200), cv2.MARKER_CROSS, 12, 2)
    return _png_uri(img)


def _rel(path: Path, out: Path) -> str:
    try:
        return Path(os.path.relpath(path, out)).as_posix()
    except ValueError:
        return path.as_uri()


def _calibration_rows(cal: dict[str, Any] | None) -> tuple[str, str]:
    if not cal:
        return "<p class='warn'>No camera calibration is stored in this session.</p>", "warn"
    rms = cal.get("rms_px")
    cls = (
        "good"
        if rms is not None and rms < 0.5
        else "warn"
        if rms is not None and rms < 1.0
        else "bad"
    )
    verdict = {"good": "good", "warn": "acceptable", "bad": "poor: recalibrate"}[cls]
    rows = [
        ("Method", cal.get("method", "?")),
        (
            "Reprojection error (RMS)",
            f"{rms:.3f} px — <span class='{cls}'>{verdict}</span>" if rms is not None else "?",
        ),  # fmt: skip
        ("Checkerboard photos used", cal.get("n_used", "?")),
        (
            "Frame coverage by corners",
            f"{100 * cal['coverage']:.0f} %" if "coverage" in cal else "?",
        ),
        ("Image size", "×".join(str(v) for v in cal.get("image_size", [])) or "?"),
    ]
    body = "".join(f"<tr><th>{_esc(k)}</th><td>{v}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>", cls


def _json_object(path: Path) -> dict[str, Any]:
    """A derived JSON file as a dict; empty when missing or not an object (the report then
    says what is missing instead of failing)."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _target_rows(geo: dict[str, Any], lights: dict[str, Any]) -> str:
    """The target fit per board (residuals, deviation from the layout, a board named off the
    layout), the flash positions' uncertainty, and the shots the camera-bump guard flagged."""
    if not isinstance(geo.get("boards"), list) or not geo["boards"]:
        return "<p class='warn'>No board geometry in derived/ (process the session).</p>"
    fit = geo.get("target_fit") or {}
    held = bool(fit.get("held_by_layout"))
    tol = fit.get("tolerance") or {}
    head = (
        f"<p>All boards in one fit, held to the layout within {tol.get('position_mm', '?')} mm"
        f" and {tol.get('angle_deg', '?')}° (RMS {fit.get('rms_px') or float('nan'):.2f} px)."
        if held
        else "<p class='warn'>Each board posed from its own corners: "
        + _esc("; ".join(fit.get("notes") or ["no layout"]))
    ) + "</p>"
    rows = []
    for b in geo["boards"]:
        if not isinstance(b, dict) or "id" not in b:
            continue
        f: dict[str, Any] = b["fit"] if isinstance(b.get("fit"), dict) else {}
        res = f.get("residual_px") or []
        off = f.get("off_layout") or ""
        cls = "bad" if off or not b.get("ok") else ("warn" if res and max(res) > 1.0 else "good")
        dev = (
            f"{f['deviation_mm']:.2f} mm, {f['deviation_deg']:.2f}°"
            if f.get("deviation_mm") is not None and f.get("deviation_deg") is not None
            else "–"
        )
        rows.append(
            f"<tr><td>{_esc(b['id'])}</td><td class='n {cls}'>"
            f"{max(res) if res else float('nan'):.2f} px</td><td class='n'>{_esc(dev)}</td>"
            f"<td>{_esc(off or '; '.join(b.get('problems') or []))}</td></tr>"
        )
    entries = [x for x in (lights.get("shots") or []) if isinstance(x, dict)]
    unc = [
        float(x["uncertainty_mm"])
        for x in entries
        if isinstance(x.get("uncertainty_mm"), int | float) and x["uncertainty_mm"] > 0
    ]
    moved = [x for x in entries if "camera_moved" in (x.get("flags") or {})]
    reposed = [str(x.get("shot_id")) for x in moved if x.get("pose")]
    lost = [str(x.get("shot_id")) for x in moved if not x.get("pose")]
    tail = ""
    if unc:
        tail += f"<p>Flash position uncertainty: median {float(np.median(unc)):.1f} mm.</p>"
    if reposed:
        tail += (
            f"<p>Camera moved (tripod knocked) in {len(reposed)} shot(s): "
            f"{_esc(', '.join(reposed))}; the target was re-posed for them on their own photos"
            " and they gave slices.</p>"
        )
    if lost:
        tail += (
            f"<p class='bad'>Camera moved (tripod knocked) in {len(lost)} shot(s): "
            f"{_esc(', '.join(lost))}; they could not be re-posed and gave no slices.</p>"
        )
    return (
        head + "<table><tr><th>Board</th><th>Worst corner residual</th><th>Off its place in the"
        " layout</th><th>Flag</th></tr>" + "".join(rows) + "</table>" + tail
    )


def _colour_rows(colour: dict[str, Any], lens: dict[str, Any]) -> str:
    """The colour chart's fit (each patch's ΔE2000 before and after the colour matrix, the
    matrix) and where the lens's vignetting correction came from."""
    parts = []
    patches = [p for p in (colour.get("patches") or []) if isinstance(p, dict)]
    if colour.get("found") and patches:
        summ = colour.get("summary") or {}
        b, a = summ.get("delta_e2000_before") or {}, summ.get("delta_e2000_after") or {}
        parts.append(
            f"<p>ColorChecker Classic ({_esc(colour.get('source', '?'))}, sampled on"
            f" {len(colour.get('shots') or [])} shots): ΔE2000 median"
            f" {float(b.get('median', float('nan'))):.2f} before the colour matrix,"
            f" <b>{float(a.get('median', float('nan'))):.2f}</b> after (worst"
            f" {float(a.get('max', float('nan'))):.2f}); slices are linear Rec.709.</p>"
        )
        rows = []
        for p in patches:
            after = float(p.get("delta_e2000_after", float("nan")))
            cls = "good" if after <= 2 else "warn" if after <= 5 else "bad"
            rows.append(
                f"<tr><td class='n'>{_esc(p.get('index'))}</td><td>{_esc(p.get('name'))}</td>"
                f"<td class='n'>{float(p.get('delta_e2000_before', float('nan'))):.2f}</td>"
                f"<td class='n {cls}'>{after:.2f}</td></tr>"
            )
        m = colour.get("matrix") or []
        mat = "<br>".join(" ".join(f"{float(v):+.3f}" for v in row) for row in m)
        parts.append(
            "<table><tr><th>#</th><th>Patch</th><th>ΔE2000 before</th><th>ΔE2000 after</th>"
            "</tr>" + "".join(rows) + f"</table><p>Colour matrix (applied to the white-balanced"
            f" camera RGB):<br><code>{mat}</code></p>"
        )
    elif colour:
        parts.append(
            "<p class='warn'>No colour correction: "
            + _esc(colour.get("note") or "no colour chart")
            + " (slices are the camera's white-balanced RGB).</p>"
        )
    else:
        parts.append("<p class='sub'>No colour stage in derived/ (process the session).</p>")
    if lens:
        src = lens.get("source", "none")
        notes = "; ".join(str(n) for n in lens.get("notes") or [])
        corner = lens.get("corner_relative_illumination")
        what = {
            "flat field": "from the flat-field photo",
            "lensfun": "from lensfun's profile of the lens",
            "strength": "from the typed vignetting strength",
        }.get(src, "none (not corrected)")
        line = f"<p>Vignetting correction: {_esc(what)}"
        if isinstance(corner, int | float):
            line += f"; the corners receive {100 * corner:.0f} % of the centre's light"
        parts.append(line + "." + (f" <span class='sub'>{_esc(notes)}</span>" if notes else ""))
        parts[-1] += "</p>"
    return "".join(parts)


def write_report(
    session: Any,
    measured: MeasuredSet,
    out: str | Path,
    *,
    files: dict[str, Path],
    sizes: dict[str, Any],
    provenance: dict[str, Any] | None = None,
) -> Path:
    """Write ``out/report.html`` for an export bundle and return its path."""
    out = Path(out)
    shots = list(session.shots)
    rejected = [s for s in shots if s.rejected]
    flagged = [s for s in shots if s.flags and not s.rejected]
    qa = read_qa(Path(session.derived_dir) / "qa.json")
    lights = Lights.read(Path(session.derived_dir) / "lights.json")
    views = measured.views()
    vdirs = measured.view_directions()
    top = measured.top_view_id()

    cards = [
        ("Shots kept", len(shots) - len(rejected)),
        ("Rejected", len(rejected)),
        ("Flagged", len(flagged)),
        ("Measured slices", len(measured)),
        ("Views (boards)", len(views)),
        ("Slice size", f"{measured.size} px"),
    ]
    card_html = "".join(f"<div class='card'>{_esc(k)}<b>{_esc(v)}</b></div>" for k, v in cards)
    cal_html, _ = _calibration_rows(session.calibration)
    target_html = _target_rows(
        _json_object(Path(session.derived_dir) / "geometry.json"),
        _json_object(Path(session.derived_dir) / "lights.json"),
    )

    colour_html = _colour_rows(
        _json_object(Path(session.derived_dir) / "color.json"),
        _json_object(Path(session.derived_dir) / "vignetting.json"),
    )

    cov_rows, cov_figs = [], []
    for vid, group in views.items():
        ls = np.array([[s.theta_i, s.phi_i] for s in group])
        frac = coverage_fraction(ls)
        cls = "good" if frac >= 0.6 else "warn" if frac >= 0.3 else "bad"
        t, p = vdirs[vid]
        mark = " (top view: base textures)" if vid == top else ""
        cov_rows.append(
            f"<tr><td>{_esc(vid)}{_esc(mark)}</td><td class='n'>{t:.1f}°</td><td class='n'>"
            f"{p:.1f}°</td><td class='n'>{len(group)}</td><td class='n {cls}'>{100 * frac:.0f} %"
            "</td></tr>"
        )
        cov_figs.append(
            f"<figure><img src='{coverage_plot(ls, (t, p))}' width='180' height='180' "
            f"alt='light coverage of {_esc(vid)}'><figcaption>{_esc(vid)}: {len(group)} lights"
            "</figcaption></figure>"
        )

    flag_rows = []
    for s in shots:
        reasons = dict(s.flags)
        for k, v in (qa.get(s.id) or {}).items():
            reasons.setdefault(k, v)
        if not reasons and not s.rejected:
            continue
        status = "rejected" + (f": {s.reject_reason}" if getattr(s, "reject_reason", None) else "")
        flag_rows.append(
            f"<tr><td>{_esc(s.id)}</td><td>{_esc(s.name)}</td>"
            f"<td>{_esc(status) if s.rejected else 'kept'}</td><td>"
            + "<br>".join(f"<b>{_esc(k)}</b>: {_esc(v)}" for k, v in reasons.items())
            + "</td></tr>"
        )
    flags_html = (
        "<table><tr><th>Shot</th><th>File</th><th>Status</th><th>Flags</th></tr>"
        + "".join(flag_rows)
        + "</table>"
        if flag_rows
        else "<p class='good'>No shot was flagged or rejected.</p>"
    )

    renders = []
    for key, cap in (("preview_sphere", "Sphere"), ("preview_cloth", "Draped cloth")):
        if key in files:
            renders.append(
                f"<figure><img src='{_esc(_rel(Path(files[key]), out))}' width='384' "
                f"height='384' alt='{cap}'><figcaption>{cap}: key light upper left, fill right"
                "</figcaption></figure>"
            )

    exr_b, st_b = int(sizes.get("exr_bytes", 0)), int(sizes.get("stats_bytes", 0))
    file_rows = [
        ("Full BTF (exr, half float)", files.get("btf"), exr_b,
         f"{sizes.get('exr_slices', '?')} slices of {measured.size} px"),
        ("Statistical BTF (stats)", files.get("stats"), st_b,
         f"{len(views.get(top, []))} base textures + {len(measured)} slices' inverse CDFs"),
    ]  # fmt: skip
    ftable = "".join(
        f"<tr><td>{_esc(n)}</td><td><a href='{_esc(_rel(Path(p), out))}'>"
        f"{_esc(Path(p).name)}</a></td><td class='n'>{format_bytes(b)}</td><td>{_esc(w)}</td></tr>"
        for n, p, b, w in file_rows
        if p is not None
    )
    ratio = exr_b / st_b if st_b else float("nan")
    power = lights.typical_power if lights is not None else None
    power_line = f"<p>Typical flash power (gray cards): {power:.4g}.</p>" if power else ""
    small_note = (
        f" (this export's sampling holds only {sizes.get('exr_slices', '?')} slices; a full "
        "bonn81 × bonn81 BTF has 6561)"
        if ratio < 1 or int(sizes.get("exr_slices", 6561) or 0) < 6561
        else ""
    )
    prov = json.dumps(provenance or {}, indent=1, default=str)
    created = session.manifest.get("created", "?") if hasattr(session, "manifest") else "?"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>btfcap export — {_esc(session.id)}</title>
<style>{_CSS}</style></head><body>
<h1>BTF export report</h1>
<div class="sub">Session <b>{_esc(session.id)}</b> · {_esc(session.path)} · captured {_esc(created)}
 · exported {_esc(_dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"))}</div>
<h2>What was captured</h2><div class="cards">{card_html}</div>{power_line}
<h2>Calibration quality</h2>{cal_html}
<h2>Target and flash geometry</h2>{target_html}
<h2>Colour and lens</h2>{colour_html}
<h2>Light coverage per view</h2>
<p class="sub">Share of the 81 bonn81 light directions within {COVERAGE_RADIUS_DEG:g}° of a
measured flash direction, per board (view). Plots: unit disk seen from above (θ = 90° at the rim,
φ = 0 to the right); gray rings are bonn81, dots the measured lights, the cross the view.</p>
<table><tr><th>View</th><th>θ_v</th><th>φ_v</th><th>Lights</th><th>Coverage</th></tr>
{"".join(cov_rows)}</table><div class="cov">{"".join(cov_figs)}</div>
<h2>QA flags</h2>{flags_html}
<h2>Preview renders</h2><div class="renders">{"".join(renders)}</div>
<h2>Files</h2><table><tr><th>What</th><th>File</th><th>Size</th><th>Content</th></tr>{ftable}
</table><p>The full BTF is <b>{ratio:.1f}×</b> the size of the statistical BTF{small_note},
from which <code>btfcap reconstruct --from-stats</code> rebuilds any slice, identical to the
session's reconstruction.</p>
<h2>Provenance</h2><pre>{_esc(prov)}</pre>
</body></html>
"""
    path = out / "report.html"
    try:
        with DurableFile(path) as f:
            f.write(page.encode("utf-8"))
    except OSError as e:
        raise BtfcapError(f"cannot write: {e.strerror or e}", path) from e
    return path
