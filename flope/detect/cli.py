"""Commands of the detection stage, mounted by ``flope/cli.py``: ``flope train detector``,
``flope train verifier``, ``flope train masknet``, ``flope eval detector`` and ``flope detect
teacher-label``. Each parses its options, shows progress and prints; the work is one library
call (:mod:`flope.detect.train`, :mod:`flope.detect.workflows`, :mod:`flope.detect.teacher`).
Training writes into ``--out`` only."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .._cli_errors import command_line, reports_errors

console = Console(stderr=True)

_VERIFIER_HELP = ("Verifier that rescores the student's candidates: auto (the committed one when it was trained "
                  "for the student), none, or a checkpoint (e.g. OUT/verifier.pt of `flope train verifier`).")
_MASK_NET_HELP = ("Mask net that redraws the kept flowers' masks: auto (the committed one when it matches the "
                  "student), none, or a checkpoint (e.g. OUT/masknet.pt of `flope train masknet`).")


def _teacher_factory(dino: Optional[str], sam: Optional[str], prompt: str = "white flower",
                     box_threshold: float = 0.3, text_threshold: float = 0.3, device: Optional[str] = None):
    """name -> teacher: Grounded-SAM with these settings, else :func:`flope.detect.train.resolve_teacher`."""
    def make(name: str):
        from .train import resolve_teacher

        if name in ("grounded-sam", "grounded_sam"):
            from .teacher import GroundedSamTeacher

            kw = dict(prompt=prompt, box_threshold=box_threshold, text_threshold=text_threshold, device=device)
            if dino:
                kw["dino"] = dino
            if sam:
                kw["sam"] = sam
            return GroundedSamTeacher(**kw)
        return resolve_teacher(name)

    return make


def _progress_factory(bar):
    """A rich Progress -> the ``progress(label, total) -> tick`` factory of :mod:`.workflows`."""
    def factory(label: str, total: int):
        task = bar.add_task(label, total=total)
        return lambda: bar.advance(task)

    return factory


@reports_errors
def train_detector(dataset: Path = typer.Argument(..., help="Training BOP dataset (flope render output)."),
                   out: Path = typer.Option(Path("runs/detector"), help="Output folder (detector.pt, train.json, Ultralytics run)."),
                   teacher: str = typer.Option("exact", help="'exact' (renderer flower-id maps), 'grounded-sam', or a labels folder from teacher-label."),
                   val: Optional[Path] = typer.Option(None, help="Validation BOP dataset (default: a split of DATASET)."),
                   extra: List[Path] = typer.Option([], "--extra", help="More training BOP datasets (e.g. renders of other plants); all their views train. Repeatable."),
                   epochs: int = typer.Option(60), imgsz: int = typer.Option(640), batch: int = typer.Option(16),
                   model: str = typer.Option("yolo11n-seg.yaml", help="Ultralytics model yaml."),
                   pretrained: Optional[Path] = typer.Option(None, help="Weights to start from: a local Ultralytics .pt or a flope detector checkpoint (e.g. the committed student)."),
                   device: Optional[str] = typer.Option(None, help="cpu / cuda / cuda:1; default: CUDA when available."),
                   workers: int = typer.Option(2, help="Data-loader processes (on CUDA; Ultralytics loads in its main process on the CPU)."), seed: int = typer.Option(0),
                   threads: Optional[int] = typer.Option(None, help="Torch threads when training on the CPU (default: one per core, at most 8)."),
                   val_fraction: float = typer.Option(0.1, help="Share of DATASET's views kept for validation when --val is not given."),
                   hours: Optional[float] = typer.Option(None, help="Train for this wall time (h) instead of --epochs."),
                   close_mosaic: int = typer.Option(10, help="Final epochs without mosaic augmentation."),
                   nbs: Optional[int] = typer.Option(None, help="Ultralytics nominal batch size (gradient accumulation to nbs); default: --batch, one optimizer step per batch."),
                   cache: bool = typer.Option(False, "--cache", help="Keep the resized training images in RAM (Ultralytics cache=ram)."),
                   optimizer: Optional[str] = typer.Option(None, help="Ultralytics optimizer (SGD, AdamW, ...); default 'auto', which picks its own learning rate."),
                   lr: Optional[float] = typer.Option(None, help="Initial learning rate (Ultralytics lr0; needs --optimizer)."),
                   warmup_epochs: Optional[float] = typer.Option(None, help="Ultralytics warm-up epochs (default 3)."),
                   overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT/detector.pt.")) -> None:
    """Distil a teacher's labels into a YOLO11n-seg student (Ultralytics, offline): OUT/detector.pt."""
    from .train import train_detector as train

    p = train(dataset, out, teacher=teacher, val_dataset=val, epochs=epochs, imgsz=imgsz, batch=batch, model=model,
              pretrained=pretrained, device=device, workers=workers, seed=seed, threads=threads, val_fraction=val_fraction,
              overwrite=overwrite, command=command_line(), close_mosaic=close_mosaic, nbs=nbs, extra_datasets=extra,
              **({"time": hours} if hours else {}), **({"cache": "ram"} if cache else {}),
              **({"optimizer": optimizer} if optimizer else {}), **({"lr0": lr} if lr is not None else {}),
              **({"warmup_epochs": warmup_epochs} if warmup_epochs is not None else {}))
    console.print(f"wrote {p}")


