"""Optional dependencies: which extra of ``pyproject.toml`` brings each, and one-line errors
when one is missing (``pip install "flope[ml]"``) instead of a ModuleNotFoundError traceback."""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import FlopeError

# top-level module -> the extra that installs it
EXTRA_OF_MODULE = {
    "torch": "ml", "torchvision": "ml", "ultralytics": "ml", "onnx": "ml", "onnxruntime": "ml",
    "transformers": "ml", "matplotlib": "ml",
    "viser": "annotate", "websockets": "annotate",
    "roboticstoolbox": "robots", "spatialmath": "robots",
    "gsplat": "gpu",
    "openvino": "openvino",
    "rosbags": "infer",
    "pyrealsense2": "realsense",
    "ray": "ray", "fsspec": "ray",
    "pycolmap": "reconstruct",
}


class MissingDependencyError(FlopeError, ModuleNotFoundError):
    """An optional dependency is not installed; ``str(err)`` names it and the extra to install."""

    def __init__(self, module: str, extra: str):
        self.module, self.extra = module, extra
        super().__init__(f'this command needs {module}: pip install "flope[{extra}]"')
        self.name = module


def missing_message(err: BaseException) -> str | None:
    """The one-line message for a ModuleNotFoundError of a known optional module, else None."""
    if isinstance(err, MissingDependencyError):
        return str(err)
    if not isinstance(err, ModuleNotFoundError) or not err.name:
        return None
    top = err.name.split(".")[0]
    extra = EXTRA_OF_MODULE.get(top)
    return None if extra is None else str(MissingDependencyError(top, extra))


def require(module: str, extra: str | None = None) -> ModuleType:
    """Import ``module`` or raise :class:`MissingDependencyError` naming the extra that brings it
    (``extra`` defaults to the one listed for the module's top-level package)."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        missing = (e.name or "").split(".")[0]
        top = module.split(".")[0]
        ex = (extra if missing == top else None) or EXTRA_OF_MODULE.get(missing)
        if ex is None:                 # not an optional dependency: a real bug, keep the traceback
            raise
        raise MissingDependencyError(missing, ex) from e
