"""CLI of the detection stage: a Typer sub-app (``train``, ``eval``, ``teacher-label``), each a
thin layer over one library call. Mounted by ``flope/cli.py`` as ``flope train detector``,
``flope eval detector`` and ``flope detect teacher-label``."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from ..errors import FlopeError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Flower detection: teacher labels, student training, evaluation.")
console = Console(stderr=True)
# NMS IoU thresholds --tune-conf tries (with each score threshold of tune_confidence)
TUNE_IOUS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def _fail(e: Exception) -> None:
    console.print(f"[red]error:[/red] {e}")
    raise typer.Exit(2)


def _teacher(name: str, dino: Optional[str], sam: Optional[str], prompt: str, box_threshold: float,
             text_threshold: float, device: Optional[str]):
    from .train import resolve_teacher
    from .teacher import GroundedSamTeacher

    if name in ("grounded-sam", "grounded_sam"):
        kw = dict(prompt=prompt, box_threshold=box_threshold, text_threshold=text_threshold, device=device)
        if dino:
            kw["dino"] = dino
        if sam:
            kw["sam"] = sam
        return GroundedSamTeacher(**kw)
    return resolve_teacher(name)


@app.command("train")
def train_detector(dataset: Path = typer.Argument(..., help="Training BOP dataset (flope render output)."),
                   out: Path = typer.Option(Path("runs/detector"), help="Output folder (detector.pt, train.json, Ultralytics run)."),
                   teacher: str = typer.Option("exact", help="'exact' (renderer flower-id maps), 'grounded-sam', or a labels folder from teacher-label."),
                   val: Optional[Path] = typer.Option(None, help="Validation BOP dataset (default: a split of DATASET)."),
                   extra: list[Path] = typer.Option([], "--extra", help="More training BOP datasets (e.g. renders of other plants); all their views train. Repeatable."),
                   epochs: int = typer.Option(60), imgsz: int = typer.Option(640), batch: int = typer.Option(16),
                   model: str = typer.Option("yolo11n-seg.yaml", help="Ultralytics model yaml."),
                   pretrained: Optional[Path] = typer.Option(None, help="Weights to start from: a local Ultralytics .pt or a flope detector checkpoint (e.g. the committed student)."),
                   device: Optional[str] = typer.Option(None, help="cpu / cuda / cuda:1; default: CUDA when available."),
                   workers: int = typer.Option(2), seed: int = typer.Option(0),
                   val_fraction: float = typer.Option(0.1, help="Share of DATASET's views kept for validation when --val is not given."),
                   hours: Optional[float] = typer.Option(None, help="Train for this wall time instead of --epochs (Ultralytics 'time')."),
                   close_mosaic: int = typer.Option(10, help="Final epochs without mosaic augmentation."),
                   nbs: Optional[int] = typer.Option(None, help="Ultralytics nominal batch size (gradient accumulation to nbs); default: --batch, one optimizer step per batch."),
                   cache: bool = typer.Option(False, "--cache", help="Keep the resized training images in RAM (Ultralytics cache=ram)."),
                   optimizer: Optional[str] = typer.Option(None, help="Ultralytics optimizer (SGD, AdamW, ...); default 'auto', which picks its own learning rate."),
                   lr0: Optional[float] = typer.Option(None, help="Initial learning rate (needs --optimizer; e.g. a lower one to fine-tune from --pretrained)."),
                   warmup_epochs: Optional[float] = typer.Option(None, help="Ultralytics warm-up epochs (default 3)."),
                   commit: bool = typer.Option(False, "--commit", help="Also copy detector.pt to the committed student path."),
                   overwrite: bool = typer.Option(False, help="Replace an existing OUT/detector.pt.")) -> None:
    """Distil a teacher's labels into a YOLO11n-seg student (Ultralytics, offline)."""
    import shutil

    from .detector import DEFAULT_WEIGHTS
    from .train import train_detector as train

    cmd = "flope " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        p = train(dataset, out, teacher=teacher, val_dataset=val, epochs=epochs, imgsz=imgsz, batch=batch, model=model,
                  pretrained=pretrained, device=device, workers=workers, seed=seed, val_fraction=val_fraction,
                  overwrite=overwrite, command=cmd, close_mosaic=close_mosaic, nbs=nbs, extra_datasets=extra,
                  **({"time": hours} if hours else {}), **({"cache": "ram"} if cache else {}),
                  **({"optimizer": optimizer} if optimizer else {}), **({"lr0": lr0} if lr0 is not None else {}),
                  **({"warmup_epochs": warmup_epochs} if warmup_epochs is not None else {}))
    except FlopeError as e:
        _fail(e)
    console.print(f"wrote {p}")
    if commit:
        DEFAULT_WEIGHTS.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, DEFAULT_WEIGHTS)
        console.print(f"copied to {DEFAULT_WEIGHTS}")


