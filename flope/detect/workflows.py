"""The detection stage's multi-step jobs as library calls (``flope train verifier``,
``flope train masknet``, ``flope eval detector`` call these; a notebook gets the same result):

- :func:`fit_verifier`: the student's candidates -> the second-stage verifier, its threshold
  chosen by detection F1 on a validation render; writes ``OUT/verifier.pt`` (+ ``.onnx``).
- :func:`fit_mask_net`: the student's kept detections -> the second-stage mask net; writes
  ``OUT/masknet.pt`` (+ ``.onnx``).
- :func:`evaluate_student`: teacher(s) and the student (with variants) side by side.
- :func:`tune_student_thresholds`: the student's own score and NMS IoU thresholds, stored in
  its checkpoint.

``progress``, where taken, is a factory ``progress(label, total) -> tick`` (``tick()`` once per
view); ``log`` takes one line of text. Both may be None.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from ..errors import FlopeError, OutputExistsError

ProgressFactory = Callable[[str, int], Callable[[], None]]
VERIFIER_FILE = "verifier.pt"
MASK_NET_FILE = "masknet.pt"
# NMS IoU thresholds tune_student_thresholds tries (with each score threshold of tune_confidence)
TUNE_IOUS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def _tick(progress: Optional[ProgressFactory], label: str, total: int) -> Optional[Callable[[], None]]:
    return None if progress is None else progress(label, total)


def _out_file(out_dir: Path, name: str, overwrite: bool) -> Path:
    path = Path(out_dir) / name
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} exists (pass --overwrite to replace it)")
    return path


def _views(datasets: Sequence, max_views: Optional[int]) -> int:
    from ._util import open_dataset

    return sum(min(len(open_dataset(d)), max_views or 10 ** 9) for d in datasets)


def fit_verifier(dataset, val, out_dir: Path, *, extra: Iterable = (), detector_weights: Optional[Path] = None,
                 max_views: Optional[int] = None, epochs: int = 12, seed: int = 0, candidate_conf: float = 0.02,
                 center_head: bool = True, center_weight: float = 0.3, relabel: bool = True, threads: int = 2,
                 overwrite: bool = False, command: str = "", log: Optional[Callable[[str], None]] = None,
                 progress: Optional[ProgressFactory] = None) -> dict:
    """Train the verifier on the student's own candidates in ``dataset`` (+ ``extra``), pick its
    threshold by detection F1 on ``val`` (a render of the TRAINING plant) and write
    ``out_dir/verifier.pt`` with its ONNX twin. Returns ``{"path", "threshold", "validation",
    "samples", "positive_fraction", "relabelled_by_center"}``."""
    from ._util import open_dataset
    from .checkpoint import _file_hash
    from .detector import FlowerDetector
    from .verify import FlowerVerifier, VerifierConfig, save_verifier
    from .verify_train import build_verifier_samples, relabel_by_center, train_verifier, tune_threshold

    log = log or (lambda s: None)
    path = _out_file(out_dir, VERIFIER_FILE, overwrite)
    det = FlowerDetector(detector_weights, backend="onnx", threads=threads, verifier=None)
    cfg = VerifierConfig(candidate_conf=candidate_conf, center_head=center_head, center_weight=center_weight)
    t0 = time.perf_counter()
    sets = [dataset, *extra]
    samples = build_verifier_samples(sets, det, cfg, max_views=max_views,
                                     progress=_tick(progress, "student candidates", _views(sets, max_views)))
    log(f"{len(samples['Y'])} candidates, {samples['Y'].mean():.1%} successful")
    net = train_verifier(samples, cfg, epochs=epochs, seed=seed, threads=threads, log=log)
    relabelled = None
    if center_head and relabel:      # success = the head's centre within 20 px, then train again
        samples, relabelled = relabel_by_center(samples, net, cfg)
        log(f"relabelled by the centre head: {relabelled['gained']} more successes, "
            f"{relabelled['lost']} fewer; training again")
        net = train_verifier(samples, cfg, epochs=epochs, seed=seed, threads=threads, log=log)
    t = tune_threshold(val, det, FlowerVerifier(net, cfg),
                       progress=_tick(progress, "threshold on validation", len(open_dataset(val))))
    cfg.threshold = float(t["best_threshold"])
    meta = {"detector_file_hash": _file_hash(det.weights), "detector": str(det.weights.name), "command": command,
            "samples": int(len(samples["Y"])), "positive_fraction": float(samples["Y"].mean()), "epochs": epochs,
            "relabelled_by_center": relabelled,
            "threshold_chosen_by": f"detection F1 on {val} ({t['views']} views)", "validation": t,
            "train_seconds": round(time.perf_counter() - t0, 1)}
    save_verifier(net, cfg, path, meta)
    return {"path": path, "threshold": cfg.threshold, "validation": t, "student_conf": float(det.conf),
            "samples": meta["samples"], "positive_fraction": meta["positive_fraction"],
            "relabelled_by_center": relabelled}


def fit_mask_net(dataset, val, out_dir: Path, *, extra: Iterable = (), detector_weights: Optional[Path] = None,
                 max_views: Optional[int] = None, max_samples: Optional[int] = None, epochs: int = 8, seed: int = 0,
                 input_mask: str = "raw", net_width: int = 12, threads: int = 2, overwrite: bool = False,
                 command: str = "", log: Optional[Callable[[str], None]] = None,
                 progress: Optional[ProgressFactory] = None) -> dict:
    """Train the mask net on the student's kept detections in ``dataset`` (+ ``extra``; at most
    ``max_samples`` of them, drawn by ``seed``), report its crop DICE on ``val`` and write
    ``out_dir/masknet.pt`` with its ONNX twin. Returns ``{"path", "samples", "samples_all",
    "validation_samples", "validation"}`` (``validation``: ``crop_dice``, ``crop_dice_input``)."""
    import numpy as np
    import torch

    from ._util import open_dataset
    from .checkpoint import _file_hash
    from .detector import FlowerDetector
    from .mask_net import MaskNetConfig, build_mask_samples, crop_dice, input_dice, save_mask_net, train_mask_net

    log = log or (lambda s: None)
    path = _out_file(out_dir, MASK_NET_FILE, overwrite)
    torch.set_num_threads(threads)
    det = FlowerDetector(detector_weights, backend="onnx", threads=threads, mask_net=None)
    cfg = MaskNetConfig(input_mask=input_mask, width=net_width)
    t0 = time.perf_counter()
    sets = [dataset, *extra]
    samples = build_mask_samples(sets, det, cfg, max_views=max_views,
                                 progress=_tick(progress, "student detections", _views(sets, max_views)))
    vs = build_mask_samples([val], det, cfg, progress=_tick(progress, "validation detections", len(open_dataset(val))))
    n_all = len(samples["X"])
    if max_samples is not None and n_all > max_samples:
        pick = np.random.default_rng(seed).choice(n_all, int(max_samples), replace=False)
        samples = {k: v[pick] for k, v in samples.items()}
    log(f"{len(samples['X'])} training detections (of {n_all}), {len(vs['X'])} validation")
    net, hist = train_mask_net(samples, cfg, epochs=epochs, seed=seed, val=vs, log=log)
    validation = {"dataset": str(val), "crop_dice": crop_dice(net, vs, cfg), "crop_dice_input": input_dice(vs, cfg)}
    meta = {"detector_file_hash": _file_hash(det.weights), "detector": str(det.weights.name), "command": command,
            "samples": int(len(samples["X"])), "epochs": epochs, "history": hist, "validation": validation,
            "train_seconds": round(time.perf_counter() - t0, 1)}
    save_mask_net(net, cfg, path, meta)
    return {"path": path, "samples": meta["samples"], "samples_all": n_all, "validation_samples": int(len(vs["X"])),
            "validation": validation}


def _stage_arg(value):
    """A ``--verifier`` / ``--mask-net`` value -> FlowerDetector's argument: "auto", None or a path."""
    if value is None or value == "auto":
        return value
    if isinstance(value, str) and value.lower() in ("none", "off"):
        return None
    p = Path(value)
    if not p.is_file():
        raise FlopeError(f"{p}: no such checkpoint (give auto, none or a .pt file)")
    return p


