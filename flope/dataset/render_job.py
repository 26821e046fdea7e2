"""``flope render``: render a labelled BOP dataset of a scene. Deterministic, parallel, resumable.

The plan (every camera pose, every parameter) is fixed from the seed and written to
``flope_dataset.json`` before the first view; each finished view leaves a part file
``synth/000000/.parts/{im:06d}.json`` (written last, atomically), so an interrupted render
resumes where it stopped, and a folder holding something else is never overwritten:
``overwrite`` removes only the files of a flope dataset (:func:`flope.dataset.bop.remove_dataset_files`),
and an output folder that is, contains or lies inside the scene folder is refused. Worker
processes end with the render (its SIGTERM, SIGKILL or an error) instead of writing on.
"""

from __future__ import annotations

import hashlib
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FlopeError, FormatError, OutputExistsError
from ..geometry.camera import REF_HEIGHT_PX, REF_WIDTH_PX, PinholeCamera, d405_color_camera
from ..io_utils import read_json, write_bytes_atomic, write_json_atomic
from ..scene.scene import FLOWERS_FILE, GAUSSIANS_FILE, Scene, load_scene
from ..views.depth_sensor import DepthSensorConfig, simulate_depth
from ..views.sampling import ViewSamplerConfig, sample_view_poses
from . import bop
from .appearance import AppearanceConfig, AppearanceConfigError, apply_appearance, relight, view_lighting


MAX_VIEWS = 999_999        # BOP image ids are six digits
MAX_SIDE_PX = 16384        # largest image width or height
MAX_WORKERS = 256
IO_THREADS = 4             # threads writing one view's files at once


class RenderConfigError(FlopeError, ValueError):
    """A :class:`RenderConfig` field out of range; ``field`` is its dotted name
    (``"views"``, ``"sampler.min_dist_m"``), ``problem`` what is wrong with it."""

    def __init__(self, field: str, problem: str):
        self.field, self.problem = field, problem
        super().__init__(f"RenderConfig.{field}: {problem}")


def _int_in(v, name: str, lo: int, hi: int) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise RenderConfigError(name, f"expected an integer, got {v!r}"[:200])
    if not lo <= v <= hi:
        raise RenderConfigError(name, f"must be in {lo}..{hi}, got {v}")


def _num_in(v, name: str, lo: float, hi: float = float("inf"), lo_open: bool = False) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise RenderConfigError(name, f"expected a number, got {v!r}"[:200])
    v = float(v)
    if not np.isfinite(v) or v < lo or (lo_open and v == lo) or v > hi:
        what = f"{'above' if lo_open else 'at least'} {lo:g}" + (f" and at most {hi:g}" if np.isfinite(hi) else "")
        raise RenderConfigError(name, f"must be finite and {what}, got {v:g}")


