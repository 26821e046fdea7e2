"""ROS bags written with rosbags' own writers and typestore serialisation, as the RealSense
driver (``realsense2_camera``) names topics and encodings: for tests and benchmarks of
:mod:`flope.sources` (no ROS install)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

OPTICAL = "camera_color_optical_frame"
#: the topics of ``realsense2_camera`` (ROS 2 humble and later; ROS 1 without the ``camera/`` level)
REALSENSE_ROS2 = ("/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                  "/camera/camera/color/camera_info")
REALSENSE_ROS1 = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info")


def typestore(ros1: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


class Msgs:
    """sensor_msgs / tf2_msgs messages of a typestore (ROS 1 or ROS 2 field names)."""

    def __init__(self, ros1: bool):
        self.ros1, self.ts = ros1, typestore(ros1)
        self.T = self.ts.types

    def header(self, stamp_ns: int, frame: str = OPTICAL):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        kw = dict(seq=0) if self.ros1 else {}
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **kw)

    def image(self, stamp_ns: int, arr: np.ndarray, encoding: str, step_pad: int = 0, bigendian: bool = False):
        h, w = arr.shape[:2]
        a = arr.astype(arr.dtype.newbyteorder(">" if bigendian else "<"))
        rows = a.reshape(h, -1).view(np.uint8)
        if step_pad:
            rows = np.concatenate([rows, np.zeros((h, step_pad), np.uint8)], 1)
        return self.T["sensor_msgs/msg/Image"](header=self.header(stamp_ns), height=h, width=w, encoding=encoding,
                                               is_bigendian=int(bigendian), step=rows.shape[1],
                                               data=np.ascontiguousarray(rows).reshape(-1))

    def compressed(self, stamp_ns: int, data: bytes, fmt: str):
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(stamp_ns), format=fmt,
                                                         data=np.frombuffer(data, np.uint8))

    def camera_info(self, stamp_ns: int, K: np.ndarray, w: int, h: int, d=(0.0,) * 5):
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        kw = dict(zip(names, (np.array(d, float), K.reshape(-1).astype(float), np.eye(3).reshape(-1), P.reshape(-1))))
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(stamp_ns), height=h, width=w,
                                                    distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **kw)

    def tf(self, items):
        """items: (stamp_ns, parent, child, parent_from_child 4x4)."""
        from flope.geometry import rotmat_to_unitquat_wxyz

        out = []
        for st, parent, child, T in items:
            q = rotmat_to_unitquat_wxyz(T[:3, :3])
            tr = self.T["geometry_msgs/msg/Transform"](
                translation=self.T["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                rotation=self.T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]))
            out.append(self.T["geometry_msgs/msg/TransformStamped"](header=self.header(st, parent), child_frame_id=child,
                                                                   transform=tr))
        return self.T["tf2_msgs/msg/TFMessage"](transforms=out)


def compressed_depth(depth_u16: np.ndarray) -> bytes:
    """image_transport's compressedDepth payload for 16UC1: a 12-byte header, then a PNG."""
    import struct

    ok, png = cv2.imencode(".png", depth_u16)
    assert ok
    return struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()


class BagWriter:
    """Writes messages with rosbags' rosbag2 (sqlite3 / mcap) or rosbag1 writer."""

    def __init__(self, path: Path, kind: str):
        self.kind, self.msgs = kind, Msgs(kind == "ros1")
        if kind == "ros1":
            from rosbags.rosbag1 import Writer

            self.w = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self.w = Writer(path, version=9,
                            storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3)
        self.conns = {}

    def __enter__(self):
        self.w.open()
        return self

    def __exit__(self, *exc):
        self.w.close()

    def write(self, topic: str, logtime_ns: int, msg=None, raw: bytes | None = None, msgtype: str | None = None):
        msgtype = msgtype or msg.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.msgs.ts)
        if raw is None:
            ts = self.msgs.ts
            raw = ts.serialize_ros1(msg, msgtype) if self.kind == "ros1" else ts.serialize_cdr(msg, msgtype)
        self.w.write(self.conns[topic], logtime_ns, raw)



def write_realsense_bag(path: str | Path, frames, kind: str = "mcap", t0_ns: int = 1_700_000_000 * 10**9,
                        fps: float = 30.0, world_frame: str = "world") -> Path:
    """A bag of ``frames`` (``(rgb uint8, depth_m float z-depth, K, world_from_camera)``) as the
    RealSense driver records it: colour ``rgb8``, aligned depth ``16UC1`` in millimetres,
    ``CameraInfo``, and the camera pose on ``/tf`` (``world_frame`` -> the optical frame).
    ``kind``: "mcap" or "sqlite3" (ROS 2), "ros1"."""
    topics = REALSENSE_ROS1 if kind == "ros1" else REALSENSE_ROS2
    dt = int(round(1e9 / fps))
    with BagWriter(Path(path), kind) as bw:
        m = bw.msgs
        for i, (rgb, depth_m, K, T) in enumerate(frames):
            st = t0_ns + i * dt
            h, w = rgb.shape[:2]
            mm = np.clip(np.round(np.nan_to_num(np.asarray(depth_m, np.float64)) * 1000.0), 0, 65535).astype(np.uint16)
            bw.write("/tf", st, m.tf([(st, world_frame, OPTICAL, np.asarray(T, float))]))
            bw.write(topics[0], st + 1_000_000, m.image(st, np.ascontiguousarray(rgb), "rgb8"))
            bw.write(topics[1], st + 2_000_000, m.image(st, mm, "16UC1"))
            bw.write(topics[2], st + 3_000_000, m.camera_info(st, np.asarray(K, float), w, h))
    return Path(path)
