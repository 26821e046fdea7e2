"""``run_estimate``: a recording or a live camera through the estimator P(I, D) and the global
flower map, with results written as files other tools read.

    from flope.estimate import EstimateConfig, run_estimate
    summary = run_estimate(source, Path("runs/estimate"), EstimateConfig(overlay_every=10))

Per frame (:meth:`flope.estimator.Estimator.estimate_stream`: the detector runs one frame
ahead on a worker thread): measurements -> :meth:`flope.refine.FlowerMap.update` with the
frame's stamp, camera, pose and depth (the measurements with a finite position; the others
are written but not fused) -> outputs. In ``OUT``:

- ``frames.jsonl`` + ``frames.index.json`` (:mod:`.records`): every frame's measurements
  and timings, and the frames skipped with their reason;
- ``flowers.json`` (``flope.flowers/1``: ``read_flowers_json`` and ``flope annotate SCENE --flowers`` open it;
  each flower with its covariance and observation count) and ``map.json`` (the whole
  :class:`~flope.refine.FlowerMap`), both rewritten every ``checkpoint_every`` frames;
- ``overlays/NNNNNN.jpg`` / ``overlays.mp4`` (:mod:`.overlay`), ``results.mcap``
  (:mod:`.results_bag`), ``summary.json``; the live view (:mod:`.live`) when ``view``.

Bad frames (an image of the wrong shape, a pose that is not rigid, ...) and frames the
estimator fails on are skipped, counted and written as ``{"index", "name", "skipped"}``; the
run goes on (five estimator failures in a row stop it: that is no longer one bad frame).

**Without camera poses** (``source.has_poses`` False) the views cannot be fused across a
moving camera, so the map is built in the camera frame of the first frame and the camera is
taken to stand still (every frame's pose is the identity): fusing a static camera's views
averages their noise; a moving camera's would smear. ``flowers.json``'s ``meta.frame`` and
the summary say ``"camera of frame 0"``, and the MCAP's ``frame_id`` is ``camera0``.

An interrupted run (Ctrl-C, SIGTERM, ``stop`` set, a source error) writes its outputs from
what was done and ends normally; a killed one leaves whole files (the JSONL line by line,
the rest atomically). ``OUT`` holding an earlier run is refused unless ``overwrite``.
"""

from __future__ import annotations

import shutil
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FlopeError, OutputExistsError
from ..estimator.estimator import EstimatorConfig
from ..geometry.camera import REF_WIDTH_PX, PinholeCamera
from ..io_utils import write_json_atomic
from ..refine.map import FlowerMap, MapConfig
from .feed import Entry, Feed
from .records import JsonlWriter, frame_record, map_tracks, skipped_record, write_map_files

SUMMARY_FORMAT = "flope.estimate_summary/1"
WORLD_FRAME, NO_POSE_FRAME = "world", "camera of frame 0"
NO_POSE_NOTE = ("the source has no camera poses: the map is in the camera frame of frame 0 and assumes the camera "
                "did not move (views of a moving camera cannot be fused without poses)")
OUTPUT_FILES = ("frames.jsonl", "frames.index.json", "flowers.json", "map.json", "summary.json", "results.mcap",
                "overlays.mp4")
TEMPORARIES = (".results.partial", ".overlays.partial.mp4")
MAX_FAILURES_IN_A_ROW = 5
MAX_LISTED_SKIPS = 100