@dataclass
class RenderConfig:
    views: int = 100                 # number of views to render
    seed: int = 0                    # seed of the camera poses and sensor noise (0 .. 2**63 - 1)
    width: int = REF_WIDTH_PX        # image width, px
    height: int = REF_HEIGHT_PX      # image height, px
    workers: int = 1                 # render processes
    sampler: ViewSamplerConfig = field(default_factory=ViewSamplerConfig)  # where the cameras go
    sensor: DepthSensorConfig = field(default_factory=DepthSensorConfig)   # the simulated depth sensor
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)  # RGB randomisation (off by default)

    def camera(self) -> PinholeCamera:
        return d405_color_camera(self.width, self.height)

    def validate(self) -> None:
        """Raise :class:`RenderConfigError` naming the first field out of range."""
        _int_in(self.views, "views", 1, MAX_VIEWS)
        _int_in(self.seed, "seed", 0, 2**63 - 1)
        _int_in(self.width, "width", 1, MAX_SIDE_PX)
        _int_in(self.height, "height", 1, MAX_SIDE_PX)
        _int_in(self.workers, "workers", 1, MAX_WORKERS)
        s = self.sampler
        _num_in(s.min_dist_m, "sampler.min_dist_m", 0.0, lo_open=True)
        _num_in(s.max_dist_m, "sampler.max_dist_m", 0.0, lo_open=True)
        if s.min_dist_m > s.max_dist_m:
            raise RenderConfigError("sampler.min_dist_m", f"{s.min_dist_m:g} is above sampler.max_dist_m "
                                    f"{s.max_dist_m:g}")
        for name in ("flower_target_prob", "front_prob"):
            _num_in(getattr(s, name), f"sampler.{name}", 0.0, 1.0)
        _num_in(s.max_view_angle_deg, "sampler.max_view_angle_deg", 0.0, 180.0)
        _num_in(s.max_roll_deg, "sampler.max_roll_deg", 0.0, 180.0)
        for name in ("look_jitter_m", "clearance_m"):
            _num_in(getattr(s, name), f"sampler.{name}", 0.0)
        _num_in(s.min_eye_height_m, "sampler.min_eye_height_m", float("-inf"))
        d = self.sensor
        for name in ("min_depth_m", "max_depth_m", "ideal_max_m", "baseline_m", "focal_px", "depth_scale_mm"):
            _num_in(getattr(d, name), f"sensor.{name}", 0.0, lo_open=True)
        if d.min_depth_m >= d.max_depth_m:
            raise RenderConfigError("sensor.min_depth_m", f"{d.min_depth_m:g} is not below sensor.max_depth_m "
                                    f"{d.max_depth_m:g}")
        for name in ("far_subpixel_gain", "far_dropout_gain", "subpixel", "sigma0_m", "edge_jump_rel"):
            _num_in(getattr(d, name), f"sensor.{name}", 0.0)
        _num_in(d.lowfreq_fraction, "sensor.lowfreq_fraction", 0.0, 1.0)
        _num_in(d.dropout_prob, "sensor.dropout_prob", 0.0, 1.0)
        _int_in(d.edge_dilate_px, "sensor.edge_dilate_px", 0, 64)
        if not isinstance(self.appearance, AppearanceConfig):
            raise RenderConfigError("appearance", f"expected an AppearanceConfig, got {type(self.appearance).__name__}")
        try:
            self.appearance.validate()
        except AppearanceConfigError as e:
            raise RenderConfigError(f"appearance.{e.field}", e.problem) from None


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
        "appearance": cfg.appearance.to_json(),
        "depth_scale": cfg.sensor.depth_scale_mm, "renderer": "flope.render.rasterize (median depth)",
        "poses_world_from_camera": np.round(poses, 12).tolist(), "complete": False,
    }


_COMPARE = ("format", "scene_digest", "views", "seed", "width", "height", "sampler", "sensor", "appearance",
            "poses_world_from_camera")
# a plan written before a field existed rendered as its default does
_COMPARE_MISSING = {"appearance": AppearanceConfig().to_json()}


# ----------------------------------------------------------------------------- per-view work
@dataclass
class RenderedView:
    """One view rendered and labelled (the render thread's work), its files not yet written."""

    im_id: int
    world_from_camera: np.ndarray
    out: object            # flope.render.RenderOutput
    gts: list[dict]
    t_start: float         # perf_counter at the start of the view
    t_render_s: float      # rasterize, flower_id map and unoccluded counts
    t_labels_s: float      # ground-truth records


