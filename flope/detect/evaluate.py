"""Detection metrics on a held-out BOP dataset, teacher and student side by side.

Truth per view: the dataset's ground-truth flowers. A **true flower** satisfies the
:class:`~flope.dataset.visibility.VisibilityRule` (default :data:`DETECTOR_EVAL_VISIBILITY`:
``visib_fract >= 0.3`` and ``px_count_visib >= 30`` pixels of the view and its centre
``center_px`` inside the image); other listed flowers are *ignored*: detecting
them is neither rewarded nor punished.

Metrics (pixel distances are rescaled to a 1280x720 image, as in the paper, when the
dataset has another resolution):

- **detection error**: distance from each true flower's centre (``center_px``, the projected
  flower origin) to its matched detection's centre. Matching: Hungarian assignment on
  centre distance between all listed flowers and the detections, pairs farther than
  ``match_px`` forbidden. ``detection_error_px`` is the mean over *successful* detections
  (the paper's definition); the mean / median / p95 over all matched true flowers are also given.
- **success rate**: fraction of true flowers whose matched detection is within ``success_px`` (20).
  ``misses_by_cause`` counts why the others were missed (:func:`miss_causes`): no detection
  near, a detection near but it is a neighbouring true flower's or an ignored flower's (one
  detection on two flowers), or the assignment.
- **precision / recall**: a detection is a true positive when matched within ``success_px``
  to a true flower; a detection matched to (or lying mostly on) an ignored flower is
  neutral; any other detection is a false positive. Recall equals the success rate.
- **mask mAP**: COCO-style AP (101-point) of the instance masks against the true flowers'
  visible masks, at mask IoU 0.5 (``mask_mAP50``) and averaged over 0.50:0.05:0.95
  (``mask_mAP50_95``); detections on ignored flowers are neutral.
- **DICE**: between each model's masks and a reference model's masks (the teacher's, for the
  student: the distillation error of the paper), instances matched one-to-one by mask IoU
  (Hungarian, IoU >= 0.5); and ``dice_vs_truth`` against the exact visible masks of the
  true flowers each model found.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from ..dataset.visibility import DETECTOR_EVAL_VISIBILITY, VisibilityRule
from ..geometry.camera import REF_HEIGHT_PX, REF_WIDTH_PX
from ._util import dataset_root, open_dataset, view_count
from .centers import CENTER_METHODS, mask_center
from .matching import hungarian, mask_dice, mask_intersections, mask_iou
from .types import Detections

def _scaled_dist(a: np.ndarray, b: np.ndarray, sx: float, sy: float) -> np.ndarray:
    a = np.asarray(a, np.float64).reshape(-1, 2)
    b = np.asarray(b, np.float64).reshape(-1, 2)
    d = (a[:, None, :] - b[None, :, :]) * [sx, sy]
    return np.linalg.norm(d, axis=2)


def average_precision(scores: list[float], is_tp: list[bool], n_gt: int) -> float:
    """COCO 101-point interpolated AP of detections (``is_tp`` per detection) against ``n_gt`` truths."""
    if n_gt == 0:
        return float("nan")
    if not scores:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="mergesort")
    tp = np.asarray(is_tp, np.float64)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    rs = np.linspace(0, 1, 101)
    idx = np.searchsorted(recall, rs, side="left")
    return float(np.mean([precision[i] if i < len(precision) else 0.0 for i in idx]))


MISS_CAUSES = ("no_detection", "neighbours_detection", "ignored_flowers_detection", "assignment")


def miss_causes(D: np.ndarray, true: np.ndarray, pairs, success_px: float = 20.0) -> dict[int, str]:
    """Why each missed true flower was missed, ``{flower index: cause}``, from a view's matching
    (``D`` (G, N) centre distances, ``true`` (G,), ``pairs`` [(flower, detection)]):

    - ``no_detection``: no detection's centre lies within ``success_px`` of it;
    - ``neighbours_detection``: the nearest detection within ``success_px`` is matched to another
      true flower (one detection on two flowers: the detector did not separate them);
    - ``ignored_flowers_detection``: ... matched to a flower the visibility rule ignores;
    - ``assignment``: a detection within ``success_px`` is left unmatched or the flower was
      matched to a farther one (the one-to-one assignment preferred another pairing).
    """
    D = np.asarray(D, np.float64)
    true = np.asarray(true, bool)
    det_of = {gi: di for gi, di in pairs}
    owner = {di: gi for gi, di in pairs}
    out = {}
    for gi in np.flatnonzero(true):
        di = det_of.get(int(gi))
        if di is not None and D[gi, di] <= success_px:
            continue
        near = np.flatnonzero(D[gi] <= success_px)
        if len(near) == 0:
            out[int(gi)] = "no_detection"
            continue
        g2 = owner.get(int(near[np.argmin(D[gi, near])]))   # never gi itself: that pair would be a success
        out[int(gi)] = ("assignment" if g2 is None else
                        "neighbours_detection" if true[g2] else "ignored_flowers_detection")
    return out


class _Acc:
    def __init__(self):
        self.err_matched, self.err_success = [], []
        self.n_true = self.n_det = self.tp = self.fp = self.success = 0
        self.ap = {round(t, 2): ([], []) for t in np.arange(0.5, 0.96, 0.05)}
        self.dice_ref, self.dice_truth = [], []
        self.seconds = []
        self.sized = []  # (visible px at 1280x720, success) per true flower
        self.miss_causes = {c: 0 for c in MISS_CAUSES}


@dataclass
class ViewMatch:
    """The evaluation's matching of one view's detections to its flowers (:func:`match_view`)."""

    gts: list
    true: np.ndarray        # (G,) bool: the flower counts (visibility rule)
    D: np.ndarray           # (G, N) centre distances, px at 1280x720
    pairs: list             # Hungarian (gt, detection) pairs within match_px
    det_state: np.ndarray   # (N,) int8: 1 success (TP), 2 neutral (on an ignored flower), 3 false (FP)
    inter: np.ndarray       # (G, N) mask intersections
    area_gt: np.ndarray
    area_det: np.ndarray


def match_view(det: Detections, view, rule: VisibilityRule, success_px: float = 20.0,
               match_px: float = 60.0) -> ViewMatch:
    """Match one view's detections to its flowers by 2D centre (Hungarian within ``match_px``)
    and give each detection its verdict: a success within ``success_px`` of a true flower, neutral
    when matched to — or, unmatched, lying mostly on — a flower the visibility rule ignores, else
    false."""
    h, w = det.image_size
    gts = list(view.gts)
    true = np.array([rule.is_true(g, h, w) for g in gts], bool)
    centers = np.array([g.center_px for g in gts], np.float64).reshape(-1, 2)
    D = _scaled_dist(centers, det.centers, REF_WIDTH_PX / w, REF_HEIGHT_PX / h)
    pairs = hungarian(D, max_cost=match_px) if D.size else []
    det_state = np.zeros(len(det), np.int8)  # 0 unmatched until the mask test below
    for gi, di in pairs:
        det_state[di] = (1 if D[gi, di] <= success_px else 3) if true[gi] else 2
    gt_masks = np.stack([view.flower_id_map == g.flower_id for g in gts]) if gts else np.zeros((0, h, w), bool)
    inter, area_gt, area_det = mask_intersections(gt_masks, det.masks)
    for di in np.flatnonzero(det_state == 0):  # unmatched: neutral when it lies mostly on an ignored flower
        on_ignored = inter[~true, di].sum() if (~true).any() else 0.0
        det_state[di] = 2 if area_det[di] > 0 and on_ignored >= 0.5 * area_det[di] else 3
    return ViewMatch(gts, true, D, pairs, det_state, inter, area_gt, area_det)


def evaluate_view(det: Detections, view, rule: VisibilityRule, acc: _Acc, success_px: float, match_px: float,
                  ref: Detections | None = None) -> None:
    h, w = det.image_size
    sx, sy = REF_WIDTH_PX / w, REF_HEIGHT_PX / h
    vm = match_view(det, view, rule, success_px, match_px)
    gts, true, D, pairs, det_state = vm.gts, vm.true, vm.D, vm.pairs, vm.det_state
    inter, area_gt, area_det = vm.inter, vm.area_gt, vm.area_det
    acc.n_true += int(true.sum())
    acc.n_det += len(det)
    hit = np.zeros(len(gts), bool)
    for gi, di in pairs:
        d = D[gi, di]
        if true[gi]:
            acc.err_matched.append(d)
            hit[gi] = d <= success_px
            if d <= success_px:
                acc.success += 1
                acc.err_success.append(d)
    for gi in np.flatnonzero(true):
        acc.sized.append((float(gts[gi].px_count_visib) * sx * sy, bool(hit[gi])))
    for cause in miss_causes(D, true, pairs, success_px).values():
        acc.miss_causes[cause] += 1
    acc.tp += int((det_state == 1).sum())
    acc.fp += int((det_state == 3).sum())
    # truth DICE for true positives
    for gi, di in pairs:
        if true[gi] and det_state[di] == 1:
            s = area_gt[gi] + area_det[di]
            acc.dice_truth.append(2 * inter[gi, di] / s if s else 0.0)
    # mask AP (COCO greedy by score), ignored flowers neutral
    union = area_gt[:, None] + area_det[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
    order = np.argsort(-det.scores, kind="mergesort")
    for thr, (sc, tp) in acc.ap.items():
        taken = np.zeros(len(gts), bool)
        for di in order:
            cand = [gi for gi in range(len(gts)) if true[gi] and not taken[gi] and iou[gi, di] >= thr]
            if cand:
                gi = max(cand, key=lambda g: iou[g, di])
                taken[gi] = True
                sc.append(float(det.scores[di]))
                tp.append(True)
            elif (~true).any() and (iou[~true, di].max() >= thr or inter[~true, di].sum() >= 0.5 * max(area_det[di], 1)):
                continue  # on an ignored flower
            else:
                sc.append(float(det.scores[di]))
                tp.append(False)
    if ref is not None:
        iou_r = mask_iou(det.masks, ref.masks)
        dice_r = mask_dice(det.masks, ref.masks)
        for i, j in (hungarian(1 - iou_r, max_cost=0.5) if iou_r.size else []):
            acc.dice_ref.append(float(dice_r[i, j]))


def _mean(x) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def summarize(acc: _Acc, name: str, rule: VisibilityRule, success_px: float, match_px: float, n_views: int,
              ref_name: str | None) -> dict:
    em = np.asarray(acc.err_matched)
    aps = {t: average_precision(sc, tp, acc.n_true) for t, (sc, tp) in acc.ap.items()}
    return {
        "model": name, "views": n_views, "true_flowers": acc.n_true, "detections": acc.n_det,
        "visibility_rule": rule.describe(), "success_px": success_px, "match_px": match_px,
        "pixel_scale": f"distances in pixels of a {REF_WIDTH_PX}x{REF_HEIGHT_PX} image",
        "detection_error_px": _mean(acc.err_success),
        "detection_error_px_matched_mean": _mean(em), "detection_error_px_matched_median": float(np.median(em)) if len(em) else float("nan"),
        "detection_error_px_matched_p95": float(np.percentile(em, 95)) if len(em) else float("nan"),
        "success_rate": acc.success / acc.n_true if acc.n_true else float("nan"),
        "precision": acc.tp / (acc.tp + acc.fp) if acc.tp + acc.fp else float("nan"),
        "recall": acc.tp / acc.n_true if acc.n_true else float("nan"),
        "false_positives": acc.fp,
        "mask_mAP50": aps[0.5], "mask_mAP50_95": _mean([v for v in aps.values() if np.isfinite(v)]),
        "dice_vs_reference": _mean(acc.dice_ref) if ref_name else None, "dice_reference": ref_name,
        "dice_pairs": len(acc.dice_ref), "dice_vs_truth": _mean(acc.dice_truth),
        "ms_per_view": 1e3 * _mean(acc.seconds),
        "success_by_size": _by_size(acc.sized),
        "misses_by_cause": dict(acc.miss_causes),
    }


SIZE_BINS_PX = (30, 300, 1500, float("inf"))  # visible flower pixels at 1280x720: ~6-20, 20-44, >= 44 px across


def _by_size(sized) -> dict:
    """Success rate per visible-size bin of the true flowers (pixels at 1280x720)."""
    out = {}
    a = np.array([s[0] for s in sized], float)
    ok = np.array([s[1] for s in sized], bool)
    for lo, hi in zip(SIZE_BINS_PX[:-1], SIZE_BINS_PX[1:]):
        sel = (a >= lo) & (a < hi)
        key = f"{int(lo)}-{int(hi)}px" if np.isfinite(hi) else f">={int(lo)}px"
        out[key] = {"n": int(sel.sum()), "success_rate": float(ok[sel].mean()) if sel.any() else float("nan")}
    return out


def evaluate_detectors(dataset, models: dict[str, Callable], reference: str | None = None,
                       rule: VisibilityRule = DETECTOR_EVAL_VISIBILITY, success_px: float = 20.0, match_px: float = 60.0,
                       max_views: int | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """Evaluate each ``models[name]`` (``view -> Detections``: a teacher's ``label`` or a
    detector run on ``view.rgb``) on ``dataset``. ``reference``: the name of the model whose
    masks the others' DICE is measured against (the teacher). Returns a JSON-able report
    ``{"dataset", "visibility_rule", "models": {name: metrics}}``."""
    ds = open_dataset(dataset)
    n = view_count(ds, max_views)
    accs = {k: _Acc() for k in models}
    for i in range(n):
        v = ds[i]
        outs = {}
        for name, fn in models.items():
            t0 = time.perf_counter()
            outs[name] = fn(v)
            accs[name].seconds.append(time.perf_counter() - t0)
        for name in models:
            ref = outs[reference] if reference and name != reference else None
            evaluate_view(outs[name], v, rule, accs[name], success_px, match_px, ref)
        if progress:
            progress(i + 1, n)
    return {"format": "flope.detect_eval/1", "dataset": dataset_root(ds), "views": n, "visibility_rule": asdict(rule),
            "visibility_rule_text": rule.describe(), "dice_reference": reference,
            "models": {name: summarize(accs[name], name, rule, success_px, match_px, n, reference if name != reference else None)
                       for name in models}}


ROWS = [("detection error (px, successes)", "detection_error_px", "{:.2f}"),
        ("detection error (px, matched mean)", "detection_error_px_matched_mean", "{:.2f}"),
        ("detection error (px, matched median)", "detection_error_px_matched_median", "{:.2f}"),
        ("success rate (<= {success_px:g} px)", "success_rate", "{:.2%}"),
        ("precision", "precision", "{:.2%}"), ("recall", "recall", "{:.2%}"),
        ("mask mAP50", "mask_mAP50", "{:.3f}"), ("mask mAP50-95", "mask_mAP50_95", "{:.3f}"),
        ("DICE vs reference", "dice_vs_reference", "{:.3f}"), ("DICE vs truth", "dice_vs_truth", "{:.3f}"),
        ("true flowers / detections", None, None), ("ms per view", "ms_per_view", "{:.1f}")]
SIZE_ROWS = [(f"  success, flowers of {k} visible", k) for k in ("30-300px", "300-1500px", ">=1500px")]
MISS_ROW = "misses: none/neighbour/ignored/assign"   # the counts of MISS_CAUSES (miss_causes)


def format_report(report: dict) -> str:
    """A plain-text table, one column per model."""
    names = list(report["models"])
    ms = [report["models"][n] for n in names]
    sp = ms[0]["success_px"] if ms else 20
    lines = [f"dataset {report['dataset']} ({report['views']} views); true flowers: {report['visibility_rule_text']}; "
             f"pixels at {REF_WIDTH_PX}x{REF_HEIGHT_PX}; DICE reference: {report.get('dice_reference')}"]
    w0 = 38
    cw = max([16] + [len(n) + 2 for n in names])
    lines.append("metric".ljust(w0) + "".join(n.rjust(cw) for n in names))
    for label, key, fmt in ROWS:
        label = label.format(success_px=sp)
        if key is None:
            cells = [f"{m['true_flowers']}/{m['detections']}" for m in ms]
        else:
            cells = []
            for m in ms:
                v = m.get(key)
                cells.append("-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v))
        lines.append(label.ljust(w0) + "".join(c.rjust(cw) for c in cells))
    for label, k in SIZE_ROWS:
        cells = []
        for m in ms:
            b = (m.get("success_by_size") or {}).get(k)
            cells.append("-" if not b or not b["n"] else f"{b['success_rate']:.1%} ({b['n']})")
        lines.append(label.ljust(w0) + "".join(c.rjust(cw) for c in cells))
    cells = []
    for m in ms:
        mc = m.get("misses_by_cause")
        cells.append("-" if not mc else " / ".join(str(mc.get(c, 0)) for c in MISS_CAUSES))
    lines.append(MISS_ROW.ljust(w0) + "".join(c.rjust(cw) for c in cells))
    return "\n".join(lines)


def compare_center_methods(dataset, rule: VisibilityRule = DETECTOR_EVAL_VISIBILITY, max_views: int | None = None) -> dict:
    """Distance (px at 1280x720) from each true flower's ``center_px`` to the centre of its
    exact visible mask by every method of :mod:`flope.detect.centers`: which one is closest."""
    ds = open_dataset(dataset)
    n = view_count(ds, max_views)
    errs = {m: [] for m in CENTER_METHODS}
    for i in range(n):
        v = ds[i]
        h, w = v.flower_id_map.shape
        sx, sy = REF_WIDTH_PX / w, REF_HEIGHT_PX / h
        for g in v.gts:
            if not rule.is_true(g, h, w):
                continue
            m = v.flower_id_map == g.flower_id
            for meth in CENTER_METHODS:
                c = mask_center(m, meth)
                errs[meth].append(float(np.hypot((c[0] - g.center_px[0]) * sx, (c[1] - g.center_px[1]) * sy)))
    return {"views": n, "visibility_rule": rule.describe(),
            "methods": {m: {"mean_px": _mean(e), "median_px": float(np.median(e)) if e else float("nan"),
                            "p95_px": float(np.percentile(e, 95)) if e else float("nan"),
                            "within_20px": float(np.mean(np.asarray(e) <= 20)) if e else float("nan"), "n": len(e)}
                        for m, e in errs.items()}}


def detector_fn(detector) -> Callable:
    """``view -> Detections`` for a :class:`FlowerDetector`."""
    return lambda view: detector.detect(view.rgb)


def dumps(report: dict) -> str:
    return json.dumps(report, indent=2, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))


def tune_confidence(dataset, detector, confs=(0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5), ious=None,
                    rule: VisibilityRule = DETECTOR_EVAL_VISIBILITY, success_px: float = 20.0,
                    max_views: int | None = None) -> dict:
    """The student's score threshold (and, with ``ious``, its NMS IoU threshold) by detection
    F1 (harmonic mean of success rate and precision) on ``dataset`` (use a validation render of
    the *training* plant, never the held-out test plant). The network runs once per view at the
    lowest score threshold (:meth:`FlowerDetector.detect_nms_variants`), NMS at each IoU
    threshold, and each score threshold filters those detections.
    ``ious`` None: the detector's own NMS IoU only. Returns ``{"best_conf", "best_iou",
    "by_conf": {conf: {success_rate, precision, f1, detection_error_px}} (at best_iou),
    "by_iou": {iou: by_conf}}``."""
    confs = sorted(float(c) for c in confs)
    ious = [float(detector.iou)] if ious is None else sorted(float(i) for i in ious)
    old_conf = detector.conf
    detector.conf = confs[0]
    cache: dict = {}

    def raw(v, k):  # the network once per view, then NMS at each IoU threshold
        if v.im_id not in cache:
            cache.clear()   # one view at a time: evaluate_detectors runs every model on a view in turn
            cache[v.im_id] = detector.detect_nms_variants(v.rgb, ious)
        return cache[v.im_id][k]

    def above(v, k, c):
        d = raw(v, k)
        return d.select(np.flatnonzero(np.asarray(d.scores) > c))

    models = {f"{iou:.3f}/{c:.3f}": (lambda v, k=k, c=c: above(v, k, c)) for k, iou in enumerate(ious) for c in confs}
    try:
        rep = evaluate_detectors(dataset, models, rule=rule, success_px=success_px, max_views=max_views)
    finally:
        detector.conf = old_conf
    by_iou = {}
    for iou in ious:
        by = by_iou[iou] = {}
        for c in confs:
            m = rep["models"][f"{iou:.3f}/{c:.3f}"]
            sr, p = float(m["success_rate"]), float(m["precision"]) if np.isfinite(m["precision"]) else 0.0
            by[c] = {"success_rate": sr, "precision": p, "f1": 2 * sr * p / (sr + p) if sr + p > 0 else 0.0,
                     "detection_error_px": m["detection_error_px"]}
    best_iou, best = max(((i, c) for i in ious for c in confs), key=lambda ic: by_iou[ic[0]][ic[1]]["f1"])
    return {"best_conf": best, "best_iou": best_iou, "by_conf": by_iou[best_iou], "by_iou": by_iou,
            "dataset": rep["dataset"], "views": rep["views"]}


def set_checkpoint_conf(path, conf: float, how: str, iou: float | None = None, imgsz: int | None = None) -> None:
    """Store the score threshold ``conf`` (with ``iou``: also the NMS IoU threshold; with
    ``imgsz``: the input size they were chosen at, which becomes the detector's default, the
    training size kept as ``train_imgsz``) and how it was chosen in a flope detector
    checkpoint's meta (atomic rewrite of ``path``). The file is read and validated by
    :func:`~flope.detect.checkpoint.load_checkpoint` first."""
    import torch

    from ..io_utils import atomic_path
    from .checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    ckpt["meta"]["conf"] = float(conf)
    if iou is not None:
        ckpt["meta"]["iou"] = float(iou)
    if imgsz is not None:
        if "imgsz" in ckpt["meta"]:
            ckpt["meta"].setdefault("train_imgsz", ckpt["meta"]["imgsz"])
        ckpt["meta"]["imgsz"] = int(imgsz)
    ckpt["meta"]["conf_chosen_by"] = str(how)
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(ckpt, tmp)