@dataclass
class EstimateConfig:
    overlay_every: int = 10          # overlays/NNNNNN.jpg of every k-th frame used; 0: none
    video: bool = False              # overlays.mp4 of every frame used (mp4v)
    video_fps: float = 10.0
    mcap: bool = True                # results.mcap
    checkpoint_every: int = 10       # flowers.json / map.json / summary.json rewritten, frames.jsonl fsynced
    map_flowers: str = "confirmed"   # the tracks flowers.json holds: "confirmed" or "active"
    max_frames: int | None = None    # stop after reading this many frames
    view: bool = False               # the live view (viser)
    view_host: str = "127.0.0.1"
    view_port: int = 8080
    threads: int | None = 1          # CPU threads per network
    backend: str = "auto"            # PoseNet backend: onnx, torch, auto
    engine: str = "onnxruntime"      # every network on onnxruntime or openvino (flope.runtime)
    # the student's input size; None: the model folder's scaled by the first frame's width / 1280
    # (the scale it was trained at, as flope pollinate does), when run_estimate builds the estimator
    detector_imgsz: int | None = None
    prefetch: int = 1
    detect_workers: int = 2          # frames detected at once: both cores busy (bench_estimate)
    overwrite: bool = False
    map: MapConfig = field(default_factory=MapConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    def validate(self) -> None:
        def bad(name, why):
            raise FlopeError(f"estimate: {name}: {why}")

        for name in ("overlay_every",):
            if getattr(self, name) < 0:
                bad(name, "must be >= 0")
        for name in ("checkpoint_every", "prefetch", "detect_workers"):
            if getattr(self, name) < 1:
                bad(name, "must be >= 1")
        if self.max_frames is not None and self.max_frames < 0:
            bad("max_frames", "must be >= 0")
        if not (self.video_fps > 0 and np.isfinite(self.video_fps)):
            bad("video_fps", "must be > 0")
        if self.map_flowers not in ("confirmed", "active"):
            bad("map_flowers", f"must be 'confirmed' or 'active', got {self.map_flowers!r}")
        if self.detector_imgsz is not None and not 32 <= self.detector_imgsz <= 4096:
            bad("detector_imgsz", "must be in [32, 4096]")
        if not 0 <= self.view_port <= 65535:
            bad("view_port", "must be in [0, 65535]")
        from ..runtime import ENGINES
        if self.engine not in ENGINES:
            bad("engine", f"must be one of {', '.join(ENGINES)}, got {self.engine!r}")

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("map", "estimator")}
        d["map"] = self.map.to_json()
        return d


