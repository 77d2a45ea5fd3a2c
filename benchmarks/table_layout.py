"""Table I layout: per-method rows of MAE / RMSE / PSNR per object and their mean, plus
geometry; as Markdown and LaTeX (pure: numbers in, text out; no clock, no paths).

``results[method][object]`` is a benchmark result (benchmarks/stages/evaluate.py) or a
skip marker ``{"skipped": True, "reason": ...}``. An object is skipped when every
method's entry for it is a skip marker; its column is left out and its reason listed.
The mean of each column is over the objects scored (as the paper's Mean: the mean of
the per-object PSNRs, not a pooled PSNR), computed before rounding.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

RERENDER = ("mae", "rmse", "psnr")
GEOMETRY = ("chamfer_mm", "completeness_pct")
HEAD = {"mae": "MAE", "rmse": "RMSE", "psnr": "PSNR", "chamfer_mm": "Chamfer mm",
        "completeness_pct": "Compl. %"}  # fmt: skip
METHOD_NAMES = {
    "density": "Density field (NeRF-style), vertex colours",
    "sdf_fixed_dir": "SDF, fixed-direction colours (NeuS2-style)",
    "sdf_opposite_normal": "SDF, opposite-normal colours (NeuralMeshing)",
    "sdf_frames_texture": "SDF, decimated + texture from frames",
}
MISSING = "n/a"


def scores(result: Mapping, pixels: str) -> dict[str, float]:
    """The table's numbers of one result: rerender errors over ``pixels`` (``masked`` or
    ``frame``), Chamfer (mm) and completeness within the threshold (%)."""
    e, g = result[pixels], result["geometry"]["surface"]
    return {"mae": float(e["mae"]), "rmse": float(e["rmse"]), "psnr": float(e["psnr"]),
            "chamfer_mm": float(g["chamfer_mm"]),
            "completeness_pct": 100.0 * float(g["completeness_within"])}  # fmt: skip


@dataclass
class TableData:
    objects: list[str]  # scored object keys, in the given order
    labels: dict[str, str]  # object key -> heading
    skipped: dict[str, str]  # object key -> reason
    rows: dict[str, dict[str, dict[str, float] | None]]  # method -> object -> scores
    means: dict[str, dict[str, float | None]]  # method -> metric -> mean over objects


def build(results: Mapping[str, Mapping[str, Mapping]], objects: Mapping[str, str],
          methods: Sequence[str], pixels: str = "masked") -> TableData:  # fmt: skip
    """Rows in ``methods`` order, columns in ``objects`` order (key -> label)."""
    skipped = {}
    for obj in objects:
        entries = [results.get(m, {}).get(obj) for m in methods]
        if entries and all(e is not None and e.get("skipped") for e in entries):
            skipped[obj] = str(entries[0].get("reason", "skipped"))
    scored = [o for o in objects if o not in skipped]
    rows: dict = {}
    means: dict = {}
    for m in methods:
        rows[m] = {}
        for o in scored:
            r = results.get(m, {}).get(o)
            rows[m][o] = None if r is None or r.get("skipped") else scores(r, pixels)
        have = [v for v in rows[m].values() if v is not None]
        complete = len(have) == len(scored) and have
        means[m] = {k: float(np.mean([v[k] for v in have])) if complete else None
                    for k in RERENDER + GEOMETRY}  # fmt: skip
    return TableData(scored, dict(objects), skipped, rows, means)


def _fmt(x: float | None, key: str, digits: Mapping[str, int]) -> str:
    return MISSING if x is None else f"{x:.{digits[key]}f}"


def _cells(t: TableData, m: str, digits: Mapping[str, int]) -> list[str]:
    """One row's cells: objects x (MAE, RMSE, PSNR), the mean, the mean geometry."""
    out = []
    for o in t.objects:
        s = t.rows[m][o]
        out += [_fmt(None if s is None else s[k], k, digits) for k in RERENDER]
    return out + [_fmt(t.means[m][k], k, digits) for k in RERENDER + GEOMETRY]


