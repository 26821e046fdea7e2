"""A model folder: every network flope runs for one plant, and ``models.json`` describing them.

One folder is one plant's models, passed around whole (``--models DIR``,
:meth:`ModelFolder.load`, :meth:`flope.estimator.Estimator.from_models`). ``models.json``
(format ``flope.models/1``)::

    {"format": "flope.models/1",
     "name": "default",                         # free text
     "command": "flope fit ...",                # what wrote it (free text)
     "trained_on": {...},                       # JSON: scenes, seeds, views (never evaluated)
     "detector": {"file": "detector.pt", "sha256": "<hex>", "onnx": "detector.onnx",
                  "onnx_sha256": "<hex>", "imgsz": 640, "conf": 0.3, "iou": 0.6},
     "verifier": {"file": "verifier.pt", "sha256": "<hex>", "onnx": "verifier.onnx",
                  "onnx_sha256": "<hex>", "config": "verifier.json", "config_sha256": "<hex>",
                  "threshold": 0.45},                                  # or null
     "mask_net": {"file": "masknet.pt", "sha256": "<hex>", "onnx": "masknet.onnx",
                  "onnx_sha256": "<hex>", "config": "masknet.json", "config_sha256": "<hex>"},  # or null
     "posenet": [{"file": "posenet.pt", "sha256": "<hex>", "config": "posenet.json",
                  "config_sha256": "<hex>", "onnx": "posenet.onnx", "onnx_sha256": "<hex>",
                  "crop_px": 128}, ...],                               # one or more (an ensemble)
     "estimator": {"orientation": "depth+net", "cup_sign": false},    # optional
     "metrics": {...}}                          # JSON: validation and Table I figures

``estimator`` holds the estimator settings that suit this plant's flowers, chosen on its
validation render by ``flope fit``: ``orientation`` ("depth+net": the petal plane's normal from
the depth image, its side from PoseNet; "net": PoseNet alone) and ``cup_sign`` (whether a cupped
flower's depth decides its side, right for the bramble's bowl, wrong for a flat flower with a
domed centre). Absent keys keep :class:`~flope.estimator.estimator.EstimatorConfig`'s defaults.

Files are plain names inside the folder (no sub-paths); each one's SHA-256 is checked on load, so
a folder whose weights changed after it was written is refused. Thresholds are copies of what
the checkpoints hold (the checkpoints stay the source), written for people to read. The ``.onnx`` twins (and the
second stages' ``.json`` sidecars) are what an inference-only install (``flope[infer]``, no
PyTorch) runs. Nothing in the folder is evaluated: the networks are read by their own validated
loaders.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from ..errors import FormatError
from ..io_utils import atomic_path, read_json

MODELS_FORMAT = "flope.models/1"
MODELS_JSON = "models.json"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_MAX_FILE_BYTES = 512 * 1024 * 1024
_TOP_KEYS = {"format", "name", "command", "trained_on", "detector", "verifier", "mask_net", "posenet", "metrics",
             "estimator"}
ORIENTATIONS = ("depth+net", "net")
_NET_KEYS = {
    "detector": {"file", "sha256", "onnx", "onnx_sha256", "imgsz", "conf", "iou"},
    "verifier": {"file", "sha256", "onnx", "onnx_sha256", "config", "config_sha256", "threshold", "candidate_conf"},
    "mask_net": {"file", "sha256", "onnx", "onnx_sha256", "config", "config_sha256"},
    "posenet": {"file", "sha256", "config", "config_sha256", "onnx", "onnx_sha256", "crop_px"},
}
_FILE_PAIRS = (("file", "sha256"), ("onnx", "onnx_sha256"), ("config", "config_sha256"))
_NUMBERS = {"imgsz": (32, 4096), "conf": (0.0, 1.0), "iou": (0.0, 1.0), "threshold": (0.0, 1.0),
            "candidate_conf": (0.0, 1.0), "crop_px": (8, 1024)}


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class NetworkFiles:
    """One network of a folder: its weights, optional ONNX twin / config sidecar, its numbers."""

    path: Path
    onnx: Optional[Path] = None
    config: Optional[Path] = None
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ModelFolder:
    """A validated model folder (see the module doc). ``verifier`` / ``mask_net`` are None when the
    folder has none; ``posenet`` holds one or more PoseNets (averaged as an ensemble)."""

    root: Path
    detector: NetworkFiles
    verifier: Optional[NetworkFiles]
    mask_net: Optional[NetworkFiles]
    posenet: tuple[NetworkFiles, ...]
    name: str = ""
    command: str = ""
    trained_on: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    estimator: dict = field(default_factory=dict)

    def estimator_config(self, base=None):
        """``base`` (an :class:`~flope.estimator.estimator.EstimatorConfig`; default its defaults)
        with this folder's ``estimator`` settings (module doc) applied."""
        return estimator_config(self.estimator, base)

    @classmethod
    def load(cls, root: str | Path, check_hashes: bool = True) -> "ModelFolder":
        return read_model_folder(root, check_hashes=check_hashes)

    @classmethod
    def default(cls) -> "ModelFolder":
        from . import DEFAULT_MODELS_DIR

        return read_model_folder(DEFAULT_MODELS_DIR)

    @property
    def posenet_paths(self) -> list[Path]:
        return [p.path for p in self.posenet]

    def detector_kwargs(self) -> dict:
        """``FlowerDetector`` keyword arguments: the folder's weights and its second stages
        (explicitly, so a folder's verifier and mask net are never dropped; absent ones are off)."""
        return {"weights": self.detector.path,
                "verifier": self.verifier.path if self.verifier else None,
                "mask_net": self.mask_net.path if self.mask_net else None}

    def build_detector(self, backend: str = "onnx", **kwargs):
        """The folder's student detector (``kwargs`` go to ``FlowerDetector``: threads...). On the
        ONNX backend a folder with the detector's ONNX twin and its thresholds runs it directly
        (no export, no checkpoint read: no PyTorch needed)."""
        from ..detect import FlowerDetector

        kw = self.detector_kwargs()
        d = self.detector
        if backend in ("onnx", "openvino") and d.onnx is not None and {"imgsz", "conf", "iou"} <= set(d.params):
            kw.update(onnx_path=d.onnx, meta={k: d.params[k] for k in ("imgsz", "conf", "iou")})
        return FlowerDetector(backend=backend, **{**kw, **kwargs})

    def summary(self) -> str:
        parts = [f"detector {self.detector.path.name}",
                 f"verifier {self.verifier.path.name}" if self.verifier else "no verifier",
                 f"mask net {self.mask_net.path.name}" if self.mask_net else "no mask net",
                 "PoseNet " + " + ".join(p.path.name for p in self.posenet)]
        return f"{self.root}: " + ", ".join(parts)


