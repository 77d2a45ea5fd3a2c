"""The user's report: one self-contained HTML page (no network, no other files).

The textured mesh in a 3D viewer (Google's <model-viewer>, its UMD build vendored from
npm in pipeline/assets/model-viewer, inlined; the GLB inlined as base64 and handed to it as a
blob URL), then the numbers a user checks: evaluation metrics, dimensions with their
sigma, per-video scale and sigma, registration scores, unobserved surface, the surface
that neither texture nor silhouettes pin (pipeline/texture/support.py: a warning above
UNSUPPORTED_WARN_FRAC of the area), and the mask contact sheets (inlined JPEGs). The
page records script errors in ``window.reportErrors`` and sets ``data-viewer="loaded"``
on <body> once the model is shown (or ``"error"``), which the headless-browser test reads.
The GLB is z up (board frame); glTF viewers are y up, hence ``orientation`` pitches it.
"""

from __future__ import annotations

import base64
import html
import json
import re
from dataclasses import dataclass, field

Z_UP_TO_Y_UP = "0deg -90deg 0deg"  # model-viewer orientation: roll pitch yaw
# a few percent of the surface is a patch a user would see on the mesh, not stray vertices
UNSUPPORTED_WARN_FRAC = 0.03


@dataclass
class ReportData:
    glb: bytes
    viewer_js: str
    title: str = "NeuralMeshing report"
    evaluation: dict | None = None  # data/eval/metrics.json
    dimensions: dict | None = None  # data/out/dimensions.json
    scale: dict | None = None  # data/fused/scale.json
    registration: dict | None = None  # data/refined/transforms.json (register + joint field)
    mesh: dict | None = None  # data/metrics/mesh.json (coverage)
    unsupported: dict | None = None  # data/out/textured/unsupported.json
    contact_sheets: dict[str, bytes] = field(default_factory=dict)  # video -> JPEG
    warnings: list[str] = field(default_factory=list)  # what the stages warned of, by stage


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    if isinstance(x, (list, tuple)):
        return ", ".join(_fmt(v, digits) for v in x)
    return html.escape(str(x))


def table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def evaluation_section(ev: dict) -> str:
    rows = []
    for mesh in ("textured", "vertex_colors"):
        for key in ("masked", "frame"):
            m = ev.get(mesh, {}).get(key)
            if m:
                rows.append([mesh, key, m["mae"], m["rmse"], m["psnr"], m["psnr_min_of_views"],
                             ev[mesh].get("mask_iou_mean")])  # fmt: skip
    p = ev.get("protocol", {})
    out = (f"<p>{p.get('frames')} frames drawn (seed {p.get('seed')}) from "
           f"{p.get('candidates')} candidates; protocol in pipeline/evaluate.py.</p>")  # fmt: skip
    out += table(["mesh", "pixels", "MAE", "RMSE", "PSNR dB", "min PSNR dB", "mask IoU"], rows)
    g = ev.get("geometry")
    if g:
        grows = [[k, g[k]["chamfer_mm"], g[k]["accuracy_mm"]["mean"], g[k]["completeness_mm"]
                  ["mean"], g[k]["completeness_within"]] for k in ("textured", "vertex_colors")
                 if k in g]  # fmt: skip
        out += "<h3>Against the ground truth</h3>" + table(
            ["mesh", "Chamfer mm", "accuracy mm", "completeness mm",
             f"completeness ≤ {g['textured']['within_mm']:g} mm"], grows)  # fmt: skip
        e, s = g.get("extents"), g.get("scale")
        if e:
            out += table(["", *e["axes"]], [["extents mm", *e["extents_mm"]],
                                            ["truth mm", *e["gt_extents_mm"]],
                                            ["error mm", *e["error_mm"]]])  # fmt: skip
        if s and "scale_error" in s:
            out += f"<p>Scale error {100 * s['scale_error']:+.3f} % (camera centres).</p>"
        rel = {v: x.get("relative_scale_error") for v, x in (s or {}).get("videos", {}).items()
               if x.get("relative_scale_error") is not None}  # fmt: skip
        if g.get("fitted_similarity"):
            out += ("<p>Unscaled mesh: brought to the truth by the similarity of the reference "
                    "video's camera centres onto the true ones (metres per SfM unit "
                    f"{_fmt(g['fitted_similarity']['m_per_unit'])}): the figures above are its "
                    "shape's.</p>")  # fmt: skip
        if rel:
            out += ("<p>Relative scale error of each video's registration (camera centres): "
                    + ", ".join(f"{html.escape(v)} {100 * e:+.3f} %" for v, e in rel.items())
                    + ".</p>")  # fmt: skip
    return out


