"""ROS bags: ROS 2 (sqlite3, MCAP) and ROS 1 bags written with rosbags' own writers, named as the
realsense2_camera driver names its topics, read back by flope.sources; TF chains; bad input."""

import warnings

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from flope.errors import FlopeError, FlopeWarning, FormatError
from flope.geometry import axis_angle_to_rotmat, invert_rigid, unitquat_wxyz_to_rotmat
from flope.sources import open_source
from flope.sources.tf import TfTree

from sources_helpers import (H, LINK_FROM_OPTICAL_Q_WXYZ, OPTICAL, W, BagWriter, compressed_depth, rendered_views,
                             rigid)

ROS2 = ("/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
        "/camera/camera/color/camera_info")
ROS1 = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info")
T0 = 1_700_000_000 * 10**9
DT = 200_000_000
MS = 1_000_000
BASE_FROM_LINK = rigid(axis_angle_to_rotmat(np.array([0.0, 0, 1]), 0.3), [0.1, 0.02, 0.3])
LINK_FROM_OPT = rigid(unitquat_wxyz_to_rotmat(LINK_FROM_OPTICAL_Q_WXYZ), [0.0, 0.015, 0.0])
AXIS, THETA, STEP = np.array([1.0, 2, 3]), 0.2, np.array([0.01, -0.02, 0.03])


@pytest.fixture(scope="module")
def views():
    return rendered_views(3)


def world_from_base_samples(world_from_camera, st):
    """Two /tf samples of world->base, 30 ms before and 70 ms after ``st``, whose interpolation
    at ``st`` (a = 0.3: lerp and slerp) is exactly the base pose that puts the camera at
    ``world_from_camera``; neither sample alone does."""
    wb = world_from_camera @ invert_rigid(BASE_FROM_LINK @ LINK_FROM_OPT)
    a = rigid(wb[:3, :3] @ axis_angle_to_rotmat(AXIS, -0.3 * THETA), wb[:3, 3] - 0.3 * STEP)
    b = rigid(wb[:3, :3] @ axis_angle_to_rotmat(AXIS, 0.7 * THETA), wb[:3, 3] + 0.7 * STEP)
    return [(st - 30 * MS, a), (st + 70 * MS, b)]


def write_frame(bw, topics, st, v, color="rgb8", depth="16UC1", info=True, depth_dt=4 * MS, logtime=None):
    m, (ct, dt, it) = bw.msgs, topics
    log = st + MS if logtime is None else logtime
    bgr = np.ascontiguousarray(v["rgb"][..., ::-1])
    if color in ("rgb8", "bgr8"):
        bw.write(ct, log, m.image(st, v["rgb"] if color == "rgb8" else bgr, color))
    elif color is not None:
        ok, buf = cv2.imencode("." + color, bgr)
        bw.write(ct + "/compressed", log, m.compressed(st, buf.tobytes(), f"rgb8; {color} compressed bgr8"))
    if depth == "16UC1":
        bw.write(dt, log + 4 * MS, m.image(st + depth_dt, v["depth_mm"], "16UC1"))
    elif depth == "16UC1-padded-bigendian":
        bw.write(dt, log + 4 * MS, m.image(st + depth_dt, v["depth_mm"], "16UC1", step_pad=6, bigendian=True))
    elif depth == "32FC1":
        d = v["depth_m"].copy()
        d[d == 0] = np.nan                                    # the 32FC1 convention for no depth
        bw.write(dt, log + 4 * MS, m.image(st + depth_dt, d, "32FC1"))
    elif depth == "compressedDepth":
        bw.write(dt + "/compressedDepth", log + 4 * MS,
                 m.compressed(st + depth_dt, compressed_depth(v["depth_mm"]), "16UC1; compressedDepth png"))
    if info:
        bw.write(it, log, m.camera_info(st, v["K"], W, H))


