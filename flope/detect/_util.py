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