class ViewRenderer:
    """Renders and writes single views of one scene (one per process).

    A view is two steps: :meth:`render` (rasterize once, with each flower's unoccluded pixel
    count from the same pass, and the labels) and :meth:`write` (RGB appearance, the depth
    sensor model, image files, then the part file, each atomically). :meth:`render_view` runs
    both; :class:`ViewWriter` runs :meth:`write` on a thread of its own so that the next view
    renders while the last one's files are encoded and written.

    ``px_count_all`` of a flower is the number of pixels that would show that flower if its
    Gaussians were rendered alone over the whole image (nothing else of the scene, no other
    flower): ``RenderOutput.px_count_alone`` (:func:`flope.render.rasterize`, ``count_alone``)."""

    def __init__(self, scene: Scene, cfg: RenderConfig, root: Path):
        from ..render import prepare_gaussians, warmup

        warmup()  # compile / load the kernels now, so the per-view timings measure rendering

        self.scene, self.cfg, self.root = scene, cfg, root
        self.cam = cfg.camera()
        self.prepared = prepare_gaussians(scene.gaussians)
        self.sensor = cfg.sensor.scaled_to(cfg.width)
        self._io_pool = None

    def _io(self):
        from concurrent.futures import ThreadPoolExecutor

        if self._io_pool is None:
            self._io_pool = ThreadPoolExecutor(IO_THREADS, thread_name_prefix="flope-file-io")
        return self._io_pool

    def render(self, im_id: int, world_from_camera: np.ndarray) -> RenderedView:
        from ..render import rasterize

        t0 = time.perf_counter()
        gains = view_lighting(self.cfg.appearance, [self.cfg.seed, im_id])  # None unless randomised
        prepared = self.prepared if gains is None else relight(self.prepared, gains)
        out = rasterize(prepared, self.cam, world_from_camera, count_alone=True)
        t1 = time.perf_counter()
        gts = bop.view_ground_truth(self.scene.flowers, world_from_camera, self.cam.K, self.cam.width,
                                    self.cam.height, out.flower_id, out.px_count_alone or {})
        return RenderedView(im_id, np.asarray(world_from_camera), out, gts, t0, t1 - t0, time.perf_counter() - t1)

    def write(self, v: RenderedView) -> dict:
        """Write the view's images, then its part file; returns the part."""
        t0 = time.perf_counter()
        view_seed = [self.cfg.seed, v.im_id]
        out = v.out
        # off: the render's colour, quantised; on: randomised from the view's seed (labels untouched)
        rgb_u8 = apply_appearance(out.rgb, out.alpha, out.depth, out.flower_id, self.cfg.appearance, view_seed)
        rng = np.random.default_rng([self.cfg.seed, v.im_id, 7])
        depth = simulate_depth(out.depth, rng, self.sensor)
        t1 = time.perf_counter()
        files = bop.encode_view_files(self.root, v.im_id, rgb_u8, depth, out.flower_id, v.gts,
                                      self.cfg.sensor.depth_scale_mm)
        # each file atomically; several at once, so that their fsyncs overlap
        for f in [self._io().submit(write_bytes_atomic, p, data) for p, data in files]:
            f.result()
        records = bop.byte_records(self.root, files)
        t2 = time.perf_counter()
        part = {"im_id": v.im_id,
                "camera": bop.camera_record(self.cam.K, v.world_from_camera, self.cfg.sensor.depth_scale_mm),
                "gts": v.gts, "time_render_s": v.t_render_s, "time_total_s": time.perf_counter() - v.t_start,
                "time_stages_s": {"render": v.t_render_s, "labels": v.t_labels_s, "depth_model": t1 - t0,
                                  "writes": t2 - t1},
                "n_blends": int(out.n_blends), "files": records}
        write_json_atomic(bop.scene_dir(self.root) / ".parts" / f"{v.im_id:06d}.json", part, indent=None)
        return part

    def render_view(self, im_id: int, world_from_camera: np.ndarray) -> dict:
        """Render and write one view on this thread; returns its part."""
        return self.write(self.render(im_id, world_from_camera))


# the writer thread's nice value (Linux: per thread): the next view's render keeps the cores it
# can use, and the writer gets what the render leaves idle (its serial steps, the tail of each
# parallel pass); when the render would use every core the writer still runs, more slowly
WRITER_NICE = 19