@reports_errors
def train_verifier(dataset: Path = typer.Argument(..., help="Training BOP dataset: renders of training plants (views the student did not train on score as the student scores new views; its own renders work too)."),
                   val: Path = typer.Option(..., help="Validation BOP dataset of the TRAINING plant: picks the threshold."),
                   extra: List[Path] = typer.Option([], "--extra", help="More training BOP datasets. Repeatable."),
                   out: Path = typer.Option(Path("runs/verifier"), help="Output folder (verifier.pt and its ONNX twin)."),
                   detector: Optional[Path] = typer.Option(None, help="Student detector checkpoint whose candidates are verified (default: the committed student)."),
                   max_views: Optional[int] = typer.Option(None, help="Views used of each training dataset (default: all)."),
                   epochs: int = typer.Option(12), seed: int = typer.Option(0),
                   candidate_conf: float = typer.Option(0.02, help="Student score above which candidates are verified."),
                   center_head: bool = typer.Option(True, "--center-head/--no-center-head", help="Also regress each flower's centre (the projected flower origin) from its crop; the detector then takes its centres from it."),
                   center_weight: float = typer.Option(0.3, help="Weight of the centre loss (smooth L1 in crop pixels) beside the BCE."),
                   relabel: bool = typer.Option(True, "--relabel/--no-relabel", help="With the centre head: relabel the candidates by its centres (success = within 20 px of the flower) and train a second time."),
                   threads: int = typer.Option(2, help="CPU threads per network."),
                   overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT/verifier.pt.")) -> None:
    """Train the second-stage verifier on the student's own candidates: OUT/verifier.pt."""
    from rich.progress import Progress

    from .workflows import fit_verifier

    with Progress(console=console) as bar:
        r = fit_verifier(dataset, val, out, extra=extra, detector_weights=detector, max_views=max_views, epochs=epochs,
                         seed=seed, candidate_conf=candidate_conf, center_head=center_head,
                         center_weight=center_weight, relabel=relabel, threads=threads, overwrite=overwrite,
                         command=command_line(), log=console.print, progress=_progress_factory(bar))
    t = r["validation"]
    for th, m in t["by_threshold"].items():
        print(f"threshold {th:.2f}: success {m['success_rate']:.1%}  precision {m['precision']:.1%}  F1 {m['f1']:.3f}")
    so = t["student_only"]
    print(f"student alone (score > {r['student_conf']:.2f}): success {so['success_rate']:.1%}  "
          f"precision {so['precision']:.1%}  F1 {so['f1']:.3f}")
    console.print(f"threshold {r['threshold']:.2f}; wrote {r['path']}")


@reports_errors
def train_masknet(dataset: Path = typer.Argument(..., help="Training BOP dataset: renders of training plants."),
                  val: Path = typer.Option(..., help="Validation BOP dataset of the TRAINING plant: the crop DICE reported per epoch."),
                  extra: List[Path] = typer.Option([], "--extra", help="More training BOP datasets. Repeatable."),
                  out: Path = typer.Option(Path("runs/masknet"), help="Output folder (masknet.pt and its ONNX twin)."),
                  detector: Optional[Path] = typer.Option(None, help="Student detector checkpoint whose detections it redraws (default: the committed student, with its verifier)."),
                  max_views: Optional[int] = typer.Option(None, help="Views used of each training dataset (default: all)."),
                  max_samples: Optional[int] = typer.Option(None, help="Train on a random subset of this many detections."),
                  epochs: int = typer.Option(8), seed: int = typer.Option(0),
                  input_mask: str = typer.Option("raw", help="The detector's mask the net sees: raw (the network's; the net replaces the guided filter) or refined (after the filter)."),
                  net_width: int = typer.Option(12, help="Channels of the U-Net's first level."),
                  threads: int = typer.Option(2, help="CPU threads per network."),
                  overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT/masknet.pt.")) -> None:
    """Train the second-stage mask net on the student's kept detections: OUT/masknet.pt."""
    from rich.progress import Progress

    from .workflows import fit_mask_net

    with Progress(console=console) as bar:
        r = fit_mask_net(dataset, val, out, extra=extra, detector_weights=detector, max_views=max_views,
                         max_samples=max_samples, epochs=epochs, seed=seed, input_mask=input_mask,
                         net_width=net_width, threads=threads, overwrite=overwrite, command=command_line(),
                         log=console.print, progress=_progress_factory(bar))
    v = r["validation"]
    console.print(f"validation crop DICE {v['crop_dice']:.3f} (its input masks {v['crop_dice_input']:.3f}); "
                  f"wrote {r['path']}")


@reports_errors
def eval_detector(dataset: Path = typer.Argument(..., help="Held-out BOP dataset (with --tune-conf: a validation render of the TRAINING plant)."),
                  weights: Optional[Path] = typer.Option(None, help="Student detector checkpoint (default: the committed student)."),
                  models: Optional[Path] = typer.Option(None, "--models", help="Model folder (models.json): its student, verifier and mask net (unless --weights / --verifier / --mask-net say otherwise)."),
                  out: Optional[Path] = typer.Option(None, help="Folder for the report (OUT/detector_eval.json)."),
                  backend: str = typer.Option("onnx", help="torch | onnx | openvino"),
                  imgsz: Optional[int] = typer.Option(None, help="Student input long side (default: training imgsz)."),
                  conf: Optional[float] = typer.Option(None, help="Score threshold (default: the checkpoint's, else 0.25)."),
                  teacher: List[str] = typer.Option(["exact"], help="Teacher(s) to evaluate beside the student: exact, grounded-sam or a labels folder. The first is the DICE reference."),
                  dino: Optional[str] = typer.Option(None, help="Grounding DINO id or local folder (grounded-sam)."),
                  sam: Optional[str] = typer.Option(None, help="SAM id or local folder (grounded-sam)."),
                  min_visib: float = typer.Option(0.3, help="True flowers: visib_fract at least this..."),
                  min_px: int = typer.Option(30, help="...and at least this many visible pixels (centre inside the image)."),
                  success_px: float = typer.Option(20.0, help="A detection succeeds within this centre error (px)."),
                  max_views: Optional[int] = typer.Option(None, help="Evaluate only the first N views."),
                  centers: bool = typer.Option(False, "--centers", help="Also compare the 2D-centre methods on the exact masks."),
                  device: Optional[str] = typer.Option(None, help="cpu / cuda; default: CUDA when available."),
                  threads: Optional[int] = typer.Option(None, help="CPU threads per network."),
                  mask_refine: bool = typer.Option(True, "--mask-refine/--raw-masks", help="Refine the student's masks with the guided filter (default) or keep the network's."),
                  verifier: str = typer.Option("auto", help=_VERIFIER_HELP),
                  mask_net: str = typer.Option("auto", help=_MASK_NET_HELP),
                  compare_raw: bool = typer.Option(False, "--compare-raw", help="Also evaluate the student with its raw network masks (same run)."),
                  compare_verifier: bool = typer.Option(False, "--compare-verifier", help="Also evaluate the student alone, without the verifier (same run)."),
                  compare_mask_net: bool = typer.Option(False, "--compare-mask-net", help="Also evaluate the student without the mask net (the guided filter's masks; same run)."),
                  tune_conf: bool = typer.Option(False, "--tune-conf", help="Instead: pick the student's own score and NMS IoU thresholds (verifier off) by detection F1 on DATASET and store them in --weights (a copy outside the package); with --imgsz, at that input size, stored with them.")) -> None:
    """Teacher(s) and student side by side on a held-out dataset: table (+ OUT/detector_eval.json)."""
    from ..io_utils import write_text_atomic
    from .evaluate import dumps, format_report

    if tune_conf:
        from .workflows import tune_student_thresholds

        t = tune_student_thresholds(dataset, weights, backend=backend, imgsz=imgsz, device=device, threads=threads,
                                    mask_refine=mask_refine, min_visib=min_visib, min_px=min_px,
                                    success_px=success_px, max_views=max_views)
        for iou, by in t["by_iou"].items():
            for c, r in by.items():
                print(f"NMS IoU {iou:.2f}  conf {c:.2f}: success {r['success_rate']:.1%}  precision {r['precision']:.1%}  "
                      f"F1 {r['f1']:.3f}  error {r['detection_error_px']:.2f} px")
        at = f" at {imgsz} px" if imgsz else ""
        console.print(f"best conf {t['best_conf']:.2f}, NMS IoU {t['best_iou']:.2f}{at}: stored in {weights}")
        return
    from .workflows import evaluate_student

    if models is not None:
        from ..models import read_model_folder

        folder = read_model_folder(models)
        weights = weights or folder.detector.path
        if verifier == "auto":
            verifier = str(folder.verifier.path) if folder.verifier else "none"
        if mask_net == "auto":
            mask_net = str(folder.mask_net.path) if folder.mask_net else "none"
    report = evaluate_student(dataset, weights=weights, backend=backend, imgsz=imgsz, conf=conf, device=device,
                              threads=threads, mask_refine=mask_refine, verifier=verifier, mask_net=mask_net,
                              teachers=teacher, teacher_factory=_teacher_factory(dino, sam, device=device),
                              compare_raw=compare_raw, compare_verifier=compare_verifier,
                              compare_mask_net=compare_mask_net, centers=centers, min_visib=min_visib, min_px=min_px,
                              success_px=success_px, max_views=max_views)
    print(format_report(report))
    if centers:
        for m, r in report["center_methods"]["methods"].items():
            print(f"centre by {m:9s}: mean {r['mean_px']:.2f} px, median {r['median_px']:.2f}, p95 {r['p95_px']:.2f}, <=20 px {r['within_20px']:.2%}")
    if out is not None:
        p = Path(out) / "detector_eval.json"
        write_text_atomic(p, dumps(report) + "\n")
        console.print(f"wrote {p}")


@reports_errors
def teacher_label(dataset: Path = typer.Argument(..., help="BOP dataset to label."),
                  out: Path = typer.Option(..., help="Labels folder to write."),
                  teacher: str = typer.Option("exact", help="exact | grounded-sam"),
                  dino: Optional[str] = typer.Option(None, help="Grounding DINO id or local folder (default IDEA-Research/grounding-dino-tiny)."),
                  sam: Optional[str] = typer.Option(None, help="SAM id or local folder (default facebook/sam-vit-huge)."),
                  prompt: str = typer.Option("white flower"), box_threshold: float = typer.Option(0.3),
                  text_threshold: float = typer.Option(0.3),
                  device: Optional[str] = typer.Option(None, help="cpu / cuda; default: CUDA when available."),
                  quality: bool = typer.Option(True, help="Print the quality report against the exact labels."),
                  overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing labels folder.")) -> None:
    """Label every view with a teacher (boxes, scores, centres, instance masks)."""
    from .teacher import format_quality, label_dataset, teacher_quality

    t = _teacher_factory(dino, sam, prompt, box_threshold, text_threshold, device)(teacher)
    labels = label_dataset(dataset, t, out, overwrite=overwrite)
    console.print(f"wrote {out} ({len(labels.im_ids)} views)")
    if quality:
        print(format_quality(teacher_quality(dataset, labels)))
