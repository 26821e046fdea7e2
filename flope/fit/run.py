"""``flope fit``: every model of a new plant, trained into one model folder.

    from flope.fit import FitConfig, fit
    report = fit("data/myplant", "models/myplant", FitConfig(hours=1.5))

Stages, in order (each under its share of the budget, :mod:`flope.fit.budget`):

1. ``render``   — training, validation and test renders of the plant (:mod:`flope.fit.renders`);
2. ``detector`` — the student detector, fine-tuned from the committed one on the exact labels;
3. ``tune``     — its input size and score and NMS thresholds, by detection F1 on the validation render;
4. ``verifier`` — the second-stage verifier on the student's own candidates;
5. ``mask_net`` — the second-stage mask net on the student's detections;
6. ``posenet``  — one PoseNet, fine-tuned from the committed one;
7. ``eval``     — Table I on the test render(s), with the new models and the committed ones;
8. ``write``    — the model folder: the networks with plain names and ``models.json``.

Everything but the folder's files goes under ``OUT/work/``. ``OUT/fit.json``
(:mod:`flope.fit.state`) records each finished stage, so a re-run with the same arguments skips
them and starts an interrupted stage again (a training stage from its beginning, a render where it
stopped); other arguments into the same OUT are refused unless ``overwrite``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from ..errors import FlopeError
from ..runtime import default_cpu_threads
from .budget import planned_seconds, remaining_seconds
from .config import STAGES, FitConfig
from .evaluate import run_eval, run_write
from .progress import FitProgress
from .renders import run_render_stage
from .state import FitState, scene_hashes
from .training import run_detector, run_mask_net, run_posenet, run_tune, run_verifier

# stages that start again from their beginning when interrupted (a render resumes where it stopped)
RESTARTED = ("detector", "tune", "verifier", "mask_net", "posenet", "eval", "write")


@dataclass
class FitRun:
    """What every stage needs: the record, the inputs, the resolved device and threads."""

    state: FitState
    scene: Path
    test_scene: Optional[Path]
    config: FitConfig
    device: str
    threads: int
    command: str
    progress: FitProgress
    render_runner: Optional[object] = None  # flope.dataset.render_job.ViewRunner (None: this machine)


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without one is an error."""
    import torch

    has = torch.cuda.is_available()
    if device == "cuda" and not has:
        raise FlopeError("--device cuda: torch sees no CUDA GPU here (use --device auto or cpu)")
    return "cuda" if (device == "cuda" or (device == "auto" and has)) else "cpu"


def check_scene(scene: Path, option: str, out: Path) -> Path:
    from ..scene.scene import GAUSSIANS_FILE

    if not (scene / GAUSSIANS_FILE).is_file():
        raise FlopeError(f"{scene}: not a scene folder (no {GAUSSIANS_FILE}) for {option}; make one with "
                         "`flope scene make` or `flope scene import`")
    s, o = scene.resolve(), out.resolve()
    if s == o or s in o.parents or o in s.parents:
        raise FlopeError(f"{out}: --out must lie outside the scene folder {scene} ({option}), and not contain it")
    return scene


def fit_args(scene: Path, test_scene: Optional[Path], config: FitConfig) -> dict:
    """What a fit is asked to do, as ``fit.json`` records it (compared on a re-run)."""
    return {"scene": str(scene.resolve()), "scene_sha256": scene_hashes(scene),
            "test_scene": str(test_scene.resolve()) if test_scene is not None else None,
            "test_scene_sha256": scene_hashes(test_scene) if test_scene is not None else None,
            "config": config.to_json()}


def run_render(run: FitRun, planned_s: float):
    outputs, result = run_render_stage(run.state, run.scene, run.test_scene, run.config, planned_s, run.progress,
                                       runner=run.render_runner)
    key = (" / ".join(f"{k} {s['views']}" for k, s in result["sets"].items())
           + f" views, {result['seconds_per_view']:.2f} s per view")
    return outputs, result, key


