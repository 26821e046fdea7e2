"""Flower annotations: ``flowers.json`` (format ``flope.flowers/1``) and the paper's
``flower_poses.npy`` (an N×4×4 array of ``world_from_flower`` poses in metres).

``flowers.json``::

    {"format": "flope.flowers/1", "units": "m",
     "flowers": [{"id": 0, "position": [x, y, z],
                  "rotation": [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]],
                  "radius": 0.015}]}

``rotation`` is ``R_world_flower`` written row by row; its third column is the flower's
facing direction (the flower frame's z axis) in the world. ``radius`` is the flower's
radius in metres (centre to petal tip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..io_utils import read_json, write_json_atomic

FLOWERS_FORMAT = "flope.flowers/1"
DEFAULT_RADIUS_M = 0.015


@dataclass
class Flower:
    id: int
    position_world: np.ndarray  # (3,) metres
    R_world_flower: np.ndarray  # (3, 3), third column = facing direction
    radius: float = DEFAULT_RADIUS_M

    @property
    def facing_world(self) -> np.ndarray:
        return self.R_world_flower[:, 2]

    @property
    def world_from_flower(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R_world_flower
        T[:3, 3] = self.position_world
        return T

    def to_json(self) -> dict:
        return {"id": int(self.id), "position": [float(v) for v in self.position_world],
                "rotation": [[float(v) for v in row] for row in self.R_world_flower],
                "radius": float(self.radius)}


def _num(path, field, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FormatError(path, field, f"expected a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise FormatError(path, field, f"must be finite, got {v}")
    return float(v)


def _vec(path, field, v, n) -> np.ndarray:
    if not isinstance(v, list) or len(v) != n:
        raise FormatError(path, field, f"expected a list of {n} numbers")
    return np.array([_num(path, f"{field}[{i}]", x) for i, x in enumerate(v)])


def check_rotation(path, field: str, R: np.ndarray, tol: float = 1e-3) -> None:
    if R.shape != (3, 3):
        raise FormatError(path, field, f"expected a 3x3 matrix, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise FormatError(path, field, "non-finite values")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol:
        raise FormatError(path, field, f"not orthonormal (max |RᵀR − I| = {err:.2g})")
    if np.linalg.det(R) < 0:
        raise FormatError(path, field, "determinant is -1 (a reflection, not a rotation)")


def flowers_from_json_obj(obj, path: str | Path | None = None) -> list[Flower]:
    if not isinstance(obj, dict):
        raise FormatError(path, "<root>", "expected a JSON object")
    fmt = obj.get("format")
    if fmt is None:
        raise FormatError(path, "format", f"missing (expected {FLOWERS_FORMAT!r})")
    if fmt != FLOWERS_FORMAT:
        raise FormatError(path, "format", f"unknown format version {fmt!r} (this flope reads {FLOWERS_FORMAT!r})")
    units = obj.get("units", "m")
    if units != "m":
        raise FormatError(path, "units", f"expected 'm', got {units!r}")
    items = obj.get("flowers")
    if not isinstance(items, list):
        raise FormatError(path, "flowers", "missing or not a list")
    out: list[Flower] = []
    seen: dict[int, int] = {}
    for i, it in enumerate(items):
        base = f"flowers[{i}]"
        if not isinstance(it, dict):
            raise FormatError(path, base, "expected an object")
        for key in ("id", "position", "rotation"):
            if key not in it:
                raise FormatError(path, f"{base}.{key}", "missing")
        fid = it["id"]
        if isinstance(fid, bool) or not isinstance(fid, int):
            raise FormatError(path, f"{base}.id", f"expected an integer, got {type(fid).__name__}")
        if fid < 0:
            raise FormatError(path, f"{base}.id", f"must be >= 0, got {fid}")
        if fid in seen:
            raise FormatError(path, f"{base}.id", f"duplicate flower id {fid} (also flowers[{seen[fid]}])")
        seen[fid] = i
        pos = _vec(path, f"{base}.position", it["position"], 3)
        rot = it["rotation"]
        if not isinstance(rot, list) or len(rot) != 3:
            raise FormatError(path, f"{base}.rotation", "expected 3 rows of 3 numbers")
        R = np.stack([_vec(path, f"{base}.rotation[{r}]", row, 3) for r, row in enumerate(rot)])
        check_rotation(path, f"{base}.rotation", R)
        radius = _num(path, f"{base}.radius", it.get("radius", DEFAULT_RADIUS_M))
        if radius <= 0:
            raise FormatError(path, f"{base}.radius", f"must be > 0, got {radius}")
        out.append(Flower(fid, pos, R, radius))
    return out


def read_flowers_json(path: str | Path) -> list[Flower]:
    return flowers_from_json_obj(read_json(path), path)


def flowers_to_json_obj(flowers: list[Flower]) -> dict:
    ids = [f.id for f in flowers]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate flower ids")
    return {"format": FLOWERS_FORMAT, "units": "m", "flowers": [f.to_json() for f in flowers]}


def write_flowers_json(path: str | Path, flowers: list[Flower]) -> None:
    write_json_atomic(path, flowers_to_json_obj(flowers))


def read_flower_poses_npy(path: str | Path, radius: float = DEFAULT_RADIUS_M) -> list[Flower]:
    """Import the paper's ``flower_poses.npy``: (N, 4, 4) ``world_from_flower`` poses in metres.

    Loaded with ``allow_pickle=False``. Ids are the row indices.
    """
    path = Path(path)
    if not path.exists():
        raise FormatError(path, "<file>", "does not exist")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise FormatError(path, "<array>", f"not a plain .npy array ({e})") from None
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise FormatError(path, "<array>", f"expected shape (N, 4, 4), got {arr.shape}")
    arr = arr.astype(np.float64)
    out = []
    for i, T in enumerate(arr):
        if not np.all(np.isfinite(T)):
            raise FormatError(path, f"[{i}]", "non-finite values")
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
            raise FormatError(path, f"[{i}][3]", f"last row must be [0 0 0 1], got {T[3].tolist()}")
        check_rotation(path, f"[{i}][:3,:3]", T[:3, :3], tol=1e-2)
        U, _, Vt = np.linalg.svd(T[:3, :3])
        out.append(Flower(i, T[:3, 3].copy(), U @ Vt, radius))
    return out


def flowers_from_poses(poses_world_from_flower: np.ndarray, radius: float = DEFAULT_RADIUS_M) -> list[Flower]:
    return [Flower(i, T[:3, 3].copy(), T[:3, :3].copy(), radius) for i, T in enumerate(np.asarray(poses_world_from_flower))]
