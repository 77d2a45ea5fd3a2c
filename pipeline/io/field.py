"""A trained field on disk, resumable checkpoints, and vertex-coloured PLY meshes.

``data/fields/<vid>/``: ``model.pt`` (``{"config", "model"}``: what
``NeuSField.from_state`` reads, plus ``unit_from_world`` and the occupancy grid) and
``field.json`` (transform, preset, frames used, steps, final metrics). Checkpoints are
``torch.save`` d to a temporary sibling and moved into place, so a kill never leaves a
half-written file. torch is imported inside the functions that need it: stages that
only read and write meshes (decimate) then start ~2 s sooner.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d

from pipeline.errors import InputError
from pipeline.io.atomic import atomic_dir, dumps_json
from pipeline.io.stage_inputs import read_stage_json

MODEL_FILE = "model.pt"
INFO_FILE = "field.json"
SCHEMA = "neuralmeshing.field/1"


def save_checkpoint(path: str | Path, state: dict) -> None:
    """``torch.save`` to a temporary file in the same folder, then ``os.replace``."""
    import torch  # lazy: see the module docstring

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def load_checkpoint(path: str | Path) -> dict | None:
    """A checkpoint dict, or None when absent or unreadable (then training starts over)."""
    import torch  # lazy: see the module docstring

    path = Path(path)
    if not path.is_file():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # noqa: BLE001 - a corrupt cache is only a cache miss
        return None


def write_field(out_dir: str | Path, model_state: dict, info: dict) -> None:
    """``model.pt`` + ``field.json`` as one atomic directory."""
    import torch  # lazy: see the module docstring

    info = {"schema": SCHEMA, **info}
    text = dumps_json(info)
    with atomic_dir(out_dir) as tmp:
        torch.save(model_state, tmp / MODEL_FILE)
        (tmp / INFO_FILE).write_text(text)


def read_field(field_dir: str | Path) -> tuple[dict, dict]:
    """(model state for ``NeuSField.from_state``, field.json) of a field stage output."""
    import torch  # lazy: see the module docstring

    field_dir = Path(field_dir)
    info = read_stage_json(field_dir / INFO_FILE, "field info")
    if info.get("schema") != SCHEMA:
        raise InputError(f"{field_dir / INFO_FILE}: schema {info.get('schema')!r}, "
                         f"expected {SCHEMA!r}: rerun the field stage")  # fmt: skip
    try:
        state = torch.load(field_dir / MODEL_FILE, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise InputError(f"{field_dir / MODEL_FILE} not found: rerun the field stage") from None
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a broken file
        raise InputError(f"{field_dir / MODEL_FILE} is unreadable ({err}): rerun the field "
                         "stage") from None  # fmt: skip
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise InputError(f"{field_dir / MODEL_FILE} holds no field model: rerun the field stage")
    return state, info


def _add_comments(path: Path, comments: list[str]) -> None:
    """Insert ``comment`` lines after the PLY header's format line."""
    data = path.read_bytes()
    end = data.index(b"end_header\n")
    lines = data[:end].split(b"\n")
    extra = [f"comment {c}".encode("ascii") for c in comments if "\n" not in c]
    lines[2:2] = extra  # after "ply" and "format ..."
    path.write_bytes(b"\n".join(lines) + data[end:])


def write_ply(
    path: str | Path,
    vertices: np.ndarray,  # [V, 3]
    faces: np.ndarray,  # [F, 3]
    colors: np.ndarray | None = None,  # [V, 3] in [0, 1]
    normals: np.ndarray | None = None,  # [V, 3]
    comments: list[str] | None = None,
) -> None:
    """Binary PLY with vertex colours (open3d), written atomically; ``comments``: header
    comment lines (e.g. ``scaled false``), which PLY readers skip."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )
    if colors is not None:
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
    if normals is not None:
        mesh.vertex_normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.tmp-", suffix=".ply", dir=path.parent)
    os.close(fd)
    try:
        if not o3d.io.write_triangle_mesh(tmp, mesh, write_ascii=False, compressed=False):
            raise OSError(f"open3d could not write {path}")
        if comments:
            _add_comments(Path(tmp), comments)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices [V, 3], faces [F, 3], colours [V, 3] or None) of a PLY mesh."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh {path} not found: run the stage that writes it")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(f"mesh {path} has no triangles (unreadable or empty)")
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64), colors


def hull_state(hull: np.ndarray | None) -> dict:
    """The state entries of a visual hull bool [C, C, C] (bit-packed; ``hull_of`` reads
    them back)."""
    if hull is None:
        return {"hull_unit": None, "hull_unit_shape": None}
    return {"hull_unit": np.packbits(hull), "hull_unit_shape": list(hull.shape)}


def hull_of(state: dict) -> np.ndarray | None:
    """The saved visual hull bool [C, C, C] over the unit cube (bit-packed in the state; a
    field from before it was saved has none)."""
    packed, shape = state.get("hull_unit"), state.get("hull_unit_shape")
    if packed is None or shape is None:
        return None
    n = int(np.prod(shape))
    return np.unpackbits(np.asarray(packed, np.uint8), count=n).astype(bool).reshape(shape)
