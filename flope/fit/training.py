"""The training stages of a fit, each one library call of :mod:`flope.detect` / :mod:`flope.pose`
on the renders of the render stage, writing under ``OUT/work/<stage>/``.

An interrupted training stage starts again from its beginning: its folder is removed first
(the renders and the earlier stages' files stay). Each returns (the files to record, its result,
a one-line key figure).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from ..errors import TooFewSamplesError
from ..io_utils import atomic_path, read_json
from ..models import DEFAULT_MODELS_DIR
from .renders import set_folder

DEFAULT_STUDENT = DEFAULT_MODELS_DIR / "flower-yolo11n-seg.pt"
DEFAULT_POSENET = DEFAULT_MODELS_DIR / "posenet.pt"


def fresh_dir(path: Path) -> Path:
    """An empty stage folder (what an interrupted run left there is removed)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def copy_file(src: Path, dst: Path) -> Path:
    with atomic_path(dst, suffix=dst.suffix) as tmp:
        shutil.copyfile(src, tmp)
    return dst


def tuned_detector(run) -> Path:
    """The student with its tuned thresholds (what the second stages and PoseNet build on): the
    fitted one, or the committed one re-tuned when that scored higher on the validation render."""
    return run.state.work / "tune" / "detector.pt"


def kept_second_stages(run) -> dict:
    """Which second stages the folder keeps: each only when it beat going without it on the
    validation render (the verifier's detection F1 above the student alone's; the mask net's crop
    DICE above that of its input masks)."""
    v, m = run.state.record("verifier")["result"], run.state.record("mask_net")["result"]
    better = lambda a, b: a is not None and b is not None and a > b  # noqa: E731
    return {"verifier": better(v.get("f1"), v.get("student_alone_f1")),
            "mask_net": better(m.get("crop_dice"), m.get("crop_dice_input"))}


def _rnd(x, nd: int = 4):
    import math

    return round(float(x), nd) if isinstance(x, (int, float)) and math.isfinite(float(x)) else None


# ----------------------------------------------------------------------------- detector
def _epochs_done(results_csv: Path) -> int:
    if not results_csv.is_file():
        return 0
    return max(0, len(results_csv.read_text().strip().splitlines()) - 1)


def _amp(run):
    """Ultralytics' ``amp``: off on CPU; on CUDA bfloat16 where the GPU has it (it needs no AMP
    check, which would try to download a model), else fp16 (``True``)."""
    if run.device != "cuda" or not run.config.detector.amp:
        return False
    import torch

    return "bf16" if torch.cuda.is_bf16_supported() else True


def run_detector(run, planned_s: float):
    from ..detect.train import train_detector

    d = run.config.detector
    out = fresh_dir(run.state.work / "detector")
    cuda = run.device == "cuda"
    extra = {}
    if d.epochs is None:        # Ultralytics re-estimates the epochs from the first one's time
        extra["time"] = max(1.0 / 60, planned_s * d.train_fraction_of_budget / 3600.0)
        epochs = 300
    else:
        epochs = d.epochs
    if d.cache:
        extra["cache"] = "ram"
    results_csv = out / "ultralytics" / "results.csv"
    run.progress.timed("train the student detector", planned_s,
                       status=lambda: f"(epoch {_epochs_done(results_csv) + 1})")
    weights = train_detector(
        set_folder(run.state.work, "train"), out, teacher="exact", val_dataset=set_folder(run.state.work, "val"),
        epochs=epochs, imgsz=d.imgsz, batch=d.batch or (32 if cuda else 8), pretrained=d.start_from or DEFAULT_STUDENT,
        device="cuda" if cuda else "cpu", workers=d.loader_workers if d.loader_workers >= 0 else (8 if cuda else 2),
        seed=run.config.seed, threads=run.threads, overwrite=True, command=run.command, optimizer=d.optimizer, lr0=d.lr,
        warmup_epochs=d.warmup_epochs, close_mosaic=d.close_mosaic, amp=_amp(run), **extra)
    tj = read_json(out / "train.json")
    vm = tj.get("val_metrics") or {}
    n = _epochs_done(results_csv)
    result = {"epochs": n, "imgsz": d.imgsz, "amp": str(_amp(run)), "time_h": _rnd(extra.get("time")),
              "seconds_train": tj.get("seconds_train"), "started_from": str(d.start_from or DEFAULT_STUDENT),
              "val_mask_map50": _rnd(vm.get("metrics/mAP50(M)")), "val_box_map50": _rnd(vm.get("metrics/mAP50(B)"))}
    key = f"{n} epoch(s) at imgsz {d.imgsz}; val mask mAP50 {result['val_mask_map50']}"
    return [weights, out / "train.json"], result, key