def write_bag(path, kind, views, color="rgb8", depth="16UC1", topics=None, tf=True, info=True, early=False):
    topics = topics or (ROS1 if kind == "ros1" else ROS2)
    with BagWriter(path, kind) as bw:
        m = bw.msgs
        if tf:
            bw.write("/tf_static", T0 - 10**9, m.tf([(0, "base", "camera_link", BASE_FROM_LINK),
                                                     (0, "camera_link", OPTICAL, LINK_FROM_OPT)]))
        if early:                                             # before the first /tf sample: no pose
            write_frame(bw, topics, T0 - 500 * MS, views[0], color, depth, info)
        for i, v in enumerate(views):
            st = T0 + i * DT
            write_frame(bw, topics, st, v, color, depth, info)
            if tf:
                for s, T in world_from_base_samples(v["world_from_camera"], st):
                    bw.write("/tf", s, m.tf([(s, "world", "base", T)]))
    return path


def read_all(src):
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        frames = list(src)
    return frames, [str(w.message) for w in rec if issubclass(w.category, FlopeWarning)]


@pytest.mark.parametrize("kind, color, depth", [
    ("sqlite3", "rgb8", "16UC1"),
    ("sqlite3", "bgr8", "16UC1-padded-bigendian"),
    ("mcap", "png", "compressedDepth"),
    ("mcap", "bgr8", "32FC1"),
    ("ros1", "rgb8", "16UC1"),
])
def test_bag_round_trip(tmp_path, views, kind, color, depth):
    path = write_bag(tmp_path / ("rec.bag" if kind == "ros1" else "rec"), kind, views, color, depth)
    with open_source(path) as src:
        assert type(src).__name__ == "BagSource" and len(src) == 3 and src.has_poses
        assert (src.world_frame, src.camera_frame) == ("world", OPTICAL)
        assert src.color_topic.startswith((ROS1 if kind == "ros1" else ROS2)[0])
        frames, warned = read_all(src)
    assert warned == [] and src.skipped == [] and src.no_pose == []
    topic = src.color_topic
    for i, (f, v) in enumerate(zip(frames, views)):
        st = T0 + i * DT
        assert f.index == i and f.name == f"{topic}@{st}" and f.stamp_s == pytest.approx(st * 1e-9)
        np.testing.assert_array_equal(f.rgb, v["rgb"])
        assert f.depth_m.dtype == np.float32
        if depth == "32FC1":
            np.testing.assert_array_equal(f.depth_m, v["depth_m"])
        else:                                                 # millimetres, as written
            np.testing.assert_array_equal(f.depth_m, v["depth_m"])
            np.testing.assert_allclose(f.depth_m, v["depth_mm"] * 0.001, atol=1e-6)
        np.testing.assert_array_equal(f.K, v["K"])
        np.testing.assert_allclose(f.world_from_camera, v["world_from_camera"], atol=1e-6)


def test_jpeg_colour_and_ros1_names_in_a_ros2_bag(tmp_path, views):
    path = write_bag(tmp_path / "rec", "mcap", views[:1], color="jpg", depth="16UC1", topics=ROS1)
    src = open_source(path)
    assert src.color_topic == "/camera/color/image_raw/compressed" and src.camera_info_topic == ROS1[2]
    (f,), _ = read_all(src)
    assert np.abs(f.rgb.astype(int) - views[0]["rgb"]).mean() < 4                 # JPEG: lossy
    np.testing.assert_array_equal(f.depth_m, views[0]["depth_m"])


