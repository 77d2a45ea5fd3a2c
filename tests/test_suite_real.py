"""Real-photo suite captures (benchmarks/suite/real.py): the held-out split, the renumbered
cameras, and the held-out score against a known answer — photos rendered from a textured
box in mm cameras score ~perfectly for the same box in metres and worse for a moved one."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from benchmarks.suite.real import write_real_capture
from benchmarks.suite.score import heldout_views, score_real
from benchmarks.suite.spec import CaptureSpec, RealSpec
from pipeline.cameras import Intrinsics
from pipeline.geometry import look_at_cam_from_world
from pipeline.io.mesh import write_obj
from pipeline.render.mesh_render import MeshRenderer
from pipeline.synth import make_box

W0, H0 = 320, 240  # the "photos"
K = Intrinsics(W0, H0, 300.0, 300.0, 160.0, 120.0)


def _cameras_mm(n: int) -> list[np.ndarray]:
    """Cameras (world: mm) on a ring 300 mm from the origin, looking at it."""
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([300 * np.cos(a), 300 * np.sin(a), 150.0])
        out.append(look_at_cam_from_world(eye, np.zeros(3)))
    return out


def _world_mat(cam_from_world: np.ndarray) -> np.ndarray:
    k4 = np.eye(4)
    k4[:3, :3] = [[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]]
    return k4 @ cam_from_world


def _fake_real(root, n: int = 10):
    """A DTU-like folder: images rendered from a 70 x 50 x 110 mm box, masks, npz in mm."""
    box = make_box()
    renderer = MeshRenderer.from_textured(box)
    (root / "image").mkdir(parents=True)
    (root / "mask").mkdir()
    arrays = {}
    for i, cfw_mm in enumerate(_cameras_mm(n)):
        cfw_m = cfw_mm.copy()
        cfw_m[:3, 3] *= 0.001
        out = renderer.render(K, cfw_m)
        rgb = np.clip(out.rgb * 255 + 0.5, 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / "image" / f"{i:06d}.png"), rgb[..., ::-1])
        cv2.imwrite(str(root / "mask" / f"{i:03d}.png"), out.mask.astype(np.uint8) * 255)
        arrays[f"world_mat_{i}"] = _world_mat(cfw_mm)
        arrays[f"scale_mat_{i}"] = np.diag([200.0, 200.0, 200.0, 1.0])
    np.savez(root / "cameras_sphere.npz", **arrays)
    return box, arrays


SPEC = RealSpec(path="x", images="image", cameras="cameras_sphere.npz", cameras_unit_m=0.001,
                masks="mask", holdout_every=4)  # fmt: skip


def test_split_renumbers_the_cameras_and_keeps_the_masks(tmp_path):
    _, arrays = _fake_real(tmp_path / "src")
    info = write_real_capture(SPEC, tmp_path / "src", "real", tmp_path / "cap")
    assert info["heldout"] == ["000000.png", "000004.png", "000008.png"]
    assert len(info["train"]) == 7 and info["size_px"] == [W0, H0]
    with np.load(tmp_path / "cap" / "cameras.npz") as train:
        assert sorted(train.files) == sorted(f"{k}_{j}" for k in ("world_mat", "scale_mat")
                                             for j in range(7))  # fmt: skip
        np.testing.assert_array_equal(train["world_mat_3"], arrays["world_mat_5"])
    with np.load(tmp_path / "cap" / "heldout" / "cameras.npz") as held:
        np.testing.assert_array_equal(held["world_mat_2"], arrays["world_mat_8"])
    masks = sorted(p.name for p in (tmp_path / "cap" / "masks").iterdir())
    assert masks == [f"{p[:-4]}.png" for p in info["train"]]  # named like their images


def _project(root, mesh):
    """A finished-run layout: data/frames/<video>/images at the photos' size, the mesh."""
    frames = root / "data" / "frames" / "real" / "images"
    frames.mkdir(parents=True)
    cv2.imwrite(str(frames / "000001.png"), np.zeros((H0, W0, 3), np.uint8))
    write_obj(mesh, root / "data" / "out" / "textured" / "mesh.obj")


def test_heldout_score_is_high_for_the_true_mesh_and_drops_when_it_moves(tmp_path):
    box, _ = _fake_real(tmp_path / "src")
    cap = tmp_path / "cap"
    write_real_capture(SPEC, tmp_path / "src", "real", cap)
    views = heldout_views(cap, (W0 // 2, H0 // 2), 0.001)
    assert [v.image.shape for v in views] == [(H0 // 2, W0 // 2, 3)] * 3
    assert views[0].intrinsics.fx == pytest.approx(K.fx / 2)
    assert np.abs(views[1].cam_from_world[:3, 3]).max() < 1.0  # metres, not mm
    _project(tmp_path / "good", box)
    good = score_real(tmp_path / "good", cap, "real", "fake")
    assert good["completed"] and good["heldout_views"] == 3
    assert good["heldout_mask_iou"] > 0.95 and good["masked_psnr_db"] > 25
    shift = np.eye(4)
    shift[0, 3] = 0.01  # 10 mm
    moved = box.transformed(shift)
    _project(tmp_path / "moved", moved)
    bad = score_real(tmp_path / "moved", cap, "real", "fake")
    assert bad["heldout_mask_iou"] < good["heldout_mask_iou"] - 0.1
    assert bad["masked_psnr_db"] < good["masked_psnr_db"] - 3


def test_a_real_capture_takes_no_synth_and_holdout_needs_cameras():
    with pytest.raises(ValueError, match="takes no synth"):
        CaptureSpec(conditions="c", seed=0, synth={"light": "hard"}, real=SPEC)
    with pytest.raises(ValueError, match="needs cameras"):
        RealSpec(path="x", holdout_every=8)
