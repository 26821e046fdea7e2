"""``flope estimate`` on this machine: throughput and per-frame latency against the bare
estimator loop, and the refined map's accuracy against the truth, on a sweep of the held-out
plant.

    python benchmarks/bench_estimate.py [--frames 240] [--sizes 1280x720,848x480] [--work runs/bench_estimate]
        [--engines onnxruntime,openvino] [--detect-workers 2]

1. The held-out plant (``flope.plant.make_held_out_plant(1)``; ``--plant-seed``) is rendered along a helix
   around it (``flope.testing.views.helix_poses``: two turns, 25 cm outside the flowers'
   reach, lowest to highest flower) at each size, with simulated D405 depth, and written as a
   FloPE recording folder (``WORK/rec_WxH_N``, PNG + 0.1 mm depth + pose files; reused when
   complete), then as a ROS 2 MCAP bag of the RealSense driver's topics (``WORK/bag_WxH_N``:
   ``rgb8`` colour, aligned ``16UC1`` depth in mm, ``CameraInfo``, the pose on ``/tf``; written
   with rosbags' writer), which the runs read (``--source folder``: the folder). Frames are
   read through ``flope.sources.open_source`` (the readers of ``flope estimate``), or a minimal
   reader of the folder when flope.sources is missing.
2. Speed, student path (the model folder's student detector, verifier and mask net and its
   PoseNets, once per inference engine of ``--engines`` (:mod:`flope.runtime`; the first is the
   baseline the others' FPS is divided by); one thread per network, ``--detect-workers`` frames
   detected at once on worker threads ahead of the rest, so two cores work; the detector's input scaled with the width as ``flope estimate``
   does: 576 at 1280×720, 384 at 848×480): the **bare loop** — frames read and put through
   ``Estimator.estimate_stream``, nothing else — is timed before and after ``run_estimate``
   with its default outputs (``frames.jsonl``, ``flowers.json`` / ``map.json`` every 10
   frames, an overlay JPEG every 10th frame, ``results.mcap``), on the same frames and the
   same estimator. FPS = frames / wall seconds; latency = a frame's time from leaving the
   source to its result (bare) or to its outputs written (run), p50 / p95.
3. Accuracy at the first size, per engine: the confirmed map flowers matched one-to-one to the true ones
   (Hungarian on 3D distance, at most 3 cm): flowers found among those seen (>= 30 visible
   pixels at 1280×720 in >= 3 frames), map flowers matching none, position error (cm) and
   facing error (°) of the matched ones.

The machine is shared: the two bare-loop timings bracket the run's, and their spread says how
much the load moved. Writes ``WORK/bench_estimate.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

MATCH_M = 0.03
SEEN_PX_1280 = 30
SEEN_FRAMES = 3


class _Frame:
    __slots__ = ("index", "stamp_s", "rgb", "depth_m", "K", "world_from_camera", "name")

    def __init__(self, **kw):
        for k, v in kw.items():
            setattr(self, k, v)


class _RecordingReader:
    """The recording folder this benchmark writes, read with OpenCV (when flope.sources is missing)."""

    has_poses = True

    def __init__(self, folder: Path, depth_scale: float):
        import yaml

        self.folder, self.scale = folder, depth_scale
        self.names = sorted(p.stem for p in (folder / "rgb").glob("frame_*.png"))
        k = yaml.safe_load((folder / "intrinsics.yaml").read_text())
        self.K = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]])
        self.description, self.skipped = f"recording {folder} (benchmark reader)", []

    def __len__(self):
        return len(self.names)

    def __iter__(self):
        import cv2

        for i, n in enumerate(self.names):
            rgb = cv2.imread(str(self.folder / "rgb" / f"{n}.png"))[..., ::-1].copy()
            d = cv2.imread(str(self.folder / "depth" / f"{n}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * self.scale
            T = np.array((self.folder / "pose" / f"{n}.txt").read_text().split(), float).reshape(4, 4)
            yield _Frame(index=i, stamp_s=i / 30.0, rgb=rgb, depth_m=d, K=self.K, world_from_camera=T, name=f"{n}.png")

    def close(self):
        pass


def open_frames(folder: Path):
    try:
        from flope.sources import open_source
    except ImportError:
        return _RecordingReader(folder, 1e-4)
    if (folder / "metadata.yaml").is_file():          # a ROS 2 bag
        return open_source(folder)
    return open_source(folder, depth_scale=1e-4)


def make_bag(rec: Path, bag: Path) -> Path:
    """The recording as a ROS 2 MCAP bag of the RealSense driver's topics (unless done)."""
    import shutil

    from flope.testing.bags import write_realsense_bag

    done = bag.with_name(bag.name + ".complete")
    if done.exists() and bag.is_dir():
        return bag
    shutil.rmtree(bag, ignore_errors=True)
    src = open_frames(rec)
    write_realsense_bag(bag, ((f.rgb, f.depth_m, f.K, f.world_from_camera) for f in src), kind="mcap")
    src.close()
    done.write_text("ok\n")
    return bag


