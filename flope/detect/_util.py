"""Small helpers shared by the detection stage."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path


def pick_device(device: str | None = None) -> str:
    """``device`` if given, else ``"cuda"`` when torch sees a GPU, else ``"cpu"``."""
    if device:
        return str(device)
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def flope_cache_dir() -> Path:
    """``$FLOPE_CACHE`` or ``~/.cache/flope`` (created)."""
    p = Path(os.environ.get("FLOPE_CACHE", Path.home() / ".cache" / "flope"))
    p.mkdir(parents=True, exist_ok=True)
    return p


def open_dataset(dataset):
    """A :class:`flope.dataset.BopDataset` for a path; anything else is returned as is
    (any sequence of views with ``rgb``, ``flower_id_map``, ``gts``, ``im_id`` works)."""
    if isinstance(dataset, (str, Path)):
        from ..dataset import BopDataset

        return BopDataset(dataset)
    return dataset


def view_count(ds, max_views: int | None) -> int:
    """How many views of ``ds`` to use: all of them, or the first ``max_views``."""
    return len(ds) if max_views is None else min(len(ds), int(max_views))


def dataset_root(ds) -> str | None:
    root = getattr(ds, "root", None)
    return None if root is None else str(root)


@contextmanager
def detector_settings(detector, **values):
    """Set attributes of ``detector`` (e.g. ``conf``, ``mask_refine``, ``verifier``, ``mask_net``)
    for the ``with`` block and put the old values back after it, also on an error."""
    old = {k: getattr(detector, k, None) for k in values}
    for k, v in values.items():
        setattr(detector, k, v)
    try:
        yield detector
    finally:
        for k, v in old.items():
            setattr(detector, k, v)


def ort_cpu_session(path: Path, threads: int = 1, engine: str = "onnxruntime"):
    """A CPU session for a second-stage network (:func:`flope.runtime.cpu_session`): ``threads``
    intra-op threads (one by default: no thread pool of its own), no spin-waiting, so it does not
    slow the detector's network running beside it."""
    from ..runtime import cpu_session

    return cpu_session(path, engine=engine, threads=threads)


