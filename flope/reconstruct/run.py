"""``flope reconstruct CAPTURE OUT``: a capture -> a metric, z-up flope scene, in resumable stages.

    sfm    camera poses and sparse points (pycolmap SfM, or triangulation with known poses)
    align  metric scale, gravity, origin, plant region (:mod:`flope.reconstruct.align`)
    init   the training's initial points (:mod:`flope.reconstruct.init`)
    train  3D Gaussian splatting (:func:`flope.reconstruct.train.train_gaussians`)
    write  OUT/gaussians.ply, flowers.json (empty), scene.json, reconstruct.json, preview.jpg

Each stage's files go to ``OUT/work/`` and are recorded with their hashes in
``OUT/reconstruct_state.json`` (:mod:`flope.reconstruct.state`): a re-run resumes at the first
unfinished stage, and an error keeps what the finished stages wrote.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import FlopeError, FlopeWarning
from ..fit.progress import FitProgress
from ..geometry import transform_poses
from ..io_utils import write_json_atomic
from .align import align_model, truth_report
from .init import init_points, load_points, save_points
from .inputs import Capture, load_capture
from .sfm import SparseModel, run_sfm, sparse_from_capture_points, triangulate_known
from .state import STAGES, ReconstructState

WRITE_RESERVE_S = 120.0   # the budget kept for the write stage (renders of the test views)
MIN_TRAIN_S = 60.0


@dataclass
class ReconstructConfig:
    poses: str = "auto"            # "known": the capture's poses; "sfm": estimated; "auto": known when the capture has them
    hours: float = 1.0             # wall-time budget of the whole reconstruction
    device: str = "auto"           # training device: auto, cpu, cuda
    matching: str = "auto"         # SfM matching: auto, exhaustive, sequential
    threads: int = 2               # SfM threads
    seed: int = 0
    scale: float | None = None     # metres per model unit, when nothing else gives the scale
    marker_size_m: float | None = None
    marker_dictionary: str = "DICT_4X4_50"
    intrinsics: str | None = None
    poses_file: str | None = None
    images: str | None = None      # a COLMAP model's image folder
    video_frames: int = 150
    depth_scale: float | None = None
    voxel_m: float = 0.004
    max_init_points: int = 200_000
    test_every: int = 8            # every n-th registered frame is held out of training (0: none)
    iterations: int | None = None  # training iterations; None: as many as the budget allows
    train_scale: float = 1.0       # the training's image size / the capture's (0 < s <= 1)

    def validate(self) -> None:
        if self.poses not in ("auto", "known", "sfm"):
            raise FlopeError(f"--poses: expected known, sfm or auto, got {self.poses!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise FlopeError(f"--device: expected auto, cpu or cuda, got {self.device!r}")
        if not (self.hours > 0 and np.isfinite(self.hours)):
            raise FlopeError(f"--hours: must be a finite number > 0, got {self.hours}")
        if self.threads < 1:
            raise FlopeError(f"--threads: must be >= 1, got {self.threads}")
        if not 0 < self.train_scale <= 1:
            raise FlopeError(f"--train-scale: must be in (0, 1], got {self.train_scale}")
        if self.iterations is not None and self.iterations < 1:
            raise FlopeError(f"--iterations: must be >= 1, got {self.iterations}")
        if self.test_every < 0 or self.test_every == 1:
            raise FlopeError(f"--test-every: 0 (no held-out views) or >= 2, got {self.test_every}")


def _load(capture_path: Path, cfg: ReconstructConfig) -> Capture:
    return load_capture(capture_path, intrinsics=cfg.intrinsics, poses=cfg.poses_file, images=cfg.images,
                        video_frames=cfg.video_frames, depth_scale=cfg.depth_scale)


def _poses_mode(cap: Capture, cfg: ReconstructConfig) -> str:
    if cfg.poses == "auto":
        return "known" if cap.world_from_camera is not None and cap.K is not None else "sfm"
    if cfg.poses == "known" and cap.world_from_camera is None:
        raise FlopeError(f"{cap.source}: --poses known, but this {cap.kind} capture has no camera poses; pass "
                         "--poses FILE with one pose per image, or use --poses sfm")
    if cfg.poses == "known" and cap.K is None:
        raise FlopeError(f"{cap.source}: --poses known needs the intrinsics; pass --intrinsics FILE")
    return cfg.poses


def test_ids(n: int, every: int) -> list[int]:
    """Held-out frames (indices into the registered frames): every ``every``-th, from the middle."""
    if every <= 0 or n < 2 * every:
        return []
    return list(range(every // 2, n, every))


# ----------------------------------------------------------------------------- stages
def _stage_sfm(cap: Capture, mode: str, cfg: ReconstructConfig, work: Path) -> tuple[list[Path], dict]:
    if mode == "known" and cap.points_xyz is not None and len(cap.points_xyz):
        model, notes = sparse_from_capture_points(cap), ["the COLMAP model's own points"]
    elif mode == "known" and cap.depths is not None:
        from .init import backproject_depth, voxel_subsample

        n = len(cap)
        parts = [backproject_depth(cap.images[i], cap.depths[i], cap.K[i], cap.world_from_camera[i],
                                   stride=max(1, cap.size_wh[0] // 40))
                 for i in range(n)]
        xyz, rgb = voxel_subsample(np.concatenate([p for p, _ in parts]), np.concatenate([c for _, c in parts]), 0.01)
        model = SparseModel(np.arange(n), cap.world_from_camera.copy(), cap.K.copy(), xyz, rgb,
                            np.zeros(len(xyz)), np.zeros(0, np.int64), np.zeros(0, np.int64))
        notes = ["known poses and depth: points back-projected from the depth frames, no triangulation"]
    elif mode == "known":
        model, notes = triangulate_known(cap, work / "sfm", cfg.matching, cfg.threads)
    else:
        model, notes = run_sfm(cap, work / "sfm", cfg.matching, cfg.threads, cfg.seed)
    path = model.save(work / "sparse.npz")
    return [path], {"mode": mode, **model.summary(), "notes": notes}


def _stage_align(cap: Capture, mode: str, cfg: ReconstructConfig, work: Path) -> tuple[list[Path], dict]:
    model = SparseModel.load(work / "sparse.npz")
    if len(model.xyz) == 0 and not (mode == "known" and cap.poses_metric):
        raise FlopeError(f"{cap.source}: no sparse points to align with")
    al = align_model(model, cap, poses_given=(mode == "known"), scale=cfg.scale, marker_length_m=cfg.marker_size_m,
                     marker_dictionary=cfg.marker_dictionary)
    rec = al.record()
    poses_w = transform_poses(al.world_from_model, model.world_from_camera)
    if mode == "sfm" and cap.world_from_camera is not None and cap.poses_metric:
        rec["truth"] = truth_report(poses_w, cap.world_from_camera[model.image_index])
    path = work / "alignment.json"
    write_json_atomic(path, {**rec, "world_from_camera": poses_w.tolist(), "image_index": model.image_index.tolist()})
    return [path], rec


def _read_alignment(work: Path) -> dict:
    from ..io_utils import read_json

    return read_json(work / "alignment.json")


def _stage_init(cap: Capture, cfg: ReconstructConfig, work: Path) -> tuple[list[Path], dict]:
    model = SparseModel.load(work / "sparse.npz")
    al = _read_alignment(work)
    T = np.asarray(al["world_from_model"])
    poses = np.asarray(al["world_from_camera"])
    frames = None
    if cap.depths is not None:
        frames = [(cap.images[int(i)], cap.depths[int(i)], model.K[k], poses[k]) for k, i in enumerate(model.image_index)]
    xyz_w = model.xyz @ T[:3, :3].T + T[:3, 3]
    measured = len(model.obs_point) > 0 or cap.points_xyz is not None  # not points taken from the depth itself
    xyz, rgb, info = init_points(sparse_xyz=xyz_w if measured else None, sparse_rgb=model.rgb, frames=frames,
                                 centre=np.asarray(al["centre_world"]), camera_distance_m=float(al["camera_distance_m"]),
                                 voxel_m=cfg.voxel_m, max_points=cfg.max_init_points)
    return [save_points(work / "init.npz", xyz, rgb)], info


CALIBRATION_ITERATIONS = 30


def _train_config(train_mod, cfg: ReconstructConfig, iterations: int | None = None):
    """The training's config: the device, seed and threads of ``cfg``; with ``iterations`` the
    default schedule fitted to that many: densification from 1/14 to 1/2 of the run (INRIA's
    proportions) but never past the default's, the SH degree raised at most every 1/7 of it,
    and no opacity reset unless the run is at least twice the reset period (a reset late in a
    short run leaves the Gaussians no time to recover)."""
    base = train_mod.TrainConfig()
    changes = {"device": cfg.device, "seed": cfg.seed, "num_threads": cfg.threads, "resolution_scale": cfg.train_scale}
    if iterations is not None:
        n = int(iterations)
        changes.update(iterations=n, densify_from=min(base.densify_from, max(1, n // 14)),
                       densify_until=min(base.densify_until, max(2, n // 2)),
                       sh_increase_every=min(base.sh_increase_every, max(1, n // 7)),
                       opacity_reset_every=base.opacity_reset_every if n >= 2 * base.opacity_reset_every else n + 1)
    return replace(base, **changes)


def _iterations_for(train_mod, args: tuple, cfg: ReconstructConfig, work: Path, seconds: float) -> tuple[int, float]:
    """Iterations that fit ``seconds``: a short calibration run measures the seconds per
    iteration (after its first, which compiles); the default schedule's count at most."""
    import shutil

    calib = work / "train_calibration"
    if calib.exists():
        shutil.rmtree(calib)
    marks = {}

    def seen(p):
        marks[int(p.iteration)] = float(p.elapsed_s)

    tc = replace(_train_config(train_mod, cfg, CALIBRATION_ITERATIONS), log_every=1, eval_every=10 ** 9,
                 checkpoint_every=10 ** 9, densify_from=10 ** 6, densify_until=10 ** 6 + 1)
    train_mod.train_gaussians(*args, tc, calib, progress=seen)
    shutil.rmtree(calib, ignore_errors=True)
    first, last = min(marks), max(marks)
    per_it = (marks[last] - marks[first]) / max(1, last - first)
    # densification adds Gaussians and time per iteration: 1.5x the calibration's on average
    n = int(seconds / max(1.5 * per_it, 1e-6))
    return max(100, min(train_mod.TrainConfig().iterations, n)), per_it