def _lower_priority(nice: int) -> None:
    """Raise this thread's nice value by ``nice`` (threads it starts inherit it); a no-op where
    the OS has no per-thread priority or refuses."""
    if nice <= 0 or not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:
        pass


class ViewWriter:
    """Runs :meth:`ViewRenderer.write` on one thread of its own, at most ``depth`` views queued
    (each holds its images in memory). ``submit`` renders on the caller's thread and returns a
    future of the part; leaving the ``with`` block waits for every write (an error in one is
    raised by its future's ``result()``)."""

    def __init__(self, vr: ViewRenderer, depth: int = 2, nice: int = WRITER_NICE):
        from concurrent.futures import ThreadPoolExecutor

        self.vr = vr
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="flope-view-writer", initializer=_lower_priority,
                                        initargs=(nice,))
        self._slots = threading.BoundedSemaphore(max(1, depth))

    def submit(self, im_id: int, world_from_camera: np.ndarray):
        v = self.vr.render(im_id, world_from_camera)
        self._slots.acquire()
        try:
            fut = self._pool.submit(self.vr.write, v)
        except BaseException:
            self._slots.release()
            raise
        fut.add_done_callback(lambda _f: self._slots.release())
        return fut

    def close(self, cancel: bool = False) -> None:
        self._pool.shutdown(wait=True, cancel_futures=cancel)

    def __enter__(self) -> "ViewWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(cancel=exc_type is not None)


def render_views(vr: ViewRenderer, views, on_done: Callable[[dict], None] | None = None,
                 nice: int = WRITER_NICE) -> dict[int, dict]:
    """Render and write ``views`` (pairs (im_id, world_from_camera)) in order, each view's files
    written while the next one renders; returns {im_id: part}. ``on_done`` gets each part as its
    files are written."""
    parts: dict[int, dict] = {}
    pending: list = []

    def collect(block: bool) -> None:
        while pending and (block or pending[0].done()):
            d = pending.pop(0).result()
            parts[d["im_id"]] = d
            if on_done:
                on_done(d)

    with ViewWriter(vr, nice=nice) as w:
        for im_id, pose in views:
            pending.append(w.submit(im_id, np.asarray(pose)))
            collect(False)
        collect(True)
    return parts


_WORKER: ViewRenderer | None = None


def _init_worker(scene_path: str, cfg: RenderConfig, root: str, threads: int, parent_pid: int | None = None) -> None:
    global _WORKER
    _die_with_parent(parent_pid if parent_pid is not None else os.getppid())
    import numba

    numba.set_num_threads(max(1, threads))
    _WORKER = ViewRenderer(load_scene(scene_path), cfg, Path(root))


def _die_with_parent(parent_pid: int, poll_s: float = 0.5) -> None:
    """End this worker process when its parent ``parent_pid`` ends, however it ends (SIGKILL
    included): Linux's ``PR_SET_PDEATHSIG`` (SIGKILL), and on any system a daemon thread that
    exits the process once ``os.getppid()`` is no longer the parent."""
    import signal
    import threading

    if sys.platform.startswith("linux"):
        import ctypes

        try:
            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watch thread below still ends the worker
    if os.getppid() != parent_pid:  # the parent ended before the worker was told to follow it
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="flope-parent-watch", daemon=True).start()