def make_recording(scene, poses, w: int, h: int, folder: Path) -> list[list[int]]:
    """Render the sweep into ``folder`` (unless done); per frame the true flowers seen."""
    from flope.testing.views import render_rgbd, write_recording

    done = folder / "visible.json"
    if done.exists():
        vis = json.loads(done.read_text())
        if len(vis) == len(poses):
            return vis
    vis = []
    min_px = SEEN_PX_1280 * (w / 1280.0) ** 2
    t0 = time.perf_counter()
    for k, (rgb, d, K, T, ids) in enumerate(render_rgbd(scene, poses, w, h, seed=w, with_ids=True)):
        write_recording(folder, [(rgb, d, K, T)], start=k)
        cnt = np.bincount(ids[ids >= 0].ravel(), minlength=1)
        vis.append([int(i) for i in np.nonzero(cnt >= min_px)[0]])
        if k % 20 == 0:
            print(f"  rendered {k + 1}/{len(poses)} at {w}x{h} ({time.perf_counter() - t0:.0f} s)", flush=True)
    done.write_text(json.dumps(vis))
    return vis


def _f(v, nd: int) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def engine_precision(est) -> str:
    """The detector network's compiled precision ("f32" on ONNX Runtime)."""
    from flope.runtime import session_precision

    return session_precision(getattr(est.detector.backend, "session", None))


def bare_loop(est, folder: Path, detect_workers: int = 1) -> dict:
    """Frames read and put through estimate_stream, nothing else."""
    src = open_frames(folder)
    t_in = []

    def tuples():
        for f in src:
            t_in.append(time.perf_counter())
            yield f.rgb, f.depth_m, f.K, f.world_from_camera

    lat = []
    t0 = time.perf_counter()
    n = 0
    for res in est.estimate_stream(tuples(), prefetch=1, detect_workers=detect_workers):
        lat.append((time.perf_counter() - t_in[n]) * 1e3)
        n += 1
    wall = time.perf_counter() - t0
    src.close()
    return {"frames": n, "fps": n / wall, "latency_p50_ms": float(np.percentile(lat, 50)),
            "latency_p95_ms": float(np.percentile(lat, 95))}


