"""Inference with a trained PoseNet: batched crops -> ``R_crop_flower`` and centre offsets.

    orienter = Orienter.load("flope/models/default/posenet.pt", backend="onnx")
    R_crop_flower, offsets = orienter.predict(crops_uint8)   # (N, S, S, 3) RGB
    orienter = load_orienter(DEFAULT_MODELS)                 # the committed pair, averaged facings

Backends: ``"torch"`` (eval mode, ``torch.no_grad``) and ``"onnx"`` (ONNX Runtime, CPU; the
``.onnx`` next to the ``.pt``). The projection to SO(3) is done in NumPy for both, so the two
give the same rotations. A model is ``posenet.pt`` (a ``state_dict``, loaded with
``weights_only=True``) plus ``posenet.json`` (its config); ``posenet.onnx`` optional.

:class:`OrienterEnsemble` runs several models on the same crops and averages their facing
directions (the only part of the rotation a radially symmetric flower defines): the default
(:data:`DEFAULT_MODELS`) is the committed pair, ``posenet`` (three default-generator plants) and
``posenet-dr`` (the same plus eight domain-randomised plants).
"""

from __future__ import annotations

import pickle
import time
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..geometry.rotations import project_to_so3, rotmat_between_vectors
from ..io_utils import read_json
from .config import REPRESENTATIONS, PoseNetConfig
from ..models import DEFAULT_MODELS_DIR

DEFAULT_MODEL = DEFAULT_MODELS_DIR / "posenet.pt"
DEFAULT_MODELS = (DEFAULT_MODEL, DEFAULT_MODEL.with_name("posenet-dr.pt"))
BACKENDS = ("torch", "onnx", "openvino", "auto")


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
        if not isinstance(meta, dict) or "model" not in meta:
            raise FormatError(js, "model", "missing")
        cfg = PoseNetConfig.from_json(meta["model"], js)
        if backend == "auto":
            backend = "onnx" if ox.exists() else "torch"
        if backend in ("onnx", "openvino"):
            if not ox.exists():
                raise FormatError(ox, "<file>", "ONNX model missing (use backend='torch' or re-export)")
            from ..runtime import cpu_session

            sess = cpu_session(ox, engine="openvino" if backend == "openvino" else "onnxruntime", threads=threads,
                               spin=True)
            return cls(cfg, "onnx", session=sess, meta=meta, path=ox)
        import torch

        from .model import PoseNet

        if not pt.exists():
            raise FormatError(pt, "<file>", "PoseNet weights missing")
        model = PoseNet(cfg)
        try:
            sd = torch.load(pt, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, OSError, EOFError) as e:
            raise FormatError(pt, "<file>", f"not a PoseNet state dict ({type(e).__name__}: {str(e)[:200]})") from None
        if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
            raise FormatError(pt, "<file>", "expected a state dict (names -> tensors)")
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


class OrienterEnsemble:
    """Several :class:`Orienter` s on the same crops (their crop size and margin must agree).
    ``predict`` -> (``R_crop_flower`` (N, 3, 3), offsets (N, 2)): the first member's rotation turned
    (smallest rotation) so that its facing (z axis, third column) is the normalised sum of all the
    members' facings; the twist about the facing is the first member's (unobservable for a
    radially symmetric flower); offsets averaged. A sum that cancels (members opposed) keeps the
    first member's. ``meta`` is the first member's (its validation error sets the estimator's
    rotation sigma: the ensemble's own is smaller, so that is conservative)."""

    def __init__(self, members):
        members = list(members)
        if not members:
            raise ValueError("an ensemble needs at least one Orienter")
        a = members[0]
        for m in members[1:]:
            if (m.crop_size, m.crop_margin) != (a.crop_size, a.crop_margin):
                raise ValueError(f"ensemble members disagree on the crop: {m.path} has size {m.crop_size}, margin "
                                 f"{m.crop_margin}; {a.path} has {a.crop_size}, {a.crop_margin}")
        self.members = members
        self.last_seconds = 0.0

    crop_size = property(lambda self: self.members[0].crop_size)
    crop_margin = property(lambda self: self.members[0].crop_margin)
    meta = property(lambda self: self.members[0].meta)
    backend = property(lambda self: self.members[0].backend)
    path = property(lambda self: self.members[0].path)

    def predict(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        outs = [m.predict(images) for m in self.members]
        R0 = outs[0][0]
        off = np.mean([o for _, o in outs], axis=0)
        if len(R0) and len(outs) > 1:
            z = np.sum([R[:, :, 2] for R, _ in outs], axis=0)
            n = np.linalg.norm(z, axis=1)
            ok = n > 1e-6
            zt = np.where(ok[:, None], z / np.maximum(n, 1e-12)[:, None], R0[:, :, 2])
            R0 = rotmat_between_vectors(R0[:, :, 2], zt) @ R0
        self.last_seconds = time.perf_counter() - t0
        return R0, off


def load_orienter(models=DEFAULT_MODELS, backend: str = "auto", threads: int | None = None):
    """An :class:`Orienter` for one model path, an :class:`OrienterEnsemble` for a sequence of
    several (default: the committed pair; a one-element sequence gives the plain Orienter)."""
    if isinstance(models, (str, Path)):
        return Orienter.load(models, backend=backend, threads=threads)
    models = list(models)
    if len(models) == 1:
        return Orienter.load(models[0], backend=backend, threads=threads)
    return OrienterEnsemble([Orienter.load(m, backend=backend, threads=threads) for m in models])


def model_files(models, backend: str) -> list[Path]:
    """The files a loaded model (or ensemble) runs from: the ``.onnx`` for the ONNX backend,
    else the ``.pt``, one per model (for the model size of Table I)."""
    models = [models] if isinstance(models, (str, Path)) else list(models)
    return [model_paths(m)[2 if backend == "onnx" else 0] for m in models]