# ----------------------------------------------------------------------------- reading
def _json_only(path: Path, field_name: str, v, depth: int = 0) -> None:
    """Free-form fields hold plain JSON (finite numbers, strings, lists, dicts; depth <= 8)."""
    if depth > 8:
        raise FormatError(path, field_name, "nested too deep")
    if isinstance(v, dict):
        for k, x in v.items():
            _json_only(path, f"{field_name}.{k}", x, depth + 1)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _json_only(path, f"{field_name}[{i}]", x, depth + 1)
    elif isinstance(v, float) and not math.isfinite(v):
        raise FormatError(path, field_name, "not a finite number")
    elif not (v is None or isinstance(v, (str, int, float, bool))):
        raise FormatError(path, field_name, "not plain JSON")


def _member(root: Path, path: Path, field_name: str, sha_field: str, name, sha, check_hash: bool) -> Path:
    if not isinstance(name, str) or not _NAME.match(name):
        raise FormatError(path, field_name, "must be a plain file name inside the folder (letters, digits, . _ -)")
    p = root / name
    if not p.is_file():
        raise FormatError(path, field_name, f"{name!r} is not a file in {root}")
    if p.stat().st_size > _MAX_FILE_BYTES:
        raise FormatError(path, field_name, f"{name!r} is larger than {_MAX_FILE_BYTES >> 20} MiB")
    if not isinstance(sha, str) or not _HEX64.match(sha):
        raise FormatError(path, sha_field, "must be 64 lowercase hex digits")
    if check_hash and file_sha256(p) != sha:
        raise FormatError(path, field_name, f"{name!r} does not match its sha256 (the file changed after models.json was written)")
    return p


