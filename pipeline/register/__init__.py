"""Registration of partial meshes onto the reference video's (fan-in stage `register`)."""

from pipeline.register.cloud import PartialMesh
from pipeline.register.pair import Hypothesis, PairResult, VideoSide, register_pair
from pipeline.register.validate import ViewSet

__all__ = ["Hypothesis", "PairResult", "PartialMesh", "VideoSide", "ViewSet", "register_pair"]
