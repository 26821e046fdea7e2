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


def ort_cpu_session(path: Path, threads: int = 1):
    """An ONNX Runtime CPU session for a second-stage network: ``threads`` intra-op threads (one
    by default: no thread pool of its own), no spin-waiting, so it does not slow the detector's
    network running beside it."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = max(int(threads), 1), 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def read_stage_checkpoint(path: Path, fmt: str) -> dict:
    """A second-stage network's checkpoint (``torch.load(weights_only=True)``: tensors and plain
    values only), with its ``format`` checked (:class:`~flope.errors.FormatError` naming the file)."""
    import torch

    from ..errors import FormatError

    ck = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise FormatError(path, "format", f"expected {fmt!r}, got {ck.get('format') if isinstance(ck, dict) else type(ck)}")
    return ck


def stage_onnx_session(onnx_path: Path, backend: str, threads: int = 1):
    """The :func:`ort_cpu_session` of a second-stage network's ``.onnx`` twin, or None to run it on
    PyTorch: ``backend`` "torch" never, "auto" when the twin exists and onnxruntime imports,
    "onnx" whenever the twin exists (an ImportError when onnxruntime is missing). The caller
    raises its own error for "onnx" without a twin (None returned)."""
    if backend not in ("auto", "onnx", "torch"):
        raise ValueError(f"backend must be auto, onnx or torch, got {backend!r}")
    if backend == "torch" or not Path(onnx_path).is_file():
        return None
    if backend == "auto":
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            return None
    return ort_cpu_session(onnx_path, threads)


def install_stage_checkpoint(src: Path, dst: Path) -> None:
    """Copy a second-stage network's checkpoint ``src`` and its ``.onnx`` twin to ``dst`` (and
    ``dst``'s twin), each written atomically, the twin first: ``--commit`` never leaves the new
    checkpoint beside a stale twin that would run the old weights on ONNX Runtime."""
    from ..io_utils import write_bytes_atomic

    src, dst = Path(src), Path(dst)
    write_bytes_atomic(dst.with_suffix(".onnx"), src.with_suffix(".onnx").read_bytes())
    write_bytes_atomic(dst, src.read_bytes())
