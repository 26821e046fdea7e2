"""The student at inference: a YOLO-seg flower detector on PyTorch, ONNX Runtime or OpenVINO.

``FlowerDetector(weights, backend=...).detect(rgb)`` returns :class:`Detections` at the
image's own resolution: boxes, scores, 2D centres, instance masks (letterbox undone), and an
empty result when there is no flower. Pre- and post-processing are flope's own numpy code,
shared by every backend, so backends differ only in the network they run:

1. letterbox: resize the long side to ``imgsz`` (aspect kept), pad each side to a multiple of
   32 with grey 114 (Ultralytics' rectangular inference; 1280x720 at 640 -> 640x384 input);
2. network: ``(1, 4 + 1 + 32, A)`` xyxy boxes / score / mask coefficients, ``(1, 32, h/4, w/4)`` protos;
3. confidence threshold, greedy NMS, ``max_det``;
4. masks: each instance's prototype combination is warped (bilinear, inverse affine of the
   letterbox) straight onto the pixels of its box in the original image and thresholded
   at 0.5 probability; pixels outside the box are off (as Ultralytics' ``crop_mask``);
5. (``verifier``, default behind the committed student) the candidates, taken at the
   verifier's low score floor in step 3, rescored by the second-stage CNN
   (:mod:`flope.detect.verify`) and kept at or above its threshold, its probability their score;
6. (``mask_refine``, default) each mask refined on the image's colour edges by the guided
   filter (:mod:`flope.detect.mask_refine`), its centre retaken from the refined mask;
7. (``mask_net``, default behind the committed student when its checkpoint matches) each kept
   flower's mask redrawn from its crop by the second-stage U-Net (:mod:`flope.detect.mask_net`;
   a net fed the raw mask replaces step 6), its centre retaken from the new mask; the
   verifier's centre head, when on, gives the centres last.

Weights: flope's compact checkpoint (``format: flope.detector/1``), read, built and exported
to ONNX by :mod:`flope.detect.checkpoint`.

Images in RGB (docs/conventions.md); boxes pixel-edge ``x1 y1 x2 y2``; centres pixel-centre ``(u, v)``.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import FlopeError
from ._util import pick_device
from .centers import DEFAULT_CENTER_METHOD, mask_center, mask_centers
from .checkpoint import _ExportNet, _file_hash, build_model, default_weights, export_onnx, load_checkpoint
from .mask_refine import GuidedRefineConfig, box_pixel_bounds, refine_mask_window
from .types import Detections

STRIDE = 32
BACKENDS = ("torch", "onnx", "openvino")
MAX_NMS = 3000


def fast_nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy NMS (OpenCV's C++ ``NMSBoxes``), indices best score first; same rule as
    :func:`flope.detect.teacher.nms` (a box is dropped when its IoU with a kept one exceeds ``iou``)."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    b = np.asarray(boxes, np.float64)
    xywh = np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1)
    idx = cv2.dnn.NMSBoxes(xywh.tolist(), np.asarray(scores, np.float64).tolist(), 0.0, float(iou))
    idx = np.asarray(idx, np.int64).reshape(-1)
    return idx[np.argsort(-np.asarray(scores)[idx], kind="stable")]


# ----------------------------------------------------------------------------- backends
class _TorchBackend:
    name = "torch"
    thread_safe = True   # a fused, eval-mode module under inference_mode: no state between calls

    def __init__(self, weights: Path, device: str | None, threads: int | None):
        import torch

        if threads:
            torch.set_num_threads(int(threads))
        self.torch = torch
        self.device = pick_device(device)
        ckpt = load_checkpoint(weights)
        self.meta = ckpt.get("meta", {})
        self.net = _ExportNet.make(build_model(ckpt, weights).fuse(verbose=False), dynamic=False).to(self.device)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with self.torch.inference_mode():
            y, p = self.net(self.torch.from_numpy(x).to(self.device))
        return y.float().cpu().numpy(), p.float().cpu().numpy()


class _OnnxBackend:
    name = "onnx"
    thread_safe = True   # InferenceSession.run may be called from several threads at once

    def __init__(self, weights: Path, device: str | None, threads: int | None, onnx_path: Path | None = None,
                 meta: dict | None = None):
        import onnxruntime as ort

        self.path = Path(onnx_path) if onnx_path else export_onnx(weights)
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = int(threads)
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        avail = ort.get_available_providers()
        want_gpu = (device is None or str(device).startswith("cuda")) and "CUDAExecutionProvider" in avail
        providers = (["CUDAExecutionProvider"] if want_gpu else []) + ["CPUExecutionProvider"]
        self.session = ort.InferenceSession(str(self.path), so, providers=providers)
        # ``meta`` given (a model folder's imgsz / conf / iou): the checkpoint is not read, so the
        # ONNX twin runs without PyTorch
        self.meta = dict(meta) if meta is not None else (load_checkpoint(weights).get("meta", {}) if weights else {})

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, p = self.session.run(["pred", "proto"], {"images": x})
        return y, p


class _OpenVinoBackend:
    name = "openvino"
    thread_safe = True   # one infer request per calling thread (flope.runtime.OpenVinoSession)

    def __init__(self, weights: Path, device: str | None, threads: int | None, onnx_path: Path | None = None,
                 meta: dict | None = None):
        from ..runtime import cpu_session

        if device is not None and not str(device).lower().startswith("cpu"):
            raise FlopeError(f"backend 'openvino' runs on the CPU here, got device {device!r}")
        self.path = Path(onnx_path) if onnx_path else export_onnx(weights)
        self.session = cpu_session(self.path, engine="openvino", threads=threads)
        self.meta = dict(meta) if meta is not None else (load_checkpoint(weights).get("meta", {}) if weights else {})

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, p = self.session.run(["pred", "proto"], {"images": x})
        return y, p


def _resolve_second_stage(arg, cls, default_path: Path, weights_hash: str | None, backend: str = "auto"):
    """``FlowerDetector``'s ``verifier`` / ``mask_net`` argument -> a loaded ``cls`` or None (see
    its doc): None is off, an instance is used as is, ``"auto"`` is the committed file at
    ``default_path`` when it was trained for the detector's weights (its
    ``meta["detector_file_hash"]`` equals ``weights_hash``), else none; anything else is a path.
    Loaded with one ONNX Runtime thread: a second session's thread pool on the cores the
    detector's network uses slowed that network by 1.5x in ``bench_detect`` at two threads."""
    if arg is None:
        return None
    if isinstance(arg, cls):
        return arg
    if isinstance(arg, str) and arg == "auto":
        if weights_hash is None or not default_path.is_file():
            return None
        stage = cls.load(default_path, backend=backend)
        return stage if stage.meta.get("detector_file_hash") == weights_hash else None
    return cls.load(arg, backend=backend)


