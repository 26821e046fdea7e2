"""``flope render``: render a labelled BOP dataset of a scene. Deterministic, parallel, resumable.

The plan (every camera pose, every parameter) is fixed from the seed and written to
``flope_dataset.json`` before the first view; each finished view leaves a part file
``synth/000000/.parts/{im:06d}.json`` (written last, atomically), so an interrupted render
resumes where it stopped, and a folder holding something else is never overwritten.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FormatError, OutputExistsError
from ..geometry.camera import PinholeCamera, d405_color_camera
from ..io_utils import read_json, write_json_atomic
from ..scene.scene import FLOWERS_FILE, GAUSSIANS_FILE, Scene, load_scene
from ..views.depth_sensor import DepthSensorConfig, simulate_depth
from ..views.sampling import ViewSamplerConfig, sample_view_poses
from . import bop


@dataclass
class RenderConfig:
    views: int = 100
    seed: int = 0
    width: int = 1280
    height: int = 720
    workers: int = 1
    sampler: ViewSamplerConfig = field(default_factory=ViewSamplerConfig)
    sensor: DepthSensorConfig = field(default_factory=DepthSensorConfig)

    def camera(self) -> PinholeCamera:
        return d405_color_camera(self.width, self.height)


def _scene_digest(scene_path: Path) -> str:
    h = hashlib.sha256()
    for name in (GAUSSIANS_FILE, FLOWERS_FILE):
        p = scene_path / name
        if p.exists():
            with open(p, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 22), b""):
                    h.update(chunk)
    return h.hexdigest()[:16]


def _plan(scene_path: Path, scene: Scene, cfg: RenderConfig) -> dict:
    poses = sample_view_poses(scene, cfg.views, cfg.seed, cfg.sampler)
    cam = cfg.camera()
    return {
        "format": bop.DATASET_FORMAT, "split": bop.SPLIT, "scene_id": bop.SCENE_ID,
        "scene": str(scene_path.resolve()), "scene_digest": _scene_digest(scene_path),
        "views": cfg.views, "seed": cfg.seed, "width": cfg.width, "height": cfg.height,
        "K": cam.K.tolist(), "sampler": asdict(cfg.sampler), "sensor": asdict(cfg.sensor),
        "depth_scale": cfg.sensor.depth_scale_mm, "renderer": "flope.render.rasterize (median depth)",
        "poses_world_from_camera": np.round(poses, 12).tolist(), "complete": False,
    }


_COMPARE = ("format", "scene_digest", "views", "seed", "width", "height", "sampler", "sensor", "poses_world_from_camera")


# ----------------------------------------------------------------------------- per-view work
class ViewRenderer:
    """Renders and writes single views of one scene (one per process)."""

    def __init__(self, scene: Scene, cfg: RenderConfig, root: Path):
        from ..render import prepare_gaussians, warmup

        warmup()  # compile / load the kernels now, so the per-view timings measure rendering

        self.scene, self.cfg, self.root = scene, cfg, root
        self.cam = cfg.camera()
        self.prepared = prepare_gaussians(scene.gaussians)
        ids = scene.gaussians.flower_id
        self.flowers_only = prepare_gaussians(scene.gaussians.subset(ids >= 0)) if ids is not None and (ids >= 0).any() else None
        self._flower_prepared: dict[int, object] = {}
        self.sensor = cfg.sensor.scaled_to(cfg.width)

    def _flower_alone(self, fid: int):
        if fid not in self._flower_prepared:
            from ..render import prepare_gaussians

            ids = self.scene.gaussians.flower_id
            self._flower_prepared[fid] = prepare_gaussians(self.scene.gaussians.subset(ids == fid))
        return self._flower_prepared[fid]

    def px_count_all(self, fid: int, bbox_xywh: list[int], world_from_camera: np.ndarray) -> int:
        """Pixels of flower ``fid`` rendered alone (unoccluded), on a crop around its disc."""
        from ..render import rasterize

        x, y, w, h = bbox_xywh
        if w <= 0 or h <= 0:
            return 0
        m = int(4 + 0.3 * max(w, h))  # the Gaussians at the petal tips reach past the disc
        x0, y0 = max(0, x - m), max(0, y - m)
        x1, y1 = min(self.cam.width, x + w + m), min(self.cam.height, y + h + m)
        crop = PinholeCamera(x1 - x0, y1 - y0, self.cam.fx, self.cam.fy, self.cam.cx - x0, self.cam.cy - y0)
        out = rasterize(self._flower_alone(fid), crop, world_from_camera)
        return int((out.flower_id == fid).sum())

    def unoccluded_counts(self, listed: list[dict], world_from_camera: np.ndarray) -> dict[int, int]:
        """Pixel count of each listed flower when nothing occludes it (BOP ``px_count_all``).

        One render of all flowers' Gaussians without the rest of the plant gives it exactly for
        a flower whose disc box no other listed flower's overlaps (another flower, in front or
        behind, changes where the accumulated opacity crosses 0.5 at the edges); the others
        (flowers in clusters) are rendered alone on a crop around their disc."""
        from ..render import rasterize

        if not listed or self.flowers_only is None:
            return {}
        only = rasterize(self.flowers_only, self.cam, world_from_camera).flower_id
        fids, n = np.unique(only[only >= 0], return_counts=True)
        by_id = dict(zip(fids.tolist(), n.tolist()))
        counts = {}
        for g in listed:
            x, y, w, h = g["bbox_obj"]
            shadowed = any(o is not g and o["bbox_obj"][2] > 0
                           and o["bbox_obj"][0] < x + w and x < o["bbox_obj"][0] + o["bbox_obj"][2]
                           and o["bbox_obj"][1] < y + h and y < o["bbox_obj"][1] + o["bbox_obj"][3] for o in listed)
            fid = g["flower_id"]
            counts[fid] = self.px_count_all(fid, g["bbox_obj"], world_from_camera) if shadowed else int(by_id.get(fid, 0))
        return counts

    def render_view(self, im_id: int, world_from_camera: np.ndarray) -> dict:
        from ..render import rasterize

        t0 = time.perf_counter()
        out = rasterize(self.prepared, self.cam, world_from_camera)
        t_render = time.perf_counter() - t0
        rgb_u8 = (np.clip(out.rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
        rng = np.random.default_rng([self.cfg.seed, im_id, 7])
        depth = simulate_depth(out.depth, rng, self.sensor)
        K = self.cam.K
        # a first pass lists candidate flowers; their unoccluded pixel counts need their disc boxes
        pre = bop.view_ground_truth(self.scene.flowers, world_from_camera, K, self.cam.width, self.cam.height,
                                    out.flower_id, {})
        counts = self.unoccluded_counts(pre, world_from_camera)
        gts = bop.view_ground_truth(self.scene.flowers, world_from_camera, K, self.cam.width, self.cam.height,
                                    out.flower_id, counts)
        bop.write_view_files(self.root, im_id, rgb_u8, depth, out.flower_id, gts, self.cfg.sensor.depth_scale_mm)
        part = {"im_id": im_id, "camera": bop.camera_record(K, world_from_camera, self.cfg.sensor.depth_scale_mm),
                "gts": gts, "time_render_s": t_render, "time_total_s": time.perf_counter() - t0,
                "n_blends": int(out.n_blends)}
        write_json_atomic(bop.scene_dir(self.root) / ".parts" / f"{im_id:06d}.json", part, indent=None)
        return part


_WORKER: ViewRenderer | None = None


def _init_worker(scene_path: str, cfg: RenderConfig, root: str, threads: int) -> None:
    global _WORKER
    import numba

    numba.set_num_threads(max(1, threads))
    _WORKER = ViewRenderer(load_scene(scene_path), cfg, Path(root))


def _work(im_id: int, pose: list) -> dict:
    assert _WORKER is not None
    return _WORKER.render_view(im_id, np.asarray(pose))


# ----------------------------------------------------------------------------- the job
def render_dataset(scene_path: str | Path, out: str | Path, cfg: RenderConfig, overwrite: bool = False,
                   progress: Callable[[int, int], None] | None = None) -> dict:
    """Render ``cfg.views`` labelled views of the scene folder ``scene_path`` into ``out``.

    Resumes a previous, interrupted run of the same plan; refuses (``OutputExistsError``) a
    non-empty ``out`` holding anything else unless ``overwrite``. Returns a summary dict
    (views rendered now, views reused, seconds, views per second, mean render seconds).
    """
    scene_path, root = Path(scene_path), Path(out)
    scene = load_scene(scene_path)
    plan = _plan(scene_path, scene, cfg)
    meta_path = root / "flope_dataset.json"
    if root.exists() and any(root.iterdir()):
        old = None
        if meta_path.exists():
            try:
                old = read_json(meta_path)
            except FormatError:
                old = None
        same = old is not None and all(old.get(k) == plan[k] for k in _COMPARE)
        if not same:
            if not overwrite:
                what = "a dataset rendered with other parameters" if old else "files that are not a flope dataset"
                raise OutputExistsError(f"{root}: not empty ({what}); choose another folder or pass --overwrite")
            shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    if not meta_path.exists() or read_json(meta_path).get("complete") is not True:
        write_json_atomic(meta_path, plan, indent=None)
    write_json_atomic(root / "camera.json", {"cx": cfg.camera().cx, "cy": cfg.camera().cy, "fx": cfg.camera().fx,
                                             "fy": cfg.camera().fy, "width": cfg.width, "height": cfg.height,
                                             "depth_scale": cfg.sensor.depth_scale_mm})
    diam = 2000.0 * max(f.radius for f in scene.flowers) if scene.flowers else 0.0
    write_json_atomic(root / "models_info.json", {str(bop.OBJ_ID): {"diameter": diam, "name": "flower",
                                                                    "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}})
    parts_dir = bop.scene_dir(root) / ".parts"
    parts: dict[int, dict] = {}
    for p in sorted(parts_dir.glob("*.json")) if parts_dir.exists() else []:
        try:
            d = read_json(p)
            parts[int(d["im_id"])] = d
        except (FormatError, KeyError, ValueError):
            p.unlink()  # a torn part file from a crash: redo that view
    todo = [i for i in range(cfg.views) if i not in parts]
    reused = cfg.views - len(todo)
    poses = plan["poses_world_from_camera"]
    t0 = time.perf_counter()
    done_now = 0
    if progress:
        progress(reused, cfg.views)
    if todo:
        if cfg.workers <= 1:
            vr = ViewRenderer(scene, cfg, root)
            for i in todo:
                parts[i] = vr.render_view(i, np.asarray(poses[i]))
                done_now += 1
                if progress:
                    progress(reused + done_now, cfg.views)
        else:
            import multiprocessing as mp

            threads = max(1, (os.cpu_count() or 1) // cfg.workers)
            with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                     initargs=(str(scene_path), cfg, str(root), threads)) as ex:
                futs = [ex.submit(_work, i, poses[i]) for i in todo]
                for fut in as_completed(futs):
                    d = fut.result()
                    parts[d["im_id"]] = d
                    done_now += 1
                    if progress:
                        progress(reused + done_now, cfg.views)
    elapsed = time.perf_counter() - t0
    bop.merge_parts(root, list(range(cfg.views)), parts)
    plan["complete"] = True
    write_json_atomic(meta_path, plan, indent=None)
    rt = [parts[i]["time_render_s"] for i in range(cfg.views)]
    return {"out": str(root), "views": cfg.views, "rendered": done_now, "reused": reused, "seconds": elapsed,
            "views_per_second": done_now / elapsed if done_now and elapsed > 0 else None,
            "mean_render_s": float(np.mean(rt)), "flowers_labelled": int(sum(len(parts[i]["gts"]) for i in range(cfg.views)))}
