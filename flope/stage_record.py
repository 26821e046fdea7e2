"""The record file of a resumable multi-stage job (``flope fit``'s ``fit.json``,
``flope reconstruct``'s ``reconstruct_state.json``): one home for what both keep per stage.

A subclass names its file (``STATE_JSON``) and its stages in order (``STAGES``), and opens or
refuses an earlier record by its own arguments. Per stage the record holds ``status``
("running", "done", "failed"), ``attempts``, ``planned_s``, ``seconds``, ``outputs`` (paths
relative to OUT -> SHA-256), ``result`` and an optional ``plan`` that survives a restart. A stage
is finished when it is done and its outputs still have the hashes it recorded. Every change is
written atomically.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Iterable, Optional

from .io_utils import write_json_atomic
from .models.folder import file_sha256

WORK_DIR = "work"


class StageRecord:
    STATE_JSON = ""
    STAGES: tuple[str, ...] = ()

    def __init__(self, out: Path, obj: dict):
        self.out, self.obj = Path(out), obj

    @property
    def path(self) -> Path:
        return self.out / self.STATE_JSON

    @property
    def work(self) -> Path:
        return self.out / WORK_DIR

    def save(self) -> None:
        write_json_atomic(self.path, self.obj)

    def record(self, name: str) -> Optional[dict]:
        return self.obj["stages"].get(name)

    def finished(self, name: str) -> bool:
        """Done, and every output it recorded still there with its hash."""
        rec = self.record(name)
        if not rec or rec.get("status") != "done":
            return False
        for rel, sha in (rec.get("outputs") or {}).items():
            p = self.out / rel
            if not p.is_file() or file_sha256(p) != sha:
                return False
        return True

    def begin(self, name: str, planned_s: float | None = None) -> dict:
        """Mark ``name`` running (again); the records of the stages after it are dropped. A
        ``plan`` it recorded stays (a render keeps its sizes, a training its schedule)."""
        for k in self.STAGES[self.STAGES.index(name) + 1:]:
            self.obj["stages"].pop(k, None)
        old = self.obj["stages"].get(name) or {}
        rec = {"status": "running", "attempts": int(old.get("attempts", 0)) + 1,
               "planned_s": None if planned_s is None else round(float(planned_s), 1)}
        if "plan" in old:
            rec["plan"] = old["plan"]
        self.obj["stages"][name] = rec
        self.save()
        return rec

    def set_plan(self, name: str, plan: dict) -> None:
        self.obj["stages"][name]["plan"] = plan
        self.save()

    def fail(self, name: str, message: str) -> None:
        self.obj["stages"][name].update(status="failed", error=message)
        self.save()

    def finish(self, name: str, seconds: float, outputs: Iterable[Path], result: dict) -> dict:
        rec = self.obj["stages"][name]
        rec.update(status="done", seconds=round(float(seconds), 2),
                   outputs={str(Path(p).resolve().relative_to(self.out.resolve())): file_sha256(p) for p in outputs},
                   result=result)
        rec.pop("error", None)
        self.save()
        return rec


def remove_written(out: Path, names: Iterable[str]) -> None:
    """Remove what a job wrote into ``out``: its ``work/`` folder and the files ``names``
    (its record among them), nothing else."""
    out = Path(out)
    work = out / WORK_DIR
    if work.is_dir() and not work.is_symlink():
        shutil.rmtree(work)
    for name in names:
        p = out / name
        if p.is_file() or p.is_symlink():
            p.unlink()