def markdown(t: TableData, digits: Mapping[str, int]) -> str:
    """The rerender table (objects x metrics, Mean, mean geometry) as a Markdown table."""
    heads = ["Method"] + [f"{t.labels[o]} {HEAD[k]}" for o in t.objects for k in RERENDER]
    heads += [f"Mean {HEAD[k]}" for k in RERENDER] + [HEAD[k] for k in GEOMETRY]
    lines = [
        "| " + " | ".join(heads) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(heads) - 1)) + "|",
    ]
    for m in t.rows:
        lines.append("| " + " | ".join([METHOD_NAMES.get(m, m)] + _cells(t, m, digits)) + " |")
    return "\n".join(lines) + "\n"


def geometry_markdown(t: TableData, digits: Mapping[str, int]) -> str:
    """Per-object Chamfer (mm) and completeness (%)."""
    heads = ["Method"] + [f"{t.labels[o]} {HEAD[k]}" for o in t.objects for k in GEOMETRY]
    lines = [
        "| " + " | ".join(heads) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(heads) - 1)) + "|",
    ]
    for m, row in t.rows.items():
        cells = [_fmt(None if row[o] is None else row[o][k], k, digits)
                 for o in t.objects for k in GEOMETRY]  # fmt: skip
        lines.append("| " + " | ".join([METHOD_NAMES.get(m, m)] + cells) + " |")
    return "\n".join(lines) + "\n"


def latex_escape(s: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"),
                 ("#", r"\#"), ("$", r"\$")):  # fmt: skip
        s = s.replace(a, b)
    return s


def latex(t: TableData, digits: Mapping[str, int], caption: str) -> str:
    """The rerender table in the paper's Table I layout (booktabs, table*)."""
    n = 3 * (len(t.objects) + 1) + len(GEOMETRY)
    groups = [rf"\multicolumn{{3}}{{c}}{{{latex_escape(t.labels[o])}}}" for o in t.objects]
    groups += [r"\multicolumn{3}{c}{Mean}", r"\multicolumn{2}{c}{Geometry (mean)}"]
    sub = [HEAD[k] for _ in range(len(t.objects) + 1) for k in RERENDER]
    sub += [latex_escape(HEAD[k]) for k in GEOMETRY]
    lines = [
        r"\begin{table*}[t]", r"  \addtolength{\tabcolsep}{-4pt}",
        rf"\caption{{{latex_escape(caption)}}}", r"\centering",
        rf"\begin{{tabular}}{{ l{'c' * n} }}", r"  \toprule",
        "Method & " + " & ".join(groups) + r" \\", " & " + " & ".join(sub) + r" \\",
        r"\midrule",
    ]  # fmt: skip
    for m in t.rows:
        cells = [latex_escape(METHOD_NAMES.get(m, m))] + _cells(t, m, digits)
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\label{tab:benchmark_table1}",
              r"\end{table*}"]  # fmt: skip
    return "\n".join(lines) + "\n"


def document(masked: TableData, frame: TableData, digits: Mapping[str, int], caption: str,
             provenance: Sequence[tuple[str, str]]) -> str:  # fmt: skip
    """benchmarks/table.md: both pixel sets, per-object geometry, skips, provenance."""
    parts = ["# Table I on synthetic captures (benchmarks/dvc.yaml)", "", caption, "",
             "## Rerender error, masked pixels (rendered silhouette U object mask)", "",
             markdown(masked, digits), "## Rerender error, whole frame", "",
             markdown(frame, digits), "## Geometry per object", "",
             geometry_markdown(masked, digits)]  # fmt: skip
    if masked.skipped:
        parts += ["## Skipped objects", ""]
        parts += [f"- {masked.labels[o]} (`{o}`): {r}" for o, r in masked.skipped.items()] + [""]
    parts += ["## Provenance", ""] + [f"- {k}: {v}" for k, v in provenance] + [""]
    return "\n".join(parts)
