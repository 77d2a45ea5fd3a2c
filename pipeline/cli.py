"""`neuralmeshing`: the jobs that are not DVC stages (DVC stays the pipeline's runner).

    neuralmeshing synth --out data/capture [-S synth.object=procedural:can ...]
    neuralmeshing demo                 # make the demo capture if missing, then dvc repro
    neuralmeshing check-params         # validate params.yaml
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from pipeline.errors import NeuralMeshingError
from pipeline.params import SECTIONS, parse_params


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
    parse_params(_load_raw(args.params), *SECTIONS, source=str(args.params))
    print(f"{args.params}: ok")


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
