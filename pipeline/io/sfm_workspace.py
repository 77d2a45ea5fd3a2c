"""The SfM stage's work directory: the COLMAP database kept between runs, keyed by
content so that a killed or re-run stage reuses exactly what is still valid."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import pycolmap


def file_digests(image_dir: Path, names: Sequence[str]) -> list[str]:
    """Content hashes of the frame files: a re-taken video with the same frame names
    and even the same file sizes must not reuse stale features."""
    return [hashlib.sha1((Path(image_dir) / n).read_bytes()).hexdigest() for n in names]


class SfmWorkspace:
    """The work directory: database.db (kept), pairs.txt, state.json, mapping/ (scratch)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.db = self.root / "database.db"
        self.pairs = self.root / "pairs.txt"
        self.state_path = self.root / "state.json"
        self.mapping = self.root / "mapping"

    def state(self) -> dict:
        try:
            return json.loads(self.state_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def set_state(self, **kv) -> None:
        state = {**self.state(), **kv}
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(state, indent=2))
        tmp.replace(self.state_path)

    def prepare(self, keys: dict) -> dict:
        """Drop what the keys invalidate; return the state of what can be reused."""
        self.root.mkdir(parents=True, exist_ok=True)
        state = self.state()
        if state.get("features_key") != keys["features"] or not self._db_readable():
            self.db.unlink(missing_ok=True)
            state = {"features_key": keys["features"], "matches_key": keys["matches"]}
            self.state_path.write_text(json.dumps(state))
        elif state.get("matches_key") != keys["matches"]:
            with contextlib.closing(pycolmap.Database.open(self.db)) as db:
                db.clear_matches()
                db.clear_two_view_geometries()
            state = {k: v for k, v in state.items() if k.startswith("features")}
            state["matches_key"] = keys["matches"]
            self.state_path.write_text(json.dumps(state))
        return state

    def _db_readable(self) -> bool:
        if not self.db.exists():
            return False
        try:
            with contextlib.closing(pycolmap.Database.open(self.db)) as db:
                db.num_images()
            return True
        except Exception:  # noqa: BLE001 - a killed run may leave a broken file
            return False