def test_topics_found_by_type_when_not_the_driver_defaults(tmp_path, views):
    topics = ("/d405/color/image_rect_raw", "/d405/aligned_depth_to_color/image_raw", "/d405/color/camera_info")
    with BagWriter(tmp_path / "rec", "sqlite3") as bw:
        write_frame(bw, topics, T0, views[0])
        bw.write("/d405/depth/image_rect_raw", T0, bw.msgs.image(T0, views[1]["depth_mm"], "16UC1"))
    src = open_source(tmp_path / "rec")
    assert (src.color_topic, src.depth_topic, src.camera_info_topic) == topics
    assert not src.has_poses and "no poses" in src.description
    (f,), _ = read_all(src)
    assert f.world_from_camera is None and src.no_pose == []
    np.testing.assert_array_equal(f.depth_m, views[0]["depth_m"])
    # only an unaligned depth topic: it is not used, and that is said
    with BagWriter(tmp_path / "unaligned", "sqlite3") as bw:
        write_frame(bw, topics, T0, views[0], depth=None)
        bw.write("/d405/depth/image_rect_raw", T0, bw.msgs.image(T0, views[1]["depth_mm"], "16UC1"))
    with pytest.warns(FlopeWarning, match="no depth aligned to colour; not used: /d405/depth/image_rect_raw"):
        src = open_source(tmp_path / "unaligned")
    (f,), _ = read_all(src)
    assert src.depth_topic is None and f.depth_m is None


def test_missing_tf_gives_no_pose_or_a_skip(tmp_path, views):
    path = write_bag(tmp_path / "rec", "mcap", views[:2], early=True)
    src = open_source(path)
    frames, warned = read_all(src)
    assert len(frames) == 3 and frames[0].world_from_camera is None
    name, why = src.no_pose[0]
    assert name == f"{ROS2[0]}@{T0 - 500 * MS}" and "/tf has world->base from" in why and "asked" in why
    assert any(w.startswith(name + ": pose: ") for w in warned)
    np.testing.assert_allclose(frames[1].world_from_camera, views[0]["world_from_camera"], atol=1e-6)
    strict = open_source(path, require_poses=True)
    frames, _ = read_all(strict)
    assert [f.index for f in frames] == [1, 2] and strict.skipped[0][0] == name
    # holding the first sample for 0.5 s gives the early frame a pose
    frames, _ = read_all(open_source(path, tf_tolerance_s=0.5))
    assert frames[0].world_from_camera is not None


def test_world_and_camera_frame_options(tmp_path, views):
    path = write_bag(tmp_path / "rec", "sqlite3", views[:1])
    (f,), _ = read_all(open_source(path, world_frame="base"))
    np.testing.assert_allclose(f.world_from_camera, BASE_FROM_LINK @ LINK_FROM_OPT, atol=1e-9)
    with pytest.raises(FormatError, match=r"world_frame: 'nowhere' is not in TF; frames: base, camera_color_optical"):
        open_source(path, world_frame="nowhere")
    with pytest.raises(FormatError, match="camera_frame: 'lens' is not in TF"):
        open_source(path, camera_frame="lens")
    with pytest.warns(FlopeWarning, match="'camera_link' is not an optical frame"):
        src = open_source(path, camera_frame="camera_link")
    (f,), _ = read_all(src)
    np.testing.assert_allclose(f.world_from_camera, views[0]["world_from_camera"] @ invert_rigid(LINK_FROM_OPT),
                               atol=1e-6)