def _network(root: Path, path: Path, role: str, obj, check_hashes: bool) -> NetworkFiles:
    if not isinstance(obj, dict):
        raise FormatError(path, role, "must be an object")
    unknown = set(obj) - _NET_KEYS[role.split("[")[0]]
    if unknown:
        raise FormatError(path, f"{role}.{sorted(unknown)[0]}", "unknown field")
    if "file" not in obj:
        raise FormatError(path, f"{role}.file", "missing")
    files = {}
    for name_key, sha_key in _FILE_PAIRS:
        if name_key in obj:
            files[name_key] = _member(root, path, f"{role}.{name_key}", f"{role}.{sha_key}", obj[name_key],
                                      obj.get(sha_key), check_hashes)
        elif sha_key in obj:
            raise FormatError(path, f"{role}.{sha_key}", f"given without {name_key!r}")
    params = {}
    for k, (lo, hi) in _NUMBERS.items():
        if k in obj:
            v = obj[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise FormatError(path, f"{role}.{k}", f"must be a number in [{lo}, {hi}]")
            params[k] = v
    return NetworkFiles(files["file"], files.get("onnx"), files.get("config"), params)


def read_model_folder(root: str | Path, check_hashes: bool = True) -> ModelFolder:
    """Read and validate ``root/models.json`` (a :class:`~flope.errors.FormatError` naming the file
    and the field for anything wrong: format, unknown fields, a missing or changed file)."""
    root = Path(root)
    path = root / MODELS_JSON
    if not root.is_dir():
        raise FormatError(root, "<folder>", "is not a model folder (no such directory)")
    if not path.is_file():
        raise FormatError(path, "<file>", "missing: a model folder holds models.json (written by `flope fit`)")
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise FormatError(path, "<root>", "must be a JSON object")
    if obj.get("format") != MODELS_FORMAT:
        raise FormatError(path, "format", f"expected {MODELS_FORMAT!r}, got {obj.get('format')!r}")
    unknown = set(obj) - _TOP_KEYS
    if unknown:
        raise FormatError(path, sorted(unknown)[0], "unknown field")
    for k in ("name", "command"):
        if not isinstance(obj.get(k, ""), str):
            raise FormatError(path, k, "must be a string")
    for k in ("trained_on", "metrics"):
        if not isinstance(obj.get(k, {}), dict):
            raise FormatError(path, k, "must be an object")
        _json_only(path, k, obj.get(k, {}))
    if "detector" not in obj:
        raise FormatError(path, "detector", "missing")
    detector = _network(root, path, "detector", obj["detector"], check_hashes)
    second = {k: None if obj.get(k) is None else _network(root, path, k, obj[k], check_hashes)
              for k in ("verifier", "mask_net")}
    pn = obj.get("posenet")
    if not isinstance(pn, list) or not pn or len(pn) > 8:
        raise FormatError(path, "posenet", "must be a list of 1 to 8 PoseNets")
    posenet = tuple(_network(root, path, f"posenet[{i}]", o, check_hashes) for i, o in enumerate(pn))
    for i, p in enumerate(posenet):
        if p.config is None:
            raise FormatError(path, f"posenet[{i}].config", "missing (the PoseNet's .json sidecar)")
    settings = _estimator_settings(path, obj.get("estimator", {}))
    return ModelFolder(root, detector, second["verifier"], second["mask_net"], posenet, obj.get("name", ""),
                       obj.get("command", ""), obj.get("trained_on", {}), obj.get("metrics", {}), settings)


def _estimator_settings(path: Path, obj) -> dict:
    """The ``estimator`` field, checked key by key (module doc)."""
    if obj is None:
        return {}
    if not isinstance(obj, dict):
        raise FormatError(path, "estimator", "must be an object")
    unknown = set(obj) - {"orientation", "cup_sign"}
    if unknown:
        raise FormatError(path, f"estimator.{sorted(unknown)[0]}", "unknown field")
    if "orientation" in obj and obj["orientation"] not in ORIENTATIONS:
        raise FormatError(path, "estimator.orientation", f"must be one of {', '.join(ORIENTATIONS)}")
    if "cup_sign" in obj and not isinstance(obj["cup_sign"], bool):
        raise FormatError(path, "estimator.cup_sign", "must be true or false")
    return dict(obj)


def estimator_config(settings: dict, base=None):
    """An EstimatorConfig: ``base`` (default: the defaults) with ``settings`` (a folder's
    ``estimator`` field) applied: ``cup_sign`` false turns the cup rule off."""
    from dataclasses import replace

    from ..estimator.estimator import EstimatorConfig

    cfg = base if base is not None else EstimatorConfig()
    kw = {}
    if "orientation" in settings:
        kw["orientation"] = settings["orientation"]
    if "cup_sign" in settings:
        kw["cup_min_m"] = EstimatorConfig().cup_min_m if settings["cup_sign"] else math.inf
    return replace(cfg, **kw) if kw else cfg


# ----------------------------------------------------------------------------- writing
def _entry(root: Path, path: Path, **extra_files) -> dict:
    path = Path(path)
    if path.parent.resolve() != root.resolve():
        raise ValueError(f"{path}: a model folder's files must lie in {root}")
    e: dict[str, Any] = {"file": path.name, "sha256": file_sha256(path)}
    for key, p in extra_files.items():
        if p is not None and Path(p).exists():
            e[key] = Path(p).name
            e[f"{key}_sha256"] = file_sha256(p)
    return e


def write_models_json(root: str | Path, *, detector: Path, posenet: Sequence[Path], verifier: Optional[Path] = None,
                      mask_net: Optional[Path] = None, name: str = "", command: str = "",
                      trained_on: Optional[dict] = None, metrics: Optional[dict] = None,
                      estimator: Optional[dict] = None) -> Path:
    """Write ``root/models.json`` for networks already in ``root`` (hashes computed here, the
    thresholds copied from the checkpoints), atomically; returns its path. The result reads back
    with :func:`read_model_folder`."""
    from ..detect.checkpoint import load_checkpoint

    from ..detect.checkpoint import export_onnx

    root = Path(root)
    meta = load_checkpoint(detector).get("meta", {}) or {}
    if not Path(detector).with_suffix(".onnx").is_file():   # the twin inference-only installs run
        export_onnx(detector, Path(detector).with_suffix(".onnx"))
    det = _entry(root, detector, onnx=Path(detector).with_suffix(".onnx"))
    for k in ("imgsz", "conf", "iou"):
        if isinstance(meta.get(k), (int, float)) and not isinstance(meta.get(k), bool):
            det[k] = meta[k]
    obj: dict[str, Any] = {"format": MODELS_FORMAT, "name": name, "command": command,
                           "trained_on": trained_on or {}, "detector": det, "verifier": None, "mask_net": None}
    if verifier is not None:
        from ..detect.verify import FlowerVerifier

        v = FlowerVerifier.load(verifier, backend="torch")
        obj["verifier"] = {**_entry(root, verifier, onnx=Path(verifier).with_suffix(".onnx"),
                                    config=Path(verifier).with_suffix(".json")),
                           "threshold": float(v.config.threshold), "candidate_conf": float(v.config.candidate_conf)}
    if mask_net is not None:
        obj["mask_net"] = _entry(root, mask_net, onnx=Path(mask_net).with_suffix(".onnx"),
                                 config=Path(mask_net).with_suffix(".json"))
    pns = []
    for p in posenet:
        p = Path(p)
        e = _entry(root, p, config=p.with_suffix(".json"), onnx=p.with_suffix(".onnx"))
        cfg = (read_json(p.with_suffix(".json")) or {}).get("model", {})
        if isinstance(cfg.get("crop_size"), int):
            e["crop_px"] = cfg["crop_size"]
        pns.append(e)
    obj["posenet"] = pns
    obj["metrics"] = metrics or {}
    _json_only(root / MODELS_JSON, "metrics", obj["metrics"])
    if estimator:
        obj["estimator"] = _estimator_settings(root / MODELS_JSON, estimator)
    _json_only(root / MODELS_JSON, "trained_on", obj["trained_on"])
    out = root / MODELS_JSON
    with atomic_path(out, suffix=".json") as tmp:
        Path(tmp).write_text(json.dumps(obj, indent=1) + "\n")
    return out


def resolve_models(models: str | Path | ModelFolder | None) -> ModelFolder:
    """``--models`` as given: None -> the committed default folder, a path -> that folder."""
    if isinstance(models, ModelFolder):
        return models
    return ModelFolder.default() if models is None else read_model_folder(models)
