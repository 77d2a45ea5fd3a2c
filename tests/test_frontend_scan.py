"""Front end (frames -> SfM -> marker) on a synthetic capture of a real scanned object.

Uses the HOPE alphabet-soup can scan from the shared third-party data (skips
when absent); same acceptance as the procedural demo capture.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.cameras import CameraSet
from pipeline.geometry import camera_centers, pose_errors, similarity_scale
from pipeline.io.atomic import read_json
from pipeline.io.capture import read_ground_truth, write_capture
from pipeline.params import FramesParams, MarkerParams, SfmParams, SynthParams, VideoParams
from stages import frames as frames_stage
from stages import marker as marker_stage
from stages import sfm as sfm_stage
from tests._shared import require_shared

pytestmark = pytest.mark.shared_data


@pytest.fixture(scope="module")
def scan_run(tmp_path_factory) -> Path:
    obj = require_shared("meshes", "hope_alphabet_soup", "textured.obj")
    root = tmp_path_factory.mktemp("scan")
    synth = SynthParams(object=str(obj), object_scale=0.01, object_up="+y",
                        placements=["upright"], duration_s=5.0, seed=3)  # fmt: skip
    write_capture(synth, MarkerParams().board, root / "capture", progress=False)
    video = "upright"
    frames, sfm = root / "frames" / video, root / "sfm" / video
    frames_stage.main({"frames": FramesParams(fps=8.0)},
                      {"video": root / "capture" / "upright.mp4"},
                      {"frames": frames, "metrics": root / "m_frames.json"}, video)  # fmt: skip
    sfm_stage.main({"sfm": SfmParams(), "videos": {video: VideoParams(path="-")}},
                   {"frames": frames, "work": root / "work"},
                   {"sfm": sfm, "metrics": root / "m_sfm.json"},
                   video)  # fmt: skip
    marker_stage.main({"marker": MarkerParams()}, {"frames": frames, "sfm": sfm},
                      {"marker": root / "marker.json", "metrics": root / "m_marker.json"},
                      video)  # fmt: skip
    return root


def test_scan_capture_front_end_accuracy(scan_run):
    gt = read_ground_truth(scan_run / "capture" / "ground_truth.json").videos["upright"]
    cams = CameraSet.from_dict(read_json(scan_run / "sfm" / "upright" / "cameras.json"))
    manifest = read_json(scan_run / "frames" / "upright" / "manifest.json")
    index = {f["name"]: f["source_index"] for f in manifest["frames"]}
    gt_cfw = gt.cam_from_world[[index[n] for n in cams.names]]
    assert len(cams) / sum(f["kept"] for f in manifest["frames"]) >= 0.95
    rot_deg, centre_m, gt_from_sfm = pose_errors(cams.cam_from_world, gt_cfw)
    assert np.median(rot_deg) <= 0.2 and np.median(centre_m) <= 1e-3
    marker = read_json(scan_run / "marker.json")
    err = marker["scale"] / similarity_scale(gt_from_sfm) - 1
    assert abs(err) <= 3e-3 and abs(err) <= 3 * marker["scale_rel_sigma"]
    metric = cams.transformed(np.array(marker["world_from_sfm"]), units="m")
    assert np.median(np.linalg.norm(metric.centers - camera_centers(gt_cfw), axis=1)) <= 2e-3