def _stage_train(cap: Capture, cfg: ReconstructConfig, state: ReconstructState, seconds: float,
                 progress: FitProgress) -> tuple[list[Path], dict]:
    from ..geometry import PinholeCamera
    from ..scene.gaussians import write_ply

    from . import train as train_mod  # torch: without it, a one-line error naming the [ml] extra
    work = state.work
    model = SparseModel.load(work / "sparse.npz")
    al = _read_alignment(work)
    poses = [np.asarray(T) for T in al["world_from_camera"]]
    idx = [int(i) for i in model.image_index]
    h, w = cap.images[0].shape[:2]
    images = [cap.images[i].astype(np.float32) / 255.0 for i in idx]
    cams = [PinholeCamera.from_K(model.K[k], w, h) for k in range(len(idx))]
    depths = [cap.depths[i] for i in idx] if cap.depths is not None else None
    xyz, rgb = load_points(work / "init.npz")
    held = test_ids(len(idx), cfg.test_every)
    t0 = time.perf_counter()
    plan = state.record("train").get("plan")
    if plan is None and cfg.iterations is not None:
        plan = {"iterations": cfg.iterations, "seconds_per_iteration_at_start": None}
        state.set_plan("train", plan)
    if plan is None:
        iterations, per_it = _iterations_for(train_mod, (images, cams, poses, xyz, rgb), cfg, work, seconds)
        state.set_plan("train", {"iterations": iterations, "seconds_per_iteration_at_start": per_it})
    else:
        iterations, per_it = int(plan["iterations"]), plan["seconds_per_iteration_at_start"]
    if per_it is None:
        progress.log(f"  training: {iterations} iterations")
    else:
        progress.log(f"  training: {iterations} iterations ({per_it * 1000:.0f} ms each at the start) in about "
                     f"{seconds / 60:.0f} min")
    tick = progress.counter("train")
    last = {}

    def report(p):
        last.update(iteration=p.iteration, gaussians=p.n_gaussians, test_psnr=p.test_psnr or last.get("test_psnr"))
        tick(int(p.iteration), int(p.iterations))

    cloud = train_mod.train_gaussians(images, cams, poses, xyz, rgb, _train_config(train_mod, cfg, iterations),
                                      work / "train", progress=report, test_ids=tuple(held), depths=depths)
    path = work / "trained.ply"
    write_ply(path, cloud, include_flower_id=False)
    return [path], {"gaussians": len(cloud), "iterations": iterations, "test_ids": held,
                    "seconds": time.perf_counter() - t0, "planned_s": seconds,
                    "seconds_per_iteration_at_start": per_it}


