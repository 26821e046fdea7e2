"""Stage 4: flower orientation (PoseNet), rotation representations, losses, training and depth uplift.

- :mod:`.rotations` — R⁹+SVD, 6D Gram-Schmidt, unit-sphere representations; swing-twist; the
  twist-free chordal loss.
- :mod:`.crops` — rectified (crop-camera) masked crops.
- :mod:`.model` — :class:`PoseNet` (ResNet-18-style, width multiplier).
- :mod:`.data` / :mod:`.train` — crop banks with exact rotation augmentation; :func:`train_posenet`.
- :mod:`.infer` — :class:`Orienter` (torch / ONNX Runtime backends).
- :mod:`.uplift` — pixel + depth (z-depth or ray depth) -> camera point; robust mask depth.

torch is imported only by the modules that need it.
"""

from .uplift import DepthConfig, MaskDepth, camera_to_world, mask_depth, pixel_rays, uplift

_LAZY = {"PoseNet": "model", "PoseNetConfig": "model", "Orienter": "infer", "train_posenet": "train",
         "TrainConfig": "train", "AugmentConfig": "data", "build_crop_bank": "data", "extract_crops": "crops",
         "symmetric_chordal_loss": "rotations", "svd_project": "rotations"}

__all__ = ["DepthConfig", "MaskDepth", "camera_to_world", "mask_depth", "pixel_rays", "uplift", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