def _resolve_second_stages(verifier, mask_net, weights: Path | None, engine: str = "onnxruntime") -> tuple:
    """(verifier, mask net) for ``FlowerDetector``; the weights are hashed once, only for "auto".
    ``engine`` "openvino": the stages loaded from files run on OpenVINO too."""
    from .mask_net import FlowerMaskNet, default_mask_net_path
    from .verify import FlowerVerifier, default_verifier_path

    auto = any(isinstance(a, str) and a == "auto" for a in (verifier, mask_net))
    h = _file_hash(Path(weights)) if (auto and weights is not None) else None
    b = "openvino" if engine == "openvino" else "auto"
    return (_resolve_second_stage(verifier, FlowerVerifier, default_verifier_path(), h, b),
            _resolve_second_stage(mask_net, FlowerMaskNet, default_mask_net_path(), h, b))


# ----------------------------------------------------------------------------- pre / post
def letterbox_shape(height: int, width: int, imgsz: int) -> tuple[float, tuple[int, int], tuple[int, int]]:
    """(scale, (new_h, new_w) resized, (in_h, in_w) padded to multiples of 32) for rect inference."""
    r = imgsz / max(height, width)
    nh, nw = max(1, int(round(height * r))), max(1, int(round(width * r)))
    ih, iw = int(np.ceil(nh / STRIDE) * STRIDE), int(np.ceil(nw / STRIDE) * STRIDE)
    return r, (nh, nw), (ih, iw)