def _render(cloud, cam, T, device: str):
    from ..render import rasterize

    backend = "numba" if device == "cpu" else "auto"
    return rasterize(cloud, cam, T, backend=backend)


def _preview(path: Path, pairs: list[tuple[str, np.ndarray, np.ndarray]], thumb_w: int = 320) -> Path:
    import cv2

    from ..io_utils import atomic_path

    rows = []
    for label, inp, ren in pairs:
        s = thumb_w / inp.shape[1]
        a = cv2.resize(inp, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        b = cv2.resize(ren, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        for img, txt in ((a, f"{label} input"), (b, f"{label} render")):
            cv2.putText(img, txt, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([a, np.full((a.shape[0], 4, 3), 30, np.uint8), b], axis=1))
    sheet = np.concatenate([np.concatenate([r, np.full((4, r.shape[1], 3), 30, np.uint8)]) for r in rows])
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90]):
            raise FlopeError(f"{path}: cannot write the preview")
    return path


def _stage_write(cap: Capture, cfg: ReconstructConfig, state: ReconstructState) -> tuple[list[Path], dict]:
    from ..geometry import PinholeCamera
    from ..scene.flowers import write_flowers_json
    from ..scene.gaussians import read_ply, write_ply
    from ..scene.scene import load_scene
    from .init import FAR_OF_CAMERA_DISTANCE

    out, work = state.out, state.work
    model = SparseModel.load(work / "sparse.npz")
    al = _read_alignment(work)
    cloud = read_ply(work / "trained.ply")
    centre = np.asarray(al["centre_world"])
    near = np.linalg.norm(cloud.means - centre, axis=1) < FAR_OF_CAMERA_DISTANCE * float(al["camera_distance_m"])
    cloud = cloud.subset(near)
    cloud.flower_id = np.full(len(cloud), -1, np.int32)
    write_ply(out / "gaussians.ply", cloud)
    write_flowers_json(out / "flowers.json", [])
    meta = {"units": "m", "plant_bounds": al["plant_bounds"], "source": "flope reconstruct",
            "reconstruct": {k: al[k] for k in ("world_from_model", "scale_from", "up_from", "centre_world")}}
    write_json_atomic(out / "scene.json", meta)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*the scene has no flowers", category=FlopeWarning)
        load_scene(out)  # what was written reads back as a flope scene
    idx = [int(i) for i in model.image_index]
    h, w = cap.images[0].shape[:2]
    poses = [np.asarray(T) for T in al["world_from_camera"]]
    held = state.record("train")["result"].get("test_ids", [])
    metrics = {}
    pairs = []
    from ..render import prepare_gaussians

    prep = prepare_gaussians(cloud)
    if held:
        from .metrics import psnr, ssim

        ps, ss = [], []
        for k in held:
            ren = _render(prep, PinholeCamera.from_K(model.K[k], w, h), poses[k], cfg.device).rgb
            gt = cap.images[idx[k]].astype(np.float32) / 255.0
            ps.append(float(psnr(ren, gt)))
            ss.append(float(ssim(ren, gt)))
            if len(pairs) < 6:
                pairs.append((f"test {idx[k]}", cap.images[idx[k]], (np.clip(ren, 0, 1) * 255 + 0.5).astype(np.uint8)))
        metrics = {"test_views": len(held), "psnr_db": float(np.mean(ps)), "ssim": float(np.mean(ss)),
                   "psnr_db_per_view": ps, "ssim_per_view": ss}
    for k in np.linspace(0, len(idx) - 1, 6).round().astype(int):
        if len(pairs) >= 6:
            break
        if int(k) in held:
            continue
        ren = _render(prep, PinholeCamera.from_K(model.K[int(k)], w, h), poses[int(k)], cfg.device).rgb
        pairs.append((f"train {idx[int(k)]}", cap.images[idx[int(k)]], (np.clip(ren, 0, 1) * 255 + 0.5).astype(np.uint8)))
    _preview(out / "preview.jpg", pairs)
    report = {"capture": cap.summary(), "config": asdict(cfg),
              "stages": {k: {"seconds": v.get("seconds"), "result": v.get("result")}
                         for k, v in state.obj["stages"].items() if v.get("status") == "done"},
              "gaussians": len(cloud), "metrics": metrics, "truth": al.get("truth")}
    write_json_atomic(out / "reconstruct.json", report)
    return [out / "gaussians.ply", out / "scene.json", out / "reconstruct.json", out / "preview.jpg"], \
        {"gaussians": len(cloud), **{k: v for k, v in metrics.items() if not k.endswith("per_view")}}


