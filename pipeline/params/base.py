"""The base of every params section: unknown keys are errors, values frozen."""

from __future__ import annotations

import re

from pydantic import BaseModel, ConfigDict

VIDEO_ID = re.compile(r"[A-Za-z0-9_-]+")  # use with fullmatch


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
