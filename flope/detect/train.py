"""Distillation: teacher labels -> YOLO-seg dataset -> Ultralytics YOLO11n-seg student.

:func:`train_detector` labels the training views with a teacher (the exact teacher by
default; or stored :class:`TeacherLabels`), exports them with
:func:`flope.detect.yolo_export.export_yolo_seg`, trains ``yolo11n-seg.yaml`` with
Ultralytics (from scratch, or from a local pretrained ``.pt``) fully offline
(:func:`flope.detect.ultralytics_env.ultralytics_offline`, ``amp=False``, no plots unless
asked), and writes::

    OUT/yolo_data/          the exported YOLO-seg dataset (data.yaml)
    OUT/ultralytics/        Ultralytics' run folder (weights/best.pt, results.csv, args.yaml)
    OUT/detector.pt         flope detector checkpoint of the best epoch (fp16, weights_only-loadable)
    OUT/train.json          parameters, teacher, final validation metrics, timing, command
"""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import FlopeError, FormatError, OutputExistsError
from ..io_utils import write_json_atomic
from ._util import dataset_root, open_dataset, pick_device
from .checkpoint import save_checkpoint
from .teacher import Teacher, TeacherLabels, make_teacher
from .ultralytics_env import ultralytics_offline
from .yolo_export import export_yolo_seg


def ultralytics_device(device: str | None) -> str:
    """flope device string -> Ultralytics' (``"cpu"``, ``"0"``, ``"1"``, ``"mps"``)."""
    d = pick_device(device)
    if d.startswith("cuda"):
        return d.split(":", 1)[1] if ":" in d else "0"
    return d


def cpu_training_threads(threads: int | None = None) -> int:
    """Torch threads for training on the CPU: ``threads``, or one per core (at most 8).
    Ultralytics alone trains on one core fewer than the machine has: 1 thread on 2 cores."""
    from ..runtime import default_cpu_threads

    return max(1, int(threads)) if threads else default_cpu_threads()


def _set_cpu_threads(n: int):
    """An Ultralytics ``on_train_start`` callback: ``n`` torch threads when training on the CPU
    (its trainer has already set its own count when it picked the device)."""
    def on_train_start(trainer) -> None:
        import torch

        if trainer.device.type == "cpu":
            torch.set_num_threads(n)
    return on_train_start


def resolve_teacher(teacher) -> Teacher | TeacherLabels:
    """A teacher object from a name (``"exact"``, ``"grounded-sam"``), a labels folder, or an object."""
    if isinstance(teacher, (str, Path)):
        if Path(teacher).is_dir() and (Path(teacher) / "labels.json").exists():
            return TeacherLabels(teacher)
        return make_teacher(str(teacher))
    return teacher


def _ultralytics_weights(pretrained: str | Path, out: Path) -> Path:
    """``pretrained`` as a file Ultralytics can start from: an Ultralytics ``.pt`` as it is; a
    flope detector checkpoint (``format: flope.detector/1``, e.g. the committed student) is
    rebuilt and written as ``OUT/pretrained_from_flope.pt`` (an Ultralytics checkpoint dict)."""
    import torch

    from ..io_utils import atomic_path
    from .checkpoint import build_model, load_checkpoint

    path = Path(pretrained)
    if not path.exists():
        raise FlopeError(f"{path}: pretrained weights do not exist")
    try:
        ckpt = load_checkpoint(path)
    except FormatError:  # not flope's format (an Ultralytics .pt): Ultralytics reads it
        return path
    model = build_model(ckpt, path).train()
    dst = out / "pretrained_from_flope.pt"
    with atomic_path(dst, suffix=".pt") as tmp:
        torch.save({"model": model, "train_args": {}}, tmp)
    return dst


