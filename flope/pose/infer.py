"""Inference with a trained PoseNet: batched crops -> ``R_crop_flower`` and centre offsets.

    orienter = Orienter.load("flope/assets/models/posenet.pt", backend="onnx")
    R_crop_flower, offsets = orienter.predict(crops_uint8)   # (N, S, S, 3) RGB

Backends: ``"torch"`` (eval mode, ``torch.no_grad``) and ``"onnx"`` (ONNX Runtime, CPU; the
``.onnx`` next to the ``.pt``). The projection to SO(3) is done in NumPy for both, so the two
give the same rotations. A model is ``posenet.pt`` (a ``state_dict``, loaded with
``weights_only=True``) plus ``posenet.json`` (its config); ``posenet.onnx`` optional.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..geometry.rotations import project_to_so3
from ..io_utils import read_json
from .model import PoseNetConfig
from .rotations import REPRESENTATIONS

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "assets" / "models" / "posenet.pt"
BACKENDS = ("torch", "onnx", "auto")


def features_to_rotmat_np(feat: np.ndarray, representation: str) -> np.ndarray:
    f = np.asarray(feat, np.float64)
    if representation == "svd9":
        return project_to_so3(f.reshape(-1, 3, 3))
    if representation == "gs6":
        z = f[:, :3] / np.maximum(np.linalg.norm(f[:, :3], axis=1, keepdims=True), 1e-8)
        b = f[:, 3:] - np.sum(f[:, 3:] * z, axis=1, keepdims=True) * z
        x = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-8)
        return np.stack([x, np.cross(z, x), z], axis=-1)
    if representation == "sphere3":
        z = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-8)
        hint = np.where(np.abs(z[:, :1]) > 0.9, np.array([[0.0, 1, 0]]), np.array([[1.0, 0, 0]]))
        x = hint - np.sum(hint * z, axis=1, keepdims=True) * z
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        return np.stack([x, np.cross(z, x), z], axis=-1)
    raise ValueError(f"representation must be one of {sorted(REPRESENTATIONS)}, got {representation!r}")


def model_paths(path: str | Path) -> tuple[Path, Path, Path]:
    """(pt, json, onnx) for a model given as a ``.pt``, ``.json``, ``.onnx`` or a folder."""
    p = Path(path)
    if p.is_dir():
        p = p / "posenet.pt"
    stem = p.with_suffix("")
    return stem.with_suffix(".pt"), stem.with_suffix(".json"), stem.with_suffix(".onnx")


class Orienter:
    """A loaded PoseNet. ``predict(images)``: (N, S, S, 3) uint8 RGB masked crops ->
    (``R_crop_flower`` (N, 3, 3), centre offsets (N, 2) in half-crop units)."""

    def __init__(self, cfg: PoseNetConfig, backend: str, torch_model=None, session=None, meta: dict | None = None,
                 path: Path | None = None):
        self.cfg, self.backend, self._model, self._session = cfg, backend, torch_model, session
        self.meta = meta or {}
        self.path = path
        self.last_seconds = 0.0

    @classmethod
    def load(cls, path: str | Path = DEFAULT_MODEL, backend: str = "auto", threads: int | None = None) -> "Orienter":
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        pt, js, ox = model_paths(path)
        if not js.exists():
            raise FormatError(js, "<file>", "PoseNet config sidecar missing (train with `flope train pose`)")
        meta = read_json(js)
        if "model" not in meta:
            raise FormatError(js, "model", "missing")
        cfg = PoseNetConfig.from_json(meta["model"])
        if backend == "auto":
            backend = "onnx" if ox.exists() else "torch"
        if backend == "onnx":
            if not ox.exists():
                raise FormatError(ox, "<file>", "ONNX model missing (use backend='torch' or re-export)")
            import onnxruntime as ort

            so = ort.SessionOptions()
            if threads:
                so.intra_op_num_threads = int(threads)
                so.inter_op_num_threads = 1
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            sess = ort.InferenceSession(str(ox), so, providers=["CPUExecutionProvider"])
            return cls(cfg, "onnx", session=sess, meta=meta, path=ox)
        import torch

        from .model import PoseNet

        if not pt.exists():
            raise FormatError(pt, "<file>", "PoseNet weights missing")
        model = PoseNet(cfg)
        sd = torch.load(pt, map_location="cpu", weights_only=True)
        try:
            model.load_state_dict(sd)
        except RuntimeError as e:
            raise FormatError(pt, "state_dict", f"does not match the config in {js.name}: {e}") from None
        model.eval()
        if threads:
            torch.set_num_threads(int(threads))
        return cls(cfg, "torch", torch_model=model, meta=meta, path=pt)

    @property
    def crop_size(self) -> int:
        return int(self.cfg.crop_size)

    @property
    def crop_margin(self) -> float:
        return float(self.cfg.crop_margin)

    def features(self, images: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(np.asarray(images, np.uint8).transpose(0, 3, 1, 2), dtype=np.float32) / np.float32(255.0)
        if len(x) == 0:
            return np.zeros((0, REPRESENTATIONS[self.cfg.representation] + 2), np.float32)
        if self.backend == "onnx":
            return self._session.run(None, {"crops": x})[0]
        import torch

        with torch.no_grad():
            return self._model(torch.from_numpy(x)).numpy()

    def predict(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        f = self.features(images)
        d = REPRESENTATIONS[self.cfg.representation]
        R = features_to_rotmat_np(f[:, :d], self.cfg.representation) if len(f) else np.zeros((0, 3, 3))
        off = np.asarray(f[:, d:d + 2], np.float64)
        self.last_seconds = time.perf_counter() - t0
        return R, off
