"""Small helpers shared by the detection stage."""

from __future__ import annotations

import os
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