def test_tf_tree_interpolates_and_inverts():
    from scipy.spatial.transform import Rotation, Slerp

    rng = np.random.default_rng(3)
    tree = TfTree()
    r = Rotation.random(2, random_state=5)
    ta, tb = rng.normal(size=3), rng.normal(size=3)
    for st, rot, t in ((1000, r[0], ta), (3000, r[1], tb)):
        q = rot.as_quat()                                         # xyzw
        tree.add("/world", "base", st, t, q[[3, 0, 1, 2]], static=False)
    tree.add("base", "cam", 0, [0.0, 0.0, 0.1], [1.0, 0, 0, 0], static=True)
    for st in (1000, 1500, 2999, 3000):
        a = (st - 1000) / 2000
        want = rigid(Slerp([0, 1], r)([a]).as_matrix()[0], (1 - a) * ta + a * tb) @ rigid(np.eye(3), [0, 0, 0.1])
        got, why = tree.lookup("world", "cam", st)
        assert why is None
        np.testing.assert_allclose(got, want, atol=1e-12)
        back, _ = tree.lookup("cam", "world", st)
        np.testing.assert_allclose(back, invert_rigid(want), atol=1e-12)
    assert tree.lookup("world", "cam", 999)[0] is None and tree.lookup("world", "cam", 999, tolerance_ns=1)[0] is not None
    assert tree.lookup("world", "elsewhere", 1500) == (None, "no TF chain from 'world' to 'elsewhere'")
    tree.add("other", "cam", 0, [0.0, 0, 0], [1.0, 0, 0, 0], static=True)
    assert tree.conflicts and "'cam' has parents 'base' and 'other'" in tree.conflicts[0]
    with pytest.raises(ValueError, match="quaternion far from unit"):
        tree.add("a", "b", 0, [0.0, 0, 0], [0.0, 0, 0, 0], static=True)


def test_bad_messages_are_skipped_and_named(tmp_path, views):
    """Mismatched sizes, an unknown depth encoding, unsynchronised depth, a corrupt colour and a
    corrupt depth message, colour stamps out of log order: each named, the rest read."""
    vs = [views[i % 3] for i in range(6)]
    ct, dt, it = ROS2
    with BagWriter(tmp_path / "rec", "sqlite3") as bw:
        m = bw.msgs
        for i, v in enumerate(vs):
            st = T0 + i * DT
            if i == 1:                                                        # 80x60 depth
                write_frame(bw, ROS2, st, v, depth=None)
                bw.write(dt, st + 5 * MS, m.image(st, v["depth_mm"][::2, ::2].copy(), "16UC1"))
            elif i == 2:                                                      # unknown depth encoding
                write_frame(bw, ROS2, st, v, depth=None)
                bw.write(dt, st + 5 * MS, m.image(st, v["depth_mm"], "yuv422"))
            elif i == 3:                                                      # depth 100 ms off
                write_frame(bw, ROS2, st, v, depth_dt=100 * MS)
            elif i == 4:                                                      # corrupt colour message
                write_frame(bw, ROS2, st, v, color=None)
                bw.write(ct, st + MS, raw=b"\x00\x01\x00\x00garbage", msgtype="sensor_msgs/msg/Image")
            elif i == 5:                                                      # logged first
                write_frame(bw, ROS2, st, v, logtime=T0 - 10**9)
            else:
                write_frame(bw, ROS2, st, v)
        bw.write(dt, T0 + 7 * DT, raw=b"\x00\x01\x00\x00\xff", msgtype="sensor_msgs/msg/Image")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        src = open_source(tmp_path / "rec")
    opened = [str(w.message) for w in rec]
    assert any(f"{ct}: 1 messages out of header-stamp order" in w for w in opened)
    assert any(w.startswith(f"{dt}@{T0 + 7 * DT}: <message>: corrupt message") for w in opened)
    assert len(src) == 5 and src.skipped[0][0] == f"{ct}@{T0 + 4 * DT + MS}"
    frames, warned = read_all(src)
    assert [f.index for f in frames] == [0, 4]
    assert [f.name for f in frames] == [f"{ct}@{T0}", f"{ct}@{T0 + 5 * DT}"]
    np.testing.assert_array_equal(frames[1].rgb, vs[5]["rgb"])
    reasons = dict(src.skipped)
    assert "corrupt message" in reasons[f"{ct}@{T0 + 4 * DT + MS}"]
    assert reasons[f"{ct}@{T0 + DT}"] == (f"{dt}@{T0 + DT}: 80x60 px, but the colour image is 160x120 (depth must "
                                          "be aligned to colour)")
    assert f"{dt}@{T0 + 2 * DT} encoding: 'yuv422' is not a depth encoding" in reasons[f"{ct}@{T0 + 2 * DT}"]
    assert reasons[f"{ct}@{T0 + 3 * DT}"] == f"{dt}: no depth message within 0.02 s"
    assert len(src.skipped) == 4 and len(warned) == 3 and all("\n" not in w for w in warned)