def dimensions_section(d: dict) -> str:
    unit, suffix = ("mm", "mm") if d.get("scaled", True) else ("SfM units", "sfm")
    rows = []
    for box in ("upright", "oriented"):
        if box in d:
            b = d[box]
            axes = b.get("axes", ["1", "2", "3"])
            triples = zip(axes, b[f"extents_{suffix}"], b[f"sigma_{suffix}"], strict=True)
            rows += [[box, a, e, s] for a, e, s in triples]
    note = ("<p>σ: the scale's, half a marching-cubes voxel and, for each of an extent's two "
            f"sides, a pixel at the object ({_fmt(d[f'pixel_{suffix}'])} {unit}), in "
            "quadrature.</p>" if f"pixel_{suffix}" in d else "")  # fmt: skip
    return table(["box", "axis", f"extent {unit}", f"σ {unit}"], rows) + note


SOURCES = {"board": "the printed board seen in the frames",
           "cameras": "the known metric cameras (videos.<id>.cameras, cameras_unit_m)"}


def scale_line(scale: dict | None, registration: dict | None) -> str:
    """The report's first line: is the mesh metric, where its scale came from, and whether
    it is a partial capture (one video, one placement)."""
    s = scale or {}
    if s.get("scaled", True):
        sigma = s.get("fused_rel_sigma")
        source = SOURCES.get(s.get("scale_source", "board"), s.get("scale_source"))
        line = (f"scaled: true: metres, scale from {html.escape(str(source))}"
                + (f" (relative σ {_fmt(sigma)})" if sigma else "") + ".")
    else:
        line = ("scaled: false: no board was found and no metric cameras were given, so the "
                "mesh and its dimensions are in the SfM units of video "
                f"{_fmt(s.get('reference'))}, not metres (scale_source: none).")
    videos = (registration or {}).get("videos") or {}
    if not s.get("scaled", True) and len(videos) > 1:
        line += (" The other videos are in it at the relative scale their registration "
                 "measured: " + ", ".join(
                     f"{html.escape(v)} {_fmt(x.get('scale'), 6)} (relative σ "
                     f"{_fmt(x.get('scale_sigma'), 2)})" for v, x in videos.items()
                     if x.get("method") != "reference") + ".")  # fmt: skip
    if len(videos) == 1:
        line += (" Partial capture: one video of one placement; the side the object stood "
                 "on (or any side no frame saw) is closed by a guess, not measured.")
    return f'<p id="scale-line"><strong>{line}</strong></p>'


def warnings_block(warnings: list[str]) -> str:
    """The stages' warnings under the first line: a user must not miss them."""
    if not warnings:
        return ""
    items = "".join(f"<li>{html.escape(w)}</li>" for w in warnings)
    return f'<div id="warnings"><strong>WARNING</strong><ul>{items}</ul></div>'


def scale_section(s: dict) -> str:
    rows = [[v, x.get("scale"), x.get("scale_rel_sigma"), x.get("scaled"),
             x.get("scale_source", "board" if x.get("scaled") else "none")]
            for v, x in s.get("videos", {}).items()]  # fmt: skip
    return (f"<p>Reference video: {_fmt(s.get('reference'))}; fused relative σ "
            f"{_fmt(s.get('fused_rel_sigma'))}.</p>"
            + table(["video", "scale (m per SfM unit)", "relative σ", "scaled", "source"], rows))


def registration_section(r: dict) -> str:
    keys = ["method", "hypothesis", "iou_mean", "iou_min", "fitness", "inlier_rmse_m",
            "scale_ratio", "scale_ratio_sigma", "scale", "scale_sigma"]  # fmt: skip
    refined = ["rotation_deg", "center_shift_mm"]  # the joint field's correction, if any
    rows = [[v, *[x.get(k) for k in keys], *[(x.get("refinement") or {}).get(k) for k in refined],
             "; ".join(map(str, x.get("warnings") or []))]
            for v, x in r.get("videos", {}).items()]  # fmt: skip
    return table(["video", *keys, "refined by (deg)", "centre moved (mm)", "warnings"], rows)


def mesh_summary(m: dict) -> str:
    """One line on data/out/mesh.ply: its size, and watertight in open3d's sense."""
    if "faces" not in m:
        return ""
    wt = m.get("watertight")
    verdict = ("not checked" if wt is None else "yes" if wt else
               f"no (closed: {_fmt(m.get('closed'))}, crossing face pairs: "
               f"{_fmt(m.get('self_intersecting_pairs'))})")  # fmt: skip
    return (f"<p>Full mesh: {_fmt(m.get('faces'))} faces, {_fmt(m.get('vertices'))} vertices; "
            f"watertight (closed, no faces crossing): {verdict}.</p>")


def coverage_section(m: dict) -> str:
    c = m.get("coverage") or {}
    if not c:
        return mesh_summary(m) + "<p>No coverage figures.</p>"
    rows = [[k, 100 * v] for k, v in c.get("unobserved_by_direction", {}).items()]
    return mesh_summary(m) + (f"<p>Surface seen by fewer than {c.get('min_views')} frames: "
            f"{100 * c.get('unobserved_area_frac', 0):.3f} % of the area (film those sides "
            "again if it is large).</p>" + table(["facing", "unobserved % of area"], rows))


def _num(x: float) -> str:
    return f"{x:.1f}" if x >= 0.1 else f"{x:.2g}"