def check_out(out: str | Path, overwrite: bool) -> list[Path]:
    """Refuse an ``out`` that is a file, or holds an earlier run's outputs unless ``overwrite``;
    returns the overlay JPEGs found there."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FlopeError(f"{out}: is not a folder (--out names the folder the results go to)")
    found = [n for n in OUTPUT_FILES if (out / n).exists()]
    jpgs = sorted((out / "overlays").glob("[0-9]*.jpg")) if (out / "overlays").is_dir() else []
    if jpgs:
        found.append("overlays/")
    if found and not overwrite:
        raise OutputExistsError(f"{out}: holds the results of an earlier run ({', '.join(found[:4])}); "
                                "pass --overwrite to replace them, or another --out")
    return jpgs


def prepare_out(out: Path, overwrite: bool) -> None:
    """Make ``out`` (:func:`check_out` first); with ``overwrite`` only an earlier run's outputs
    and temporaries go: anything else in the folder stays."""
    jpgs = check_out(out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    for n in OUTPUT_FILES:
        (out / n).unlink(missing_ok=True)
    for p in jpgs:
        p.unlink()
    for n in OUTPUT_FILES:          # temporaries of atomic writes a killed run left behind
        for p in out.glob(f".{n}.*"):
            p.unlink()
    if (out / "overlays").is_dir():
        for p in (out / "overlays").glob(".[0-9]*.jpg.*"):
            p.unlink()
    for n in TEMPORARIES:
        p = out / n
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def scaled_imgsz(train_imgsz: int, width: int) -> int:
    """The detector input size that keeps a ``width``-pixel frame's flowers at the scale of
    training (1280-wide renders letterboxed to ``train_imgsz``), a multiple of 32."""
    return max(64, int(round(train_imgsz * width / REF_WIDTH_PX / 32.0)) * 32)


def _pct(v: list, qs=(50, 95)) -> dict:
    if not v:
        return {f"p{q}": None for q in qs}
    a = np.asarray(v, float)
    return {**{f"p{q}": round(float(np.percentile(a, q)), 3) for q in qs}, "max": round(float(a.max()), 3)}


def _models_info(folder, estimator) -> dict:
    det = getattr(estimator, "detector", None)
    from ..runtime import session_precision

    sess = getattr(getattr(det, "backend", None), "session", None)
    info = {"detector_imgsz": getattr(det, "imgsz", None),
            "detector_backend": getattr(det, "backend_name", None),
            "detector_precision": session_precision(sess) if sess is not None else None,
            "detector_verifier": getattr(getattr(det, "verifier", None), "path", None) is not None,
            "detector_mask_net": getattr(getattr(det, "mask_net", None), "path", None) is not None}
    if folder is None:
        return {"folder": None, "estimator": type(estimator).__name__, **info}
    return {"folder": str(folder.root), "name": folder.name, "summary": folder.summary(),
            "detector": folder.detector.path.name, "posenet": [p.path.name for p in folder.posenet], **info}


def run_estimate(source, out: str | Path, config: EstimateConfig | None = None, models=None,
                 progress: Callable[[int, int | None], None] | None = None, estimator=None,
                 stop: threading.Event | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Run ``source`` (a :class:`flope.sources.FrameSource`: ``description``, ``has_poses``,
    ``skipped``, iterable of frames, ``len()`` when known) through the estimator into ``out``;
    returns the summary (also ``out/summary.json``). ``models``: a model folder (path or
    :class:`~flope.models.ModelFolder`; None: the committed default); ``estimator``: an
    :class:`~flope.estimator.Estimator` to use instead (with a detector). ``progress(done,
    total)`` after every frame (``total`` None when the source's length is unknown); ``stop``
    ends the run after the frames in flight; ``log`` gets a line for the live view's URL.
    The caller closes ``source``."""
    cfg = config or EstimateConfig()
    cfg.validate()
    out = Path(out)
    check_out(out, cfg.overwrite)            # before the networks load: a refusal is at once
    folder = None
    scale_imgsz = estimator is None and cfg.detector_imgsz is None
    if estimator is None:
        from ..estimator import Estimator
        from ..models import resolve_models

        folder = resolve_models(models)
        estimator = Estimator.from_models(folder, backend=cfg.backend, threads=cfg.threads, config=cfg.estimator,
                                          engine=cfg.engine)
    elif models is not None:
        from ..models import resolve_models

        folder = resolve_models(models)
    if getattr(estimator, "detector", None) is None:
        raise FlopeError("estimate: the estimator has no detector")
    if cfg.detector_imgsz is not None:
        estimator.detector.imgsz = int(cfg.detector_imgsz)
    # several frames at once only with a detector that may run on several threads
    workers = cfg.detect_workers if getattr(estimator.detector, "thread_safe", False) else 1
    prepare_out(out, cfg.overwrite)

    posed = bool(getattr(source, "has_poses", True))
    frame_name = WORLD_FRAME if posed else NO_POSE_FRAME
    meta = {"frame": frame_name, "written_by": "flope estimate", "source": str(getattr(source, "description", ""))}
    if not posed:
        meta["note"] = NO_POSE_NOTE
    try:
        total = len(source)
    except TypeError:
        total = None
    if total is not None and cfg.max_frames is not None:
        total = min(total, cfg.max_frames)

    fmap = FlowerMap(cfg.map)
    frames_log = JsonlWriter(out / "frames.jsonl", fsync_every=cfg.checkpoint_every)
    st = {"used": 0, "skipped": 0, "detections": 0, "fused": 0, "failures_in_a_row": 0}
    skip_reasons: dict[str, int] = {}
    skip_list: list[dict] = []
    latency, stage = [], {"detect": [], "pose": [], "map": [], "outputs": []}
    overlays = bag = view = None
    stopped = None
    t_start = time.perf_counter()

    def summary(complete: bool) -> dict:
        wall = time.perf_counter() - t_start
        src_skipped = [{"name": str(n), "reason": str(r)} for n, r in list(getattr(source, "skipped", []) or [])]
        return {
            "format": SUMMARY_FORMAT, "complete": complete, "stopped": stopped, "source": meta["source"],
            "has_poses": posed, "frame": frame_name, **({"note": NO_POSE_NOTE} if not posed else {}),
            "frames": {"read": feed.n_read, "used": st["used"], "skipped": st["skipped"], "skipped_reasons": skip_reasons,
                       "skipped_frames": skip_list, "skipped_by_source": len(src_skipped),
                       "source_skipped": src_skipped[:MAX_LISTED_SKIPS]},
            "detections": st["detections"], "measurements_fused": st["fused"],
            "wall_s": round(wall, 3), "throughput_fps": round(st["used"] / wall, 3) if wall > 0 else None,
            "latency_ms": _pct(latency), "stage_ms": {k: _pct(v) for k, v in stage.items()},
            "models": _models_info(folder, estimator),
            "map": {"flowers": len(map_tracks(fmap, cfg.map_flowers)), "flowers_are": cfg.map_flowers,
                    "confirmed": len(fmap.confirmed()), "active": len(fmap.active()), "tracks_ever": fmap.next_id},
            "outputs": {"frames": "frames.jsonl", "flowers": "flowers.json", "map": "map.json",
                        "mcap": "results.mcap" if cfg.mcap else None,
                        "overlays": f"overlays/ ({overlays.n_images} images)" if overlays and overlays.every else None,
                        "video": "overlays.mp4" if cfg.video else None},
            "config": cfg.to_json(),
        }

    def checkpoint(final: bool) -> dict:
        frames_log.sync()
        write_map_files(out, fmap, cfg.map_flowers, {**meta, "frames_used": st["used"]})
        s = summary(final)
        write_json_atomic(out / "summary.json", s)
        return s

    def done_one() -> None:     # frames the source skipped itself count as done too (len() has them)
        if progress is not None:
            progress(st["used"] + st["skipped"] + len(getattr(source, "skipped", None) or ()), total)

    def on_skipped(e: Entry, why: str | None = None) -> None:
        why = why or e.why
        idx, name = getattr(e.frame, "index", None), getattr(e.frame, "name", "")
        try:
            idx = int(idx)
        except (TypeError, ValueError):
            idx = None
        frames_log.write(skipped_record(idx, name, why))
        st["skipped"] += 1
        skip_reasons[why] = skip_reasons.get(why, 0) + 1
        if len(skip_list) < MAX_LISTED_SKIPS:
            skip_list.append({"index": idx, "name": str(name), "reason": why})
        done_one()

    def on_result(e: Entry, res) -> None:
        rgb, depth, K, T = e.args
        f = e.frame
        t0 = time.perf_counter()
        ms = res.measurements
        use = [i for i, m in enumerate(ms) if np.all(np.isfinite(m.position_world))]
        cam = PinholeCamera.from_K(K, rgb.shape[1], rgb.shape[0])
        pairs = fmap.update([ms[i] for i in use], float(f.stamp_s), cam, T, depth)
        ids = [None] * len(ms)
        for k, tid in pairs:
            ids[use[k]] = int(tid)
        t1 = time.perf_counter()
        tracks = fmap.active()
        if overlays is not None and overlays.wants():
            from .overlay import draw_overlay

            overlays.add(f.index, draw_overlay(rgb, K, ms, ids, label=f"{f.name}  {len(ms)} flowers  map {len(tracks)}"))
        elif overlays is not None:
            overlays.add(f.index, None)
        if bag is not None:
            bag.frame(float(f.stamp_s), ms, T if posed else None, tracks)
        if view is not None:
            view.update(rgb, K, T, tracks, f"frame **{f.name}** · {len(ms)} detections · map: "
                                           f"{len(fmap.confirmed())} confirmed, {len(tracks)} active")
        t2 = time.perf_counter()
        tm = res.timings_ms
        timings = {"detect": tm.get("detector", tm.get("detect", 0.0)), "detect_wait": tm.get("detect", 0.0),
                   "pose": tm.get("crop", 0.0) + tm.get("orient", 0.0) + tm.get("uplift", 0.0),
                   "map": (t1 - t0) * 1e3, "outputs": (t2 - t1) * 1e3, "total": (t2 - e.t_in) * 1e3}
        frames_log.write(frame_record(f, ms, ids, T if posed else None, timings))
        st["used"] += 1
        st["detections"] += len(ms)
        st["fused"] += len(pairs)
        latency.append(timings["total"])
        for k in stage:
            stage[k].append(timings[k])
        if st["used"] % cfg.checkpoint_every == 0:
            checkpoint(False)
        done_one()

    def source_frames():      # iter(source) inside the feed: a source that fails to start is a source error
        yield from source

    feed = Feed(source_frames(), posed, cfg.max_frames, stop.is_set if stop is not None else None)
    train_imgsz = getattr(estimator.detector, "imgsz", None)

    def frames():
        for args in feed.frames():   # (the detector of a frame starts after it is yielded)
            if scale_imgsz and train_imgsz and not st.get("imgsz_set"):
                estimator.detector.imgsz = scaled_imgsz(train_imgsz, args[0].shape[1])
                st["imgsz_set"] = True
            yield args

    stream = None
    try:
        from .overlay import OverlayWriter

        overlays = OverlayWriter(out, cfg.overlay_every, cfg.video, cfg.video_fps)
        if not overlays.active:
            overlays = None
        if cfg.mcap:
            from .results_bag import ResultsBag

            bag = ResultsBag(out / "results.mcap", "world" if posed else "camera0")
        if cfg.view:
            from .live import LiveView

            view = LiveView(cfg.view_host, cfg.view_port)
            url = view.start()
            if log is not None:
                log(f"live view: {url}")
        stream = estimator.estimate_stream(frames(), prefetch=cfg.prefetch, detect_workers=workers)
        while True:
            try:
                res = next(stream)
            except StopIteration:
                break
            except Exception as err:    # a frame the estimator cannot take: skip it, go on after it
                e = feed.next_result(on_skipped)
                if e is None:
                    raise
                why = f"estimator: {type(err).__name__}: {' '.join(str(err).split())}"[:300]
                on_skipped(e, why)
                st["failures_in_a_row"] += 1
                if st["failures_in_a_row"] >= MAX_FAILURES_IN_A_ROW:
                    raise FlopeError(f"estimate: the estimator failed on {MAX_FAILURES_IN_A_ROW} frames in a row "
                                     f"(last: {why})") from err
                feed.requeue()
                stream = estimator.estimate_stream(frames(), prefetch=cfg.prefetch, detect_workers=workers)
                continue
            st["failures_in_a_row"] = 0
            on_result(feed.next_result(on_skipped), res)
        feed.flush(on_skipped)
        stopped = feed.ended
    except KeyboardInterrupt:
        stopped = "interrupted"
    except BaseException as err:
        stopped = f"error: {type(err).__name__}: {' '.join(str(err).split())}"[:300]
        raise
    finally:
        if stream is not None:
            stream.close()          # its detector thread ends with it
        for closer in (lambda: overlays and overlays.close(), lambda: bag and bag.close(),
                       lambda: view and view.stop()):
            try:
                closer()
            except Exception:
                if stopped is None or not stopped.startswith("error"):
                    raise
        frames_log.close()
        frames_log.write_index(out / "frames.index.json")
        result = checkpoint(stopped is not None and not stopped.startswith("error"))
    return result