def accuracy(scene, out: Path, visible: list[list[int]]) -> dict:
    from flope.detect.matching import hungarian
    from flope.scene import read_flowers_json

    flowers = read_flowers_json(out / "flowers.json")
    counts = np.bincount([i for v in visible for i in v], minlength=len(scene.flowers))
    seen = [f for f in scene.flowers if counts[f.id] >= SEEN_FRAMES]
    if not flowers or not seen:
        return {"seen": len(seen), "found": 0, "map_flowers": len(flowers)}
    P = np.array([f.position_world for f in flowers])
    G = np.array([g.position_world for g in seen])
    D = np.linalg.norm(P[:, None] - G[None], axis=2)
    pairs = hungarian(D, max_cost=MATCH_M)
    pos = [D[r, c] * 100 for r, c in pairs]
    rot = [float(np.degrees(np.arccos(np.clip(flowers[r].facing_world @ seen[c].facing_world, -1, 1)))) for r, c in pairs]
    return {"facing_deg": [round(r, 2) for r in rot], "true_flowers": len(scene.flowers), "seen": len(seen), "found": len(pairs), "map_flowers": len(flowers),
            "unmatched_map_flowers": len(flowers) - len(pairs),
            "position_cm_mean": float(np.mean(pos)) if pos else None, "position_cm_median": float(np.median(pos)) if pos else None,
            "facing_deg_mean": float(np.mean(rot)) if rot else None, "facing_deg_median": float(np.median(rot)) if rot else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=240, help="Views of the sweep (240 for the report).")
    ap.add_argument("--sizes", default="1280x720,848x480")
    ap.add_argument("--work", type=Path, default=Path("runs/bench_estimate"))
    ap.add_argument("--models", type=Path, default=None, help="Model folder (default: the committed models).")
    ap.add_argument("--threads", type=int, default=1, help="CPU threads per network.")
    ap.add_argument("--plant-seed", type=int, default=1, help="Seed of the held-out plant (1 for the report; "
                                                              "others to tune on).")
    ap.add_argument("--source", choices=("bag", "folder"), default="bag",
                    help="Read the sweep from a ROS 2 MCAP bag (the RealSense driver's topics, depth in mm) or "
                         "from the recording folder.")
    ap.add_argument("--engines", default="onnxruntime,openvino",
                    help="Inference engines, the first the baseline (flope.runtime: onnxruntime, openvino).")
    ap.add_argument("--detect-workers", type=int, default=2, help="Frames detected at once (flope estimate "
                                                                  "--detect-workers).")
    args = ap.parse_args()
    from flope.estimate import EstimateConfig, run_estimate
    from flope.estimate.run import scaled_imgsz
    from flope.estimator import Estimator
    from flope.plant import make_held_out_plant
    from flope.testing.views import helix_poses

    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = make_held_out_plant(args.plant_seed)
    poses = helix_poses(scene, args.frames)
    print(f"held-out plant: {len(scene.flowers)} flowers ({time.perf_counter() - t0:.0f} s); {args.frames} views; "
          f"{os.cpu_count()} CPU cores", flush=True)
    engines = [e for e in args.engines.split(",") if e]
    ests = {e: Estimator.from_models(args.models, backend="onnx", threads=args.threads, engine=e) for e in engines}
    train_imgsz = ests[engines[0]].detector.imgsz
    report = {"frames": args.frames, "source": args.source, "cpu_cores": os.cpu_count(), "threads_per_network": args.threads,
              "detect_workers": args.detect_workers, "baseline": engines[0], "sizes": {}}
    for i, (w, h) in enumerate(sizes):
        tag = f"{w}x{h}_{args.frames}" + ("" if args.plant_seed == 1 else f"_seed{args.plant_seed}")
        visible = make_recording(scene, poses, w, h, args.work / f"rec_{tag}")
        rec = args.work / f"rec_{tag}" if args.source == "folder" else make_bag(args.work / f"rec_{tag}",
                                                                                args.work / f"bag_{tag}")
        src = open_frames(rec)
        f0 = next(iter(src))
        src.close()
        report["sizes"][f"{w}x{h}"] = rows = {}
        for engine, est in ests.items():
            est.detector.imgsz = scaled_imgsz(train_imgsz, w)    # what flope estimate runs at this width
            for _ in range(2):                      # warm up the networks at this size
                est.estimate(f0.rgb, f0.depth_m, f0.K, f0.world_from_camera)
            before = bare_loop(est, rec, args.detect_workers)
            out = args.work / f"out_{w}x{h}_{engine}"
            src = open_frames(rec)
            s = run_estimate(src, out, EstimateConfig(overwrite=True, detect_workers=args.detect_workers), estimator=est)
            src.close()
            after = bare_loop(est, rec, args.detect_workers)
            bare_fps = 0.5 * (before["fps"] + after["fps"])
            row = {"detector_imgsz": est.detector.imgsz, "precision": engine_precision(est),
                   "bare_before": before, "bare_after": after, "run_fps": s["throughput_fps"],
                   "run_latency_ms": s["latency_ms"], "run_vs_bare": s["throughput_fps"] / bare_fps,
                   "stage_ms": s["stage_ms"], "frames_used": s["frames"]["used"], "map": s["map"]}
            if engine != engines[0]:
                row["run_fps_vs_baseline"] = s["throughput_fps"] / rows[engines[0]]["run_fps"]
            if i == 0:
                row["accuracy"] = accuracy(scene, out, visible)
            rows[engine] = row
            vs = f" | {row['run_fps_vs_baseline']:.2f}x {engines[0]}" if "run_fps_vs_baseline" in row else ""
            print(f"{w}x{h} {engine} ({row['precision']}, detector imgsz {est.detector.imgsz}, "
                  f"{args.detect_workers} detect worker(s)): run_estimate {s['throughput_fps']:.2f} FPS "
                  f"(latency p50 {s['latency_ms']['p50']:.0f} ms, p95 {s['latency_ms']['p95']:.0f} ms) | bare "
                  f"estimate_stream {before['fps']:.2f} / {after['fps']:.2f} FPS before / after | run / bare "
                  f"{row['run_vs_bare']:.2f}{vs}", flush=True)
            if "accuracy" in row:
                a = row["accuracy"]
                print(f"  map vs truth: found {a.get('found')} of {a.get('seen')} seen flowers "
                      f"({a.get('true_flowers')} on the plant), {a.get('unmatched_map_flowers')} map flowers unmatched; "
                      f"position {_f(a.get('position_cm_mean'), 3)} cm mean / {_f(a.get('position_cm_median'), 3)} "
                      f"median; facing {_f(a.get('facing_deg_mean'), 2)}° mean / {_f(a.get('facing_deg_median'), 2)}° "
                      f"median", flush=True)
    (args.work / "bench_estimate.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.work / 'bench_estimate.json'}")


if __name__ == "__main__":
    main()
