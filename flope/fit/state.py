"""``OUT/fit.json``: what a fit was asked to do and which stages it finished (format ``flope.fit/1``).

    {"format": "flope.fit/1", "command": "flope fit ...",
     "args": {"scene": "/abs/scene", "scene_sha256": {"gaussians.ply": "<hex>", ...},
              "test_scene": null, "test_scene_sha256": null, "config": {FitConfig fields}},
     "stages": {"render": {"status": "done", "attempts": 1, "planned_s": 900.0, "seconds": 812.4,
                           "outputs": {"work/render/train/flope_dataset.json": "<sha256>", ...},
                           "plan": {...}, "result": {...}}, ...}}

Written atomically after every change. A stage is finished when its status is ``done`` and its
outputs still have the hashes it recorded; a re-run skips finished stages, runs an interrupted or
damaged one again (and every stage after it), and refuses other arguments unless ``overwrite``.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import FlopeError, FormatError, OutputExistsError
from ..io_utils import read_json
from ..models.folder import MODELS_JSON, file_sha256
from ..stage_record import StageRecord, remove_written
from .config import STAGES, config_differences

FIT_FORMAT = "flope.fit/1"
FIT_JSON = "fit.json"
# the model files a fit writes into OUT (and removes again with overwrite); nothing else there is touched
MODEL_FILES = ("detector.pt", "verifier.pt", "verifier.onnx", "masknet.pt", "masknet.onnx",
               "posenet.pt", "posenet.json", "posenet.onnx", MODELS_JSON)
_OPTION_OF = {"hours": "--hours", "device": "--device", "seed": "--seed"}


def _what_differs(field_name: str) -> str:
    if field_name == "scene":
        return "SCENE"
    if field_name == "scene_sha256":
        return "SCENE's files (gaussians.ply / flowers.json changed)"
    if field_name == "test_scene":
        return "--test-scene"
    if field_name == "test_scene_sha256":
        return "--test-scene's files (gaussians.ply / flowers.json changed)"
    name = field_name.removeprefix("config.")
    return _OPTION_OF.get(name, f"--config field {name}")


def _value(obj: dict, dotted: str):
    for k in dotted.split("."):
        obj = obj.get(k) if isinstance(obj, dict) else None
    return obj


def scene_hashes(scene: Path) -> dict:
    """SHA-256 of a scene folder's files that define it (its Gaussians and its flowers)."""
    from ..scene.scene import FLOWERS_FILE, GAUSSIANS_FILE

    return {name: file_sha256(scene / name) for name in (GAUSSIANS_FILE, FLOWERS_FILE) if (scene / name).is_file()}


def differences(old: dict, new: dict) -> list[str]:
    """Dotted names of the arguments that differ (``config.hours``, ``scene``, ...)."""
    out = [k for k in ("scene", "scene_sha256", "test_scene", "test_scene_sha256") if old.get(k) != new.get(k)]
    return out + ["config." + k for k in config_differences(old.get("config") or {}, new.get("config") or {})]


class FitState(StageRecord):
    """The fit record of one OUT folder (see the module doc)."""

    STATE_JSON = FIT_JSON
    STAGES = STAGES

    @classmethod
    def open(cls, out: str | Path, args: dict, command: str, overwrite: bool = False) -> "FitState":
        """The record of ``out`` for a fit with ``args``: a new one for a new or empty folder, the
        earlier one when its arguments are the same; with other arguments a FlopeError naming the
        first that differs, unless ``overwrite`` (the earlier fit's files are removed, nothing else)."""
        out = Path(out)
        path = out / FIT_JSON
        if path.is_file():
            old = read_json(path)
            if not isinstance(old, dict) or old.get("format") != FIT_FORMAT:
                raise FormatError(path, "format", f"expected {FIT_FORMAT!r}")
            if not isinstance(old.get("args"), dict) or not isinstance(old.get("stages"), dict):
                raise FormatError(path, "args" if not isinstance(old.get("args"), dict) else "stages", "must be an object")
            diff = differences(old["args"], args)
            if not diff:
                state = cls(out, old)
                state.obj["command"] = command
                state.save()
                return state
            if not overwrite:
                k = diff[0]
                raise FlopeError(f"{path}: {_what_differs(k)} differs from the fit already in {out} "
                                 f"({_value(old['args'], k)!r} there, {_value(args, k)!r} now); pass --overwrite "
                                 "to start that fit again, or choose another --out")
            remove_fit_files(out)
        elif out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise OutputExistsError(f"{out}: not empty and holds no {FIT_JSON} (not a `flope fit` folder); "
                                    "choose a new or empty folder")
        out.mkdir(parents=True, exist_ok=True)
        state = cls(out, {"format": FIT_FORMAT, "command": command, "args": args, "stages": {}})
        state.save()
        return state

    def actual_seconds(self) -> dict[str, float]:
        """Seconds of the finished stages in order, up to the first one that is not."""
        out = {}
        for name in STAGES:
            if not self.finished(name):
                break
            out[name] = float(self.record(name)["seconds"])
        return out


def remove_fit_files(out: Path) -> None:
    """Remove what a fit wrote into ``out`` (``work/``, ``fit.json``, the model files), nothing else."""
    remove_written(out, (FIT_JSON, *MODEL_FILES))