# ----------------------------------------------------------------------------- thresholds
def tune_sizes(run) -> list[int]:
    """The inference sizes the tune stage tries: the training size and ``imgsz_steps`` larger
    ones, ``imgsz_step`` px apart (a student trained with scale augmentation finds flowers that
    cover few pixels better on a larger input, at a cost in speed)."""
    t, d = run.config.tune, run.config.detector
    return [d.imgsz + k * t.imgsz_step for k in range(t.imgsz_steps + 1)]


def pick_size(by_imgsz: dict[int, dict], margin: float) -> int:
    """The smallest size whose validation F1 is within ``margin`` of the best one's."""
    best = max(r["f1"] for r in by_imgsz.values())
    return min(s for s, r in by_imgsz.items() if r["f1"] >= best - margin)


def detect_ms(weights: Path, dataset: Path, threads: int, views: int = 8) -> float:
    """Median milliseconds of one ``detect`` (network, NMS, masks) of the checkpoint ``weights``
    at its stored input size on the first ``views`` views of ``dataset``, after one warm-up."""
    from ..dataset import BopDataset
    from ..detect.detector import FlowerDetector

    det = FlowerDetector(weights, backend="onnx", threads=threads, verifier=None, mask_net=None)
    ds = BopDataset(dataset)
    rgbs = [ds[i].rgb for i in range(min(len(ds), views))]
    det.detect(rgbs[0])
    ms = []
    for rgb in rgbs:
        t0 = time.perf_counter()
        det.detect(rgb)
        ms.append(1000 * (time.perf_counter() - t0))
    return float(sorted(ms)[len(ms) // 2])


def _tune_at(run, weights: Path, imgsz: int | None) -> tuple[dict, dict]:
    from ..detect.workflows import tune_student_thresholds

    val = set_folder(run.state.work, "val")
    t = tune_student_thresholds(val, weights, backend="onnx", threads=run.threads,
                                max_views=run.config.tune.max_views, imgsz=imgsz)
    best = t["by_iou"][t["best_iou"]][t["best_conf"]]
    return t, {"f1": _rnd(best["f1"]), "success_pct": _rnd(100 * best["success_rate"], 2),
               "precision_pct": _rnd(100 * best["precision"], 2), "conf": _rnd(t["best_conf"]),
               "iou": _rnd(t["best_iou"]), "detect_ms": _rnd(detect_ms(weights, val, run.threads), 1)}


def run_tune(run, planned_s: float):
    from ..detect.checkpoint import load_checkpoint

    out = fresh_dir(run.state.work / "tune")
    sizes = tune_sizes(run)
    run.progress.timed(f"input size ({', '.join(map(str, sizes))} px) and score / NMS thresholds on the "
                       "validation render", planned_s)
    # the fitted student at each size and, as the baseline it must beat, the committed one at its own
    by_imgsz, views = {}, None
    for s in sizes:
        t, by_imgsz[s] = _tune_at(run, copy_file(run.state.work / "detector" / "detector.pt", out / f"fit-{s}.pt"), s)
        views = t.get("views")
        run.progress.log(f"  tune at {s} px: val F1 {by_imgsz[s]['f1']:.3f} (success {by_imgsz[s]['success_pct']:.1f} %, "
                         f"precision {by_imgsz[s]['precision_pct']:.1f} %), detection {by_imgsz[s]['detect_ms']:.0f} ms per view")
    size = pick_size(by_imgsz, run.config.tune.imgsz_f1_margin)
    _, committed = _tune_at(run, copy_file(DEFAULT_STUDENT, out / "committed.pt"), None)
    chosen = "fit" if by_imgsz[size]["f1"] >= committed["f1"] else "committed"
    best = by_imgsz[size] if chosen == "fit" else committed
    final = copy_file(out / (f"fit-{size}.pt" if chosen == "fit" else "committed.pt"), out / "detector.pt")
    imgsz = int(load_checkpoint(final)["meta"].get("imgsz", size))
    result = {**{k: best[k] for k in ("conf", "iou", "f1", "success_pct", "precision_pct")}, "imgsz": imgsz,
              "train_imgsz": run.config.detector.imgsz, "by_imgsz": {str(s): r for s, r in by_imgsz.items()},
              "views": views, "chosen": chosen, "fit_f1": by_imgsz[size]["f1"], "committed_f1": committed["f1"]}
    key = (f"val F1 {result['f1']:.3f} (success {result['success_pct']:.1f} %, precision "
           f"{result['precision_pct']:.1f} %) at {imgsz} px, score {result['conf']:.2f}, NMS IoU {result['iou']:.2f}; "
           f"kept the {chosen} student (fit {result['fit_f1']:.3f}, committed {result['committed_f1']:.3f})")
    return [final], result, key


# ----------------------------------------------------------------------------- second stages
def _not_trained(run, name: str, e: Exception):
    """A second stage the training render cannot teach (the student found no flower there, or
    nothing else): no network, its figures None, so the folder goes without it."""
    run.progress.log(f"{name}: not trained ({e}); the model folder goes without it")
    return [], {"not_trained": str(e)}, f"not trained: {e}"


def run_verifier(run, planned_s: float):
    from ..detect.workflows import fit_verifier

    v = run.config.verifier
    out = fresh_dir(run.state.work / "verifier")
    try:
        r = fit_verifier(set_folder(run.state.work, "train"), set_folder(run.state.work, "val"), out,
                         detector_weights=tuned_detector(run), max_views=v.max_views, epochs=v.epochs,
                         seed=run.config.seed, candidate_conf=v.candidate_conf, threads=run.threads, overwrite=True,
                         command=run.command, log=run.progress.log, progress=run.progress.task)
    except TooFewSamplesError as e:
        return _not_trained(run, "verifier", e)
    at = r["validation"]["by_threshold"][r["threshold"]]
    alone = r["validation"]["student_only"]
    result = {"threshold": _rnd(r["threshold"]), "f1": _rnd(at["f1"]), "success_pct": _rnd(100 * at["success_rate"], 2),
              "precision_pct": _rnd(100 * at["precision"], 2), "student_alone_f1": _rnd(alone["f1"]),
              "samples": r["samples"], "positive_fraction": _rnd(r["positive_fraction"])}
    key = f"threshold {result['threshold']:.2f}: val F1 {result['f1']:.3f} (student alone {result['student_alone_f1']:.3f})"
    files = [Path(r["path"])] + [p for p in [Path(r["path"]).with_suffix(".onnx")] if p.is_file()]
    return files, result, key


def run_mask_net(run, planned_s: float):
    from ..detect.workflows import fit_mask_net

    m = run.config.mask_net
    out = fresh_dir(run.state.work / "masknet")
    try:
        r = fit_mask_net(set_folder(run.state.work, "train"), set_folder(run.state.work, "val"), out,
                         detector_weights=tuned_detector(run), max_views=m.max_views, max_samples=m.max_samples,
                         epochs=m.epochs, seed=run.config.seed, threads=run.threads, overwrite=True,
                         command=run.command, log=run.progress.log, progress=run.progress.task)
    except TooFewSamplesError as e:
        return _not_trained(run, "mask net", e)
    v = r["validation"]
    result = {"crop_dice": _rnd(v["crop_dice"]), "crop_dice_input": _rnd(v["crop_dice_input"]), "samples": r["samples"],
              "validation_samples": r["validation_samples"]}
    key = f"val crop DICE {result['crop_dice']} (its input masks {result['crop_dice_input']})"
    files = [Path(r["path"])] + [p for p in [Path(r["path"]).with_suffix(".onnx")] if p.is_file()]
    return files, result, key


# ----------------------------------------------------------------------------- PoseNet
def run_posenet(run, planned_s: float):
    from ..pose.data import AugmentConfig
    from ..pose.model import PoseNetConfig
    from ..pose.train import TrainConfig, train_posenet

    p = run.config.posenet
    start = Path(p.start_from or DEFAULT_POSENET)
    side = start.with_suffix(".json")
    model_cfg = PoseNetConfig.from_json((read_json(side) or {}).get("model"), side)
    out = fresh_dir(run.state.work / "posenet")
    minutes = max(0.2, planned_s * p.train_fraction_of_budget / 60.0)
    tc = TrainConfig(model=model_cfg, aug=AugmentConfig(mask_jitter_px=p.mask_jitter_px, mask_warp_prob=p.mask_warp_prob,
                                                        mask_warp_px=p.mask_warp_px),
                     epochs=p.epochs, batch_size=p.batch, lr=p.lr, seed=run.config.seed, threads=run.threads,
                     max_minutes=minutes, epochs_to_fit_minutes=True, pretrained_path=str(start), mask_source=p.masks,
                     detector_weights=str(tuned_detector(run)))
    run.progress.timed("train PoseNet", planned_s)
    t0 = time.perf_counter()
    rep = train_posenet(set_folder(run.state.work, "train"), out, tc, val_dataset=set_folder(run.state.work, "val"),
                        cache_dir=run.state.work / "posenet_cache", device=run.device, command=run.command,
                        log=run.progress.log)
    v = rep.get("val") or {}
    result = {"rot_mean_deg": _rnd(v.get("rot_mean_deg"), 3), "rot_median_deg": _rnd(v.get("rot_median_deg"), 3),
              "val_crops": v.get("n"), "train_crops": rep.get("n_train_crops"), "epochs": len(rep.get("history", [])),
              "stopped_early": bool(rep.get("stopped_early")), "max_minutes": round(minutes, 2),
              "started_from": str(start), "seconds": round(time.perf_counter() - t0, 1)}
    key = (f"val rotation error {result['rot_mean_deg']}° mean, {result['rot_median_deg']}° median "
           f"({result['val_crops']} crops, {result['epochs']} epoch(s))")
    files = [out / f"posenet.{x}" for x in ("pt", "json", "onnx") if (out / f"posenet.{x}").is_file()]
    return files, result, key
