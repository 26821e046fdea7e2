"""The point cloud a 3DGS training starts from: the sparse points, or the depth frames
back-projected, in flope's world frame, voxel-subsampled, with colours."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FlopeError
from ..io_utils import atomic_path

MAX_INIT_POINTS = 200_000
FAR_OF_CAMERA_DISTANCE = 4.0   # points farther than this × the cameras' distance from the plant are dropped


def voxel_subsample(xyz: np.ndarray, rgb: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel of side ``voxel_m``: the mean position and colour of its points."""
    if len(xyz) == 0:
        return xyz.reshape(0, 3), rgb.reshape(0, 3)
    key = np.floor(np.asarray(xyz, np.float64) / voxel_m).astype(np.int64)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out_xyz = np.zeros((len(counts), 3))
    out_rgb = np.zeros((len(counts), 3))
    np.add.at(out_xyz, inv, xyz)
    np.add.at(out_rgb, inv, rgb)
    return out_xyz / counts[:, None], out_rgb / counts[:, None]


def backproject_depth(rgb_u8: np.ndarray, depth_m: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
                      stride: int = 4, max_depth_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World points and colours of every ``stride``-th pixel with z-depth > 0 (and below
    ``max_depth_m``), back-projected through ``K`` (OpenCV axes)."""
    d = depth_m[::stride, ::stride].astype(np.float64)
    v, u = np.mgrid[0:depth_m.shape[0]:stride, 0:depth_m.shape[1]:stride]
    ok = d > 0
    if max_depth_m is not None:
        ok &= d < max_depth_m
    z = d[ok]
    x = (u[ok] - K[0, 2]) / K[0, 0] * z
    y = (v[ok] - K[1, 2]) / K[1, 1] * z
    p = np.stack([x, y, z], axis=1) @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    return p, rgb_u8[::stride, ::stride][ok].astype(np.float64) / 255.0


def init_points(*, sparse_xyz: np.ndarray | None = None, sparse_rgb: np.ndarray | None = None,
                frames: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None,
                centre: np.ndarray, camera_distance_m: float, voxel_m: float = 0.004,
                max_points: int = MAX_INIT_POINTS, stride: int | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Initial points (M, 3) and colours (M, 3) in [0, 1]: back-projected depth of ``frames``
    ((rgb_u8, depth_m, K, world_from_camera) each) and the sparse points, either or both; points
    farther than ``FAR_OF_CAMERA_DISTANCE`` × ``camera_distance_m`` from ``centre`` dropped,
    ``stride``: every n-th pixel (default: about 160 across a frame); then voxel-subsampled (the voxel grown by 25 % steps until at most ``max_points`` remain)."""
    far = FAR_OF_CAMERA_DISTANCE * camera_distance_m
    xs, cs, source = [], [], []
    if frames:
        step = stride or max(1, frames[0][1].shape[1] // 160)  # about 160 samples across a frame
        parts = [backproject_depth(*f, stride=step, max_depth_m=far) for f in frames]
        xs += [p for p, _ in parts]
        cs += [c for _, c in parts]
        source.append("depth")
    if sparse_xyz is not None and len(sparse_xyz):  # SfM points also reach past the depth's range
        xs.append(np.asarray(sparse_xyz, np.float64))
        cs.append(np.asarray(sparse_rgb, np.float64))
        source.append("sparse")
    if not source:
        raise FlopeError("init: no points: the sparse model is empty and the capture has no depth")
    xyz, rgb, source = np.concatenate(xs), np.concatenate(cs), "+".join(source)
    keep = np.linalg.norm(xyz - centre, axis=1) < far
    xyz, rgb = xyz[keep], rgb[keep]
    if len(xyz) == 0:
        raise FlopeError(f"init: no point lies within {far:.2f} m of the plant")
    n_raw = len(xyz)
    v = voxel_m
    sx, sr = voxel_subsample(xyz, rgb, v)
    while len(sx) > max_points:
        v *= 1.25
        sx, sr = voxel_subsample(xyz, rgb, v)
    return sx, np.clip(sr, 0.0, 1.0), {"source": source, "raw_points": int(n_raw), "points": int(len(sx)),
                                       "voxel_m": v}


def save_points(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, xyz=xyz, rgb=rgb)
    return path


def load_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return z["xyz"], z["rgb"]
