"""Frames rendered from the embedded plant, and writers of the layouts and bags flope.sources reads
(the bags written with rosbags' own writers and typestore serialisation)."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

W, H = 160, 120
OPTICAL = "camera_color_optical_frame"
# camera_link_from_optical of the RealSense driver (ROS body axes -> OpenCV axes), xyzw (-0.5, 0.5, -0.5, 0.5)
LINK_FROM_OPTICAL_Q_WXYZ = np.array([0.5, -0.5, 0.5, -0.5])


@functools.lru_cache(maxsize=None)
def rendered_views(n: int = 3) -> tuple[dict, ...]:
    """``n`` views of the default plant at 160×120: rgb (uint8), depth_mm (uint16, the D405
    model's z-depth in mm), depth_m (float32, exact mm quantisation), K, world_from_camera."""
    from flope.geometry import d405_color_camera, look_at_world_from_camera
    from flope.plant import make_default_plant
    from flope.render import rasterize
    from flope.views import simulate_depth

    scene = make_default_plant(0)
    cam = d405_color_camera(W, H)
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        f = scene.flowers[i]
        side = np.array([np.cos(i), np.sin(i), 0.3])
        T = look_at_world_from_camera(f.position_world + 0.25 * f.facing_world + 0.04 * side, f.position_world)
        v = rasterize(scene.gaussians, cam, T)
        rgb = (np.clip(v.rgb, 0, 1) * 255).round().astype(np.uint8)
        depth_mm = np.clip(np.round(simulate_depth(v.depth, rng) * 1000.0), 0, 65535).astype(np.uint16)
        assert (depth_mm > 0).mean() > 0.05
        out.append(dict(rgb=rgb, depth_mm=depth_mm, depth_m=(depth_mm.astype(np.float32) * np.float32(0.001)),
                        K=cam.K, world_from_camera=T))
    return tuple(out)


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), img)


# ----------------------------------------------------------------------------- folders
def write_recording(folder: Path, views, depth_unit_m: float = 0.001, pose_numbers: int = 12) -> Path:
    """The FloPE recording layout: rgb/, depth/ (uint16 in ``depth_unit_m``), pose/, intrinsics.yaml."""
    for i, v in enumerate(views):
        name = f"frame_{i:05d}"
        write_png(folder / "rgb" / f"{name}.png", v["rgb"])
        write_png(folder / "depth" / f"{name}.png", np.round(v["depth_m"].astype(np.float64) / depth_unit_m).astype(np.uint16))
        T = v["world_from_camera"]
        nums = np.concatenate([T[:3, :3].reshape(-1), T[:3, 3]]) if pose_numbers == 12 else T.reshape(-1)
        (folder / "pose").mkdir(exist_ok=True)
        np.savetxt(folder / "pose" / f"{name}.txt", nums[None], fmt="%.17g")
    K = views[0]["K"].tolist()
    (folder / "intrinsics.yaml").write_text(
        f"fx: {K[0][0]!r}\nfy: {K[1][1]!r}\ncx: {K[0][2]!r}\ncy: {K[1][2]!r}\nw: {W}\nh: {H}\n")
    return folder


def write_tum(folder: Path, views, t0: float = 1305031102.175304, dt: float = 0.2, depth_offsets=None) -> list[float]:
    """A TUM RGB-D sequence (5000 per metre depth, xyzw ground truth, camera.yaml); returns the rgb times."""
    from flope.geometry import rotmat_to_unitquat_wxyz

    rgb_lines, depth_lines, gt_lines, times = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"], []
    for i, v in enumerate(views):
        t = t0 + i * dt
        td = t + (depth_offsets[i] if depth_offsets else 0.004)
        times.append(t)
        write_png(folder / "rgb" / f"{t:.6f}.png", v["rgb"])
        write_png(folder / "depth" / f"{td:.6f}.png", np.round(v["depth_m"].astype(np.float64) * 5000).astype(np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
        T = v["world_from_camera"]
        q = rotmat_to_unitquat_wxyz(T[:3, :3]).tolist()
        for off, TT, qq in ((-0.05, T[:3, 3] + 1.0, [-x for x in q]), (0.003, T[:3, 3], q), (0.05, T[:3, 3] - 1.0, q)):
            x, y, z = TT.tolist()
            gt_lines.append(f"{t + off:.6f} {x!r} {y!r} {z!r} {qq[1]!r} {qq[2]!r} {qq[3]!r} {qq[0]!r}")
    for name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines), ("groundtruth.txt", gt_lines)):
        (folder / name).write_text("\n".join(lines) + "\n")
    K = views[0]["K"].tolist()
    (folder / "camera.yaml").write_text(f"%YAML:1.0\nCamera.fx: {K[0][0]!r}\nCamera.fy: {K[1][1]!r}\n"
                                        f"Camera.cx: {K[0][2]!r}\nCamera.cy: {K[1][2]!r}\nCamera.width: {W}\n"
                                        f"Camera.height: {H}\n")
    return times


# ----------------------------------------------------------------------------- ROS messages
from flope.testing.bags import BagWriter, Msgs, compressed_depth, typestore  # noqa: E402,F401


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T