_RUNNERS = {"render": run_render, "detector": run_detector, "tune": run_tune, "verifier": run_verifier,
            "mask_net": run_mask_net, "posenet": run_posenet, "eval": run_eval, "write": run_write}


def fit(scene: str | Path, out: str | Path, config: Optional[FitConfig] = None, test_scene: str | Path | None = None,
        progress: Optional[FitProgress] = None, overwrite: bool = False, command: Optional[str] = None,
        render_runner=None, threads: Optional[int] = None) -> dict:
    """Train every model of the plant in the scene folder ``scene`` into the model folder ``out``
    (see the module doc). Returns the report: ``out``, ``models_json``, ``budget_s``, ``seconds``
    and per stage ``name``, ``planned_s``, ``seconds``, ``skipped`` (finished by an earlier run)
    and ``key`` (its key figure); ``metrics`` as in models.json. ``render_runner``: how the render
    stage runs its views (:func:`flope.dataset.render_dataset`'s ``runner``, e.g. a
    :class:`flope.cluster.RayRunner`); the renders are the same either way. ``threads``: CPU
    threads of the networks when ``config.threads`` is 0 (None: the CPU count, at most 8; a Ray
    task passes the CPUs it was given)."""
    config = config or FitConfig()
    config.validate()
    progress = progress or FitProgress()
    scene, out = Path(scene), Path(out)
    check_scene(scene, "SCENE", out)
    test_scene = check_scene(Path(test_scene), "--test-scene", out) if test_scene is not None else None
    device = resolve_device(config.device)
    threads = config.threads or threads or default_cpu_threads()
    command = command or f"flope.fit.fit({str(scene)!r}, {str(out)!r})"
    state = FitState.open(out, fit_args(scene, test_scene, config), command, overwrite=overwrite)
    run = FitRun(state, scene, test_scene, config, device, threads, command, progress, render_runner)
    total_s = config.hours * 3600.0
    shares = config.budget.shares()
    rows, resuming = [], True
    for i, name in enumerate(STAGES):
        if resuming and state.finished(name):
            rec = state.record(name)
            progress.stage_started(name, i, len(STAGES), rec["planned_s"], 0.0)
            progress.stage_finished(name, rec["seconds"], True)
            rows.append({"name": name, "planned_s": rec["planned_s"], "seconds": rec["seconds"], "skipped": True,
                         "key": rec["result"].get("key", "")})
            continue
        resuming = False
        actual = state.actual_seconds()
        plan = planned_seconds(total_s, shares, actual)
        planned = plan.get(name, 0.0)
        before = state.record(name)
        if before is not None and before.get("status") == "running":
            how = "from its beginning" if name in RESTARTED else "where it stopped"
            progress.log(f"{name}: interrupted in an earlier run; running it again {how}")
        state.begin(name, planned)
        progress.stage_started(name, i, len(STAGES), planned, remaining_seconds(plan, actual, name, 0.0))
        t0 = time.perf_counter()
        outputs, result, key = _RUNNERS[name](run, planned)
        seconds = time.perf_counter() - t0
        state.finish(name, seconds, outputs, dict(result, key=key))
        progress.stage_finished(name, seconds, False)
        rows.append({"name": name, "planned_s": round(planned, 1), "seconds": round(seconds, 2), "skipped": False,
                     "key": key})
    report = {"out": str(out), "models_json": str(out / "models.json"), "budget_s": total_s,
              "seconds": round(sum(r["seconds"] for r in rows), 1), "device": device, "stages": rows,
              "metrics": read_metrics(out)}
    state.obj["summary"] = {"stages": rows, "seconds": report["seconds"], "budget_s": total_s, "device": device}
    state.save()
    return report


def read_metrics(out: Path) -> dict:
    from ..models.folder import read_model_folder

    return read_model_folder(out).metrics
