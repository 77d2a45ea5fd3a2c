"""What a user sees on bad input: one row per case, the message and the time to fail.

    python benchmarks/bench_bad_inputs.py              # every case (~10 min on 2 cores)
    python benchmarks/bench_bad_inputs.py --only typo  # some cases (substring of the name)

Each case edits a fresh copy of the demo project (code, params, capture; a temporary git
repository), runs `dvc repro` (or the case's targets) from nothing, and records the exit
status, the first `error:` line (else the last `WARNING`/`warning` line) and the seconds
from the start of `dvc repro` to its end. Writes docs/bad_inputs.md and
benchmarks/results/bad_inputs.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks.bench_demo import git_env  # noqa: E402
from benchmarks.bench_demo import make_project as demo_project  # noqa: E402

Edit = Callable[[Path, dict], None]


@dataclass(frozen=True)
class Case:
    name: str
    what: str
    edit: Edit
    targets: tuple[str, ...] = ()
    interrupt_after: str | None = None  # send SIGINT this long after this stage starts


def _video(root: Path, vid: str = "upright") -> Path:
    return root / "data" / "capture" / f"{vid}.mp4"


def _empty(root: Path, p: dict) -> None:
    _video(root).write_bytes(b"")


def _garbage(root: Path, p: dict) -> None:
    size = _video(root).stat().st_size
    _video(root).write_bytes(np.random.default_rng(0).bytes(size))


def _partly_corrupt(root: Path, p: dict) -> None:
    data = bytearray(_video(root).read_bytes())
    data[400_000:1_200_000] = np.random.default_rng(0).bytes(800_000)
    _video(root).write_bytes(bytes(data))


def _frames_to_folder(root: Path, p: dict, n: int | None = None) -> Path:
    """The upright video as an image folder (every frame, or the first ``n``)."""
    folder = root / "data" / "capture" / "upright_images"
    folder.mkdir()
    cap = cv2.VideoCapture(str(_video(root)))
    i = 0
    while n is None or i < n:
        ok, image = cap.read()
        if not ok:
            break
        cv2.imwrite(str(folder / f"img_{i:04d}.jpg"), image)
        i += 1
    p["videos"]["upright"]["path"] = "data/capture/upright_images"
    return folder


def _three_images(root: Path, p: dict) -> None:
    _frames_to_folder(root, p, 3)


def _mixed_sizes(root: Path, p: dict) -> None:
    folder = _frames_to_folder(root, p)
    for f in sorted(folder.iterdir())[::2]:
        image = cv2.imread(str(f))
        cv2.imwrite(str(f), cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2)))


def _corrupt_jpeg(root: Path, p: dict) -> None:
    folder = _frames_to_folder(root, p)
    victim = sorted(folder.iterdir())[5]
    victim.write_bytes(victim.read_bytes()[:200])


def _yaml_syntax(root: Path, p: dict) -> None:
    (root / "params.yaml").write_text("videos:\n  upright: {path: data/capture/upright.mp4\n")


def _typo(root: Path, p: dict) -> None:
    p["field"]["presett"] = "quick"


def _bad_value(root: Path, p: dict) -> None:
    p["mesh"]["resolution"] = "abc"


def _second_path_missing(root: Path, p: dict) -> None:
    p["videos"]["flipped"]["path"] = "data/capture/flipped_take2.mp4"


def _space_in_path(root: Path, p: dict) -> None:
    shutil.move(_video(root), root / "data/capture/my video.mp4")
    p["videos"]["upright"]["path"] = "data/capture/my video.mp4"


def _rename_id(new: str) -> Edit:
    def edit(root: Path, p: dict) -> None:
        p["videos"] = {new: p["videos"]["upright"], "flipped": p["videos"]["flipped"]}

    return edit


def _wrong_board(required: bool) -> Edit:
    def edit(root: Path, p: dict) -> None:
        p["marker"]["board"].update(squares_x=10, squares_y=7)  # not the printed 12 x 9
        p["marker"]["required"] = required

    return edit


def _unscaled_with_boxes(root: Path, p: dict) -> None:
    """No board found, marker.required false, and the masks' box drawn in one frame per
    video (the boxes a user would draw, here the true masks' bounding boxes)."""
    _wrong_board(False)(root, p)
    p["mask"]["method"] = "box"
    for vid in p["videos"]:
        mask = cv2.imread(str(root / f"data/capture/masks/{vid}/frame_000010.png"), 0)
        ys, xs = np.nonzero(mask)
        box = [int(xs.min()) - 4, int(ys.min()) - 4, int(xs.max()) + 4, int(ys.max()) + 4]
        p["videos"][vid]["mask_box"] = {"frame": "frame_000010.png", "box_px": box}


def _other_object(root: Path, p: dict) -> None:
    """The flipped video films another object (a can instead of the box)."""
    out = root / "data" / "capture" / "other"
    subprocess.run([sys.executable, "-m", "pipeline.cli", "synth", "--out", str(out),
                    "--videos", "flipped", "-S", "synth.placements=[flipped]",
                    "-S", "synth.object=procedural:can"],
                   cwd=root, env=git_env(), check=True, capture_output=True)  # fmt: skip
    p["videos"]["flipped"]["path"] = "data/capture/other/flipped.mp4"


def _nothing(root: Path, p: dict) -> None:
    pass


CASES = [
    Case("empty_video", "upright.mp4 is 0 bytes", _empty, ("frames@upright",)),
    Case("garbage_video", "upright.mp4 overwritten with random bytes", _garbage,
         ("frames@upright",)),  # fmt: skip
    Case("partly_corrupt_video", "bytes 400 000-1 200 000 of upright.mp4 random",
         _partly_corrupt, ("sfm@upright",)),  # fmt: skip
    Case("three_images", "an image folder of 3 frames", _three_images, ("frames@upright",)),
    Case("mixed_sizes", "an image folder, every other image at half size", _mixed_sizes,
         ("frames@upright",)),  # fmt: skip
    Case("corrupt_jpeg", "an image folder with one truncated JPEG", _corrupt_jpeg,
         ("frames@upright",)),  # fmt: skip
    Case("yaml_syntax", "params.yaml: an unclosed brace", _yaml_syntax),
    Case("typo_key", "field: {presett: quick}", _typo),
    Case("bad_value", "mesh.resolution: abc", _bad_value),
    Case("second_path_missing", "videos.flipped.path names no file", _second_path_missing),
    Case("space_in_path", "videos.upright.path: data/capture/my video.mp4", _space_in_path,
         ("frames@upright",)),  # fmt: skip
    Case("id_with_space", "video id 'up right'", _rename_id("up right")),
    Case("id_with_slash", "video id 'up/right'", _rename_id("up/right")),
    Case("no_board_required", "marker.board 10 x 7 squares (the print has 12 x 9), "
         "marker.required: true", _wrong_board(True), ("marker@upright",)),  # fmt: skip
    Case("no_board_unscaled", "the same board mismatch, marker.required: false (both videos)",
         _wrong_board(False), ("mask@upright",)),  # fmt: skip
    Case("no_board_box_masks", "no board found, marker.required: false, mask.method: box "
         "with a box drawn in one frame per video", _unscaled_with_boxes, ("register",)),
    Case("two_objects", "the flipped video films another object (a can)", _other_object,
         ("register",)),  # fmt: skip
    Case("interrupted", "Ctrl-C (SIGINT) 5 s into sfm@upright", _nothing, ("sfm@upright",),
         interrupt_after="sfm@upright"),  # fmt: skip
]


def make_project(root: Path) -> Path:
    demo_project(root, "default", REPO / "data" / "capture")
    return root


def run_repro(root: Path, case: Case) -> tuple[int, str, float]:
    """(exit status, combined output, seconds) of `dvc repro` in ``root``."""
    cmd = [sys.executable, "-m", "dvc", "repro", *case.targets]
    start = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=root, env=git_env(), stdout=subprocess.PIPE, text=True,
                            stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    lines, started = [], None
    for line in proc.stdout:
        lines.append(line)
        if case.interrupt_after and f"Running stage '{case.interrupt_after}'" in line:
            started = time.monotonic()
        if started and time.monotonic() - started > 5:
            os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole group
            started = None
    proc.wait()
    return proc.returncode, "".join(lines), time.monotonic() - start


def message(output: str, rc: int) -> str:
    """The stage's error line, else DVC's own, else (it completed) its loudest line."""
    lines = [ln.strip() for ln in output.splitlines()]
    picks = [lambda ln: ln.startswith("error:"), lambda ln: ln.startswith("ERROR:")]
    if rc == 0:
        picks = [lambda ln: "WARNING" in ln or "UNSCALED" in ln or "unscaled" in ln]
    for pick in picks:
        found = [ln for ln in lines if pick(ln)]
        if found:
            return found[0]
    return "completed" if rc == 0 else ""


def run_case(case: Case, work: Path) -> dict:
    root = make_project(work / case.name)
    params = yaml.safe_load((root / "params.yaml").read_text())
    case.edit(root, params)
    if case.name != "yaml_syntax":
        (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    rc, output, seconds = run_repro(root, case)
    left = sorted(str(p.relative_to(root)) for p in (root / "data").glob("*/**/*")
                  if "capture" not in p.parts and p.is_file())  # fmt: skip
    return {"case": case.name, "input": case.what, "targets": list(case.targets) or ["(all)"],
            "rc": rc, "message": message(output, rc), "seconds": round(seconds, 1),
            "files_left": len(left), "tail": output[-600:]}  # fmt: skip


def write_table(rows: list[dict], path: Path) -> None:
    head = ["# Bad input: what a user sees", "",
            "Regenerated by `python benchmarks/bench_bad_inputs.py` (a fresh copy of the demo "
            "project per row, `dvc repro` of the targets from nothing; seconds from its start "
            f"to its end, on a {os.cpu_count()}-core CPU machine). rc 0 rows are inputs that "
            "must work; `files left` counts the files under data/ besides the capture (the "
            "outputs of the stages before the failing one included). rc is `dvc repro`'s: 255 "
            "when a stage failed (the stage itself exits 2, or 128 + the signal).", "",
            "| input | `dvc repro` | rc | s | files left | message |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    body = [f"| {r['input']} | {' '.join(r['targets'])} | {r['rc']} | {r['seconds']:.0f} | "
            f"{r['files_left']} | {r['message'].replace('|', '/')} |" for r in rows]  # fmt: skip
    path.write_text("\n".join(head + body) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="run the cases whose name holds this")
    args = ap.parse_args(argv)
    results_path = REPO / "benchmarks/results/bad_inputs.json"
    with tempfile.TemporaryDirectory(prefix="nm_bad_") as tmp:
        for case in CASES:
            if args.only in case.name:
                r = run_case(case, Path(tmp))
                print(f"{case.name}: rc {r['rc']} in {r['seconds']} s: {r['message']}",
                      flush=True)  # fmt: skip
                save(results_path, r)
    return 0


def save(results_path: Path, record: dict) -> None:
    """Merge one case's record into the results (read again: runs of other cases may have
    written since) and regenerate the table."""
    old = {r["case"]: r for r in json.loads(results_path.read_text())} if (
        results_path.exists()) else {}  # fmt: skip
    old[record["case"]] = record
    rows = [old[c.name] for c in CASES if c.name in old]
    results_path.write_text(json.dumps(rows, indent=1) + "\n")
    write_table(rows, REPO / "docs/bad_inputs.md")


if __name__ == "__main__":
    sys.exit(main())
