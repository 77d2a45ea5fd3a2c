"""Suite stage `summary` (per variant): the records -> one table, medians and pass rates.

    python -m benchmarks.suite.summary --variant default \\
        --in-records benchmarks/results/suite/default \\
        --out-md benchmarks/suite.md --out-json benchmarks/results/suite.json \\
        --out-summary benchmarks/results/suite_summary.json

Every capture of the list gets a row, in the list's order; one without a record shows as
not run. ``suite.json`` is the list of records; ``suite_summary.json`` the medians and the
checks against the issue's targets (Targets in spec.py), the figures the table ends with.
Skipped and not-run captures count in no rate; a failed run counts as not complete.
Real photos (no ground-truth geometry) count in the completion rate and their own
held-out PSNR check only; the medians and the other checks are over the rendered ones.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

from benchmarks.suite._stage import cli
from benchmarks.suite.spec import SuiteParams, Targets, box_like, empty_record
from pipeline.io.atomic import atomic_file, read_json, write_json

MEDIANS = ("chamfer_mm", "completeness_2mm", "scale_err_rel", "registration_err_deg",
           "masked_psnr_db", "wall_s")  # fmt: skip


def load_records(suite: SuiteParams, folder: Path) -> list[dict]:
    """One record per capture of the list, in its order (absent: not run)."""
    out = []
    for name, cap in suite.captures.items():
        path = Path(folder) / f"{name}.json"
        rec = read_json(path) if path.is_file() else (
            empty_record(name, cap.conditions, "not run") | {"skipped": True})  # fmt: skip
        out.append(rec | {"box_like": box_like(suite, name)})
    return out


def median(records: list[dict], key: str) -> float | None:
    vals = [r[key] for r in records if r.get("completed") and r.get(key) is not None]
    return float(statistics.median(vals)) if vals else None


def share(flags: list[bool]) -> float | None:
    return sum(flags) / len(flags) if flags else None


def chamfer_bound_mm(rec: dict, t: Targets) -> float:
    """1 mm, or 1 % of the object's diagonal when that is larger."""
    return max(t.chamfer_mm, t.chamfer_diag_frac * (rec.get("gt_diagonal_mm") or 0.0))


def _axes_within(rec: dict, t: Targets) -> list[bool]:
    errs, sigmas = rec.get("extent_err_mm") or [], rec.get("extent_sigma_mm") or []
    return [abs(e) <= t.extent_sigmas * s for e, s in zip(errs, sigmas, strict=False)
            if e is not None and s is not None]  # fmt: skip


def _sigma_axes(rec: dict) -> list[tuple[float, float]]:
    """(true extent, reported sigma) per axis, where the record has both."""
    ext, sig = rec.get("gt_extents_mm") or [], rec.get("extent_sigma_mm") or []
    return [(e, s) for e, s in zip(ext, sig, strict=False) if e is not None and s is not None]


def checks(records: list[dict], t: Targets) -> list[dict]:
    """Each target: the measured value (a share or a median), the target, pass or not
    (None: nothing to judge)."""
    tried = [r for r in records if not r.get("skipped")]
    done = [r for r in tried if r["completed"] and not r.get("real")]  # with GT geometry
    real = [r for r in tried if r["completed"] and r.get("real") and r["masked_psnr_db"]]
    with_board = [r for r in done if (r.get("board_frames_frac") or 0) >= t.scale_board_frac_min]
    rows = [
        ("complete", share([r["completed"] for r in tried]), t.complete_frac, ">="),
        ("chamfer each <= bound", share([r["chamfer_mm"] is not None and r["chamfer_mm"] <=
                                         chamfer_bound_mm(r, t) for r in done]), 1.0, ">="),
        ("chamfer median (mm)", median(done, "chamfer_mm"), t.chamfer_median_mm, "<="),
        ("completeness median", median(done, "completeness_2mm"), t.completeness_median, ">="),
        ("completeness each", share([(r["completeness_2mm"] or 0) >= t.completeness_min
                                     for r in done]), 1.0, ">="),
        ("extent axes within 2 sigma", share([a for r in done for a in _axes_within(r, t)]),
         t.extent_axes_frac, ">="),
        ("extent sigma <= 1 % of the extent (box, 640 px)",
         share([s <= t.sigma_extent_frac * e for r in done if r.get("box_like")
                for e, s in _sigma_axes(r)]), 1.0, ">="),
        ("scale error each (board in view)", share([r["scale_err_rel"] is not None and
                                                    abs(r["scale_err_rel"]) <= t.scale_err_rel
                                                    for r in with_board]), 1.0, ">="),
        ("masked PSNR median (dB)", median(done, "masked_psnr_db"), t.psnr_median_db, ">="),
        ("real photos: held-out masked PSNR each", share([r["masked_psnr_db"] >= t.real_psnr_db
                                                          for r in real]), 1.0, ">="),
    ]  # fmt: skip
    return [{"check": name, "value": v, "target": tgt, "op": op,
             "pass": None if v is None else (v >= tgt if op == ">=" else v <= tgt)}
            for name, v, tgt, op in rows]  # fmt: skip


