"""`neuralmeshing`: the jobs that are not DVC stages (DVC stays the pipeline's runner).

    neuralmeshing synth --out data/capture [-S synth.object=procedural:can ...]
    neuralmeshing demo                 # make the demo capture if missing, then dvc repro
    neuralmeshing check-params         # validate params.yaml
    neuralmeshing select-box VIDEO     # draw the object's box in a frame (mask method box)
    neuralmeshing pick-points VIDEO    # matching points for manual registration
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from pipeline.errors import NeuralMeshingError
from pipeline.params import parse_params, read_raw, validate_project


def _apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """``-S section.key=value`` (value parsed as YAML), like ``dvc exp run -S``."""
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            raise NeuralMeshingError(f"-S expects section.key=value, got {item!r}")
        node = raw
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    return raw


def _load_raw(path: Path) -> dict:
    return (yaml.safe_load(path.read_text()) or {}) if path.exists() else {}


def cmd_synth(args: argparse.Namespace) -> None:
    from pipeline.io.capture import write_capture  # heavy imports only when used

    raw = _apply_overrides(_load_raw(args.params), args.set)
    p = parse_params(raw, "synth", "marker", source=str(args.params))
    ids = args.videos.split(",") if args.videos else None
    gt = write_capture(p["synth"], p["marker"].board, args.out, ids)
    print(f"wrote {gt}")


def cmd_demo(args: argparse.Namespace) -> None:
    raw = _load_raw(args.params)
    p = parse_params(raw, "videos", "synth", "marker", source=str(args.params))
    missing = [v.path for v in p["videos"].values() if not Path(v.path).exists()]
    if missing:
        from pipeline.io.capture import write_capture

        out = Path(missing[0]).parent
        print(f"demo capture missing ({', '.join(missing)}): generating it in {out}")
        write_capture(p["synth"], p["marker"].board, out, list(p["videos"]))
    dvc = shutil.which("dvc") or str(Path(sys.executable).with_name("dvc"))
    subprocess.run([dvc, "repro", *args.dvc_args], check=True)
    print("outputs: data/frames/, data/sfm/, data/markers/; metrics: dvc metrics show")


def cmd_check_params(args: argparse.Namespace) -> None:
    """What every stage checks first: all sections, the video ids, every input path."""
    model = validate_project(read_raw(args.params), source=str(args.params))
    print(f"{args.params}: ok ({len(model.videos)} video(s): {', '.join(model.videos)})")


def cmd_select_box(args: argparse.Namespace) -> None:
    from pipeline.io import mask_box  # OpenCV GUI checks only when used

    raw = _load_raw(args.params)
    videos = parse_params(raw, "videos", source=str(args.params))["videos"]
    if args.video not in videos:
        raise NeuralMeshingError(f"video {args.video!r} is not in {args.params} "
                                 f"(videos: {', '.join(videos)})")  # fmt: skip
    frames_dir = args.frames_dir or Path("data/frames") / args.video
    frame, image = mask_box.pick_frame(frames_dir, args.frame)
    if args.box:
        box = tuple(int(v) for v in args.box.split(","))
        if len(box) != 4:
            raise NeuralMeshingError(f"--box expects X0,Y0,X1,Y1, got {args.box!r}")
    elif (why := mask_box.gui_problem()) is not None:
        print(mask_box.manual_instructions(args.video, frame, image, why), file=sys.stderr)
        raise SystemExit(1)
    else:
        box = mask_box.select_in_window(image, f"select-box {args.video} ({frame}): drag, Enter")
        if box is None:
            raise NeuralMeshingError("no box drawn (cancelled): params.yaml unchanged")
    mask_box.write_mask_box(args.params, args.video, frame, box)
    print(f"{args.params}: videos.{args.video}.mask_box = {{frame: {frame}, box_px: "
          f"{list(box)}}} (use it with mask.method: box or sam2)")  # fmt: skip


def cmd_pick_points(args: argparse.Namespace) -> None:
    from pipeline.io.pick_points import pick_points

    p = parse_params(_load_raw(args.params), "videos", "scale", source=str(args.params))
    videos = list(p["videos"])
    if args.video not in videos:
        raise NeuralMeshingError(f"video {args.video!r} is not in {args.params} "
                                 f"(videos: {', '.join(videos)})")  # fmt: skip
    ref = p["scale"].reference or videos[0]
    snippet = pick_points(args.partial_dir, ref, args.video)
    print(f"add to {args.params} (merge with an existing register section):\n{snippet}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="neuralmeshing", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("synth", help="render a synthetic capture with exact ground truth")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--videos", default=None, help="comma-separated ids (default: placement names)")
    s.add_argument("-S", "--set", action="append", default=[], metavar="KEY=VALUE")
    s.set_defaults(fn=cmd_synth)
    d = sub.add_parser("demo", help="run the pipeline on the embedded demo capture")
    d.add_argument("dvc_args", nargs="*", help="extra arguments for dvc repro")
    d.set_defaults(fn=cmd_demo)
    c = sub.add_parser("check-params", help="validate params.yaml")
    c.set_defaults(fn=cmd_check_params)
    b = sub.add_parser("select-box", help="draw the object's box in a frame (mask method box)")
    b.add_argument("video", help="video id in params.yaml")
    b.add_argument("--frame", default=None, help="frame file name (default: the middle one)")
    b.add_argument("--frames-dir", type=Path, default=None, help="default data/frames/VIDEO")
    b.add_argument("--box", default=None, metavar="X0,Y0,X1,Y1", help="set it without a window")
    b.set_defaults(fn=cmd_select_box)
    k = sub.add_parser("pick-points", help="pick >= 3 matching points on two partial meshes "
                       "(manual registration, register.points)")  # fmt: skip
    k.add_argument("video", help="video id in params.yaml (not the reference)")
    k.add_argument("--partial-dir", type=Path, default=Path("data/partial"))
    k.set_defaults(fn=cmd_pick_points)
    args = ap.parse_args(argv)
    try:
        args.fn(args)
    except NeuralMeshingError as err:
        print(f"error: [{args.cmd}] {err}", file=sys.stderr)
        return 2
    except subprocess.CalledProcessError as err:
        print(f"error: [{args.cmd}] {err}", file=sys.stderr)
        return err.returncode or 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
