"""A learned second-stage instance mask: a tiny U-Net that redraws each kept flower's mask.

A YOLO11n-seg mask is a combination of prototypes at 1/4 of the network input (one prototype
cell covers ~9 × 9 pixels of a 1280 × 720 frame at imgsz 576), so its outline is a blurred,
rounded version of the flower's; the colour guided filter (:mod:`flope.detect.mask_refine`)
pulls it onto colour edges but cannot tell a white petal from a white neighbour or a bright
leaf. The mask net looks at a ``crop_size`` square crop around each kept detection's box
(``crop_scale`` × the box's long side, RGB) with the detection's mask as a fourth channel and
returns the flower's visible mask in that crop (a logit per crop pixel), trained against the
renderer's exact instance masks of the flowers the detections were matched to. The crop's
probabilities are warped back to the image (bilinear) and thresholded at ``threshold``.

- :func:`make_mask_net`: the U-Net (three poolings, widths ``w``-2w-4w-4w, bilinear
  up-sampling with skip connections), input (N, 4, S, S) in [0, 1], output (N, S, S) logits.
- :func:`mask_net_crops`: its inputs, batch-first (the verifier's crops at this size and scale).
- :func:`paste_crop_probabilities`: crop probabilities back to full-image boolean masks.
- :func:`build_mask_samples`, :func:`train_mask_net`: training data (the detector's kept
  detections on training renders, the exact masks of their matched flowers) and the loop;
  ``flope train masknet`` is the command.
- :class:`FlowerMaskNet`: load a checkpoint (``torch.load(weights_only=True)``) and redraw the
  masks of a :class:`~flope.detect.types.Detections`, on ONNX Runtime (the ``.onnx`` twin
  :func:`save_mask_net` writes) or PyTorch.

Images are RGB uint8 (H, W, 3); boxes pixel-edge ``x1, y1, x2, y2``; masks (N, H, W) bool.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import FormatError, TooFewSamplesError
from ..io_utils import write_bytes_atomic
from ._util import load_onnx_only_stage, read_stage_checkpoint, stage_onnx_session, torch_available, write_stage_sidecar
from .types import Detections
from .verify import _crop_region, _to_tensor, _torch, crop_frames, verifier_crops
from ..models import DEFAULT_MODELS_DIR

FORMAT = "flope.masknet/1"


@dataclass
class MaskNetConfig:
    """``crop_size`` px square crops at ``crop_scale`` × the box's long side; ``width`` of the
    first U-Net level; ``input_mask``: which of the detector's masks is the fourth channel
    (``"raw"``: the network's, before the guided filter — the net then replaces the filter;
    ``"refined"``: after it); the redrawn mask is ``probability >= threshold``;
    ``dice_weight``: the soft-DICE term's weight beside the per-pixel BCE in training;
    ``boxes_from_masks``: the detector's boxes become the redrawn masks' tight boxes (the
    orientation network's crops are cut around the box: a box that fits the mask gives it the
    flower centred at its scale)."""

    crop_size: int = 48
    crop_scale: float = 1.3
    width: int = 12
    input_mask: str = "raw"
    threshold: float = 0.5
    dice_weight: float = 1.0
    boxes_from_masks: bool = True


def make_mask_net(width: int = 12):
    """The U-Net (module doc): (N, 4, S, S) in [0, 1] → (N, S, S) mask logits; S divisible by 8."""
    torch = _torch()
    nn = torch.nn
    F = torch.nn.functional

    def blk(a, b):
        return nn.Sequential(nn.Conv2d(a, b, 3, padding=1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True),
                             nn.Conv2d(b, b, 3, padding=1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True))

    class MaskUNet(nn.Module):
        def __init__(self, w: int):
            super().__init__()
            self.e1, self.e2, self.e3, self.e4 = blk(4, w), blk(w, 2 * w), blk(2 * w, 4 * w), blk(4 * w, 4 * w)
            self.d3, self.d2, self.d1 = blk(8 * w, 2 * w), blk(4 * w, w), blk(2 * w, w)
            self.out = nn.Conv2d(w, 1, 1)

        def forward(self, x):
            e1 = self.e1(x)
            e2 = self.e2(F.max_pool2d(e1, 2))
            e3 = self.e3(F.max_pool2d(e2, 2))
            e4 = self.e4(F.max_pool2d(e3, 2))
            up = lambda t, ref: F.interpolate(t, size=ref.shape[2:], mode="bilinear", align_corners=False)  # noqa: E731
            d3 = self.d3(torch.cat([up(e4, e3), e3], 1))
            d2 = self.d2(torch.cat([up(d3, e2), e2], 1))
            d1 = self.d1(torch.cat([up(d2, e1), e1], 1))
            return self.out(d1)[:, 0]

    return MaskUNet(int(width))


def mask_net_crops(rgb: np.ndarray, masks: np.ndarray, boxes: np.ndarray, config: MaskNetConfig = MaskNetConfig()
                   ) -> np.ndarray:
    """(N, S, S, 4) uint8 inputs: RGB crops around each box with its mask (0 / 255) as the
    fourth channel (:func:`flope.detect.verify.verifier_crops` at ``config``'s size and scale)."""
    return verifier_crops(rgb, masks, boxes, config.crop_size, config.crop_scale)


def crop_targets(masks: np.ndarray, boxes: np.ndarray, config: MaskNetConfig = MaskNetConfig()) -> np.ndarray:
    """(N, S, S) uint8 (0..255): full-image masks ``masks`` (N, H, W) resampled into the crop of
    each box, the same warp as :func:`mask_net_crops` (bilinear: a soft target at the outline)."""
    n = len(boxes)
    if n == 0:
        return np.zeros((0, config.crop_size, config.crop_size), np.uint8)
    H, W = masks.shape[1:]
    dummy = np.zeros((H, W, 3), np.uint8)
    return verifier_crops(dummy, masks, boxes, config.crop_size, config.crop_scale)[..., 3]


def paste_crop_probabilities(prob: np.ndarray, boxes: np.ndarray, image_hw: tuple[int, int],
                             config: MaskNetConfig = MaskNetConfig(), return_boxes: bool = False):
    """(N, H, W) bool: crop probabilities ``prob`` (N, S, S) warped back onto the image (the
    inverse of the crops' affine map, bilinear) and thresholded at ``config.threshold``; zero
    outside each crop's footprint. With ``return_boxes`` also the masks' tight pixel-edge boxes
    (N, 4) (:func:`flope.detect.centers.mask_boxes`; zeros for an empty mask), found in the windows."""
    H, W = (int(x) for x in image_hw)
    S = config.crop_size
    out = np.zeros((len(boxes), H, W), bool)
    tight = np.zeros((len(boxes), 4), np.float32)
    for i, box in enumerate(np.asarray(boxes, np.float64).reshape(-1, 4)):
        a, half, cx, cy, (u0, v0, u1, v1) = _crop_region(box, S, config.crop_scale, H, W)
        if u1 <= u0 or v1 <= v0:
            continue
        M = np.array([[a, 0.0, S / 2.0 - (cx - u0) * a], [0.0, a, S / 2.0 - (cy - v0) * a]], np.float32)
        win = cv2.warpAffine(np.ascontiguousarray(prob[i], np.float32), M, (u1 - u0, v1 - v0),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        m = win >= config.threshold
        out[i, v0:v1, u0:u1] = m
        cols, rows = np.flatnonzero(m.any(axis=0)), np.flatnonzero(m.any(axis=1))
        if len(cols):
            tight[i] = (u0 + cols[0], v0 + rows[0], u0 + cols[-1] + 1, v0 + rows[-1] + 1)
    return (out, tight) if return_boxes else out


def default_mask_net_path() -> Path:
    return DEFAULT_MODELS_DIR / "flower-masknet.pt"


class FlowerMaskNet:
    """A trained mask net (:func:`save_mask_net`'s checkpoint) that redraws detections' masks.

    ``backend``: ``"onnx"`` (the checkpoint's ``.onnx`` twin on ONNX Runtime), ``"torch"``, or
    ``"auto"`` (ONNX when its twin and onnxruntime are there). The network is in eval mode and
    runs without gradients."""

    def __init__(self, net, config: MaskNetConfig, meta: dict | None = None, path: Path | None = None,
                 session=None):
        self.net, self.config, self.meta, self.path, self.session = net, config, meta or {}, path, session
        if net is not None:
            net.eval()

    @property
    def backend(self) -> str:
        return "onnx" if self.session is not None else "torch"

    @classmethod
    def load(cls, path: str | Path | None = None, backend: str = "auto", threads: int = 1) -> "FlowerMaskNet":
        p = Path(path) if path is not None else default_mask_net_path()
        if not p.exists():
            raise FileNotFoundError(f"{p}: no mask-net checkpoint (train one with `flope train masknet`)")
        if backend != "torch" and not torch_available():   # inference-only install: the twin + sidecar
            config, meta, session = load_onnx_only_stage(p, FORMAT, "mask net", threads,
                                                         "openvino" if backend == "openvino" else "onnxruntime")
            return cls(None, MaskNetConfig(**config), meta, p, session)
        torch = _torch()
        ck = read_stage_checkpoint(p, FORMAT)
        for key in ("config", "state_dict"):
            if key not in ck:
                raise FormatError(p, key, "missing")
        try:
            cfg = MaskNetConfig(**json.loads(ck["config"]))
        except (TypeError, ValueError) as e:
            raise FormatError(p, "config", str(e)) from e
        meta = json.loads(ck.get("meta", "{}"))
        onnx_path = p.with_suffix(".onnx")
        session = stage_onnx_session(onnx_path, backend, threads)
        if session is None and backend in ("onnx", "openvino"):
            raise FileNotFoundError(f"{onnx_path}: no ONNX twin of {p} (save_mask_net writes it)")
        net = None
        if session is None:
            net = make_mask_net(cfg.width)
            try:
                net.load_state_dict({k: torch.as_tensor(v) for k, v in ck["state_dict"].items()})
            except RuntimeError as e:
                raise FormatError(p, "state_dict", str(e)) from e
        return cls(net, cfg, meta, p, session)

    def predict_crops(self, crops: np.ndarray) -> np.ndarray:
        """(N, S, S) float32 probabilities for (N, S, S, 4) uint8 crops."""
        if len(crops) == 0:
            return np.zeros((0, self.config.crop_size, self.config.crop_size), np.float32)
        if self.session is not None:
            x = np.ascontiguousarray(crops.transpose(0, 3, 1, 2), dtype=np.float32) / np.float32(255.0)
            logit = self.session.run(None, {"crops": x})[0]
            return (1.0 / (1.0 + np.exp(-logit))).astype(np.float32)
        torch = _torch()
        with torch.inference_mode():
            return torch.sigmoid(self.net(_to_tensor(crops))).numpy().astype(np.float32)

    def masks(self, rgb: np.ndarray, det: Detections, input_masks: np.ndarray | None = None,
              return_boxes: bool = False):
        """(N, H, W) bool: the net's masks for ``det`` on ``rgb`` (``input_masks`` default
        ``det.masks``), and with ``return_boxes`` their tight boxes (N, 4). A detection whose
        redrawn mask comes out empty keeps its input mask and its box."""
        m_in = det.masks if input_masks is None else input_masks
        if len(det) == 0:
            out = np.zeros_like(m_in, dtype=bool)
            return (out, np.zeros((0, 4), np.float32)) if return_boxes else out
        prob = self.predict_crops(mask_net_crops(rgb, m_in, det.boxes, self.config))
        out, tight = paste_crop_probabilities(prob, det.boxes, det.image_size, self.config, return_boxes=True)
        empty = tight[:, 2] <= tight[:, 0]
        out[empty] = m_in[empty]
        tight[empty] = det.boxes[empty]
        return (out, tight) if return_boxes else out

    def save(self, path: str | Path) -> Path:
        return save_mask_net(self.net, self.config, path, self.meta)


def export_mask_net_onnx(net, config: MaskNetConfig, path: str | Path) -> Path:
    """The ``.onnx`` twin (input ``crops`` (N, 4, S, S) float in [0, 1], output ``logits`` (N, S, S))."""
    import io

    torch = _torch()
    net.eval()
    S = config.crop_size
    buf = io.BytesIO()
    torch.onnx.export(net, (torch.zeros(2, 4, S, S),), buf, input_names=["crops"], output_names=["logits"],
                      dynamic_axes={"crops": {0: "n"}, "logits": {0: "n"}}, opset_version=17, dynamo=False)
    return write_bytes_atomic(Path(path), buf.getvalue())


def save_mask_net(net, config: MaskNetConfig, path: str | Path, meta: dict | None = None, onnx: bool = True) -> Path:
    """Write the checkpoint (tensors + JSON strings only, for ``torch.load(weights_only=True)``)
    and, with ``onnx``, its ``.onnx`` twin beside it; atomic."""
    import io

    torch = _torch()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    ck = {"format": FORMAT, "config": json.dumps(asdict(config)), "meta": json.dumps(meta or {}),
          "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}}
    buf = io.BytesIO()
    torch.save(ck, buf)
    write_bytes_atomic(p, buf.getvalue())
    if onnx:
        export_mask_net_onnx(net, config, p.with_suffix(".onnx"))
        write_stage_sidecar(p, FORMAT, asdict(config), meta)
    return p


def _head_centers(detector) -> bool:
    v = getattr(detector, "verifier", None)
    return bool(v is not None and v.has_center_head and detector.verifier_centers)


def build_mask_samples(datasets, detector, config: MaskNetConfig = MaskNetConfig(), max_views: int | None = None,
                       success_px: float = 20.0, both_masks: bool = False, progress=None) -> dict:
    """Training samples from ``detector`` (a :class:`~flope.detect.detector.FlowerDetector`, its
    verifier on) on every view of ``datasets`` (BOP paths or datasets; ``max_views`` each): the
    detections it keeps that the evaluation matches to a flower within ``success_px`` (any
    visible flower, the visibility rule's ignored ones too), with

    ``{"X": (N, S, S, 4) uint8`` (RGB + the ``config.input_mask`` mask), ``"Y": (N, S, S)
    uint8`` (the matched flower's exact visible mask, 0..255), ``"side": (N,)`` (crop side, px
    of the image)``}``; with ``both_masks`` also ``"M_raw"`` and ``"M_refined"`` (N, S, S) uint8,
    both of the detector's masks in the same crops (to compare the two inputs on one set)."""
    from ._util import detector_settings, open_dataset, view_count
    from .evaluate import DETECTOR_EVAL_VISIBILITY, match_view

    if config.input_mask not in ("raw", "refined"):
        raise ValueError(f"input_mask must be 'raw' or 'refined', got {config.input_mask!r}")
    refine0 = detector.mask_refine
    X, Y, side, MR, MF = [], [], [], [], []
    rule = DETECTOR_EVAL_VISIBILITY
    with detector_settings(detector, mask_refine=False, mask_net=None):
        for ds in datasets:
            ds = open_dataset(ds)
            n = view_count(ds, max_views)
            for i in range(n):
                v = ds[i]
                d = detector.detect(v.rgb)
                if len(d):
                    ref = detector.refine(v.rgb, d) if refine0 else d
                    if _head_centers(detector):   # the refinement retakes centres; the head's stay
                        ref = Detections(ref.boxes, ref.scores, d.centers, ref.masks, ref.image_size)
                    vm = match_view(ref, v, rule, success_px=success_px)
                    pick = [(gi, di) for gi, di in vm.pairs if vm.D[gi, di] <= success_px]
                    if pick:
                        gi, di = (np.array(x) for x in zip(*pick))
                        src = d if config.input_mask == "raw" else ref
                        boxes = d.boxes[di]
                        X.append(mask_net_crops(v.rgb, src.masks[di], boxes, config))
                        gt = np.stack([v.flower_id_map == vm.gts[g].flower_id for g in gi])
                        Y.append(crop_targets(gt, boxes, config))
                        if both_masks:
                            MR.append(crop_targets(d.masks[di], boxes, config))
                            MF.append(crop_targets(ref.masks[di], boxes, config))
                        side.append(crop_frames(boxes, config.crop_scale)[1].astype(np.float32))
                if progress is not None:
                    progress()
    S = config.crop_size
    out = {"X": np.concatenate(X) if X else np.zeros((0, S, S, 4), np.uint8),
           "Y": np.concatenate(Y) if Y else np.zeros((0, S, S), np.uint8),
           "side": np.concatenate(side) if side else np.zeros(0, np.float32)}
    if both_masks:
        out["M_raw"] = np.concatenate(MR) if MR else np.zeros((0, S, S), np.uint8)
        out["M_refined"] = np.concatenate(MF) if MF else np.zeros((0, S, S), np.uint8)
    return out


def _augment(x, y, rng):
    """Flips, 90° turns (input and target alike) and a colour jitter of the RGB channels."""
    torch = _torch()
    if rng.random() < 0.5:
        x, y = x.flip(3), y.flip(2)
    if rng.random() < 0.5:
        x, y = x.flip(2), y.flip(1)
    k = int(rng.integers(4))
    if k:
        x, y = torch.rot90(x, k, (2, 3)), torch.rot90(y, k, (1, 2))
    n = x.shape[0]
    gain = torch.from_numpy(rng.uniform(0.8, 1.2, (n, 3, 1, 1)).astype(np.float32))
    bias = torch.from_numpy(rng.uniform(-0.06, 0.06, (n, 3, 1, 1)).astype(np.float32))
    rgb = (x[:, :3] * gain + bias).clamp_(0, 1)
    return torch.cat([rgb, x[:, 3:]], 1), y


def mask_losses(logits, target, dice_weight: float = 1.0):
    """Per-pixel BCE (soft targets in [0, 1]) + ``dice_weight`` × (1 - soft DICE per sample)."""
    torch = _torch()
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum((1, 2))
    dice = (2 * inter + 1.0) / (p.sum((1, 2)) + target.sum((1, 2)) + 1.0)
    return bce + dice_weight * (1.0 - dice).mean()


def train_mask_net(samples: dict, config: MaskNetConfig = MaskNetConfig(), epochs: int = 12, batch: int = 128,
                   lr: float = 2e-3, val: dict | None = None, seed: int = 0, log=print, progress=None):
    """Train the U-Net on :func:`build_mask_samples` samples (AdamW, cosine schedule, flips,
    turns and colour jitter). Returns ``(net in eval mode, history)``; the history has the loss
    per epoch and, with ``val`` samples, their crop-level DICE at ``config.threshold``."""
    torch = _torch()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    X, Y = samples["X"], samples["Y"]
    if len(X) == 0:
        raise TooFewSamplesError("no training samples (did the detector keep any matched detection?)")
    net = make_mask_net(config.width)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * int(np.ceil(len(X) / batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(steps, 1), pct_start=0.15)
    hist = []
    for ep in range(epochs):
        net.train()
        t0, tot, nb = time.perf_counter(), 0.0, 0
        for idx in np.array_split(rng.permutation(len(X)), max(1, int(np.ceil(len(X) / batch)))):
            x = _to_tensor(X[idx])
            y = torch.from_numpy(Y[idx].astype(np.float32) / 255.0)
            x, y = _augment(x, y, rng)
            loss = mask_losses(net(x), y, config.dice_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach())
            nb += 1
            if progress is not None:
                progress()
        row = {"epoch": ep + 1, "loss": tot / max(nb, 1), "seconds": time.perf_counter() - t0}
        if val is not None and len(val["X"]):
            row["val_dice"] = crop_dice(net, val, config)
            row["val_dice_input"] = input_dice(val, config)
        hist.append(row)
        if log:
            log(json.dumps(row))
    net.eval()
    return net, hist


def _dice(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    inter = (pred & target).reshape(len(pred), -1).sum(1)
    s = pred.reshape(len(pred), -1).sum(1) + target.reshape(len(target), -1).sum(1)
    return np.where(s > 0, 2 * inter / np.maximum(s, 1), 1.0)


def crop_dice(net, samples: dict, config: MaskNetConfig, batch: int = 512) -> float:
    """Mean DICE, in the crops, of ``net``'s masks against the samples' targets (both at 0.5)."""
    torch = _torch()
    net.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(samples["X"]), batch):
            p = torch.sigmoid(net(_to_tensor(samples["X"][i:i + batch]))).numpy() >= config.threshold
            out.append(_dice(p, samples["Y"][i:i + batch] >= 128))
    return float(np.concatenate(out).mean()) if out else float("nan")


def input_dice(samples: dict, config: MaskNetConfig) -> float:
    """The same DICE for the input masks (the fourth channel): the baseline the net must beat."""
    return float(_dice(samples["X"][..., 3] >= 128, samples["Y"] >= 128).mean()) if len(samples["X"]) else float("nan")
