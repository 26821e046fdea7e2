"""Captures flope reconstruct reads: image folders, videos (frame selection), transforms.json,
COLMAP models, RGB-D recordings; bad inputs refused with a one-line message."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from flope.errors import FlopeError, FormatError
from flope.geometry import look_at_world_from_camera
from flope.reconstruct.inputs import load_capture, select_video_frames, sharpness


def _texture(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (h // 4, w // 4 * 3, 3), dtype=np.uint8), (w * 3, h),
                      interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(base, (0, 0), 0.7)


def _write_png(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def test_image_folder_in_natural_order(tmp_path):
    tex = _texture()
    for i in (10, 2, 1):
        img = tex[:, i * 4:i * 4 + 160].copy()
        img[0, 0] = (i, i, i)
        _write_png(tmp_path / "imgs" / f"img{i}.png", img)
    cap = load_capture(tmp_path / "imgs")
    assert cap.kind == "images" and len(cap) == 3 and cap.K is None and cap.world_from_camera is None
    assert [int(im[0, 0, 0]) for im in cap.images] == [1, 2, 10]
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    cap = load_capture(tmp_path / "imgs", intrinsics=K)
    assert np.allclose(cap.K, K) and cap.K.shape == (3, 3, 3)


def test_empty_folder_and_missing_path_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FlopeError, match="no images"):
        load_capture(tmp_path / "empty")
    with pytest.raises(FlopeError, match="does not exist"):
        load_capture(tmp_path / "nope")


def test_video_frames_picked_by_sharpness_and_spacing(tmp_path):
    tex = _texture(seed=1)
    path = tmp_path / "sweep.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    assert vw.isOpened()
    frames = []
    for i in range(60):
        x = 2 * i if i < 40 else 80   # pans 2 px a frame, then holds still for 20 frames
        f = tex[:, x:x + 160].copy()
        if i % 3 != 1:                 # two frames of three are motion-blurred
            f = cv2.blur(f, (9, 1))
        frames.append(f)
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()
    picked, idx = select_video_frames(path, max_frames=20, min_motion_frac=0.02)
    assert len(picked) == len(idx) and picked[0].shape == (120, 160, 3)
    assert all(i % 3 == 1 for i in idx), idx            # the sharp frame of each span of 3
    assert sum(i >= 40 for i in idx) <= 1, idx           # the still end adds no frame (no baseline)
    assert sharpness(cv2.cvtColor(frames[1], cv2.COLOR_RGB2GRAY)) > sharpness(cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY))
    cap = load_capture(path, video_frames=20)
    assert cap.kind == "video" and len(cap) == len(idx)


def test_undecodable_video_refused(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    with pytest.raises(FlopeError, match="broken.mp4") as e:
        load_capture(bad)
    assert "\n" not in str(e.value) and ("decode" in str(e.value))


def _poses(n, r=1.0):
    return [look_at_world_from_camera(np.array([r * np.cos(a), r * np.sin(a), 0.3]), np.zeros(3))
            for a in np.linspace(0, 1.0, n)]


def test_transforms_json(tmp_path):
    tex = _texture(seed=2)
    poses = _poses(4)
    frames = []
    for i, T in enumerate(poses):
        _write_png(tmp_path / "ns" / "images" / f"f{i}.png", tex[:, 10 * i:10 * i + 160])
        frames.append({"file_path": f"images/f{i}.png", "transform_matrix": (T @ np.diag([1.0, -1, -1, 1])).tolist()})
    (tmp_path / "ns" / "transforms.json").write_text(json.dumps({"fl_x": 120.0, "fl_y": 121.0, "cx": 80.0, "cy": 60.0,
                                                                 "w": 160, "h": 120, "frames": frames}))
    cap = load_capture(tmp_path / "ns")
    assert cap.kind == "transforms" and len(cap) == 4 and not cap.poses_metric
    assert np.allclose(cap.world_from_camera, np.array(poses), atol=1e-9)
    assert np.allclose(cap.K[0], [[120, 0, 80], [0, 121, 60], [0, 0, 1]])
    frames[2]["file_path"] = "images/missing.png"
    (tmp_path / "ns" / "transforms.json").write_text(json.dumps({"fl_x": 120.0, "frames": frames}))
    with pytest.raises(FormatError, match=r"frames\[2\].file_path"):
        load_capture(tmp_path / "ns" / "transforms.json")


def _colmap_model(tmp_path, model_name="PINHOLE", params=(120.0, 120.0, 80.0, 60.0), binary=True):
    import pycolmap

    tex = _texture(seed=3)
    poses = _poses(3)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model_name, width=160, height=120, params=list(params),
                                                    camera_id=1))
    for i, T in enumerate(poses):
        _write_png(tmp_path / "proj" / "images" / f"v{i}.png", tex[:, 20 * i:20 * i + 160])
        cfw = np.linalg.inv(T)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"v{i}.png", camera_id=1, image_id=i + 1),
                                         pycolmap.Rigid3d(cfw[:3, :4]))
    for p in np.random.default_rng(0).normal(0, 0.1, (5, 3)):
        rec.add_point3D(p, pycolmap.Track(), np.array([10, 200, 30], np.uint8))
    model = tmp_path / "proj" / "sparse" / "0"
    model.mkdir(parents=True)
    rec.write_binary(str(model)) if binary else rec.write_text(str(model))
    return model, poses


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_model_folder(tmp_path, binary):
    model, poses = _colmap_model(tmp_path, binary=binary)
    for path in (model, tmp_path / "proj"):     # the model itself, or the project holding sparse/0
        cap = load_capture(path)
        assert cap.kind == "colmap" and len(cap) == 3
        assert np.allclose(cap.world_from_camera, np.array(poses), atol=1e-6)
        assert np.allclose(cap.K[0], [[120, 0, 80], [0, 120, 60], [0, 0, 1]])
        assert cap.points_xyz.shape == (5, 3) and np.allclose(cap.points_rgb[0], [10 / 255, 200 / 255, 30 / 255])


def test_colmap_distorted_camera_refused(tmp_path):
    model, _ = _colmap_model(tmp_path, "SIMPLE_RADIAL", (120.0, 80.0, 60.0, 0.1))
    with pytest.raises(FlopeError, match="SIMPLE_RADIAL has distortion"):
        load_capture(model)


def test_rgbd_recording_folder_with_poses(tmp_path):
    from flope.geometry import d405_color_camera
    from flope.testing.capture import write_recording

    cam = d405_color_camera(160, 120)
    tex = _texture(seed=4)
    rgbs = [tex[:, 5 * i:5 * i + 160].copy() for i in range(3)]
    depths = [np.full((120, 160), 0.5 + 0.1 * i, np.float32) for i in range(3)]
    poses = np.array(_poses(3))
    write_recording(tmp_path / "rec", rgbs, depths, cam, poses)
    cap = load_capture(tmp_path / "rec")
    assert cap.kind == "frames" and cap.poses_metric and len(cap) == 3
    assert np.allclose(cap.world_from_camera, poses, atol=1e-9)
    assert np.allclose([float(np.median(d)) for d in cap.depths], [0.5, 0.6, 0.7], atol=1e-4)
    assert np.allclose(cap.K[0], cam.K)


def test_poses_file_and_intrinsics_checked(tmp_path):
    tex = _texture()
    for i in range(3):
        _write_png(tmp_path / "imgs" / f"{i}.png", tex[:, i * 4:i * 4 + 160])
    (tmp_path / "poses.json").write_text(json.dumps([np.eye(4).tolist()] * 2))
    with pytest.raises(FormatError, match="2 poses for 3 images"):
        load_capture(tmp_path / "imgs", poses=tmp_path / "poses.json")
    (tmp_path / "poses.json").write_text(json.dumps([p.tolist() for p in _poses(3)]))
    cap = load_capture(tmp_path / "imgs", poses=tmp_path / "poses.json")
    assert cap.world_from_camera.shape == (3, 4, 4) and not cap.poses_metric
    (tmp_path / "intr.yaml").write_text("fx: 100\nfy: 100\ncx: 50\ncy: 40\nw: 100\nh: 80\n")
    with pytest.raises(FlopeError, match="--intrinsics: 160x120 px"):
        load_capture(tmp_path / "imgs", intrinsics=str(tmp_path / "intr.yaml"))
