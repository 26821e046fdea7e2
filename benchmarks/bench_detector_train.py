"""Seconds per training batch of the student detector on the CPU: Ultralytics' own thread count
against flope's (``flope.detect.train.cpu_training_threads``: one per core), in the same run.

    python benchmarks/bench_detector_train.py --dataset runs/fit/work/render/train [--views 64] [--imgsz 576]

Ultralytics sets torch to one thread fewer than the machine has cores when it trains on the
CPU (1 thread on 2 cores) and loads batches in its main process; ``flope.detect.train``
sets the thread count back in an ``on_train_start`` callback. The benchmark exports
``--dataset`` once (exact teacher labels) and trains YOLO11n-seg from the committed student for
one epoch on ``--views`` of its views (Ultralytics ``fraction``), without validation, first as
Ultralytics leaves it and then with flope's callback. Each batch is timed from the one before;
the first two batches of each run are left out (warm-up). Prints the median seconds per batch
of each and their ratio; writes ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path


def _time_batches(data_yaml: Path, project: Path, pretrained: Path, views_fraction: float, imgsz: int, batch: int,
                  callback=None) -> dict:
    import torch
    from ultralytics import YOLO

    threads_before = torch.get_num_threads()
    yolo = YOLO("yolo11n-seg.yaml", task="segment", verbose=False)
    stamps: list[float] = []
    seen: dict = {}
    yolo.add_callback("on_train_batch_end", lambda tr: stamps.append(time.perf_counter()))
    if callback is not None:
        yolo.add_callback("on_train_start", callback)
    yolo.add_callback("on_train_epoch_start", lambda tr: seen.setdefault("threads", torch.get_num_threads()))
    try:
        yolo.train(data=str(data_yaml), epochs=1, imgsz=imgsz, batch=batch, device="cpu", workers=0, seed=0, amp=False,
                   plots=False, project=str(project), name="run", exist_ok=True, verbose=False, nbs=batch,
                   pretrained=str(pretrained), optimizer="AdamW", lr0=0.0012, fraction=views_fraction, val=False,
                   warmup_epochs=0.3, close_mosaic=0)
    finally:
        torch.set_num_threads(threads_before)
    gaps = [b - a for a, b in zip(stamps, stamps[1:])][1:]
    if len(gaps) < 3:
        raise SystemExit(f"only {len(stamps)} batches: give more --views")
    return {"threads": seen.get("threads"), "batches": len(stamps), "median_s_per_batch": statistics.median(gaps),
            "mean_s_per_batch": statistics.mean(gaps)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True, help="BOP training render (e.g. a fit's OUT/work/render/train).")
    ap.add_argument("--views", type=int, default=64, help="Views trained on in each run.")
    ap.add_argument("--imgsz", type=int, default=576)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--out", default="runs/bench_detector_train.json")
    args = ap.parse_args()

    from flope.dataset import BopDataset
    from flope.detect.teacher import ExactTeacher
    from flope.detect.train import _set_cpu_threads, _ultralytics_weights, cpu_training_threads
    from flope.detect.ultralytics_env import ultralytics_offline
    from flope.detect.yolo_export import export_yolo_seg
    from flope.fit.training import DEFAULT_STUDENT

    ultralytics_offline()
    ds = BopDataset(args.dataset)
    with tempfile.TemporaryDirectory(prefix="flope_bench_det_") as tmp:
        tmp = Path(tmp)
        data_yaml = export_yolo_seg(ds, ExactTeacher(), tmp / "yolo_data", val_fraction=0.05, seed=0)
        pretrained = _ultralytics_weights(DEFAULT_STUDENT, tmp)
        fraction = min(1.0, args.views / max(1, len(ds)))
        base = _time_batches(data_yaml, tmp / "a", pretrained, fraction, args.imgsz, args.batch)
        n = cpu_training_threads()
        flope_run = _time_batches(data_yaml, tmp / "b", pretrained, fraction, args.imgsz, args.batch,
                                  callback=_set_cpu_threads(n))
    ratio = base["median_s_per_batch"] / flope_run["median_s_per_batch"]
    print(f"{'':28s} {'threads':>7s} {'batches':>7s} {'s/batch (median)':>17s} {'mean':>6s}")
    for name, r in (("Ultralytics' own threads", base), ("flope (one per core)", flope_run)):
        print(f"{name:28s} {r['threads']!s:>7s} {r['batches']:7d} {r['median_s_per_batch']:17.2f} {r['mean_s_per_batch']:6.2f}")
    print(f"speed-up: {ratio:.2f}x  (imgsz {args.imgsz}, batch {args.batch}, {args.views} views)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"dataset": str(args.dataset), "imgsz": args.imgsz, "batch": args.batch,
                                          "views": args.views, "ultralytics": base, "flope": flope_run,
                                          "speedup": ratio}, indent=1))


if __name__ == "__main__":
    main()