def summarize(records: list[dict], t: Targets) -> dict:
    tried = [r for r in records if not r.get("skipped")]
    return {"n_captures": len(records), "n_run": len(tried),
            "n_completed": sum(r["completed"] for r in tried),
            "medians": {k: median([r for r in records if not r.get("real")], k)
                        for k in MEDIANS},
            "checks": checks(records, t)}  # fmt: skip


def _num(v, digits: int = 2, scale: float = 1.0) -> str:
    return "" if v is None else f"{v * scale:.{digits}f}"


def _extents(rec: dict) -> str:
    errs, sig = rec.get("extent_err_mm"), rec.get("extent_sigma_mm")
    if not errs or not sig:
        return ""
    return ", ".join(f"{e:+.2f} ± {s:.2f}" for e, s in zip(errs, sig, strict=False))


def _psnr(rec: dict) -> str:
    """Masked PSNR; a real capture's held-out one, or its training frames' marked so."""
    if rec["masked_psnr_db"] is None and rec.get("train_masked_psnr_db") is not None:
        return f"{rec['train_masked_psnr_db']:.2f} (training frames)"
    held = " (held out)" if rec.get("heldout_views") else ""
    return _num(rec["masked_psnr_db"]) + held


def _state(rec: dict) -> str:
    if rec["completed"]:
        return "yes"
    if rec["error"] == "not run":
        return "not run"
    return f"skipped: {rec['error']}" if rec.get("skipped") else f"no: {rec['error']}"


def markdown(records: list[dict], summ: dict, variant: str) -> str:
    head = ["capture", "conditions", "completed", "Chamfer mm", "complete. 2 mm %",
            "extents err ± σ mm (l, w, h)", "scale err %", "reg err °", "masked PSNR dB",
            "unsupported %", "wall s"]  # fmt: skip
    lines = [f"# Capture suite, variant `{variant}`", "",
             "Regenerate: `cd benchmarks && dvc repro -R suite` (docs/suite.md).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    for r in records:
        cells = [r["capture"], r["conditions"], _state(r), _num(r["chamfer_mm"], 3),
                 _num(r["completeness_2mm"], 1, 100), _extents(r), _num(r["scale_err_rel"], 3, 100),
                 _num(r["registration_err_deg"], 3), _psnr(r),
                 _num(r.get("unsupported_area_frac"), 1, 100), _num(r["wall_s"], 0)]  # fmt: skip
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    m = summ["medians"]
    lines += ["", f"{summ['n_completed']} of {summ['n_run']} run captures completed "
              f"({summ['n_captures'] - summ['n_run']} skipped or not run).", "",
              "Medians over the completed: " + ", ".join(f"{k} {_num(v, 4)}" for k, v in m.items()),
              "", "| check | value | target | pass |", "|---|---|---|---|"]  # fmt: skip
    for c in summ["checks"]:
        ok = {True: "yes", False: "no", None: "n/a"}[c["pass"]]
        lines.append(f"| {c['check']} | {_num(c['value'], 4)} | {c['op']} {c['target']} | {ok} |")
    return "\n".join(lines) + "\n"


def main(suite: SuiteParams, variant: str, inputs: dict[str, Path],
         outputs: dict[str, Path]) -> None:  # fmt: skip
    records = load_records(suite, inputs["records"])
    summ = {"variant": variant, **summarize(records, suite.targets)}
    write_json(outputs["json"], records)
    write_json(outputs["summary"], summ)
    with atomic_file(outputs["md"]) as f:
        f.write(markdown(records, summ, variant))


if __name__ == "__main__":
    sys.exit(
        cli("summary", __doc__, ["records"], ["md", "json", "summary"], main, per_capture=False)
    )