def test_structural_problems_raise(tmp_path, views):
    with BagWriter(tmp_path / "chatter", "sqlite3") as bw:
        String = bw.msgs.T["std_msgs/msg/String"]
        bw.write("/chatter", T0, String(data="hello"))
    with pytest.raises(FormatError, match=r"color_topic: no colour image topic .*the bag has: /chatter \(String\)"):
        open_source(tmp_path / "chatter")
    path = write_bag(tmp_path / "rec", "mcap", views[:1], info=False)
    with pytest.raises(FormatError, match=r"camera_info_topic: no CameraInfo for /camera/camera/color/image_raw"):
        open_source(path)
    (f,), _ = read_all(open_source(path, intrinsics=views[0]["K"]))
    np.testing.assert_array_equal(f.K, views[0]["K"])
    with pytest.raises(FormatError, match=r"color_topic: '/cam/rgb' is not in the bag; it has: "
                                          r"/camera/camera/aligned_depth_to_color/image_raw \(Image\)"):
        open_source(path, color_topic="/cam/rgb", intrinsics=views[0]["K"])
    with pytest.raises(FormatError, match="depth_topic: '/tf' is tf2_msgs/msg/TFMessage, expected"):
        open_source(path, depth_topic="/tf", intrinsics=views[0]["K"])
    with pytest.raises(FlopeError, match="depth_scale"):
        open_source(path, depth_scale=0, intrinsics=views[0]["K"])
    with pytest.raises(FlopeError, match="option layout does not apply to a ROS bag source"):
        open_source(path, layout="tum")
    storage = next(p for p in path.iterdir() if p.suffix == ".mcap")
    assert len(open_source(storage, intrinsics=views[0]["K"])) == 1          # the storage file: its bag
    lone = tmp_path / "lone.db3"
    lone.write_bytes(b"SQLite format 3\x00")
    with pytest.raises(FormatError, match="needs the metadata.yaml of its bag folder"):
        open_source(lone)
    with BagWriter(tmp_path / "unsynced", "sqlite3") as bw:                 # depth on another clock
        for i in range(2):
            write_frame(bw, ROS2, T0 + i * DT, views[i], depth_dt=10**9)
    with pytest.raises(FormatError, match=r"sync_tolerance_s: no /camera/camera/color/image_raw message has a "
                                          r"/camera/camera/aligned_depth_to_color/image_raw message within 0.02 s"):
        open_source(tmp_path / "unsynced")
    assert len(open_source(tmp_path / "unsynced", sync_tolerance_s=1.5)) == 2
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\nnot a bag")
    with pytest.raises(FormatError, match=r"bad\.bag: <bag>: not a readable ROS bag"):
        open_source(bad)


def test_depth_scale_and_camera_info_checks(tmp_path, views):
    path = write_bag(tmp_path / "rec", "sqlite3", views[:1])
    (f,), warned = read_all(open_source(path, depth_scale=1.0))
    np.testing.assert_array_equal(f.depth_m, views[0]["depth_mm"].astype(np.float32))
    assert any("is the depth scale right?" in w for w in warned)
    with BagWriter(tmp_path / "info", "sqlite3") as bw:                  # CameraInfo of another size
        write_frame(bw, ROS2, T0, views[0], info=False)
        bw.write(ROS2[2], T0, bw.msgs.camera_info(T0, views[0]["K"], w=2 * W, h=2 * H, d=(0.1, 0, 0, 0, 0)))
    with pytest.warns(FlopeWarning, match="non-zero distortion is ignored"):
        src = open_source(tmp_path / "info")
    frames, _ = read_all(src)
    assert frames == [] and "CameraInfo is 320x240 px, the image 160x120" in src.skipped[0][1]