# ----------------------------------------------------------------------------- driver
def reconstruct(capture: str | Path, out: str | Path, cfg: ReconstructConfig = ReconstructConfig(), *,
                until: str | None = None, overwrite: bool = False, progress: FitProgress | None = None,
                command: str = "flope reconstruct") -> dict:
    """Run (or resume) the stages on ``capture`` into ``out``; ``until`` stops after that stage.
    Returns the state's stage records."""
    cfg.validate()
    if until is not None and until not in STAGES:
        raise FlopeError(f"--until: expected one of {', '.join(STAGES)}, got {until!r}")
    progress = progress or FitProgress()
    capture = Path(capture).resolve()
    args = {"capture": str(capture), **{k: v for k, v in asdict(cfg).items() if k not in ("hours", "device")}}
    t_start = time.perf_counter()
    budget = cfg.hours * 3600.0
    cap = _load(capture, cfg)
    mode = _poses_mode(cap, cfg)   # a capture that cannot be used is refused before OUT is written
    state = ReconstructState.open(out, args, command, overwrite)
    work = state.work
    work.mkdir(exist_ok=True)
    earlier_s = state.seconds_done()   # the stages finished by earlier runs count against the budget
    progress.log(f"capture: {cap.kind}, {len(cap)} frames {cap.size_wh[0]}x{cap.size_wh[1]}"
                 f"{', depth' if cap.depths is not None else ''}"
                 f"{', poses' if cap.world_from_camera is not None else ''}")
    for n in cap.notes:
        progress.log(f"  {n}")
    stop = STAGES.index(until) + 1 if until else len(STAGES)
    planned = {"sfm": 2.0 * len(cap), "align": 5.0, "init": 10.0, "train": None, "write": WRITE_RESERVE_S}
    for i, name in enumerate(STAGES[:stop]):
        if state.finished(name):
            progress.stage_finished(name, float(state.record(name).get("seconds", 0.0)), skipped=True)
            continue
        spent = earlier_s + (time.perf_counter() - t_start)
        plan = planned[name]
        if name == "train":
            plan = max(MIN_TRAIN_S, budget - spent - WRITE_RESERVE_S)
        eta = max(0.0, budget - spent)
        progress.stage_started(name, i, len(STAGES), float(plan), eta)
        state.begin(name, plan)
        t0 = time.perf_counter()
        try:
            if name == "sfm":
                outputs, result = _stage_sfm(cap, mode, cfg, work)
            elif name == "align":
                outputs, result = _stage_align(cap, mode, cfg, work)
            elif name == "init":
                outputs, result = _stage_init(cap, cfg, work)
            elif name == "train":
                outputs, result = _stage_train(cap, cfg, state, float(plan), progress)
            else:
                outputs, result = _stage_write(cap, cfg, state)
        except (FlopeError, KeyboardInterrupt) as e:
            state.fail(name, str(e) or type(e).__name__)
            raise
        secs = time.perf_counter() - t0
        state.finish(name, secs, outputs, json.loads(json.dumps(result, default=_jsonable)))
        progress.stage_finished(name, secs, skipped=False)
        for n in result.get("notes", []) if isinstance(result, dict) else []:
            progress.log(f"  {n}")
    return state.obj["stages"]


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON: {type(o).__name__}")