def letterbox(rgb: np.ndarray, imgsz: int) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Network input (1, 3, H', W') float32 in [0, 1] and the transform: input = original*r + (pad_x, pad_y)."""
    h, w = rgb.shape[:2]
    r, (nh, nw), (ih, iw) = letterbox_shape(h, w, imgsz)
    img = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nh, nw) != (h, w) else rgb
    top, left = (ih - nh) // 2, (iw - nw) // 2
    img = cv2.copyMakeBorder(img, top, ih - nh - top, left, iw - nw - left, cv2.BORDER_CONSTANT, value=(114, 114, 114))
    x = np.ascontiguousarray(img.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0
    # cv2.resize maps pixel-edge coordinates linearly: x_in = x_orig * (nw / w); use the per-axis scale
    return x, r, (float(left), float(top))


class FlowerDetector:
    """YOLO-seg flower detector. ``detect(rgb)`` -> :class:`Detections` at ``rgb``'s resolution.

    ``weights``: flope detector checkpoint (default: the committed student). ``backend``:
    ``"torch"``, ``"onnx"`` (ONNX Runtime; exported on first use) or ``"openvino"`` (the same ONNX
    twin on OpenVINO's CPU plugin, its verifier and mask net too: :mod:`flope.runtime`).
    ``imgsz``: long side of the network input (default: the training imgsz in the checkpoint).
    ``conf``, ``iou``, ``max_det``: score threshold and NMS IoU threshold (default: the
    checkpoint's ``meta["conf"]`` / ``meta["iou"]``, chosen on a validation render of the training
    plant, else 0.25 / 0.6), cap on detections.
    ``center_method``: how the 2D centre is taken from each mask (:mod:`flope.detect.centers`).
    ``device``: None picks CUDA when available. ``threads``: CPU threads (None: library default).
    ``mask_refine``: refine each mask on the image's colour edges with the guided filter
    (:mod:`flope.detect.mask_refine`; ``refine_config`` its parameters) and take the centre from
    the refined mask; False keeps the network's masks (prototypes at 1/4 of the input).
    ``verifier``: the second stage (:mod:`flope.detect.verify`) that rescores the student's
    candidates above its ``candidate_conf`` and keeps those with probability >= its
    ``threshold`` (their score is then that probability; ``conf`` is not used). ``"auto"``
    (default): the committed verifier when ``weights`` is the student it was trained for (same
    file hash), else none; None: off; a path or a :class:`~flope.detect.verify.FlowerVerifier`.
    ``verifier_centers``: when the verifier has a centre head, each kept flower's centre is the
    one it regresses from its crop (the projected flower origin, which a mask's outline only
    approximates) instead of ``center_method`` on the mask; False keeps the mask's.
    ``mask_net``: the learned second-stage mask (:mod:`flope.detect.mask_net`) that redraws
    each kept flower's mask from its crop; with a net whose input is the network's raw mask it
    replaces the guided filter, else it runs after it. ``"auto"`` (default), None, a path or a
    :class:`~flope.detect.mask_net.FlowerMaskNet`, as ``verifier``.
    """

    def __init__(self, weights: str | Path | None = None, backend: str = "onnx", imgsz: int | None = None,
                 conf: float | None = None, iou: float | None = None, max_det: int = 100,
                 center_method: str = DEFAULT_CENTER_METHOD, device: str | None = None, threads: int | None = None, onnx_path: str | Path | None = None,
                 mask_refine: bool = True, refine_config: GuidedRefineConfig | None = None,
                 verifier="auto", verifier_centers: bool = True, mask_net="auto", meta: dict | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.weights = Path(weights) if weights else default_weights()
        if backend == "torch":
            self.backend = _TorchBackend(self.weights, device, threads)
        elif backend == "onnx":
            self.backend = _OnnxBackend(self.weights, device, threads, Path(onnx_path) if onnx_path else None, meta)
        else:
            self.backend = _OpenVinoBackend(self.weights, device, threads, Path(onnx_path) if onnx_path else None, meta)
        meta = getattr(self.backend, "meta", {}) or {}
        self.imgsz = int(imgsz or meta.get("imgsz", 640))
        conf = conf if conf is not None else meta.get("conf", 0.25)
        iou = iou if iou is not None else meta.get("iou", 0.6)
        self.conf, self.iou, self.max_det = float(conf), float(iou), int(max_det)
        self.center_method = center_method
        self.mask_refine = bool(mask_refine)
        self.refine_config = refine_config or GuidedRefineConfig()
        self.verifier, self.mask_net = _resolve_second_stages(verifier, mask_net, self.weights,
                                                              "openvino" if backend == "openvino" else "onnxruntime")
        self.verifier_centers = bool(verifier_centers)
        self.last_timing: dict[str, float] = {}

    @classmethod
    def from_backend(cls, backend, imgsz: int = 640, conf: float = 0.25, iou: float = 0.6, max_det: int = 100,
                     center_method: str = DEFAULT_CENTER_METHOD, mask_refine: bool = True,
                     refine_config: GuidedRefineConfig | None = None, verifier=None,
                     verifier_centers: bool = True, mask_net=None) -> "FlowerDetector":
        """A detector around any callable ``x (1, 3, H, W) -> (pred, proto)`` (same layout as the
        exported network): for custom runtimes and for testing the pre/post-processing
        (``verifier``, ``mask_net``: None, a path or the loaded stage; "auto" needs weights, so it
        means none)."""
        self = cls.__new__(cls)
        self.weights, self.backend = None, backend
        self.imgsz, self.conf, self.iou, self.max_det = int(imgsz), float(conf), float(iou), int(max_det)
        self.center_method, self.last_timing = center_method, {}
        self.mask_refine, self.refine_config = bool(mask_refine), refine_config or GuidedRefineConfig()
        self.verifier, self.mask_net = _resolve_second_stages(verifier, mask_net, None)
        self.verifier_centers = bool(verifier_centers)
        return self

    @property
    def thread_safe(self) -> bool:
        """Whether ``detect`` may run on several threads at once (the backend says so; the pre-
        and post-processing keep no state between calls, ``last_timing`` is then one of the calls')."""
        return bool(getattr(self.backend, "thread_safe", False))

    @property
    def backend_name(self) -> str:
        return getattr(self.backend, "name", type(self.backend).__name__)

    def __call__(self, rgb: np.ndarray) -> Detections:
        return self.detect(rgb)

    def detect(self, rgb: np.ndarray) -> Detections:
        return self.detect_nms_variants(rgb, (self.iou,))[0]

    def detect_nms_variants(self, rgb: np.ndarray, ious) -> list[Detections]:
        """``detect(rgb)`` once per NMS IoU threshold in ``ious``, from one run of the network
        (the network and the score filter do not depend on the NMS threshold): for tuning it.
        ``last_timing`` holds the network's time and the summed post-processing of all variants."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        t0 = time.perf_counter()
        x, r, pad = letterbox(rgb, self.imgsz)
        t1 = time.perf_counter()
        pred, proto = self.backend(x)
        t2 = time.perf_counter()
        out, t_post, t_verify, t_refine = [], 0.0, 0.0, 0.0
        for iou in ious:
            t3 = time.perf_counter()
            boxes, scores, windows = self._decode(pred[0], proto[0], rgb.shape[:2], x.shape[2:], pad, iou=iou)
            t4 = time.perf_counter()
            vcenters = None
            if self.verifier is not None and len(boxes):   # before the full-image masks: only the kept get them
                scores, vcenters = self.verifier.predict_windows(rgb, boxes, scores, windows)
                k = np.flatnonzero(scores >= self.verifier.config.threshold)
                boxes, scores, windows = boxes[k], scores[k], [windows[j] for j in k]
                vcenters = vcenters[k] if (vcenters is not None and self.verifier_centers) else None
            t5 = time.perf_counter()
            det = self._assemble(boxes, scores, windows, rgb.shape[:2])
            t6 = time.perf_counter()
            if len(det):
                det = self.finish_masks(rgb, det, centers=vcenters is None)
            if vcenters is not None and len(det):        # the verifier's centre head: the flower origin
                det.centers = vcenters.astype(np.float64)
            t_post += (t4 - t3) + (t6 - t5)          # decoding and the full-image masks
            t_verify += t5 - t4
            t_refine += time.perf_counter() - t6
            out.append(det)
        self.last_timing = {"pre_ms": (t1 - t0) * 1e3, "net_ms": (t2 - t1) * 1e3, "post_ms": t_post * 1e3,
                            "verify_ms": t_verify * 1e3, "refine_ms": t_refine * 1e3}
        return out

    @property
    def score_floor(self) -> float:
        """The score the network's candidates must exceed: the verifier's ``candidate_conf``
        when a verifier is on, else ``conf``."""
        return float(self.verifier.config.candidate_conf) if self.verifier is not None else self.conf

    def finish_masks(self, rgb: np.ndarray, det: Detections, centers: bool = True) -> Detections:
        """The kept detections' final masks from the network's (``det``'s, owned by the caller):
        the guided filter (``mask_refine``) and / or the mask net (``mask_net``, which replaces the
        filter when its input is the raw mask; with its ``boxes_from_masks`` the boxes become the
        new masks' tight boxes), centres retaken from the final masks (``centers`` False: the
        caller replaces them, e.g. by the verifier's centre head, so they are not computed)."""
        net = self.mask_net
        if net is None or net.config.input_mask != "raw":
            if self.mask_refine:
                det = self.refine(rgb, det, copy=False)
        if net is not None:
            masks, tight = net.masks(rgb, det, return_boxes=True)
            boxes = tight if net.config.boxes_from_masks else det.boxes
            c = mask_centers(masks, self.center_method) if centers else det.centers
            det = Detections(boxes, det.scores, c, masks, det.image_size)
        return det

    def refine(self, rgb: np.ndarray, det: Detections, copy: bool = True) -> Detections:
        """``det``'s masks refined on ``rgb``'s colour edges (:func:`refine_mask_window`) and kept
        inside their boxes (as the network's), centres retaken from them; a mask the filter
        empties keeps its network mask. Boxes and scores are the network's. ``copy`` False:
        ``det``'s mask array is refined in place (``detect`` owns it)."""
        masks = det.masks.copy() if copy else det.masks
        centers = det.centers.copy()
        h, w = det.image_size
        for i in range(len(masks)):
            u0, v0, u1, v1 = box_pixel_bounds(det.boxes[i], h, w)
            got = refine_mask_window(rgb, masks[i], det.boxes[i], self.refine_config)
            if got is None or u1 <= u0 or v1 <= v0:
                continue
            (x0, y0), win = got
            inside = win[v0 - y0:v1 - y0, u0 - x0:u1 - x0]   # the window contains the box
            if not inside.any():
                continue
            masks[i, v0:v1, u0:u1] = inside
            c = mask_center(inside, self.center_method)
            centers[i] = (c[0] + u0, c[1] + v0)
        return Detections(det.boxes, det.scores, centers, masks, det.image_size)

    def _decode(self, pred: np.ndarray, proto: np.ndarray, image_hw: tuple[int, int], input_hw: tuple[int, int],
                pad: tuple[float, float], iou: float | None = None):
        """Score filter (``score_floor``), NMS, letterbox inverse and each instance's mask on the
        pixels of its box: ``(boxes (N, 4), scores (N,), windows [(u0, v0, bool mask)])``; the
        full-image masks are made by :meth:`_assemble`, for the candidates kept."""
        h, w = image_hw
        nm = proto.shape[0]
        p = pred.T  # (A, 4 + nc + nm)
        nc = p.shape[1] - 4 - nm
        cls_scores = p[:, 4:4 + nc]
        scores = cls_scores.max(1)
        keep = np.flatnonzero(scores > self.score_floor)
        if len(keep) == 0:
            return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), []
        p, scores = p[keep], scores[keep]
        if len(p) > MAX_NMS:  # keep the best candidates only (as Ultralytics' max_nms)
            top = np.argpartition(-scores, MAX_NMS)[:MAX_NMS]
            p, scores = p[top], scores[top]
        k = fast_nms(p[:, :4], scores, self.iou if iou is None else float(iou))[: self.max_det]
        p, scores = p[k], scores[k]
        # letterbox inverse: x_orig = (x_in - pad) * (w / new_w) -- per-axis, from the resized size
        _, (nh, nw), _ = letterbox_shape(h, w, self.imgsz)
        sx, sy = w / nw, h / nh
        boxes = (p[:, :4] - [pad[0], pad[1], pad[0], pad[1]]) * [sx, sy, sx, sy]
        boxes = np.clip(boxes, 0, [w, h, w, h]).astype(np.float32)
        coefs = p[:, 4 + nc:]
        ph, pw = proto.shape[1:]
        down_x, down_y = input_hw[1] / pw, input_hw[0] / ph  # 4
        windows, ok = [], np.ones(len(p), bool)
        for i in range(len(p)):
            x1, y1, x2, y2 = boxes[i]
            # output pixels whose centres lie in the box
            u0, u1 = int(np.ceil(x1 - 0.5)), int(np.floor(x2 - 0.5))
            v0, v1 = int(np.ceil(y1 - 0.5)), int(np.floor(y2 - 0.5))
            u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w - 1), min(v1, h - 1)
            if u1 < u0 or v1 < v0:
                ok[i] = False
                continue
            # proto crop covering the box (+1 cell margin)
            px0 = max(int(np.floor(((u0 + 0.5) / sx + pad[0]) / down_x - 0.5)) - 1, 0)
            px1 = min(int(np.ceil(((u1 + 0.5) / sx + pad[0]) / down_x - 0.5)) + 2, pw)
            py0 = max(int(np.floor(((v0 + 0.5) / sy + pad[1]) / down_y - 0.5)) - 1, 0)
            py1 = min(int(np.ceil(((v1 + 0.5) / sy + pad[1]) / down_y - 0.5)) + 2, ph)
            crop = proto[:, py0:py1, px0:px1]
            logit = (coefs[i] @ crop.reshape(nm, -1)).reshape(py1 - py0, px1 - px0).astype(np.float32)
            # output pixel (u, v) -> proto coords: ((u + 0.5) / s + pad) / down - 0.5 - crop origin
            ax, ay = 1.0 / (sx * down_x), 1.0 / (sy * down_y)
            bx = ((u0 + 0.5) / sx + pad[0]) / down_x - 0.5 - px0
            by = ((v0 + 0.5) / sy + pad[1]) / down_y - 0.5 - py0
            M = np.array([[ax, 0.0, bx], [0.0, ay, by]], np.float64)
            warped = cv2.warpAffine(logit, M, (u1 - u0 + 1, v1 - v0 + 1), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_REPLICATE)
            m = warped > 0.0
            if not m.any():
                ok[i] = False
                continue
            windows.append((u0, v0, m))
        return boxes[ok], scores[ok].astype(np.float32), windows

    def _assemble(self, boxes: np.ndarray, scores: np.ndarray, windows, image_hw: tuple[int, int]) -> Detections:
        """Full-image masks and centres (``center_method``) of decoded candidates."""
        h, w = image_hw
        if len(boxes) == 0:
            return Detections.empty(h, w)
        masks = np.zeros((len(boxes), h, w), bool)
        centers = np.full((len(boxes), 2), np.nan)
        for i, (u0, v0, m) in enumerate(windows):
            masks[i, v0:v0 + m.shape[0], u0:u0 + m.shape[1]] = m
            c = mask_center(m, self.center_method)
            centers[i] = (c[0] + u0, c[1] + v0)
        return Detections(boxes, scores, centers, masks, (h, w))
