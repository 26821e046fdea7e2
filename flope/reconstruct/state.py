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

import shutil
from pathlib import Path
from typing import Iterable, Optional

from ..errors import FlopeError, FormatError, OutputExistsError
from ..io_utils import read_json, write_json_atomic
from ..models.folder import file_sha256

STATE_FORMAT = "flope.reconstruct/1"
STATE_JSON = "reconstruct_state.json"
WORK_DIR = "work"
STAGES = ("sfm", "align", "init", "train", "write")
# the first stage each argument changes; any other argument (the capture, SfM's) is "sfm"
STAGE_OF_ARG = {"scale": "align", "marker_size_m": "align", "marker_dictionary": "align",
                "voxel_m": "init", "max_init_points": "init", "test_every": "train", "iterations": "train",
                "train_scale": "train"}
OUTPUT_FILES = ("gaussians.ply", "flowers.json", "scene.json", "reconstruct.json", "preview.jpg")


class ReconstructState:
    def __init__(self, out: Path, obj: dict):
        self.out, self.obj = Path(out), obj

    @property
    def path(self) -> Path:
        return self.out / STATE_JSON

    @property
    def work(self) -> Path:
        return self.out / WORK_DIR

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

    def save(self) -> None:
        write_json_atomic(self.path, self.obj)

    def record(self, name: str) -> Optional[dict]:
        return self.obj["stages"].get(name)

    def finished(self, name: str) -> bool:
        rec = self.record(name)
        if not rec or rec.get("status") != "done":
            return False
        for rel, sha in (rec.get("outputs") or {}).items():
            p = self.out / rel
            if not p.is_file() or file_sha256(p) != sha:
                return False
        return True

    def begin(self, name: str, planned_s: float | None = None) -> None:
        """Mark ``name`` running (again); the records of the stages after it are dropped."""
        for k in STAGES[STAGES.index(name) + 1:]:
            self.obj["stages"].pop(k, None)
        old = self.obj["stages"].get(name) or {}
        rec = {"status": "running", "attempts": int(old.get("attempts", 0)) + 1,
               "planned_s": None if planned_s is None else round(float(planned_s), 1)}
        if "plan" in old:  # a training resumes with the schedule it started with
            rec["plan"] = old["plan"]
        self.obj["stages"][name] = rec
        self.save()

    def set_plan(self, name: str, plan: dict) -> None:
        self.obj["stages"][name]["plan"] = plan
        self.save()

    def fail(self, name: str, message: str) -> None:
        self.obj["stages"][name].update(status="failed", error=message)
        self.save()

    def finish(self, name: str, seconds: float, outputs: Iterable[Path], result: dict) -> None:
        rec = self.obj["stages"][name]
        rec.update(status="done", seconds=round(float(seconds), 2),
                   outputs={str(Path(p).resolve().relative_to(self.out.resolve())): file_sha256(p) for p in outputs},
                   result=result)
        rec.pop("error", None)
        self.save()

    def seconds_done(self) -> float:
        return float(sum(float(r.get("seconds", 0.0)) for r in self.obj["stages"].values() if r.get("status") == "done"))


def remove_files(out: Path) -> None:
    """Remove what a reconstruction wrote into ``out`` (``work/``, the state, the outputs)."""
    work = out / WORK_DIR
    if work.is_dir() and not work.is_symlink():
        shutil.rmtree(work)
    for name in (STATE_JSON, *OUTPUT_FILES):
        p = out / name
        if p.is_file() or p.is_symlink():
            p.unlink()
