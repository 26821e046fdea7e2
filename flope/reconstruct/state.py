"""``OUT/reconstruct_state.json``: what a reconstruction was asked to do and which stages it
finished (format ``flope.reconstruct/1``).

    {"format": "flope.reconstruct/1", "command": "flope reconstruct ...",
     "args": {"capture": "/abs/path", "poses": "sfm", ...},
     "stages": {"sfm": {"status": "done", "attempts": 1, "seconds": 41.2,
                        "outputs": {"work/sparse.npz": "<sha256>"}, "result": {...}}, ...}}

Written atomically after every change. A stage is finished when its status is ``done`` and its
outputs still have the hashes it recorded; a re-run skips finished stages and runs the first
unfinished one and every stage after it. A re-run whose arguments differ only in those of
later stages (:data:`STAGE_OF_ARG`: the scale, the marker, the init voxel, ...) runs again from
the first stage they change; other arguments (the capture, the poses, SfM's) are refused unless
``overwrite`` (which removes what a reconstruction wrote into OUT, nothing else).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import FlopeError, FormatError, OutputExistsError
from ..io_utils import read_json
from ..stage_record import StageRecord, remove_written

STATE_FORMAT = "flope.reconstruct/1"
STATE_JSON = "reconstruct_state.json"
STAGES = ("sfm", "align", "init", "train", "write")
# the first stage each argument changes; any other argument (the capture, SfM's) is "sfm"
STAGE_OF_ARG = {"scale": "align", "marker_size_m": "align", "marker_dictionary": "align",
                "voxel_m": "init", "max_init_points": "init", "test_every": "train", "iterations": "train",
                "train_scale": "train"}
OUTPUT_FILES = ("gaussians.ply", "flowers.json", "scene.json", "reconstruct.json", "preview.jpg")


class ReconstructState(StageRecord):
    STATE_JSON = STATE_JSON
    STAGES = STAGES

    @classmethod
    def open(cls, out: str | Path, args: dict, command: str, overwrite: bool = False) -> "ReconstructState":
        out = Path(out)
        path = out / STATE_JSON
        if path.is_file():
            old = read_json(path)
            if not isinstance(old, dict) or old.get("format") != STATE_FORMAT:
                raise FormatError(path, "format", f"expected {STATE_FORMAT!r}")
            if not isinstance(old.get("args"), dict) or not isinstance(old.get("stages"), dict):
                raise FormatError(path, "args" if not isinstance(old.get("args"), dict) else "stages", "must be an object")
            diff = [k for k in sorted(set(old["args"]) | set(args)) if old["args"].get(k) != args.get(k)]
            later = [k for k in diff if STAGE_OF_ARG.get(k, "sfm") != "sfm"]
            if len(later) == len(diff):
                # arguments of later stages only: those stages run again, the earlier ones stay
                state = cls(out, old)
                state.obj["command"] = command
                state.obj["args"] = args
                if diff:
                    first = min(STAGES.index(STAGE_OF_ARG[k]) for k in diff)
                    for k in STAGES[first:]:
                        state.obj["stages"].pop(k, None)
                state.save()
                return state
            if not overwrite:
                k = diff[0]
                raise FlopeError(f"{path}: {k} differs from the reconstruction already in {out} "
                                 f"({old['args'].get(k)!r} there, {args.get(k)!r} now); pass --overwrite to start "
                                 "again, or choose another OUT")
            remove_files(out)
        elif out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise OutputExistsError(f"{out}: not empty and holds no {STATE_JSON} (not a `flope reconstruct` folder); "
                                    "choose a new or empty folder")
        out.mkdir(parents=True, exist_ok=True)
        state = cls(out, {"format": STATE_FORMAT, "command": command, "args": args, "stages": {}})
        state.save()
        return state

    def seconds_done(self) -> float:
        return float(sum(float(r.get("seconds", 0.0)) for r in self.obj["stages"].values() if r.get("status") == "done"))


def remove_files(out: Path) -> None:
    """Remove what a reconstruction wrote into ``out`` (``work/``, the state, the outputs)."""
    remove_written(out, (STATE_JSON, *OUTPUT_FILES))