def unsupported_text(u: dict, scaled: bool = True) -> str:
    """One sentence on the surface that neither texture nor silhouettes pin."""
    area = (f"{_num(1e4 * u['area_m2'])} cm²" if scaled
            else f"{_fmt(u['area_m2'], 3)} SfM units²")  # fmt: skip
    text = (f"Unsupported surface: {_num(100 * u['area_frac'])} % of the area ({area}) is "
            "neither textured nor on any silhouette's rim — its shape there is interpolated; "
            "see unsupported.ply (red")
    if u.get("unseen_area_frac"):
        text += f"; blue: {_num(100 * u['unseen_area_frac'])} % that no frame sees at all"
    return text + ")."


def unsupported_line(u: dict, scaled: bool = True) -> str:
    """``unsupported_text`` as a paragraph, in the warning style above UNSUPPORTED_WARN_FRAC."""
    warn = ' class="warn"' if u["area_frac"] > UNSUPPORTED_WARN_FRAC else ""
    n = u.get("patches") or 0
    extra = (f" {n} patch{'es' if n > 1 else ''}, the largest "
             f"{_num(1e4 * u['largest_patch_m2'])} cm²." if scaled and n else "")  # fmt: skip
    return f'<p id="unsupported-line"{warn}>{html.escape(unsupported_text(u, scaled))}{extra}</p>'


def _inline_script(js: str) -> str:
    js = re.sub(r"//# sourceMappingURL=\S+\s*$", "", js)  # no map to fetch offline
    return js.replace("</script", "<\\/script")


PAGE_JS = """
window.reportErrors = window.reportErrors || [];
(function () {
  const b64 = document.getElementById('glb-data').textContent.trim();
  const bin = atob(b64), bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  const url = URL.createObjectURL(new Blob([bytes], {type: 'model/gltf-binary'}));
  const viewer = document.getElementById('viewer');
  viewer.addEventListener('load', () => { document.body.dataset.viewer = 'loaded'; });
  viewer.addEventListener('error', (e) => {
    document.body.dataset.viewer = 'error';
    window.reportErrors.push('viewer: ' + JSON.stringify(e.detail || {}));
  });
  viewer.src = url;
})();
"""

CSS = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
model-viewer { width: 100%; height: 520px; background: #eef0f3; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
td, th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th { background: #f3f3f3; } img.sheet { max-width: 100%; }
p.warn { background: #fff3cd; border-left: 4px solid #d9822b; padding: 0.4em 0.8em; }
"""


def build_report(d: ReportData) -> str:
    """The whole page as one string."""
    parts = [("Mesh", '<model-viewer id="viewer" camera-controls touch-action="pan-y" '
              f'orientation="{Z_UP_TO_Y_UP}" shadow-intensity="0" exposure="1" '
              'alt="textured mesh"></model-viewer><p>Drag to orbit, scroll to zoom.</p>')]
    if d.evaluation:
        parts.append(("Rerender metrics", evaluation_section(d.evaluation)))
    if d.dimensions:
        parts.append(("Dimensions", dimensions_section(d.dimensions)))
    if d.scale:
        parts.append(("Scale per video", scale_section(d.scale)))
    if d.registration:
        parts.append(("Registration", registration_section(d.registration)))
    if d.mesh:
        parts.append(("Coverage", coverage_section(d.mesh)))
    scaled = (d.scale or {}).get("scaled", True)
    warnings = list(d.warnings)
    if d.unsupported:
        parts.append(("Unsupported surface", unsupported_line(d.unsupported, scaled)))
        if d.unsupported["area_frac"] > UNSUPPORTED_WARN_FRAC:
            warnings.append(f"texture: {unsupported_text(d.unsupported, scaled)}")
    if d.contact_sheets:
        sheets = "".join(
            f"<h3>{html.escape(v)}</h3><img class='sheet' alt='contact sheet {html.escape(v)}' "
            f"src='data:image/jpeg;base64,{base64.b64encode(b).decode()}'>"
            for v, b in d.contact_sheets.items()
        )  # fmt: skip
        parts.append(("Mask contact sheets", sheets))
    body = "".join(f"<h2>{html.escape(t)}</h2>\n{c}\n" for t, c in parts)
    glb = base64.b64encode(d.glb).decode()
    data = json.dumps({"evaluation": d.evaluation, "dimensions": d.dimensions})
    data = data.replace("</", "<\\/")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(d.title)}</title>
<style>{CSS}</style>
<script>window.reportErrors = [];
window.addEventListener('error', (e) => window.reportErrors.push(String(e.message)));
window.addEventListener('unhandledrejection', (e) => window.reportErrors.push(String(e.reason)));
</script>
<script>{_inline_script(d.viewer_js)}</script>
</head><body data-viewer="pending">
<h1>{html.escape(d.title)}</h1>
{scale_line(d.scale, d.registration)}
{warnings_block(warnings)}
{body}
<script type="application/octet-stream" id="glb-data">{glb}</script>
<script>{PAGE_JS}</script>
<script type="application/json" id="report-data">{data}</script>
</body></html>
"""
