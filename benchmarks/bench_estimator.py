"""End-to-end speed of the estimator P(I, D) at 1280×720 on this machine, per stage.

    python benchmarks/bench_estimator.py --dataset /work/data/heldout1 --views 30 [--detector W.pt] [--threads 1]
    python benchmarks/bench_estimator.py --dataset runs/fit/work/render/test --models runs/fit

Stages: detect (the student YOLO11n-seg on ONNX Runtime when its weights exist, else the exact
teacher from the flower-id map, labelled as such), crop (rectified, masked crops), orient
(PoseNet, all crops of the frame in one batch), uplift (mask depth, 3D point, covariance,
world frame). Frames are loaded first, so JPEG/PNG decoding is not timed. Prints a table and
writes --out (JSON). The machine is shared: the median frame is reported beside the mean.
With the student, also the streamed throughput (``Estimator.estimate_stream``: detection of the
next frame on a second thread, overlapping the rest of this one) against the frame-by-frame
loop timed right after it on the same frames. With ``--models`` (a model folder, e.g. a
``flope fit``'s), its estimator as ``Estimator.from_models`` builds it; when its detector runs
at an input size other than its training size, the detect stage is also timed at the training
size, interleaved on the same frames.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True, help="BOP dataset at 1280×720 (e.g. a held-out render).")
    ap.add_argument("--views", type=int, default=30)
    ap.add_argument("--posenet", nargs="+", default=None, help="PoseNet model(s); several: an ensemble (default: the committed pair).")
    ap.add_argument("--detector", default=None, help="Student weights (default: the committed one, if any).")
    ap.add_argument("--models", default=None, help="Model folder (models.json): its detector, second stages, "
                    "PoseNet and estimator settings (instead of --detector / --posenet).")
    ap.add_argument("--backend", default="onnx", help="PoseNet backend: onnx or torch.")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--teacher-masks", action="store_true",
                    help="Time the student detector but feed the exact teacher's instances downstream (a student "
                         "that finds every flower: realistic crop/orient/uplift load while the student is untrained).")
    ap.add_argument("--out", default="runs/bench_estimator.json")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from flope.dataset import BopDataset
    from flope.detect.teacher import ExactTeacher
    from flope.errors import FlopeError
    from flope.estimator import Estimator
    from flope.pose.infer import DEFAULT_MODELS

    ds = BopDataset(args.dataset)
    views = [ds[i] for i in range(min(len(ds), args.views))]
    det_name = "student (YOLO11n-seg, ONNX Runtime)"
    from flope.detect.detector import FlowerDetector

    folder = None
    if args.models:
        from flope.models import read_model_folder

        folder = read_model_folder(args.models)
        est = Estimator.from_models(folder, backend=args.backend, threads=args.threads)
        det = est.detector
        detect = lambda v: det.detect(v.rgb)  # noqa: E731
        det_name += f" of {args.models} at {det.imgsz} px"
    else:
        est = Estimator.default(model=args.posenet or DEFAULT_MODELS, backend=args.backend, threads=args.threads)
        try:
            det = FlowerDetector(args.detector, backend="onnx", threads=args.threads)
            detect = lambda v: det.detect(v.rgb)  # noqa: E731
        except (FlopeError, FileNotFoundError, ImportError) as e:
            teacher = ExactTeacher()
            detect = teacher.label
            det_name = f"exact teacher (no student: {str(e).splitlines()[0][:80]})"
    rows, dets = [], []
    for k, v in enumerate(views[: args.warmup] + views):
        t0 = time.perf_counter()
        d = detect(v)
        t1 = time.perf_counter()
        if args.teacher_masks:
            d = ExactTeacher().label(v)
        t1b = time.perf_counter()
        r = est.estimate(v.rgb, v.depth_m, v.K, v.world_from_camera, detections=d)
        t2 = time.perf_counter() - (t1b - t1)  # the teacher lookup (if any) is not timed
        if k >= args.warmup:
            dets.append(d)
            rows.append({"detect": (t1 - t0) * 1e3, **{s: r.timings_ms[s] for s in ("crop", "orient", "uplift")},
                         "total": (t2 - t0) * 1e3, "flowers": len(r)})
    keys = ["detect", "crop", "orient", "uplift", "total"]
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    med = {k: float(np.median([r[k] for r in rows])) for k in keys}
    res = {"device": f"CPU, {os.cpu_count()} cores, threads={args.threads}", "resolution": [views[0].width, views[0].height],
           "detector": det_name, "posenet": str(est.orienter.path), "posenet_backend": est.orienter.backend,
           "teacher_masks_downstream": bool(args.teacher_masks), "frames": len(rows), "flowers_per_frame": float(np.mean([r["flowers"] for r in rows])),
           "mean_ms": mean, "median_ms": med, "fps_mean": 1e3 / mean["total"], "fps_median": 1e3 / med["total"],
           "load_average": os.getloadavg()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"{res['resolution'][0]}×{res['resolution'][1]}, {len(rows)} frames, {res['flowers_per_frame']:.1f} flowers/frame, "
          f"detector: {det_name}{' (teacher instances downstream)' if args.teacher_masks else ''}; "
          f"PoseNet {est.orienter.backend}; load average {res['load_average'][0]:.1f}")
    print("| stage | mean ms | median ms |\n|---|---|---|")
    for k in keys:
        print(f"| {k} | {mean[k]:.1f} | {med[k]:.1f} |")
    print(f"FPS: {res['fps_mean']:.1f} (mean frame), {res['fps_median']:.1f} (median frame)")
    # streamed (Estimator.estimate_stream): the detector one frame ahead on a worker thread, so
    # the two cores overlap detection of frame k+1 with crop/orient/uplift of frame k; against
    # the frame-by-frame loop above (the baseline), same frames, wall clock
    if det_name.startswith("student") and not args.teacher_masks:
        streamer = Estimator(est.orienter, det, est.config)
        frames = [(v.rgb, v.depth_m, v.K, v.world_from_camera) for v in views]

        def timed_stream(workers: int) -> tuple[float, list[int]]:
            """Wall seconds and flowers per frame of one streamed pass (after a warm-up)."""
            for _ in streamer.estimate_stream(frames[: args.warmup], detect_workers=workers):
                pass
            t0 = time.perf_counter()
            n = [len(r) for r in streamer.estimate_stream(frames, detect_workers=workers)]
            return time.perf_counter() - t0, n

        wall, n_meas = timed_stream(1)
        t0 = time.perf_counter()
        for v in views:
            est.estimate(v.rgb, v.depth_m, v.K, v.world_from_camera, detections=det.detect(v.rgb))
        wall_seq = time.perf_counter() - t0
        # two frames detected at once (detect_workers=2: two worker threads, one ORT thread each)
        wall2, n_meas2 = timed_stream(2)
        res["fps_stream"] = len(frames) / wall
        res["fps_stream_2det"] = len(frames) / wall2
        res["fps_sequential_same_run"] = len(frames) / wall_seq
        assert n_meas == [r["flowers"] for r in rows], "streamed results differ from the frame-by-frame ones"
        assert n_meas2 == n_meas, "results with two detector threads differ from the frame-by-frame ones"
        Path(args.out).write_text(json.dumps(res, indent=2))
        print(f"streamed (detector one frame ahead on a second thread): {res['fps_stream']:.1f} FPS; two frames "
              f"detected at once (detect_workers=2): {res['fps_stream_2det']:.1f} FPS; against "
              f"{res['fps_sequential_same_run']:.1f} FPS frame by frame right after "
              f"({res['fps_stream'] / res['fps_sequential_same_run']:.2f}× / "
              f"{res['fps_stream_2det'] / res['fps_sequential_same_run']:.2f}×)")
    # baseline in the same run: the uplift stage without the amodal rim centre, same detections
    from dataclasses import replace

    base = Estimator(est.orienter, None, replace(est.config, center_rim=False))
    up = [base.estimate(v.rgb, v.depth_m, v.K, v.world_from_camera, detections=d).timings_ms["uplift"]
          for v, d in zip(views, dets)]
    res["uplift_ms_without_rim_centre"] = float(np.mean(up))
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"uplift without the rim centre (EstimatorConfig.center_rim=False), same frames: {np.mean(up):.1f} ms "
          f"(the rim centre costs {mean['uplift'] / max(np.mean(up), 1e-9):.2f}×)")
    # and the detect stage without the guided mask refinement (the network's masks), same frames,
    # timed interleaved with the refined detector so that both see the same machine load
    if det_name.startswith("student"):
        def vs(other, keys, label):   # ``det`` against ``other``, interleaved; recorded and printed
            t_a, t_b = _interleaved_ms(det, other, views)
            res.setdefault("detect_ms_interleaved", {}).update({keys[0]: t_a, keys[1]: t_b})
            Path(args.out).write_text(json.dumps(res, indent=2))
            print(f"{label} (interleaved, same frames): {t_a:.1f} / {t_b:.1f} ms ({t_a / max(t_b, 1e-9):.2f}×)")

        if folder is not None:
            mk = lambda **kw: folder.build_detector(threads=args.threads, **kw)  # noqa: E731
            from flope.detect.checkpoint import load_checkpoint

            train_imgsz = load_checkpoint(folder.detector.path)["meta"].get("train_imgsz")
            if train_imgsz and int(train_imgsz) != det.imgsz:   # the input size the tune stage chose, against training's
                vs(mk(imgsz=int(train_imgsz)), (f"imgsz_{det.imgsz}", f"imgsz_{int(train_imgsz)}"),
                   f"detect at {det.imgsz} px (chosen) / {int(train_imgsz)} px (training size)")
        else:
            mk = lambda **kw: FlowerDetector(args.detector, backend="onnx", threads=args.threads, **kw)  # noqa: E731
        vs(mk(mask_refine=False, mask_net=None), ("refined", "raw_masks"),
           "detect with / without the mask refinement (guided filter or mask net)")
        if det.mask_net is not None:   # the mask net against the guided filter it replaces
            vs(mk(mask_net=None), ("mask_net", "guided_filter"), "detect with the mask net / the guided filter")
        if det.verifier is not None:   # and without the second-stage verifier (the student's own threshold)
            vs(mk(verifier=None), ("with_verifier", "without_verifier"), "detect with / without the verifier")


def _interleaved_ms(a, b, views) -> tuple[float, float]:
    """Mean ms per frame of detectors ``a`` and ``b``, timed on each frame in turn so that both
    see the same machine load (``b`` warmed up first on the first frame)."""
    b.detect(views[0].rgb)
    t_a, t_b = [], []
    for v in views:
        t0 = time.perf_counter()
        a.detect(v.rgb)
        t1 = time.perf_counter()
        b.detect(v.rgb)
        t_a.append((t1 - t0) * 1e3)
        t_b.append((time.perf_counter() - t1) * 1e3)
    return float(np.mean(t_a)), float(np.mean(t_b))


if __name__ == "__main__":
    main()
