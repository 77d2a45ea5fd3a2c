"""Benchmark stage `locate` (per object, always run): is the object's mesh there, and which?

    python -m benchmarks.stages.locate --params benchmarks/params.yaml --object NAME \\
        --out-source benchmarks/data/NAME/source.json

The shared meshes live outside the repository ($NM_SHARED_DATA or ../shared/data) and may
be absent, so they cannot be plain DVC deps. This stage runs on every `dvc repro`
(``always_changed``) and writes what the capture depends on: the source, whether it is
available (else the reason) and the SHA-256 of every file in the mesh's folder (mesh,
material, textures). The file is the same on every machine with the same data, so the
capture reruns only when the data appears, disappears or changes.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

from benchmarks.bench_params import ObjectSpec
from benchmarks.stages._bench import cli, shared_data
from pipeline.io.atomic import write_json

INPUTS: list[str] = []
OUTPUTS = ["source"]


def resolve_source(obj: ObjectSpec) -> tuple[Path | None, str]:
    """(the mesh file, or None when absent; the reason when absent). Procedural: (None, "")."""
    if obj.source.startswith("procedural:"):
        return None, ""
    root = shared_data()
    if root is None:
        return None, "third-party data absent: set NM_SHARED_DATA or place it in ../shared/data"
    path = root / obj.source
    return (path, "") if path.is_file() else (None, f"mesh {obj.source} not in {root}")


def folder_digests(folder: Path) -> dict[str, str]:
    """SHA-256 of every file directly in ``folder`` (sorted by name)."""
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.iterdir())
        if p.is_file()
    }


def describe(obj: ObjectSpec) -> dict:
    if obj.source.startswith("procedural:"):
        return {"source": obj.source, "available": True, "procedural": True}
    path, reason = resolve_source(obj)
    if path is None:
        return {"source": obj.source, "available": False, "reason": reason}
    return {"source": obj.source, "available": True, "files": folder_digests(path.parent)}


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    info = describe(params["bench"].objects[params["object"]])
    write_json(outputs["source"], info)
    state = "available" if info["available"] else f"absent ({info['reason']})"
    print(f"locate[{params['object']}]: {info['source']} {state}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(cli("locate", __doc__, INPUTS, OUTPUTS, main))