@app.command("train-verifier")
def train_verifier(dataset: Path = typer.Argument(..., help="Training BOP dataset: renders of training plants (views the student did not train on score as the student scores new views; its own renders work too)."),
                   val: Path = typer.Option(..., help="Validation BOP dataset of the TRAINING plant: picks the threshold."),
                   extra: list[Path] = typer.Option([], "--extra", help="More training BOP datasets. Repeatable."),
                   out: Path = typer.Option(Path("runs/verifier/verifier.pt"), help="Verifier checkpoint to write."),
                   weights: Optional[Path] = typer.Option(None, help="Student checkpoint whose candidates are verified (default: the committed student)."),
                   max_views: Optional[int] = typer.Option(None, help="Views used of each training dataset (default: all)."),
                   epochs: int = typer.Option(12), seed: int = typer.Option(0),
                   candidate_conf: float = typer.Option(0.02, help="Student score above which candidates are verified."),
                   center_head: bool = typer.Option(True, "--center-head/--no-center-head", help="Also regress each flower's centre (the projected flower origin) from its crop; the detector then takes its centres from it."),
                   center_weight: float = typer.Option(0.3, help="Weight of the centre loss (smooth L1 in crop pixels) beside the BCE."),
                   relabel: bool = typer.Option(True, "--relabel/--no-relabel", help="With the centre head: relabel the candidates by its centres (success = within 20 px of the flower) and train a second time."),
                   threads: int = typer.Option(2), commit: bool = typer.Option(False, "--commit", help="Also copy to the committed verifier path."),
                   overwrite: bool = typer.Option(False, help="Replace an existing OUT.")) -> None:
    """Train the second-stage verifier on the student's own candidates (flope.detect.verify)."""
    import time

    from rich.progress import Progress

    from ._util import install_stage_checkpoint
    from .detector import FlowerDetector, _file_hash
    from .verify import (FlowerVerifier, VerifierConfig, build_verifier_samples, default_verifier_path, relabel_by_center,
                         save_verifier, train_verifier as train, tune_threshold)

    if out.exists() and not overwrite:
        _fail(FlopeError(f"{out} exists (pass --overwrite to replace it)"))
    cmd = "flope " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        det = FlowerDetector(weights, backend="onnx", threads=threads, verifier=None)
        cfg = VerifierConfig(candidate_conf=candidate_conf, center_head=center_head, center_weight=center_weight)
        t0 = time.perf_counter()
        sets = [dataset, *extra]
        from ._util import open_dataset
        total = sum(min(len(open_dataset(d)), max_views or 10 ** 9) for d in sets)
        with Progress(console=console) as bar:
            task = bar.add_task("student candidates", total=total)
            samples = build_verifier_samples(sets, det, cfg, max_views=max_views, progress=lambda: bar.advance(task))
        console.print(f"{len(samples['Y'])} candidates, {samples['Y'].mean():.1%} successful")
        net = train(samples, cfg, epochs=epochs, seed=seed, threads=threads, log=console.print)
        relabelled = None
        if center_head and relabel:      # success = the head's centre within 20 px, then train again
            samples, relabelled = relabel_by_center(samples, net, cfg)
            console.print(f"relabelled by the centre head: {relabelled['gained']} more successes, "
                          f"{relabelled['lost']} fewer; training again")
            net = train(samples, cfg, epochs=epochs, seed=seed, threads=threads, log=console.print)
        ver = FlowerVerifier(net, cfg)
        with Progress(console=console) as bar:
            task = bar.add_task("threshold on validation", total=len(open_dataset(val)))
            t = tune_threshold(val, det, ver, progress=lambda: bar.advance(task))
        for th, r in t["by_threshold"].items():
            print(f"threshold {th:.2f}: success {r['success_rate']:.1%}  precision {r['precision']:.1%}  F1 {r['f1']:.3f}")
        so = t["student_only"]
        print(f"student alone (score > {det.conf:.2f}): success {so['success_rate']:.1%}  precision {so['precision']:.1%}  F1 {so['f1']:.3f}")
        cfg.threshold = float(t["best_threshold"])
        meta = {"detector_file_hash": _file_hash(det.weights), "detector": str(det.weights.name), "command": cmd,
                "samples": int(len(samples["Y"])), "positive_fraction": float(samples["Y"].mean()), "epochs": epochs,
                "relabelled_by_center": relabelled,
                "threshold_chosen_by": f"detection F1 on {val} ({t['views']} views)", "validation": t,
                "train_seconds": round(time.perf_counter() - t0, 1)}
        save_verifier(net, cfg, out, meta)
    except FlopeError as e:
        _fail(e)
    console.print(f"threshold {cfg.threshold:.2f}; wrote {out}")
    if commit:
        dst = default_verifier_path()
        install_stage_checkpoint(out, dst)
        console.print(f"copied to {dst} (and its ONNX twin)")


