"""Teachers: who labels the rendered views the student learns from.

- :class:`ExactTeacher` reads the renderer's flower-id map: one instance per visible flower,
  exact box and mask. The default on the embedded plant, and the reference for
  :func:`teacher_quality`.
- :class:`GroundedSamTeacher` is the FloPE teacher: Grounding DINO boxes for a text prompt
  ("white flower", box and text thresholds 0.3), boxes far larger than the median dropped,
  then one SAM mask per remaining box (instances, never a union), through Hugging Face
  transformers. Any SAM family model transformers loads with ``AutoModelForMaskGeneration``
  works (SAM, SAM-HQ, SAM 2).

Labels of a whole dataset are stored by :func:`label_dataset` and read back with
:class:`TeacherLabels`::

    LABELS/labels.json           {"format": "flope.teacher_labels/1", "teacher": {...}, "dataset": root, "im_ids": [...]}
    LABELS/{im_id:06d}.npz       boxes (N,4) x1y1x2y2, scores (N,), centers (N,2), masks packed bits + shape

Images are RGB (docs/conventions.md); boxes are pixel-edge ``x1, y1, x2, y2``, centres in
flope's pixel-centre convention (see :class:`flope.detect.types.Detections`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Protocol

import numpy as np

from ..errors import FlopeError, FormatError, OutputExistsError
from ..io_utils import atomic_path, read_json, write_json_atomic
from ._util import dataset_root, open_dataset, pick_device
from .centers import DEFAULT_CENTER_METHOD, mask_boxes, mask_centers
from .matching import box_iou, hungarian, mask_dice, mask_iou
from .types import Detections

LABELS_FORMAT = "flope.teacher_labels/1"


class Teacher(Protocol):
    name: str

    def label(self, view) -> Detections: ...

    def config(self) -> dict: ...


# ----------------------------------------------------------------------------- exact teacher
@dataclass
class ExactTeacher:
    """Instances straight from the renderer's flower-id map (``view.flower_id_map``, -1 = none).

    Every flower with at least ``min_pixels`` visible pixels becomes one instance: its exact
    visible mask, the mask's tight box, the ``center_method`` centre of the mask, score 1.
    """

    min_pixels: int = 20
    center_method: str = DEFAULT_CENTER_METHOD
    name: str = "exact"

    def config(self) -> dict:
        return {"name": self.name, "min_pixels": self.min_pixels, "center_method": self.center_method}

    def label(self, view) -> Detections:
        ids_map = np.asarray(view.flower_id_map)
        h, w = ids_map.shape
        ids, counts = np.unique(ids_map[ids_map >= 0], return_counts=True)
        ids = ids[counts >= self.min_pixels]
        if len(ids) == 0:
            return Detections.empty(h, w)
        masks = np.stack([ids_map == i for i in ids])
        return Detections(mask_boxes(masks), np.ones(len(ids)), mask_centers(masks, self.center_method), masks, (h, w))


# ----------------------------------------------------------------------------- Grounding DINO + SAM
HOW_TO_GET_WEIGHTS = (
    "Model weights cannot be downloaded on this machine. On a machine with internet run\n"
    "    huggingface-cli download {model_id} --local-dir models/{short}\n"
    "(or: python -c \"from transformers import AutoModel, AutoProcessor; "
    "AutoModel.from_pretrained('{model_id}').save_pretrained('models/{short}'); "
    "AutoProcessor.from_pretrained('{model_id}').save_pretrained('models/{short}')\"),\n"
    "copy the folder here and pass it: --{flag} models/{short} (library: GroundedSamTeacher({arg}='models/{short}'))."
)


def _load_pretrained(loader: Callable, model_id: str, what: str, flag: str, arg: str, local_files_only: bool | None):
    """``loader(model_id)`` with a clear error when the weights are missing."""
    p = Path(model_id)
    if p.exists() and not p.is_dir():
        raise FlopeError(f"{model_id}: {what} must be a Hugging Face model id or a folder saved with save_pretrained")
    kwargs = {}
    if local_files_only is not None:
        kwargs["local_files_only"] = local_files_only
    try:
        return loader(str(model_id), **kwargs)
    except (OSError, ValueError) as e:  # transformers raises OSError (missing files / no network) or ValueError
        short = p.name if p.name else str(model_id).split("/")[-1]
        raise FlopeError(
            f"{model_id}: cannot load the {what} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}).\n"
            + HOW_TO_GET_WEIGHTS.format(model_id=model_id if not p.exists() else f"<hub id of {what}>",
                                        short=short, flag=flag, arg=arg)
        ) from e


def normalize_prompt(prompt: str) -> str:
    """Grounding DINO wants lower-case phrases each ending with a period: "white flower." ."""
    p = prompt.strip().lower()
    if not p:
        raise ValueError("the text prompt is empty")
    return p if p.endswith(".") else p + "."


def drop_oversized_boxes(boxes: np.ndarray, max_area_ratio: float) -> np.ndarray:
    """Bool keep-mask: boxes whose area is at most ``max_area_ratio`` x the median box area.

    Grounding DINO often adds one box around a whole cluster of flowers; it is far larger than
    the single flowers. With fewer than 3 boxes the median is not meaningful: all are kept.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(boxes) < 3 or max_area_ratio is None or max_area_ratio <= 0:
        return np.ones(len(boxes), bool)
    area = np.prod(np.clip(boxes[:, 2:] - boxes[:, :2], 0, None), axis=1)
    return area <= max_area_ratio * np.median(area)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression, best score first."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    keep = []
    while len(order):
        i = order[0]
        keep.append(i)
        if len(order) == 1:
            break
        ious = box_iou(boxes[i:i + 1], boxes[order[1:]])[0]
        order = order[1:][ious <= iou]
    return np.array(keep, dtype=np.int64)


