"""Simulated captures of a scene for the reconstruction tests and benchmark: a sweep of cameras
around the plant, rendered RGB and D405-like z-depth, written as a folder of images or as a
FloPE recording folder (rgb/, depth/, pose/, intrinsics.yaml; :mod:`flope.sources.folders`)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..geometry import PinholeCamera, look_at_world_from_camera
from ..scene.scene import Scene


def sweep_poses(centre, n: int, radius_m: float = 0.8, height_m: float = 0.25, height_wave_m: float = 0.1,
                arc_deg: float = 360.0, start_deg: float = 0.0) -> np.ndarray:
    """(n, 4, 4) ``world_from_camera`` on an arc of ``arc_deg`` around ``centre`` (world z up):
    ``radius_m`` away horizontally, ``height_m`` above it give or take a wave of
    ``height_wave_m`` (two periods over the arc), each looking at ``centre``, upright."""
    c = np.asarray(centre, np.float64)
    out = []
    for i in range(n):
        f = i / n if arc_deg >= 360.0 else i / max(1, n - 1)
        a = np.radians(start_deg + arc_deg * f)
        eye = c + np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m + height_wave_m * np.sin(2 * a)])
        out.append(look_at_world_from_camera(eye, c))
    return np.array(out)


def plant_centre(scene: Scene) -> np.ndarray:
    lo, hi = scene.bounds(plant_only=True)
    return (np.asarray(lo) + np.asarray(hi)) / 2.0


def render_capture(scene: Scene, poses: np.ndarray, camera: PinholeCamera, depth_noise: bool = True,
                   seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """RGB uint8 frames and z-depth (metres, 0 = none) of ``scene`` from ``poses``: the depth
    through the simulated D405 (:func:`flope.views.depth_sensor.simulate_depth`) when
    ``depth_noise``, else the renderer's median depth."""
    from ..render import prepare_gaussians, rasterize
    from ..views.depth_sensor import DepthSensorConfig, simulate_depth

    prep = prepare_gaussians(scene.gaussians)
    sensor = DepthSensorConfig().scaled_to(camera.width)
    rgbs, depths = [], []
    for i, T in enumerate(poses):
        out = rasterize(prep, camera, T, backend="numba")
        rgbs.append((np.clip(out.rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
        d = out.depth.astype(np.float32)
        depths.append(simulate_depth(d, np.random.default_rng([seed, i]), sensor) if depth_noise else d)
    return rgbs, depths


def write_images(folder: Path, rgbs: list[np.ndarray], prefix: str = "frame_") -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, rgb in enumerate(rgbs):
        cv2.imwrite(str(folder / f"{prefix}{i:05d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return folder


def write_recording(folder: Path, rgbs: list[np.ndarray], depths: list[np.ndarray] | None, camera: PinholeCamera,
                    poses: np.ndarray | None = None, depth_scale: float = 0.001) -> Path:
    """A FloPE recording folder: rgb/frame_NNNNN.png, depth/ (uint16, metres = value ×
    ``depth_scale``), pose/ (4×4 ``world_from_camera`` row-major), intrinsics.yaml."""
    folder = Path(folder)
    write_images(folder / "rgb", rgbs)
    if depths is not None:
        (folder / "depth").mkdir(exist_ok=True)
        for i, d in enumerate(depths):
            raw = np.clip(np.round(d / depth_scale), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(folder / "depth" / f"frame_{i:05d}.png"), raw)
    if poses is not None:
        (folder / "pose").mkdir(exist_ok=True)
        for i, T in enumerate(poses):
            (folder / "pose" / f"frame_{i:05d}.txt").write_text(" ".join(f"{v:.12g}" for v in np.asarray(T).reshape(-1)) + "\n")
    (folder / "intrinsics.yaml").write_text(f"fx: {camera.fx}\nfy: {camera.fy}\ncx: {camera.cx}\ncy: {camera.cy}\n"
                                            f"w: {camera.width}\nh: {camera.height}\n")
    return folder


def capture_sweep(scene: "Scene | Callable[[], Scene]", out: Path, views: int, width: int, height: int, seed: int = 0,
                  depth_noise: bool = True, radius_m: float = 0.75, height_m: float = 0.2,
                  height_wave_m: float = 0.12, depth_scale: float = 0.0001) -> tuple[Path, dict]:
    """A recording folder ``out/capture`` of ``scene`` (or of what the callable ``scene`` makes,
    called only when there is something to render, its seconds recorded as ``plant_s``) seen from a :func:`sweep_poses` arc of
    ``views`` D405 colour cameras (``width`` × ``height``) around the plant's centre, with
    D405 depth noise when ``depth_noise``; ``out/capture.json`` records the sizes and seconds
    and marks it complete (a second call with it present renders nothing). Returns the
    recording folder and that record."""
    import json
    import time

    from ..geometry import d405_color_camera
    from ..io_utils import write_json_atomic

    out = Path(out)
    rec, info_path = out / "capture", out / "capture.json"
    if info_path.is_file():
        return rec, json.loads(info_path.read_text())
    t0 = time.perf_counter()
    plant_s = None
    if callable(scene):
        scene = scene()
        plant_s = time.perf_counter() - t0
        t0 = time.perf_counter()
    cam = d405_color_camera(width, height)
    poses = sweep_poses(plant_centre(scene), views, radius_m=radius_m, height_m=height_m, height_wave_m=height_wave_m)
    rgbs, depths = render_capture(scene, poses, cam, depth_noise=depth_noise, seed=seed)
    write_recording(rec, rgbs, depths, cam, poses, depth_scale=depth_scale)
    info = {"views": views, "width": width, "height": height, "radius_m": radius_m, "depth_noise": depth_noise,
            "depth_scale": depth_scale, "plant_s": plant_s, "render_s": time.perf_counter() - t0,
            "valid_depth_fraction": float(np.mean([np.mean(d > 0) for d in depths]))}
    write_json_atomic(info_path, info)
    return rec, info
