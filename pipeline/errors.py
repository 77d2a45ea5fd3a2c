"""The one error type a stage may end with: it names the stage and the video."""

from __future__ import annotations


class NeuralMeshingError(Exception):
    """A failure the user can act on (bad input, bad params, SfM failure, ...).

    ``stage`` and ``video`` are filled in by whoever knows them; the stage runner
    prints ``error [stage=..., video=...]: message`` and exits non-zero.
    """

    def __init__(self, message: str, *, stage: str | None = None, video: str | None = None):
        super().__init__(message)
        self.message = message
        self.stage = stage
        self.video = video

    def with_context(self, *, stage: str | None = None, video: str | None = None):
        self.stage = self.stage or stage
        self.video = self.video or video
        return self

    def __str__(self) -> str:
        where = ", ".join(
            f"{k}={v}" for k, v in (("stage", self.stage), ("video", self.video)) if v
        )
        return f"[{where}] {self.message}" if where else self.message


class ParamsError(NeuralMeshingError):
    """params.yaml has an unknown key, a wrong type or a bad value."""


class InputError(NeuralMeshingError):
    """An input file is missing, corrupt, empty or unusable."""


class ReconstructionError(NeuralMeshingError):
    """A computation could not produce a trustworthy result (SfM, board, ...)."""