@dataclass
class GroundedSamTeacher:
    """FloPE's teacher: Grounding DINO (text-prompted boxes) then SAM (one mask per box).

    ``dino`` / ``sam``: Hugging Face model ids or local folders (``save_pretrained`` layout).
    ``box_threshold`` / ``text_threshold``: as Grounding DINO's post-processing (paper 0.3/0.3).
    ``max_box_area_ratio``: boxes larger than this x the median box area are dropped.
    ``nms_iou``: duplicates of one flower suppressed above this box IoU (None: off).
    ``device``: None picks CUDA when available. ``local_files_only``: passed to
    ``from_pretrained`` (None: transformers' default, honours ``HF_HUB_OFFLINE``).
    """

    dino: str = "IDEA-Research/grounding-dino-tiny"
    sam: str = "facebook/sam-vit-huge"
    prompt: str = "white flower"
    box_threshold: float = 0.3
    text_threshold: float = 0.3
    max_box_area_ratio: float = 4.0
    nms_iou: float | None = 0.7
    min_mask_pixels: int = 10
    center_method: str = DEFAULT_CENTER_METHOD
    device: str | None = None
    local_files_only: bool | None = None
    name: str = "grounded-sam"
    _loaded: dict = field(default_factory=dict, repr=False)

    def config(self) -> dict:
        return {k: v for k, v in asdict(self).items() if not k.startswith("_") and k != "local_files_only"}

    def _load(self):
        if self._loaded:
            return self._loaded
        from transformers import AutoModelForMaskGeneration, AutoModelForZeroShotObjectDetection, AutoProcessor

        dev = pick_device(self.device)
        dproc = _load_pretrained(AutoProcessor.from_pretrained, self.dino, "Grounding DINO processor", "dino", "dino", self.local_files_only)
        dmodel = _load_pretrained(AutoModelForZeroShotObjectDetection.from_pretrained, self.dino, "Grounding DINO model", "dino", "dino", self.local_files_only)
        sproc = _load_pretrained(AutoProcessor.from_pretrained, self.sam, "SAM processor", "sam", "sam", self.local_files_only)
        smodel = _load_pretrained(AutoModelForMaskGeneration.from_pretrained, self.sam, "SAM model", "sam", "sam", self.local_files_only)
        self._loaded.update(device=dev, dproc=dproc, dmodel=dmodel.to(dev).eval(), sproc=sproc, smodel=smodel.to(dev).eval())
        return self._loaded

    def detect_boxes(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grounding DINO on one RGB image: ((N, 4) x1y1x2y2 boxes, (N,) scores), filtered."""
        import torch

        m = self._load()
        h, w = rgb.shape[:2]
        inputs = m["dproc"](images=rgb, text=normalize_prompt(self.prompt), return_tensors="pt").to(m["device"])
        with torch.inference_mode():
            out = m["dmodel"](**inputs)
        res = m["dproc"].post_process_grounded_object_detection(
            out, inputs["input_ids"], threshold=self.box_threshold, text_threshold=self.text_threshold,
            target_sizes=[(h, w)])[0]
        boxes = res["boxes"].detach().float().cpu().numpy().reshape(-1, 4)
        scores = res["scores"].detach().float().cpu().numpy().reshape(-1)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        ok = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        boxes, scores = boxes[ok], scores[ok]
        keep = drop_oversized_boxes(boxes, self.max_box_area_ratio)
        boxes, scores = boxes[keep], scores[keep]
        if self.nms_iou is not None and len(boxes):
            k = nms(boxes, scores, self.nms_iou)
            boxes, scores = boxes[k], scores[k]
        return boxes, scores

    def segment_boxes(self, rgb: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """SAM on one RGB image, one box prompt per flower: (N, H, W) bool masks, one per box."""
        import torch

        h, w = rgb.shape[:2]
        if len(boxes) == 0:
            return np.zeros((0, h, w), bool)
        m = self._load()
        inputs = m["sproc"](images=rgb, input_boxes=[[[float(x) for x in b] for b in boxes]], return_tensors="pt").to(m["device"])
        with torch.inference_mode():
            out = m["smodel"](**inputs, multimask_output=False)
        post_args = [out.pred_masks.cpu(), inputs["original_sizes"].cpu()]
        if "reshaped_input_sizes" in inputs:  # SAM / SAM-HQ (SAM 2's processor does not take it)
            post_args.append(inputs["reshaped_input_sizes"].cpu())
        masks = m["sproc"].post_process_masks(*post_args)[0]  # (N, 1, H, W)
        masks = np.asarray(masks.numpy() if hasattr(masks, "numpy") else masks).astype(bool)
        if masks.ndim == 4:
            masks = masks[:, 0]
        return masks.reshape(len(boxes), h, w)

    def label(self, view_or_rgb) -> Detections:
        rgb = np.asarray(getattr(view_or_rgb, "rgb", view_or_rgb))
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        boxes, scores = self.detect_boxes(rgb)
        masks = self.segment_boxes(rgb, boxes)
        # SAM masks may leak outside the prompt box a little; keep them, but drop empty ones
        keep = masks.reshape(len(masks), h * w).sum(1) >= self.min_mask_pixels
        boxes, scores, masks = boxes[keep], scores[keep], masks[keep]
        if len(boxes) == 0:
            return Detections.empty(h, w)
        return Detections(boxes, scores, mask_centers(masks, self.center_method), masks, (h, w))


def make_teacher(name: str = "exact", **kwargs) -> Teacher:
    """``"exact"`` -> :class:`ExactTeacher`; ``"grounded-sam"`` -> :class:`GroundedSamTeacher` (kwargs: its fields)."""
    if name == "exact":
        return ExactTeacher(**{k: v for k, v in kwargs.items() if k in ("min_pixels", "center_method")})
    if name in ("grounded-sam", "grounded_sam", "dino-sam"):
        return GroundedSamTeacher(**kwargs)
    raise ValueError(f"unknown teacher {name!r}: expected 'exact' or 'grounded-sam'")


# ----------------------------------------------------------------------------- stored labels
def save_detections(path: Path, det: Detections) -> None:
    h, w = det.image_size
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, boxes=det.boxes, scores=det.scores, centers=det.centers,
                                masks=np.packbits(det.masks.reshape(len(det), h * w), axis=1),
                                shape=np.array([len(det), h, w], np.int64))


def load_detections(path: Path) -> Detections:
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise FormatError(path, "<file>", f"unreadable labels ({e})") from None
    for key in ("boxes", "scores", "centers", "masks", "shape"):
        if key not in z:
            raise FormatError(path, key, "missing")
    n, h, w = (int(x) for x in z["shape"])
    masks = np.unpackbits(z["masks"], axis=1, count=h * w).astype(bool).reshape(n, h, w) if n else np.zeros((0, h, w), bool)
    return Detections(z["boxes"], z["scores"], z["centers"], masks, (h, w))


class TeacherLabels:
    """Labels written by :func:`label_dataset`; ``labels[im_id]`` -> :class:`Detections`.

    Also acts as a teacher (``label(view)`` looks the view up by ``im_id``)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.meta_path = self.folder / "labels.json"
        self.meta = read_json(self.meta_path)
        if not isinstance(self.meta, dict) or self.meta.get("format") != LABELS_FORMAT:
            raise FormatError(self.meta_path, "format", f"expected {LABELS_FORMAT!r}")
        self.im_ids = [int(i) for i in self.meta.get("im_ids", [])]
        self.name = str(self.meta.get("teacher", {}).get("name", "labels"))

    def config(self) -> dict:
        return dict(self.meta.get("teacher", {}), labels=str(self.folder))

    def __contains__(self, im_id: int) -> bool:
        return (self.folder / f"{int(im_id):06d}.npz").exists()

    def __getitem__(self, im_id: int) -> Detections:
        p = self.folder / f"{int(im_id):06d}.npz"
        if not p.exists():
            raise FormatError(p, "<file>", f"no teacher labels for image {im_id} (run `flope detect teacher-label` on this dataset)")
        return load_detections(p)

    def label(self, view) -> Detections:
        return self[view.im_id]


def label_dataset(dataset, teacher: Teacher, out_dir: str | Path, overwrite: bool = False, resume: bool = True,
                  progress: Callable[[int, int], None] | None = None) -> TeacherLabels:
    """Run ``teacher`` on every view of ``dataset`` (a path or a :class:`BopDataset`) and store
    the labels in ``out_dir`` (layout in the module doc). Views already labelled by the same
    teacher configuration are skipped when ``resume``; a folder labelled by another teacher
    configuration is refused unless ``overwrite``."""
    ds = open_dataset(dataset)
    out = Path(out_dir)
    meta = {"format": LABELS_FORMAT, "teacher": teacher.config(), "dataset": dataset_root(ds),
            "im_ids": [int(i) for i in getattr(ds, "im_ids", range(len(ds)))], "complete": False}
    meta_path = out / "labels.json"
    if meta_path.exists() and not overwrite:
        old = read_json(meta_path)
        if old.get("teacher") != meta["teacher"] or old.get("im_ids") != meta["im_ids"]:
            raise OutputExistsError(f"{meta_path}: holds labels of another teacher or dataset; pass overwrite=True (--overwrite)")
    elif meta_path.exists() and overwrite:
        for p in out.glob("*.npz"):
            p.unlink()
    write_json_atomic(meta_path, meta)
    t0 = time.perf_counter()
    n_done = 0
    for i in range(len(ds)):
        im_id = meta["im_ids"][i]
        p = out / f"{im_id:06d}.npz"
        if resume and p.exists():
            continue
        save_detections(p, teacher.label(ds[i]))
        n_done += 1
        if progress:
            progress(i + 1, len(ds))
    meta["complete"] = True
    meta["seconds"] = round(time.perf_counter() - t0, 3)
    meta["views_labelled_now"] = n_done
    write_json_atomic(meta_path, meta)
    return TeacherLabels(out)


# ----------------------------------------------------------------------------- quality report
def compare_instances(pred: Detections, ref: Detections, iou_match: float = 0.5) -> dict:
    """Match ``pred`` to ``ref`` instances one-to-one (Hungarian on 1 - mask IoU, pairs with
    IoU >= ``iou_match``) and measure the matched pairs: box IoU, mask DICE, mask IoU."""
    iou = mask_iou(pred.masks, ref.masks)
    pairs = hungarian(1.0 - iou, max_cost=1.0 - iou_match) if iou.size else []
    dice = mask_dice(pred.masks, ref.masks) if pairs else np.zeros((0, 0))
    biou = box_iou(pred.boxes, ref.boxes) if pairs else np.zeros((0, 0))
    return {"pairs": pairs, "box_iou": [float(biou[i, j]) for i, j in pairs], "dice": [float(dice[i, j]) for i, j in pairs],
            "mask_iou": [float(iou[i, j]) for i, j in pairs],
            "n_pred": len(pred), "n_ref": len(ref), "false": len(pred) - len(pairs), "missed": len(ref) - len(pairs)}


def teacher_quality(dataset, teacher: Teacher | TeacherLabels, reference: Teacher | None = None,
                    iou_match: float = 0.5) -> dict:
    """Quality of a teacher's labels against the exact labels from the flower-id maps.

    Per dataset: mean box IoU and mask DICE over matched instances, counts of missed
    (reference instances without a match) and false (teacher instances without a match)
    flowers, precision and recall. Matching: Hungarian on mask IoU, a match needs IoU >= ``iou_match``.
    """
    ds = open_dataset(dataset)
    reference = reference or ExactTeacher()
    agg = {"box_iou": [], "dice": [], "mask_iou": [], "n_pred": 0, "n_ref": 0, "false": 0, "missed": 0}
    for i in range(len(ds)):
        v = ds[i]
        r = compare_instances(teacher.label(v), reference.label(v), iou_match)
        for k in ("box_iou", "dice", "mask_iou"):
            agg[k] += r[k]
        for k in ("n_pred", "n_ref", "false", "missed"):
            agg[k] += r[k]
    matched = len(agg["dice"])
    return {
        "teacher": teacher.config(), "reference": reference.config(), "views": len(ds), "iou_match": iou_match,
        "instances_teacher": agg["n_pred"], "instances_reference": agg["n_ref"], "matched": matched,
        "missed": agg["missed"], "false": agg["false"],
        "precision": matched / agg["n_pred"] if agg["n_pred"] else float("nan"),
        "recall": matched / agg["n_ref"] if agg["n_ref"] else float("nan"),
        "box_iou_mean": float(np.mean(agg["box_iou"])) if matched else float("nan"),
        "dice_mean": float(np.mean(agg["dice"])) if matched else float("nan"),
        "mask_iou_mean": float(np.mean(agg["mask_iou"])) if matched else float("nan"),
    }


def format_quality(report: dict) -> str:
    return (f"teacher {report['teacher'].get('name')} vs {report['reference'].get('name')} on {report['views']} views: "
            f"matched {report['matched']}/{report['instances_reference']}, missed {report['missed']}, false {report['false']}, "
            f"box IoU {report['box_iou_mean']:.3f}, mask DICE {report['dice_mean']:.3f} (match: mask IoU >= {report['iou_match']})")