@app.command("train-masknet")
def train_masknet(dataset: Path = typer.Argument(..., help="Training BOP dataset: renders of training plants."),
                  val: Path = typer.Option(..., help="Validation BOP dataset of the TRAINING plant: the crop DICE reported per epoch."),
                  extra: list[Path] = typer.Option([], "--extra", help="More training BOP datasets. Repeatable."),
                  out: Path = typer.Option(Path("runs/masknet/masknet.pt"), help="Mask-net checkpoint to write."),
                  weights: Optional[Path] = typer.Option(None, help="Student checkpoint whose detections it redraws (default: the committed student, with its verifier)."),
                  max_views: Optional[int] = typer.Option(None, help="Views used of each training dataset (default: all)."),
                  max_samples: Optional[int] = typer.Option(None, help="Train on a random subset of this many detections."),
                  epochs: int = typer.Option(8), seed: int = typer.Option(0),
                  input_mask: str = typer.Option("raw", help="The detector's mask the net sees: raw (the network's; the net replaces the guided filter) or refined (after the filter)."),
                  width: int = typer.Option(12, help="Width of the U-Net's first level."),
                  threads: int = typer.Option(2), commit: bool = typer.Option(False, "--commit", help="Also copy to the committed mask-net path."),
                  overwrite: bool = typer.Option(False, help="Replace an existing OUT.")) -> None:
    """Train the second-stage mask net on the student's kept detections (flope.detect.mask_net)."""
    import time

    import numpy as np
    import torch
    from rich.progress import Progress

    from ._util import install_stage_checkpoint, open_dataset
    from .detector import FlowerDetector, _file_hash
    from .mask_net import (MaskNetConfig, build_mask_samples, crop_dice, default_mask_net_path, input_dice,
                           save_mask_net, train_mask_net)

    if out.exists() and not overwrite:
        _fail(FlopeError(f"{out} exists (pass --overwrite to replace it)"))
    cmd = "flope " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        torch.set_num_threads(threads)
        det = FlowerDetector(weights, backend="onnx", threads=threads, mask_net=None)
        cfg = MaskNetConfig(input_mask=input_mask, width=width)
        t0 = time.perf_counter()
        sets = [dataset, *extra]
        total = sum(min(len(open_dataset(d)), max_views or 10 ** 9) for d in sets)
        with Progress(console=console) as bar:
            task = bar.add_task("student detections", total=total)
            samples = build_mask_samples(sets, det, cfg, max_views=max_views, progress=lambda: bar.advance(task))
            task = bar.add_task("validation detections", total=len(open_dataset(val)))
            vs = build_mask_samples([val], det, cfg, progress=lambda: bar.advance(task))
        n_all = len(samples["X"])
        if max_samples is not None and n_all > max_samples:
            pick = np.random.default_rng(seed).choice(n_all, int(max_samples), replace=False)
            samples = {k: v[pick] for k, v in samples.items()}
        console.print(f"{len(samples['X'])} training detections (of {n_all}), {len(vs['X'])} validation")
        net, hist = train_mask_net(samples, cfg, epochs=epochs, seed=seed, val=vs, log=console.print)
        meta = {"detector_file_hash": _file_hash(det.weights), "detector": str(det.weights.name), "command": cmd,
                "samples": int(len(samples["X"])), "epochs": epochs, "history": hist,
                "validation": {"dataset": str(val), "crop_dice": crop_dice(net, vs, cfg), "crop_dice_input": input_dice(vs, cfg)},
                "train_seconds": round(time.perf_counter() - t0, 1)}
        save_mask_net(net, cfg, out, meta)
    except FlopeError as e:
        _fail(e)
    console.print(f"validation crop DICE {meta['validation']['crop_dice']:.3f} (its input masks "
                  f"{meta['validation']['crop_dice_input']:.3f}); wrote {out}")
    if commit:
        dst = default_mask_net_path()
        install_stage_checkpoint(out, dst)
        console.print(f"copied to {dst} (and its ONNX twin)")


