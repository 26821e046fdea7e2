"""A scene folder: ``gaussians.ply`` + ``flowers.json`` (+ optional ``scene.json`` metadata)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FormatError, OutputExistsError
from ..io_utils import read_json, write_json_atomic
from .flowers import Flower, read_flower_poses_npy, read_flowers_json, write_flowers_json
from .gaussians import GaussianCloud, read_ply, write_ply

GAUSSIANS_FILE = "gaussians.ply"
FLOWERS_FILE = "flowers.json"
META_FILE = "scene.json"


@dataclass
class Scene:
    gaussians: GaussianCloud
    flowers: list[Flower]
    meta: dict = field(default_factory=dict)

    def flower(self, fid: int) -> Flower:
        for f in self.flowers:
            if f.id == fid:
                return f
        raise KeyError(fid)

    def bounds(self, plant_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box of the plant (``meta['plant_bounds']`` when known) in metres."""
        if plant_only and "plant_bounds" in self.meta:
            lo, hi = self.meta["plant_bounds"]
            return np.asarray(lo, float), np.asarray(hi, float)
        m = self.gaussians.means
        return np.percentile(m, 1, axis=0), np.percentile(m, 99, axis=0)


def assign_flower_ids(gaussians: GaussianCloud, flowers: list[Flower], margin: float = 1.15) -> np.ndarray:
    """Flower id per Gaussian for exports without a ``flower_id`` property: a Gaussian
    belongs to the nearest flower whose centre is within ``margin × radius``, else -1."""
    ids = np.full(len(gaussians), -1, np.int32)
    best = np.full(len(gaussians), np.inf)
    for f in flowers:
        d = np.linalg.norm(gaussians.means - f.position_world[None].astype(np.float32), axis=1)
        take = (d < margin * f.radius) & (d < best)
        ids[take] = f.id
        best[take] = d[take]
    return ids


def load_scene(folder: str | Path, flowers_path: str | Path | None = None) -> Scene:
    """Load a scene folder. ``flowers_path`` may point at another ``flowers.json`` or at the
    paper's ``flower_poses.npy``. A ``.ply`` without ``flower_id`` (a real 3DGS export) gets
    ids from the annotations."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FormatError(folder, "<folder>", "scene folder does not exist")
    gaussians = read_ply(folder / GAUSSIANS_FILE)
    fpath = Path(flowers_path) if flowers_path is not None else folder / FLOWERS_FILE
    if fpath.suffix == ".npy":
        flowers = read_flower_poses_npy(fpath)
    elif fpath.exists():
        flowers = read_flowers_json(fpath)
    elif (folder / "flower_poses.npy").exists() and flowers_path is None:
        flowers = read_flower_poses_npy(folder / "flower_poses.npy")
    else:
        raise FormatError(fpath, "<file>", "no flower annotations (flowers.json or flower_poses.npy)")
    meta = read_json(folder / META_FILE) if (folder / META_FILE).exists() else {}
    if gaussians.flower_id is None:
        gaussians.flower_id = assign_flower_ids(gaussians, flowers)
    else:
        known = {f.id for f in flowers}
        used = set(np.unique(gaussians.flower_id[gaussians.flower_id >= 0]).tolist())
        unknown = sorted(used - known)
        if unknown:
            raise FormatError(folder / GAUSSIANS_FILE, "flower_id",
                              f"ids {unknown[:5]} have no entry in {fpath.name}")
    return Scene(gaussians, flowers, meta)


def save_scene(folder: str | Path, scene: Scene, overwrite: bool = False) -> Path:
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()) and not overwrite:
        raise OutputExistsError(f"{folder}: not empty; pass overwrite=True (CLI: --overwrite) to replace it")
    folder.mkdir(parents=True, exist_ok=True)
    write_ply(folder / GAUSSIANS_FILE, scene.gaussians)
    write_flowers_json(folder / FLOWERS_FILE, scene.flowers)
    write_json_atomic(folder / META_FILE, scene.meta)
    return folder