@contextmanager
def _terminate_pool_on_exit(ex: ProcessPoolExecutor):
    """Inside the block, SIGTERM (in the main thread) raises SystemExit; on any exception the
    pool's queued views are cancelled and its workers terminated at once, so no worker goes on
    writing views after the render stopped."""
    import signal
    import threading

    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    old = signal.signal(signal.SIGTERM, on_term) if threading.current_thread() is threading.main_thread() else None
    try:
        yield
    except BaseException:
        procs = list(getattr(ex, "_processes", {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(5)
            if proc.is_alive():
                proc.kill()
        raise
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def _work(im_id: int, pose: list) -> dict:
    assert _WORKER is not None
    return _WORKER.render_view(im_id, np.asarray(pose))


# ----------------------------------------------------------------------------- the job
def _refuse_out_over_input(root: Path, scene_path: Path) -> None:
    """A FlopeError when the output folder is, contains or lies inside the scene folder."""
    out_r, scene_r = root.resolve(), scene_path.resolve()
    if out_r == scene_r or scene_r in out_r.parents or out_r in scene_r.parents:
        how = "is" if out_r == scene_r else "lies inside" if scene_r in out_r.parents else "contains"
        raise FlopeError(f"{root}: the output folder {how} the scene folder {scene_path}; choose a folder "
                         "outside it (a render never writes into or over its input)")


def _intact_parts(root: Path, views: int, files_ok: Callable[[Path, dict], bool] = bop.files_intact) -> dict[int, dict]:
    """The finished views of an interrupted render that can be trusted: a part file that
    reads, names a planned view, and whose files are all still there with the size and
    hash it recorded. Any other part file is removed (that view is rendered again), and so
    are the temporaries of interrupted atomic writes."""
    bop.remove_stray_temporaries(root)
    parts_dir = bop.scene_dir(root) / ".parts"
    parts: dict[int, dict] = {}
    for p in sorted(parts_dir.glob("*.json")) if parts_dir.is_dir() else []:
        try:
            d = read_json(p)
            im_id = int(d["im_id"])
            ok = p.name == f"{im_id:06d}.json" and 0 <= im_id < views and files_ok(root, d.get("files"))
        except (FormatError, KeyError, ValueError, TypeError, AttributeError):
            ok = False
        if ok:
            parts[im_id] = d
        else:
            p.unlink()  # torn, stray or its files damaged: redo that view
    return parts


@dataclass
class RenderJob:
    """What a view runner gets (:func:`render_dataset`'s ``runner``): the scene, its folder, the
    config, the dataset folder and the planned camera poses (``poses[im_id]``, 4x4 lists)."""

    scene_path: Path
    scene: Scene
    cfg: RenderConfig
    root: Path
    poses: list


# runner(job, todo im_ids, on_done(part)) -> {im_id: part}: renders and writes the views of ``todo``
ViewRunner = Callable[[RenderJob, list, Callable[[dict], None]], dict]


def local_runner(job: RenderJob, todo: list[int], on_done: Callable[[dict], None]) -> dict[int, dict]:
    """The views of ``todo`` on this machine: in this process (``cfg.workers`` 1) or in a pool of
    ``cfg.workers`` processes."""
    cfg, root, poses = job.cfg, job.root, job.poses
    if cfg.workers <= 1:
        return render_views(ViewRenderer(job.scene, cfg, root), [(i, poses[i]) for i in todo], on_done)
    import multiprocessing as mp

    parts: dict[int, dict] = {}
    threads = max(1, (os.cpu_count() or 1) // cfg.workers)
    with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                             initargs=(str(job.scene_path), cfg, str(root), threads, os.getpid())) as ex, \
            _terminate_pool_on_exit(ex):
        futs = [ex.submit(_work, i, poses[i]) for i in todo]
        for fut in as_completed(futs):
            d = fut.result()
            parts[d["im_id"]] = d
            on_done(d)
    return parts


def render_dataset(scene_path: str | Path, out: str | Path, cfg: RenderConfig, overwrite: bool = False,
                   progress: Callable[[int, int], None] | None = None, runner: ViewRunner | None = None,
                   files_ok: Callable[[Path, dict], bool] | None = None) -> dict:
    """Render ``cfg.views`` labelled views of the scene folder ``scene_path`` into ``out``.

    ``runner`` renders the views still to do (default :func:`local_runner`; :mod:`flope.cluster`
    has a Ray one); ``files_ok(root, records)`` says whether a finished view's files are intact
    (default: the files under ``out`` have the recorded sizes and hashes).

    Refuses a ``cfg`` field out of range (:class:`RenderConfigError`, before anything is read or
    written). Resumes a previous, interrupted run of the same plan; refuses (``OutputExistsError``) a
    non-empty ``out`` holding anything else unless ``overwrite``. Returns a summary dict
    (views rendered now, views reused, seconds, views per second, mean render seconds).
    """
    cfg.validate()
    scene_path, root = Path(scene_path), Path(out)
    _refuse_out_over_input(root, scene_path)
    scene = load_scene(scene_path)
    big = [f.id for f in scene.flowers if f.id > bop.MAX_FLOWER_ID]
    if big:
        raise FormatError(scene_path / FLOWERS_FILE, "id", f"flower id {big[0]} does not fit the dataset's uint16 "
                          f"id image (ids 0..{bop.MAX_FLOWER_ID})")
    plan = _plan(scene_path, scene, cfg)
    meta_path = root / "flope_dataset.json"
    if root.exists() and any(root.iterdir()):
        old = None
        if bop.is_flope_dataset(root):
            old = read_json(meta_path)
        same = old is not None and all(old.get(k, _COMPARE_MISSING.get(k)) == plan[k] for k in _COMPARE)
        if not same:
            if not overwrite or old is None:
                what = "a dataset rendered with other parameters" if old else "files that are not a flope dataset"
                hint = "pass --overwrite" if old else "--overwrite replaces only a flope dataset"
                raise OutputExistsError(f"{root}: not empty ({what}); choose another folder or {hint}")
            bop.remove_dataset_files(root)  # its own files only: anything else in OUT stays
    root.mkdir(parents=True, exist_ok=True)
    if not meta_path.exists() or read_json(meta_path).get("complete") is not True:
        write_json_atomic(meta_path, plan, indent=None)
    write_json_atomic(root / "camera.json", {"cx": cfg.camera().cx, "cy": cfg.camera().cy, "fx": cfg.camera().fx,
                                             "fy": cfg.camera().fy, "width": cfg.width, "height": cfg.height,
                                             "depth_scale": cfg.sensor.depth_scale_mm})
    diam = 2000.0 * max(f.radius for f in scene.flowers) if scene.flowers else 0.0
    write_json_atomic(root / "models_info.json", {str(bop.OBJ_ID): {"diameter": diam, "name": "flower",
                                                                    "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}})
    parts = _intact_parts(root, cfg.views, files_ok or bop.files_intact)
    todo = [i for i in range(cfg.views) if i not in parts]
    reused = cfg.views - len(todo)
    poses = plan["poses_world_from_camera"]
    t0 = time.perf_counter()
    done_now = 0
    if progress:
        progress(reused, cfg.views)
    if todo:
        def one_done(d: dict) -> None:
            nonlocal done_now
            done_now += 1
            if progress:
                progress(reused + done_now, cfg.views)

        job = RenderJob(scene_path, scene, cfg, root, poses)
        new = (runner or local_runner)(job, todo, one_done)
        missing = [i for i in todo if i not in new]
        if missing:
            raise FlopeError(f"{root}: the render returned no result for view {missing[0]} "
                             f"({len(missing)} views missing); run it again to render them")
        parts.update(new)
    elapsed = time.perf_counter() - t0
    bop.merge_parts(root, list(range(cfg.views)), parts)
    plan["complete"] = True
    write_json_atomic(meta_path, plan, indent=None)
    rt = [parts[i]["time_render_s"] for i in range(cfg.views)]
    return {"out": str(root), "views": cfg.views, "rendered": done_now, "reused": reused, "seconds": elapsed,
            "views_per_second": done_now / elapsed if done_now and elapsed > 0 else None,
            "mean_render_s": float(np.mean(rt)), "flowers_labelled": int(sum(len(parts[i]["gts"]) for i in range(cfg.views)))}