def evaluate_student(dataset, *, weights: Optional[Path] = None, backend: str = "onnx", imgsz: Optional[int] = None,
                     conf: Optional[float] = None, device: Optional[str] = None, threads: Optional[int] = None,
                     mask_refine: bool = True, verifier="auto", mask_net="auto", teachers: Sequence = ("exact",),
                     teacher_factory: Optional[Callable] = None, compare_raw: bool = False,
                     compare_verifier: bool = False, compare_mask_net: bool = False, centers: bool = False,
                     min_visib: float = 0.3, min_px: int = 30, success_px: float = 20.0,
                     max_views: Optional[int] = None) -> dict:
    """Teacher(s) and the student side by side on ``dataset`` (:func:`~flope.detect.evaluate.
    evaluate_detectors`'s report; the first teacher is the DICE reference). ``verifier`` /
    ``mask_net``: "auto" (the committed one when it matches the student), None / "none", or a
    checkpoint path. ``compare_*`` add the student without its verifier, without its mask net,
    or with raw network masks. ``teacher_factory(name)`` builds a teacher (default:
    :func:`~flope.detect.train.resolve_teacher`). ``centers`` adds ``report["center_methods"]``."""
    from .detector import FlowerDetector
    from .evaluate import VisibilityRule, compare_center_methods, detector_fn, evaluate_detectors

    if teacher_factory is None:
        from .train import resolve_teacher as teacher_factory
    kw = dict(backend=backend, imgsz=imgsz, conf=conf, device=device, threads=threads)
    det = FlowerDetector(weights, mask_refine=mask_refine, verifier=_stage_arg(verifier), mask_net=_stage_arg(mask_net),
                         **kw)
    models = {}
    for name in teachers:
        t = teacher_factory(name)
        models[f"teacher:{getattr(t, 'name', name)}"] = t.label
    models[f"student:{det.backend_name}@{det.imgsz}" + (" + verifier" if det.verifier is not None else "")
           + (" + mask net" if det.mask_net is not None else "")] = detector_fn(det)
    if compare_verifier and det.verifier is not None:
        alone = FlowerDetector(weights, mask_refine=mask_refine, verifier=None, mask_net=None, **kw)
        models[f"student:{alone.backend_name}@{alone.imgsz} alone"] = detector_fn(alone)
    if compare_mask_net and det.mask_net is not None:
        nomn = FlowerDetector(weights, mask_refine=mask_refine, verifier=det.verifier, mask_net=None, **kw)
        models[f"student:{nomn.backend_name}@{nomn.imgsz}" + (" + verifier" if nomn.verifier is not None else "")
               + ", guided-filter masks"] = detector_fn(nomn)
    if compare_raw and mask_refine:
        raw = FlowerDetector(weights, mask_refine=False, verifier=det.verifier, mask_net=None, **kw)
        models[f"student:{raw.backend_name}@{raw.imgsz} raw masks"] = detector_fn(raw)
    rule = VisibilityRule(min_visib_fract=min_visib, min_px=min_px)
    report = evaluate_detectors(dataset, models, reference=next(iter(models)), rule=rule, success_px=success_px,
                                max_views=max_views)
    if centers:
        report["center_methods"] = compare_center_methods(dataset, rule, max_views)
    return report