@app.command("eval")
def eval_detector(dataset: Path = typer.Argument(..., help="Held-out BOP dataset."),
                  weights: Optional[Path] = typer.Option(None, help="Student checkpoint (default: the committed student)."),
                  backend: str = typer.Option("onnx", help="torch | onnx | openvino"),
                  imgsz: Optional[int] = typer.Option(None, help="Student input long side (default: training imgsz)."),
                  conf: Optional[float] = typer.Option(None, help="Score threshold (default: the checkpoint's, else 0.25)."), teacher: List[str] = typer.Option(["exact"], help="Teacher(s) to evaluate beside the student: exact, grounded-sam or a labels folder. The first is the DICE reference."),
                  dino: Optional[str] = typer.Option(None), sam: Optional[str] = typer.Option(None),
                  min_visib: float = typer.Option(0.3, help="True flowers: visib_fract at least this..."),
                  min_px: int = typer.Option(30, help="...and at least this many visible pixels (centre inside the image)."),
                  success_px: float = typer.Option(20.0), max_views: Optional[int] = typer.Option(None),
                  centers: bool = typer.Option(False, "--centers", help="Also compare the 2D-centre methods on the exact masks."),
                  device: Optional[str] = typer.Option(None), threads: Optional[int] = typer.Option(None),
                  json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON here."),
                  mask_refine: bool = typer.Option(True, "--mask-refine/--raw-masks", help="Refine the student's masks with the guided filter (default) or keep the network's."),
                  compare_raw: bool = typer.Option(False, "--compare-raw", help="Also evaluate the student with its raw network masks (same run)."),
                  verify: bool = typer.Option(True, "--verifier/--no-verifier", help="Rescore the student's candidates with the committed verifier (default, when it matches the student)."),
                  compare_verifier: bool = typer.Option(False, "--compare-verifier", help="Also evaluate the student alone, without the verifier (same run)."),
                  use_mask_net: bool = typer.Option(True, "--mask-net/--no-mask-net", help="Redraw the kept flowers' masks with the committed mask net (default, when it matches the student)."),
                  compare_mask_net: bool = typer.Option(False, "--compare-mask-net", help="Also evaluate the student without the mask net (the guided filter's masks; same run)."),
                  tune_conf: bool = typer.Option(False, "--tune-conf", help="Instead: pick the student's own score and NMS IoU thresholds (verifier off) by detection F1 on DATASET (a validation render of the TRAINING plant) and store them in the checkpoint.")) -> None:
    """Teacher(s) and student side by side on a held-out dataset: table + JSON."""
    from ..io_utils import write_text_atomic
    from .detector import FlowerDetector
    from .evaluate import VisibilityRule, compare_center_methods, detector_fn, dumps, evaluate_detectors, format_report

    try:
        det = FlowerDetector(weights, backend=backend, imgsz=imgsz, conf=conf, device=device, threads=threads,
                             mask_refine=mask_refine, verifier=None if (tune_conf or not verify) else "auto",
                             mask_net="auto" if (use_mask_net and not tune_conf) else None)
        if tune_conf:
            from .evaluate import set_checkpoint_conf, tune_confidence

            rule = VisibilityRule(min_visib_fract=min_visib, min_px=min_px)
            t = tune_confidence(dataset, det, ious=TUNE_IOUS, rule=rule, success_px=success_px, max_views=max_views)
            for iou, by in t["by_iou"].items():
                for c, r in by.items():
                    print(f"NMS IoU {iou:.2f}  conf {c:.2f}: success {r['success_rate']:.1%}  precision {r['precision']:.1%}  "
                          f"F1 {r['f1']:.3f}  error {r['detection_error_px']:.2f} px")
            set_checkpoint_conf(det.weights, t["best_conf"], f"flope eval detector {dataset} --tune-conf (F1 over {t['views']} views)",
                                iou=t["best_iou"])
            console.print(f"best conf {t['best_conf']:.2f}, NMS IoU {t['best_iou']:.2f}: stored in {det.weights}")
            return
        models = {}
        for t in teacher:
            tt = _teacher(t, dino, sam, "white flower", 0.3, 0.3, device)
            models[f"teacher:{getattr(tt, 'name', t)}"] = tt.label
        models[f"student:{det.backend_name}@{det.imgsz}" + (" + verifier" if det.verifier is not None else "")
               + (" + mask net" if det.mask_net is not None else "")] = detector_fn(det)
        if compare_verifier and det.verifier is not None:
            alone = FlowerDetector(weights, backend=backend, imgsz=imgsz, conf=conf, device=device, threads=threads,
                                   mask_refine=mask_refine, verifier=None, mask_net=None)
            models[f"student:{alone.backend_name}@{alone.imgsz} alone"] = detector_fn(alone)
        if compare_mask_net and det.mask_net is not None:
            nomn = FlowerDetector(weights, backend=backend, imgsz=imgsz, conf=conf, device=device, threads=threads,
                                  mask_refine=mask_refine, verifier=det.verifier, mask_net=None)
            models[f"student:{nomn.backend_name}@{nomn.imgsz}" + (" + verifier" if nomn.verifier is not None else "")
                   + ", guided-filter masks"] = detector_fn(nomn)
        if compare_raw and mask_refine:
            raw = FlowerDetector(weights, backend=backend, imgsz=imgsz, conf=conf, device=device, threads=threads,
                                 mask_refine=False, verifier=det.verifier, mask_net=None)
            models[f"student:{raw.backend_name}@{raw.imgsz} raw masks"] = detector_fn(raw)
        rule = VisibilityRule(min_visib_fract=min_visib, min_px=min_px)
        report = evaluate_detectors(dataset, models, reference=next(iter(models)), rule=rule, success_px=success_px,
                                    max_views=max_views)
        if centers:
            report["center_methods"] = compare_center_methods(dataset, rule, max_views)
    except FlopeError as e:
        _fail(e)
    print(format_report(report))
    if centers:
        for m, r in report["center_methods"]["methods"].items():
            print(f"centre by {m:9s}: mean {r['mean_px']:.2f} px, median {r['median_px']:.2f}, p95 {r['p95_px']:.2f}, <=20 px {r['within_20px']:.2%}")
    if json_out:
        write_text_atomic(json_out, dumps(report) + "\n")
        console.print(f"wrote {json_out}")