def read_stage_checkpoint(path: Path, fmt: str) -> dict:
    """A second-stage network's checkpoint (``torch.load(weights_only=True)``: tensors and plain
    values only), with its ``format`` checked and, for the verifier and the mask net, its
    ``config`` checked field by field (:func:`checked_config`) and its ``meta`` a JSON object
    (:class:`~flope.errors.FormatError` naming the file and the field)."""
    import pickle

    import torch

    from ..errors import FormatError

    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, OSError, EOFError) as e:
        raise FormatError(path, "<file>", f"not a {fmt} checkpoint ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise FormatError(path, "format", f"expected {fmt!r}, got {ck.get('format') if isinstance(ck, dict) else type(ck)}")
    spec = _stage_config_spec(fmt)
    if spec is not None:
        if "config" not in ck:
            raise FormatError(path, "config", "missing")
        checked_config(path, spec[0], ck["config"], "config", spec[1])
    if "meta" in ck:
        if not isinstance(ck["meta"], str):
            raise FormatError(path, "meta", f"expected a JSON string, got {type(ck['meta']).__name__}")
        checked_meta(path, ck["meta"])
    if not isinstance(ck.get("state_dict"), dict) or not all(isinstance(v, torch.Tensor) for v in ck["state_dict"].values()):
        raise FormatError(path, "state_dict", "expected a dict of tensors")
    return ck


def _stage_config_spec(fmt: str):
    """(config dataclass, ranges) of a second-stage checkpoint format, None for another format."""
    from . import mask_net, verify

    unit = (0.0, 1.0)
    if fmt == verify.FORMAT:
        return verify.VerifierConfig, {"crop_scale": (0.1, 20.0), "candidate_conf": unit, "threshold": unit,
                                       "center_weight": (0.0, 1e3)}
    if fmt == mask_net.FORMAT:
        return mask_net.MaskNetConfig, {"crop_scale": (0.1, 20.0), "threshold": unit, "dice_weight": (0.0, 1e3),
                                        "input_mask": ("raw", "refined")}
    return None


def torch_available() -> bool:
    """Whether PyTorch imports (an inference-only install runs the ONNX twins without it)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def write_stage_sidecar(path: Path, fmt: str, config: dict, meta: dict | None) -> Path:
    """``<stem>.json`` beside a second stage's ``.onnx`` twin: its format, config and meta, so the
    twin runs without PyTorch (:func:`read_stage_sidecar`); atomic."""
    import json

    from ..io_utils import write_text_atomic

    side = Path(path).with_suffix(".json")
    write_text_atomic(side, json.dumps({"format": fmt, "config": config, "meta": meta or {}}, indent=1) + "\n")
    return side


def read_stage_sidecar(path: Path, fmt: str) -> dict:
    """The ``{"config", "meta"}`` of a second stage's JSON sidecar, checked as
    :func:`read_stage_checkpoint` checks the checkpoint's (nothing in it is evaluated)."""
    from ..errors import FormatError
    from ..io_utils import read_json

    side = Path(path).with_suffix(".json")
    obj = read_json(side)
    if not isinstance(obj, dict) or obj.get("format") != fmt:
        raise FormatError(side, "format", f"expected {fmt!r}")
    spec = _stage_config_spec(fmt)
    if "config" not in obj:
        raise FormatError(side, "config", "missing")
    config = checked_config(side, spec[0], obj["config"], "config", spec[1])
    return {"config": config, "meta": checked_meta(side, obj.get("meta", {}))}


def load_onnx_only_stage(path: Path, fmt: str, what: str, threads: int = 1,
                         engine: str = "onnxruntime") -> tuple[dict, dict, object]:
    """``(config, meta, ONNX session)`` of a second stage from its ``.onnx`` twin and ``.json``
    sidecar alone (no PyTorch); a :class:`~flope.errors.FormatError` when either is missing."""
    from ..errors import FormatError

    path = Path(path)
    onnx_path = path.with_suffix(".onnx")
    if not onnx_path.is_file() or not path.with_suffix(".json").is_file():
        raise FormatError(onnx_path, "<file>", f"without PyTorch the {what} runs from its .onnx twin and .json "
                          f"sidecar, and they are not both there (install flope[ml] or re-save the {what})")
    side = read_stage_sidecar(path, fmt)
    return side["config"], side["meta"], stage_onnx_session(onnx_path, "openvino" if engine == "openvino" else "onnx",
                                                            threads)


STAGE_BACKENDS = ("auto", "onnx", "openvino", "torch")


def stage_onnx_session(onnx_path: Path, backend: str, threads: int = 1):
    """The :func:`ort_cpu_session` of a second-stage network's ``.onnx`` twin, or None to run it on
    PyTorch: ``backend`` "torch" never, "auto" when the twin exists and onnxruntime imports,
    "onnx" whenever the twin exists (an ImportError when onnxruntime is missing), "openvino" the
    same on OpenVINO. The caller raises its own error for "onnx" without a twin (None returned)."""
    if backend not in STAGE_BACKENDS:
        raise ValueError(f"backend must be one of {STAGE_BACKENDS}, got {backend!r}")
    if backend == "torch" or not Path(onnx_path).is_file():
        return None
    if backend == "auto":
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            return None
    return ort_cpu_session(onnx_path, threads, "openvino" if backend == "openvino" else "onnxruntime")


# ----------------------------------------------------------------------------- checkpoint checks
# A checkpoint is data from outside: nothing in it reaches eval(), exec() or an import. The
# detector's model yaml is compared, key by key, with the one built here from Ultralytics' own
# yolo11-seg.yaml; a second-stage config is checked field by field (type, range) before use.
YOLO_SCALES = ("n", "s", "m", "l", "x")
MAX_CLASSES = 1000      # largest class count a detector checkpoint may declare
MAX_CONFIG_INT = 4096   # largest integer a second-stage config field (px, channels) may hold


def yolo11_seg_yaml(scale: str, nc: int) -> dict:
    """The model yaml Ultralytics builds for ``yolo11{scale}-seg.yaml`` with ``nc`` classes, read
    from the installed ``ultralytics/cfg/models/11/yolo11-seg.yaml`` (``yaml.safe_load``)."""
    import ultralytics
    import yaml

    cfg = Path(ultralytics.__file__).parent / "cfg" / "models" / "11" / "yolo11-seg.yaml"
    d = yaml.safe_load(cfg.read_text())
    d.update(nc=int(nc), scale=str(scale), yaml_file=f"yolo11{scale}-seg.yaml", channels=3)
    return d


def checked_detector_yaml(path, yaml_in) -> dict:
    """The model yaml to build a detector checkpoint's network from: ``yolo11_seg_yaml`` of the
    checkpoint's ``scale`` and ``nc``, after checking that every other key of the checkpoint's
    ``yaml`` equals it (``yaml_file`` only has to be a string). Anything else is refused with a
    :class:`~flope.errors.FormatError` naming the file and the field: no string of the file
    reaches Ultralytics' model builder, which evaluates some of them."""
    from ..errors import FormatError

    if not isinstance(yaml_in, dict):
        raise FormatError(path, "yaml", f"expected a dict, got {type(yaml_in).__name__}")
    scale, nc = yaml_in.get("scale"), yaml_in.get("nc")
    if not isinstance(scale, str) or scale not in YOLO_SCALES:
        raise FormatError(path, "yaml.scale", f"expected one of {YOLO_SCALES} (a yolo11-seg model), got {scale!r}")
    if type(nc) is not int or not 1 <= nc <= MAX_CLASSES:
        raise FormatError(path, "yaml.nc", f"expected an int in [1, {MAX_CLASSES}], got {nc!r}")
    want = yolo11_seg_yaml(scale, nc)
    for key in sorted(set(yaml_in) | set(want), key=str):
        if key not in want:
            raise FormatError(path, f"yaml.{key}", "not a key of the yolo11-seg model yaml (refused: only the "
                              "Ultralytics yolo11-seg architecture loads)")
        if key not in yaml_in:
            raise FormatError(path, f"yaml.{key}", "missing")
        if key == "yaml_file":
            if not isinstance(yaml_in[key], str):
                raise FormatError(path, "yaml.yaml_file", f"expected a string, got {type(yaml_in[key]).__name__}")
            continue
        got, exp = yaml_in[key], want[key]
        if isinstance(exp, list) and isinstance(got, list) and len(got) == len(exp):
            bad = next((i for i, (g, e) in enumerate(zip(got, exp)) if not _same(g, e)), None)
            where, g, e = (f"yaml.{key}", got, exp) if bad is None else (f"yaml.{key}[{bad}]", got[bad], exp[bad])
        else:
            where, g, e = f"yaml.{key}", got, exp
        if not _same(g, e):
            raise FormatError(path, where, f"differs from the yolo11-seg model yaml: expected {e!r}, got {str(g)[:200]!r}")
    return want


def _same(a, b) -> bool:
    """Equal values of equal types, all the way down (``True`` is not ``1``, ``"1"`` is not ``1``)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def checked_config(path, cls, raw, field: str = "config", ranges: dict | None = None) -> dict:
    """``raw`` (a dict, or a JSON string of one) checked against dataclass ``cls``: known keys
    only, each value of its field's type (int, float, bool, str; an int for a float is
    accepted), ints in ``[1, MAX_CONFIG_INT]``, floats finite; ``ranges``: ``{name: (lo, hi)}``
    inclusive bounds or ``{name: (choice, ...)}`` allowed strings. Returns the plain dict
    (nothing in it is evaluated); :class:`~flope.errors.FormatError` names file and field."""
    import dataclasses
    import math
    import typing

    from ..errors import FormatError

    raw = checked_meta(path, raw, field)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    ranges = ranges or {}
    out = {}
    for k, v in raw.items():
        where = f"{field}.{k}"
        if k not in names:
            raise FormatError(path, where, f"unknown field (known: {sorted(names)})")
        t = hints[k]
        if t is bool:
            ok = type(v) is bool
        elif t is int:
            ok = type(v) is int and 1 <= v <= MAX_CONFIG_INT
        elif t is float:
            ok = type(v) in (int, float) and math.isfinite(v)
        elif t is str:
            ok = isinstance(v, str)
        else:
            raise FormatError(path, where, f"field type {t} is not checkable")
        if not ok:
            raise FormatError(path, where, f"expected {t.__name__}{' in [1, %d]' % MAX_CONFIG_INT if t is int else ''}, got {v!r}")
        r = ranges.get(k)
        if r is not None:
            if t is str and v not in r:
                raise FormatError(path, where, f"expected one of {tuple(r)}, got {v!r}")
            if t is not str and not r[0] <= v <= r[1]:
                raise FormatError(path, where, f"expected a value in [{r[0]}, {r[1]}], got {v!r}")
        out[k] = float(v) if t is float else v
    return out


def checked_meta(path, raw, field: str = "meta") -> dict:
    """A checkpoint's ``meta`` (a dict, or a JSON string of one) as a dict; plain data only."""
    import json

    from ..errors import FormatError

    if isinstance(raw, str):
        try:
            raw = json.loads(raw)
        except ValueError as e:
            raise FormatError(path, field, f"not JSON: {e}") from None
    if not isinstance(raw, dict):
        raise FormatError(path, field, f"expected a JSON object, got {type(raw).__name__}")
    return raw
