"""A second stage that rescores the student's candidates: a tiny CNN verifier.

The YOLO11n-seg student's score separates flowers from white buds and white background only so
well; a lower score threshold finds more of the small, half-hidden flowers but lets those in.
The verifier looks again at every candidate the student proposes at a low score
(``candidate_conf``, default 0.02): a 40 × 40 crop around its box (1.5 × the box's long side,
RGB) with the candidate's *network* mask as a fourth channel, plus the student's score and the
log areas of its box and mask. It returns the probability that the candidate is a successful
detection — matched to a true flower within 20 px, the evaluation's rule
(:mod:`flope.detect.evaluate`) — and :class:`~flope.detect.detector.FlowerDetector` keeps the
candidates at or above ``threshold`` with that probability as their score, before the guided
mask refinement (so the refinement runs on the kept candidates only).

With ``VerifierConfig.center_head`` the same network also regresses where the flower's centre
(``GtFlower.center_px``, the projected flower origin: the top of the pistil dome) lies in the
crop, and the detector takes each kept flower's 2D centre from it instead of from its mask's
outline. The outline only approximates that point: a petal hidden by a leaf, two touching
flowers under one mask, or an oblique flower's raised pistil move the outline's centre off it,
while the crop still shows the pistil.

- :func:`verifier_crops`, :func:`verifier_features`: the inputs, batch-first.
- :func:`make_net`: four 3×3 conv blocks (width 16-32-64-64) → global pool, concatenated with
  the three features → 64 → 1 logit (~65 k parameters), plus 2 centre offsets with the head.
- :func:`crop_frames`: each crop's centre and side; :func:`image_to_crop_center`,
  :func:`crop_center_to_image`: a point's offset from a crop's centre in units of the crop's
  side (the head's output), and back to image pixels.
- :class:`FlowerVerifier`: load a checkpoint (``torch.load(weights_only=True)``) and score, on
  ONNX Runtime (the ``.onnx`` twin :func:`save_verifier` writes) or PyTorch.
- :mod:`flope.detect.verify_train`: the training data (candidates of the student on training
  renders, labelled by the evaluation's matching), the training loop and the threshold;
  ``flope train verifier`` is the command (it picks ``threshold`` by detection F1 on a
  validation render of the training plant).

Images are RGB uint8 (H, W, 3); boxes pixel-edge ``x1, y1, x2, y2`` (:class:`Detections`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import FormatError
from ..geometry.camera import REF_WIDTH_PX
from ..io_utils import write_bytes_atomic
from ._util import write_stage_sidecar
from .types import Detections
from ..models import DEFAULT_MODELS_DIR

FORMAT = "flope.verifier/1"
N_FEATURES = 3


@dataclass
class VerifierConfig:
    """``crop_size`` px square crops at ``crop_scale`` × the box's long side; ``width`` of the
    first conv block; the student's candidates above ``candidate_conf`` are verified and those
    with probability >= ``threshold`` kept. ``center_head``: the network also regresses the
    flower's centre in the crop (trained with ``center_weight`` × its smooth-L1 loss in crop
    pixels beside the BCE)."""

    crop_size: int = 40
    crop_scale: float = 1.5
    width: int = 16
    candidate_conf: float = 0.02
    threshold: float = 0.4
    center_head: bool = False
    center_weight: float = 0.3


def crop_frames(boxes: np.ndarray, scale: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Each box's crop (:func:`verifier_crops`): its centre ``(u, v)`` (N, 2), the box centre, and
    its side (N,) in image pixels, ``scale`` × the box's long side + 2 px."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    centre = np.stack([(b[:, 0] + b[:, 2]) / 2.0, (b[:, 1] + b[:, 3]) / 2.0], 1)
    return centre, np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) * scale + 2.0


def crop_center_to_image(boxes: np.ndarray, offsets: np.ndarray, scale: float = 1.5) -> np.ndarray:
    """(N, 2) ``(u, v)`` image pixels (pixel-centre convention) of centre-head ``offsets`` (N, 2):
    offsets from the crop's centre (where the box centre lies) in units of the crop's side, in
    the crop of :func:`verifier_crops` for each box. The inverse of :func:`image_to_crop_center`."""
    centre, side = crop_frames(boxes, scale)
    return centre + np.asarray(offsets, np.float64).reshape(-1, 2) * side[:, None]


def image_to_crop_center(boxes: np.ndarray, points_uv: np.ndarray, scale: float = 1.5) -> np.ndarray:
    """(N, 2) offsets, in units of the crop's side, of image points ``(u, v)`` from each box's crop
    centre: the centre head's training target (the true flower centre ``GtFlower.center_px``)."""
    centre, side = crop_frames(boxes, scale)
    return (np.asarray(points_uv, np.float64).reshape(-1, 2) - centre) / side[:, None]


