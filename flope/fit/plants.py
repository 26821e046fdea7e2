"""``flope fit A B C --out OUT``: several plants, each into its own model folder ``OUT/<name>``
(``name``: the scene folder's name), one after another on this machine (:func:`fit_plants`) or
as Ray tasks (:func:`flope.cluster.fit_plants_ray`). With one scene ``flope fit`` keeps ``OUT``
as the model folder itself.

Both return ``{scene: report}`` in the order of the scenes: :func:`flope.fit.fit`'s report, or
for a plant whose fit failed with a user error ``{"out": ..., "error": "one line"}`` -- the
other plants go on (:func:`failures` lists the failed ones).
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Callable, Optional, Sequence

from ..errors import FlopeError
from .config import FitConfig
from .progress import FitProgress
from .state import FIT_JSON


def plant_outs(scenes: Sequence[str | Path], out_root: str | Path, test_scene: str | Path | None = None
               ) -> list[tuple[Path, Path]]:
    """``(scene, OUT/<scene folder name>)`` per scene; a FlopeError for no scene, two scenes of one
    name, an ``OUT`` that is one plant's model folder, or an ``OUT`` inside a scene folder (or
    holding one), before anything is written."""
    from .run import check_scene

    scenes = [Path(s) for s in scenes]
    out_root = Path(out_root)
    if not scenes:
        raise FlopeError("SCENE: give at least one scene folder")
    seen: dict[str, Path] = {}
    for s in scenes:
        name = s.resolve().name
        if name in seen:
            raise FlopeError(f"{seen[name]} and {s}: two scenes with the folder name {name!r}; each plant's model "
                             f"folder is {out_root}/<scene folder name>, so rename one of them")
        seen[name] = s
    if (out_root / FIT_JSON).is_file():
        raise FlopeError(f"{out_root}: holds {FIT_JSON}, the model folder of one plant; with several scenes --out "
                         "is the folder of their model folders: choose another --out")
    for s in scenes:
        check_scene(s, "SCENE", out_root)
    if test_scene is not None:
        check_scene(Path(test_scene), "--test-scene", out_root)
    return [(s, out_root / s.resolve().name) for s in scenes]


def failures(reports: dict) -> dict:
    """``{scene: one line}`` of the plants whose fit failed."""
    return {s: r["error"] for s, r in reports.items() if r.get("error")}


def fit_plants(scenes: Sequence[str | Path], out_root: str | Path, config: Optional[FitConfig] = None,
               test_scene: str | Path | None = None, overwrite: bool = False, command: Optional[str] = None,
               progress_for: Optional[Callable[[Path], FitProgress]] = None,
               on_done: Optional[Callable[[Path, dict], None]] = None) -> dict[str, dict]:
    """:func:`flope.fit.fit` of each scene into ``OUT/<name>``, one after another (see the module
    doc). ``progress_for(scene)``: that plant's progress (entered as a context manager when it is
    one); ``on_done(scene, report)``: called as each plant ends."""
    from .run import fit

    config = config or FitConfig()
    config.validate()
    reports: dict[str, dict] = {}
    for scene, out in plant_outs(scenes, out_root, test_scene):
        try:
            with ExitStack() as stack:
                progress = progress_for(scene) if progress_for else None
                if progress is not None and hasattr(progress, "__enter__"):
                    progress = stack.enter_context(progress)
                report = fit(scene, out, config, test_scene=test_scene, progress=progress, overwrite=overwrite,
                             command=command)
        except FlopeError as e:
            report = {"out": str(out), "error": " ".join(str(e).split())}
        reports[str(scene)] = report
        if on_done:
            on_done(scene, report)
    return reports


class PlantsWatch:
    """What a driver prints while the plants fit elsewhere: a line per plant per stage as it
    finishes (read from each ``OUT/<name>/fit.json`` when it changes), a line per plant as it
    ends, and after each the count of finished stages and plants with an ETA by the budget
    (``budget_s`` per plant, ``at_once`` plants at a time)."""

    def __init__(self, pairs: Sequence[tuple[Path, Path]], budget_s: float, at_once: int, log: Callable[[str], None]):
        import time

        self.names = {out: scene.resolve().name for scene, out in pairs}
        self.budget_s, self.at_once, self.log = float(budget_s), max(1, int(at_once)), log
        self.seen = {out: self._done(out) for out in self.names}  # finished before: not new
        self.ended: dict[Path, dict] = {}
        self.t0 = time.monotonic()

    @staticmethod
    def _done(out: Path) -> dict[str, tuple]:
        from ..io_utils import read_json

        try:
            obj = read_json(out / FIT_JSON)
        except (FlopeError, OSError):
            return {}
        stages = obj.get("stages") if isinstance(obj, dict) else None
        return {k: (r.get("attempts"), r.get("seconds")) for k, r in (stages or {}).items()
                if isinstance(r, dict) and r.get("status") == "done"}

    def poll(self) -> None:
        """Print the stages finished since the last poll."""
        from .config import STAGES

        new = False
        for out, name in self.names.items():
            if out in self.ended:
                continue
            now = self._done(out)
            for stage in STAGES:
                if stage in now and now[stage] != self.seen[out].get(stage):
                    self.log(f"{name}: {stage} finished ({now[stage][1] or 0:.0f} s)")
                    new = True
            self.seen[out] = now
        if new:
            self.log(self.summary())

    def plant_ended(self, out: Path, report: dict) -> None:
        self.poll()
        self.ended[out] = report
        name = self.names[out]
        if report.get("error"):
            self.log(f"{name}: failed: {report['error']}")
        else:
            skipped = sum(1 for r in report.get("stages", []) if r.get("skipped"))
            earlier = f", {skipped} stage(s) finished by an earlier run" if skipped else ""
            self.log(f"{name}: done in {report.get('seconds', 0):.0f} s{earlier} -> {report.get('models_json')}")
        self.log(self.summary())

    def summary(self) -> str:
        import time

        from .config import STAGES

        left = [max(0.0, self.budget_s - sum(s or 0 for _, s in self.seen[o].values()))
                for o in self.names if o not in self.ended]
        eta = max(max(left, default=0.0), sum(left) / min(self.at_once, max(1, len(left))))
        done = sum(len(v) for o, v in self.seen.items() if o not in self.ended) + sum(
            len(r.get("stages", [])) for r in self.ended.values())
        ok = sum(1 for r in self.ended.values() if not r.get("error"))
        failed = len(self.ended) - ok
        text = (f"[{ok}/{len(self.names)} plants done" + (f", {failed} failed" if failed else "")
                + f", {done}/{len(self.names) * len(STAGES)} stages, {time.monotonic() - self.t0:.0f} s")
        return text + (f", ETA {int(eta // 3600)}:{int(eta % 3600 // 60):02d}:{int(eta % 60):02d} by the budget]"
                       if left else "]")