def _inside_package(path: Path) -> bool:
    import flope

    pkg = Path(flope.__file__).resolve().parent
    return Path(path).resolve().is_relative_to(pkg)


def tune_student_thresholds(dataset, weights: Path, *, backend: str = "onnx", imgsz: Optional[int] = None,
                            device: Optional[str] = None, threads: Optional[int] = None, mask_refine: bool = True,
                            min_visib: float = 0.3, min_px: int = 30, success_px: float = 20.0,
                            max_views: Optional[int] = None, ious: Sequence[float] = TUNE_IOUS) -> dict:
    """Pick the student's own score and NMS IoU thresholds (verifier and mask net off) by
    detection F1 on ``dataset`` (a validation render of the TRAINING plant) and store them in
    the checkpoint ``weights``, which must lie outside the installed package (tune a copy).
    ``imgsz`` given: they are chosen at that input size, which is stored with them.
    Returns :func:`~flope.detect.evaluate.tune_confidence`'s report."""
    from .detector import FlowerDetector
    from .evaluate import VisibilityRule, set_checkpoint_conf, tune_confidence

    if weights is None:
        raise FlopeError("tuning the thresholds writes them into the checkpoint: give --weights (a copy of the student)")
    weights = Path(weights)
    if _inside_package(weights):
        raise FlopeError(f"{weights}: inside the installed flope package; tune a copy (cp {weights} runs/student.pt)")
    det = FlowerDetector(weights, backend=backend, imgsz=imgsz, device=device, threads=threads,
                         mask_refine=mask_refine, verifier=None, mask_net=None)
    rule = VisibilityRule(min_visib_fract=min_visib, min_px=min_px)
    t = tune_confidence(dataset, det, ious=ious, rule=rule, success_px=success_px, max_views=max_views)
    set_checkpoint_conf(det.weights, t["best_conf"],
                        f"flope eval detector {dataset} --tune-conf (F1 over {t['views']} views)", iou=t["best_iou"],
                        imgsz=imgsz)
    return t