def train_detector(dataset, out_dir: str | Path, teacher="exact", val_dataset=None, val_teacher=None,
                   epochs: int = 60, imgsz: int = 640, batch: int = 16, model: str = "yolo11n-seg.yaml",
                   pretrained: str | Path | None = None, device: str | None = None, workers: int = 2, seed: int = 0,
                   val_fraction: float = 0.1, patience: int = 100, plots: bool = False, overwrite: bool = False,
                   nbs: int | None = None, extra_datasets=(), threads: int | None = None,
                   command: str | None = None, verbose: bool = False, **ultralytics_args) -> Path:
    """Train the student on ``dataset`` (path or BopDataset) labelled by ``teacher``; returns
    ``OUT/detector.pt``. ``ultralytics_args`` go to ``YOLO.train`` unchanged (e.g. ``mosaic=0.5``,
    ``fraction=0.1``, ``val=False``). ``pretrained``: a local Ultralytics ``.pt`` to start from
    (trusted file, read by Ultralytics) or a flope detector checkpoint (e.g. the committed
    student, converted by :func:`_ultralytics_weights`); None trains from scratch. ``nbs``: Ultralytics' nominal
    batch size; it accumulates gradients over ``nbs / batch`` batches per optimizer step (its
    default 64 gives only ~150 steps in 30 CPU epochs of 300 views at batch 16, far too few from
    scratch), so flope defaults it to ``batch``: one step per batch. ``extra_datasets``: more
    training datasets (all their views train; see :func:`export_yolo_seg`). ``threads``: torch
    threads on the CPU (None: one per core, :func:`cpu_training_threads`); the count before is
    restored afterwards."""
    out = Path(out_dir).resolve()
    if (out / "detector.pt").exists() and not overwrite:
        raise OutputExistsError(f"{out / 'detector.pt'}: exists; pass overwrite=True (--overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    ds = open_dataset(dataset)
    t = resolve_teacher(teacher)
    vt = resolve_teacher(val_teacher) if val_teacher is not None else None
    t0 = time.perf_counter()
    data_yaml = export_yolo_seg(ds, t, out / "yolo_data", val_fraction=val_fraction, val_dataset=val_dataset,
                                val_teacher=vt, seed=seed, overwrite=True, extra_datasets=extra_datasets)
    t_export = time.perf_counter() - t0

    ultralytics_offline()
    from ultralytics import YOLO

    import torch

    yolo = YOLO(model, task="segment", verbose=verbose)
    n_threads = cpu_training_threads(threads)
    yolo.add_callback("on_train_start", _set_cpu_threads(n_threads))
    args = dict(data=str(data_yaml), epochs=int(epochs), imgsz=int(imgsz), batch=int(batch),
                device=ultralytics_device(device), workers=int(workers), seed=int(seed), amp=False, plots=plots,
                project=str(out), name="ultralytics", exist_ok=True, patience=int(patience), verbose=verbose,
                nbs=int(nbs) if nbs else int(batch))
    if pretrained:
        args["pretrained"] = str(_ultralytics_weights(pretrained, out))
    args.update(ultralytics_args)
    t1 = time.perf_counter()
    threads_before = torch.get_num_threads()
    try:
        metrics = yolo.train(**args)
    finally:
        torch.set_num_threads(threads_before)
    t_train = time.perf_counter() - t1
    results = {}
    if metrics is not None and hasattr(metrics, "results_dict"):
        results = {k: float(v) for k, v in metrics.results_dict.items()}
    meta = {"imgsz": int(imgsz), "epochs": int(epochs), "model": str(model), "pretrained": str(pretrained) if pretrained else None,
            "dataset": dataset_root(ds), "extra_datasets": [str(e) for e in extra_datasets], "val_dataset": str(val_dataset) if val_dataset is not None else None,
            "teacher": t.config(), "seed": int(seed), "cpu_threads": n_threads, "nbs": int(nbs) if nbs else int(batch), "val_metrics": results, "command": command}
    ckpt_path = save_checkpoint(yolo.model, out / "detector.pt", meta=meta)
    write_json_atomic(out / "train.json", dict(meta, format="flope.detector_train/1", batch=int(batch),
                                               ultralytics_args={k: str(v) for k, v in ultralytics_args.items()},
                                               seconds_export=round(t_export, 2), seconds_train=round(t_train, 2),
                                               detector=str(ckpt_path)))
    return ckpt_path