def _crop_region(box, size: int, scale: float, H: int, W: int):
    """The crop's affine scale ``a``, half side and centre (:func:`crop_frames`), and the image
    window ``(u0, v0, u1, v1)`` it reads."""
    (c,), (side,) = crop_frames(box, scale)
    cx, cy, half = float(c[0]), float(c[1]), float(side) / 2.0
    u0, v0 = int(max(np.floor(cx - half) - 1, 0)), int(max(np.floor(cy - half) - 1, 0))
    u1, v1 = int(min(np.ceil(cx + half) + 2, W)), int(min(np.ceil(cy + half) + 2, H))
    return size / (2.0 * half), half, cx, cy, (u0, v0, u1, v1)


def crops_from_windows(rgb: np.ndarray, boxes: np.ndarray, windows, size: int = 40, scale: float = 1.5) -> np.ndarray:
    """:func:`verifier_crops` from per-candidate mask windows ``(u0, v0, mask)`` (the mask is
    zero outside its window: the detector's box-sized masks, before they are pasted into
    full-image arrays)."""
    rgb = np.asarray(rgb)
    H, W = rgb.shape[:2]
    out = np.zeros((len(boxes), size, size, 4), np.uint8)
    for i, box in enumerate(np.asarray(boxes, np.float64).reshape(-1, 4)):
        a, half, cx, cy, (u0, v0, u1, v1) = _crop_region(box, size, scale, H, W)
        if u1 <= u0 or v1 <= v0:
            continue
        flags = cv2.INTER_AREA if half > size else cv2.INTER_LINEAR
        # image pixel x maps to a * x + size / 2 - cx * a; a window starting at (x0, y0) shifts it
        M = np.array([[a, 0.0, size / 2.0 - (cx - u0) * a], [0.0, a, size / 2.0 - (cy - v0) * a]], np.float32)
        out[i, :, :, :3] = cv2.warpAffine(np.ascontiguousarray(rgb[v0:v1, u0:u1]), M, (size, size), flags=flags,
                                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        mx0, my0, m = windows[i]
        if m.size == 0:
            continue
        Mm = np.array([[a, 0.0, size / 2.0 - (cx - mx0) * a], [0.0, a, size / 2.0 - (cy - my0) * a]], np.float32)
        out[i, :, :, 3] = cv2.warpAffine(np.ascontiguousarray(m, dtype=np.uint8) * np.uint8(255), Mm, (size, size),
                                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out


def verifier_crops(rgb: np.ndarray, masks: np.ndarray, boxes: np.ndarray, size: int = 40,
                   scale: float = 1.5) -> np.ndarray:
    """(N, size, size, 4) uint8: RGB crops centred on each box, side ``scale`` × the box's long
    side, with the instance mask (0 / 255) as the fourth channel; outside the image is black.
    Only the window each crop covers is read (no full-image pass per candidate)."""
    H, W = np.asarray(rgb).shape[:2]
    windows = []
    for i, box in enumerate(np.asarray(boxes, np.float64).reshape(-1, 4)):
        _, _, _, _, (u0, v0, u1, v1) = _crop_region(box, size, scale, H, W)
        windows.append((u0, v0, masks[i][v0:max(v1, v0), u0:max(u1, u0)]))
    return crops_from_windows(rgb, boxes, windows, size, scale)


def features_from_windows(boxes: np.ndarray, scores: np.ndarray, mask_pixels: np.ndarray,
                          image_width: int = REF_WIDTH_PX) -> np.ndarray:
    """(N, 3) float32 from the mask pixel counts (see :func:`verifier_features`)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    k = (REF_WIDTH_PX / float(image_width)) ** 2      # areas in pixels of a 1280-wide image
    area = np.log((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) * k + 1.0)
    marea = np.log(np.asarray(mask_pixels, np.float64).reshape(-1) * k + 1.0)
    return np.stack([np.asarray(scores, np.float64).reshape(-1), area, marea], 1).astype(np.float32)


def verifier_features(boxes: np.ndarray, scores: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(N, 3) float32: the student's score, log(box area + 1), log(mask area + 1) — areas in
    pixels of the image scaled to 1280 wide (the training renders' width; the student runs at an
    input scaled the same way), the mask's pixels counted inside its box, where the student's
    masks lie."""
    from .mask_refine import box_pixel_bounds

    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    npx = np.zeros(len(b))
    for i, box in enumerate(b):
        u0, v0, u1, v1 = box_pixel_bounds(box, *masks[i].shape)
        npx[i] = np.count_nonzero(masks[i][v0:v1, u0:u1]) if (u1 > u0 and v1 > v0) else 0
    return features_from_windows(b, scores, npx, masks.shape[-1])


def _torch():
    import torch

    return torch


def make_net(width: int = 16, center_head: bool = False):
    """The verifier network (see the module doc); input (N, 4, S, S) in [0, 1] and (N, 3). Output:
    (N,) logits, or with ``center_head`` a tuple of those and (N, 2) flower-centre offsets in the
    crop (crop-side units about its centre pixel ``S / 2``; :func:`crop_center_to_image`)."""
    torch = _torch()
    nn = torch.nn

    def blk(a, b):
        return nn.Sequential(nn.Conv2d(a, b, 3, padding=1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True))

    class VerifierNet(nn.Module):
        def __init__(self, w: int, center_head: bool):
            super().__init__()
            self.center_head = center_head
            self.f = nn.Sequential(blk(4, w), nn.MaxPool2d(2), blk(w, 2 * w), nn.MaxPool2d(2), blk(2 * w, 4 * w),
                                   nn.MaxPool2d(2), blk(4 * w, 4 * w), nn.AdaptiveAvgPool2d(1), nn.Flatten())
            self.h = nn.Sequential(nn.Linear(4 * w + N_FEATURES, 64), nn.ReLU(inplace=True),
                                   nn.Linear(64, 3 if center_head else 1))

        def forward(self, x, f):
            o = self.h(torch.cat([self.f(x), f], 1))
            return (o[:, 0], o[:, 1:]) if self.center_head else o[:, 0]

    return VerifierNet(int(width), bool(center_head))


def _to_tensor(crops: np.ndarray):
    torch = _torch()
    return torch.from_numpy(np.ascontiguousarray(crops.transpose(0, 3, 1, 2))).float().div_(255.0)


def default_verifier_path() -> Path:
    return DEFAULT_MODELS_DIR / "flower-verifier.pt"


class FlowerVerifier:
    """Scores candidates: ``verifier(rgb, detections)`` → (N,) probabilities. The network runs on
    ONNX Runtime when the checkpoint has its ``.onnx`` twin beside it (``backend`` "auto" or
    "onnx"; ~6× faster than eager PyTorch for this tiny net on a CPU), else on PyTorch in eval
    mode without gradients. ``threads``: ONNX Runtime intra-op threads (default 1: no thread
    pool of its own, whose spinning would slow the detector's network run beside it)."""

    def __init__(self, net, config: VerifierConfig, meta: dict | None = None, path: Path | None = None,
                 session=None):
        self.net = net.eval() if net is not None else None   # None: the ONNX twin runs alone
        self.config = config
        self.meta = meta or {}
        self.path = path
        self.session = session

    @property
    def backend(self) -> str:
        return "onnx" if self.session is not None else "torch"

    @classmethod
    def load(cls, path: str | Path | None = None, backend: str = "auto", threads: int = 1) -> "FlowerVerifier":
        from ._util import STAGE_BACKENDS, read_stage_checkpoint, stage_onnx_session, torch_available

        if backend not in STAGE_BACKENDS:
            raise ValueError(f"backend must be one of {STAGE_BACKENDS}, got {backend!r}")
        p = Path(path) if path else default_verifier_path()
        if not p.is_file():
            raise FormatError(p, "<file>", "does not exist (train one with `flope train verifier`)")
        if backend != "torch" and not torch_available():   # inference-only install: the twin + sidecar
            return cls._load_onnx_only(p, threads, backend)
        ck = read_stage_checkpoint(p, FORMAT)
        try:
            cfg = VerifierConfig(**ck["config"])
        except (KeyError, TypeError) as e:
            raise FormatError(p, "config", f"not a VerifierConfig: {e}") from None
        net = make_net(cfg.width, cfg.center_head)
        try:
            net.load_state_dict(ck["state_dict"])
        except (KeyError, RuntimeError) as e:
            raise FormatError(p, "state_dict", f"does not match the config: {e}") from None
        onnx_path = p.with_suffix(".onnx")
        if backend in ("onnx", "openvino") and not onnx_path.is_file():
            raise FormatError(onnx_path, "<file>", "does not exist (save_verifier writes it beside the .pt)")
        session = stage_onnx_session(onnx_path, backend, threads)
        return cls(net, cfg, json.loads(ck.get("meta", "{}")), p, session)

    @classmethod
    def _load_onnx_only(cls, p: Path, threads: int, backend: str = "auto") -> "FlowerVerifier":
        from ._util import load_onnx_only_stage

        config, meta, session = load_onnx_only_stage(p, FORMAT, "verifier", threads,
                                                     "openvino" if backend == "openvino" else "onnxruntime")
        return cls(None, VerifierConfig(**config), meta, p, session)

    @property
    def has_center_head(self) -> bool:
        """Whether the network also regresses each flower's centre (``config.center_head``)."""
        return bool(self.config.center_head)

    def __call__(self, rgb: np.ndarray, det: Detections) -> np.ndarray:
        return self.predict(rgb, det)[0]

    def predict(self, rgb: np.ndarray, det: Detections) -> tuple[np.ndarray, np.ndarray | None]:
        """``(probabilities (N,), centres (N, 2) image px or None without a centre head)`` of
        ``det``'s candidates on ``rgb``."""
        if len(det) == 0:
            return np.zeros(0, np.float32), (np.zeros((0, 2)) if self.has_center_head else None)
        c = self.config
        p, t = self.predict_prepared(verifier_crops(rgb, det.masks, det.boxes, c.crop_size, c.crop_scale),
                                     verifier_features(det.boxes, det.scores, det.masks))
        return p, None if t is None else crop_center_to_image(det.boxes, t, c.crop_scale)

    def score_windows(self, rgb: np.ndarray, boxes: np.ndarray, scores: np.ndarray, windows) -> np.ndarray:
        """Probabilities from box-window masks ``(u0, v0, mask)`` (the detector's path: no
        full-image mask is made for a candidate it rejects). Same values as ``__call__``."""
        return self.predict_windows(rgb, boxes, scores, windows)[0]

    def predict_windows(self, rgb: np.ndarray, boxes: np.ndarray, scores: np.ndarray,
                        windows) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`predict` from box-window masks (see :meth:`score_windows`)."""
        if len(boxes) == 0:
            return np.zeros(0, np.float32), (np.zeros((0, 2)) if self.has_center_head else None)
        c = self.config
        npx = [np.count_nonzero(m) for _, _, m in windows]
        p, t = self.predict_prepared(crops_from_windows(rgb, boxes, windows, c.crop_size, c.crop_scale),
                                     features_from_windows(boxes, scores, npx, np.asarray(rgb).shape[1]))
        return p, None if t is None else crop_center_to_image(boxes, t, c.crop_scale)

    def score(self, crops: np.ndarray, f: np.ndarray) -> np.ndarray:
        """The network on prepared inputs: (N, S, S, 4) uint8 crops and (N, 3) features."""
        return self.predict_prepared(crops, f)[0]

    def predict_prepared(self, crops: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(probabilities (N,), centre offsets (N, 2) in crop-side units or None)`` of prepared inputs."""
        if len(crops) == 0:
            return np.zeros(0, np.float32), (np.zeros((0, 2)) if self.has_center_head else None)
        if self.session is not None:
            x = np.ascontiguousarray(crops.transpose(0, 3, 1, 2), dtype=np.float32) * np.float32(1 / 255)
            outs = self.session.run(None, {"crops": x, "features": f})
            logit, t = outs[0], (outs[1].astype(np.float64) if self.has_center_head else None)
            return (1.0 / (1.0 + np.exp(-logit.astype(np.float64)))).astype(np.float32), t
        torch = _torch()
        with torch.no_grad():
            o = self.net(_to_tensor(crops), torch.from_numpy(f))
        logit, t = o if self.has_center_head else (o, None)
        return torch.sigmoid(logit).numpy().astype(np.float32), None if t is None else t.numpy().astype(np.float64)

    def save(self, path: str | Path) -> Path:
        return save_verifier(self.net, self.config, path, self.meta)


def export_verifier_onnx(net, config: VerifierConfig, path: str | Path) -> Path:
    """The network as ONNX (opset 17, dynamic batch): inputs ``crops`` (N, 4, S, S) float in [0, 1]
    and ``features`` (N, 3), outputs ``logit`` (N,) and, with ``config.center_head``, ``center``
    (N, 2). Written atomically."""
    import io

    torch = _torch()
    S = int(config.crop_size)
    buf = io.BytesIO()
    net = net.eval()
    with torch.no_grad():
        torch.onnx.export(net, (torch.zeros(2, 4, S, S), torch.zeros(2, N_FEATURES)), buf, input_names=["crops", "features"],
                          output_names=["logit", "center"] if config.center_head else ["logit"],
                          dynamic_axes={"crops": {0: "n"}, "features": {0: "n"}, "logit": {0: "n"}, "center": {0: "n"}}
                          if config.center_head else {"crops": {0: "n"}, "features": {0: "n"}, "logit": {0: "n"}},
                          opset_version=17, dynamo=False)
    p = Path(path)
    write_bytes_atomic(p, buf.getvalue())
    return p


def save_verifier(net, config: VerifierConfig, path: str | Path, meta: dict | None = None, onnx: bool = True) -> Path:
    """Write a verifier checkpoint atomically (tensors and plain types only: loads with
    ``weights_only=True``) and, with ``onnx``, its ONNX twin beside it (same stem, ``.onnx``)."""
    import io

    torch = _torch()
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "config": asdict(config), "state_dict": net.state_dict(),
                "meta": json.dumps(meta or {})}, buf)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if onnx:
        export_verifier_onnx(net, config, p.with_suffix(".onnx"))
        write_stage_sidecar(p, FORMAT, asdict(config), meta)
    write_bytes_atomic(p, buf.getvalue())
    return p