@app.command("teacher-label")
def teacher_label(dataset: Path = typer.Argument(..., help="BOP dataset to label."),
                  out: Path = typer.Option(..., help="Labels folder to write."),
                  teacher: str = typer.Option("exact", help="exact | grounded-sam"),
                  dino: Optional[str] = typer.Option(None, help="Grounding DINO id or local folder (default IDEA-Research/grounding-dino-tiny)."),
                  sam: Optional[str] = typer.Option(None, help="SAM id or local folder (default facebook/sam-vit-huge)."),
                  prompt: str = typer.Option("white flower"), box_threshold: float = typer.Option(0.3),
                  text_threshold: float = typer.Option(0.3), device: Optional[str] = typer.Option(None),
                  quality: bool = typer.Option(True, help="Print the quality report against the exact labels."),
                  overwrite: bool = typer.Option(False)) -> None:
    """Label every view with a teacher (boxes, scores, centres, instance masks)."""
    from .teacher import format_quality, label_dataset, teacher_quality

    try:
        t = _teacher(teacher, dino, sam, prompt, box_threshold, text_threshold, device)
        labels = label_dataset(dataset, t, out, overwrite=overwrite)
        console.print(f"wrote {out} ({len(labels.im_ids)} views)")
        if quality:
            print(format_quality(teacher_quality(dataset, labels)))
    except FlopeError as e:
        _fail(e)


if __name__ == "__main__":  # python -m flope.detect.cli ... (before the lead mounts it under `flope`)
    app()
