"""The render stage of a fit: which render configs the sets use, how many views each gets.

Three sets of the plant, from three camera seeds no other set shares: ``train`` (the networks
learn from it), ``val`` (picks thresholds and epochs) and ``test`` (Table I only); with
``--test-scene`` a fourth, ``test_scene``, of that plant. All under ``OUT/work/render/``; a render
resumes by itself (:func:`flope.dataset.render_dataset`).

The sizes follow the budget: a few probe views measure the seconds per view (and the fixed cost
of starting a render), and the stage's planned seconds are shared out by ``RenderSetsConfig``'s
shares, within its minimum and maximum counts. The sizes are stored in ``fit.json`` before the
first set starts, so an interrupted stage resumes the same renders.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace
from pathlib import Path
from typing import Optional

from ..dataset import RenderConfig, render_dataset
from ..io_utils import read_json
from ..runtime import default_cpu_threads
from .config import FitConfig, RenderSetsConfig
from .progress import FitProgress

RENDER_DIR = "render"
SAFETY = 1.1          # sized renders assume views 10 % slower than the probe's


def _appearance_preset():
    """The training appearance randomisation preset (``AppearanceConfig.training()``)."""
    from ..dataset.appearance import AppearanceConfig

    return AppearanceConfig.training()


def training_render_config(views: int, seed: int, width: int, height: int, workers: int) -> RenderConfig:
    """The one place that decides how TRAINING views are rendered: with the renderer's appearance
    randomisation switched on when it has one (``RenderConfig.appearance``). Validation and test
    renders use :func:`evaluation_render_config` (the plant as captured)."""
    cfg = evaluation_render_config(views, seed, width, height, workers)
    preset = _appearance_preset()
    if preset is not None:
        cfg = replace(cfg, appearance=preset)
    return cfg


def evaluation_render_config(views: int, seed: int, width: int, height: int, workers: int) -> RenderConfig:
    """Validation and test views: no appearance randomisation."""
    return RenderConfig(views=views, seed=seed, width=width, height=height, workers=workers)


def render_workers(cfg: RenderSetsConfig) -> int:
    return cfg.workers if cfg.workers > 0 else default_cpu_threads()


def set_folder(work: Path, name: str) -> Path:
    return Path(work) / RENDER_DIR / name


def probe_rate(root: Path, wall_s: float, workers: int) -> tuple[float, float]:
    """(seconds per view, fixed seconds per render) from a finished probe render: the median view
    time of its part files over the workers, and the rest of its wall time (start-up, compiling)."""
    parts = sorted((Path(root) / "synth" / "000000" / ".parts").glob("*.json"))
    totals = [float(read_json(p)["time_total_s"]) for p in parts]
    if not totals:
        return wall_s, 0.0
    per_view = statistics.median(totals) / workers
    return per_view, max(0.0, wall_s - per_view * len(totals))


def size_sets(cfg: RenderSetsConfig, seconds_s: float, per_view_s: float, fixed_s: float,
              with_test_scene: bool) -> dict[str, int]:
    """Views per set for ``seconds_s`` of rendering at ``per_view_s`` (plus ``fixed_s`` per set),
    by the config's shares, each within its minimum and maximum (a fixed count wins)."""
    names = ["train", "val", "test"] + (["test_scene"] if with_test_scene else [])
    total = max(0.0, seconds_s - fixed_s * len(names)) / max(per_view_s * SAFETY, 1e-6)
    test_share = cfg.test_share / (2 if with_test_scene else 1)
    share = {"train": cfg.train_share, "val": cfg.val_share, "test": test_share, "test_scene": test_share}
    kind = {"train": "train", "val": "val", "test": "test", "test_scene": "test"}
    out = {}
    for n in names:
        k = kind[n]
        fixed = getattr(cfg, f"{k}_views")
        if fixed is not None:
            out[n] = int(fixed)
        else:
            out[n] = int(min(getattr(cfg, f"max_{k}_views"), max(getattr(cfg, f"min_{k}_views"), share[n] * total)))
    return out


def run_render_stage(state, scene: Path, test_scene: Optional[Path], config: FitConfig, planned_s: float,
                     progress: FitProgress, runner=None) -> tuple[list[Path], dict]:
    """Render the sets (see the module doc); returns (the files to record, the stage's result).
    ``runner``: :func:`flope.dataset.render_dataset`'s view runner (None: this machine's worker
    processes; a :class:`flope.cluster.RayRunner`: Ray tasks, its task slots counted as workers
    when the probe's rate is measured)."""
    rc = config.render
    workers = render_workers(rc)
    slots = runner.slots() if runner is not None and hasattr(runner, "slots") else workers
    t0 = time.perf_counter()
    rec = state.record("render")
    plan = rec.get("plan")
    if plan is None:
        probe = set_folder(state.work, "probe")
        pcfg = training_render_config(rc.probe_views, rc.train_seed, rc.width, rc.height, workers)
        render_dataset(scene, probe, pcfg, progress=progress.counter("render probe (seconds per view)"), runner=runner)
        per_view, fixed = probe_rate(probe, time.perf_counter() - t0, slots)
        left = planned_s - (time.perf_counter() - t0)
        plan = {"views": size_sets(rc, left, per_view, fixed, test_scene is not None),
                "seconds_per_view": round(per_view, 4), "fixed_seconds_per_render": round(fixed, 2),
                "workers": slots}
        state.set_plan("render", plan)
        progress.log(f"render: {per_view:.2f} s per view ({slots} worker(s)); views " +
                     ", ".join(f"{k} {v}" for k, v in plan["views"].items()))
    seeds = {"train": rc.train_seed, "val": rc.val_seed, "test": rc.test_seed, "test_scene": rc.test_seed}
    outputs, summaries = [], {}
    for name, views in plan["views"].items():
        make = training_render_config if name == "train" else evaluation_render_config
        rcfg = make(views, seeds[name], rc.width, rc.height, workers)
        root = set_folder(state.work, name)
        s = render_dataset(test_scene if name == "test_scene" else scene, root, rcfg,
                           progress=progress.counter(f"render {name} ({views} views)"), runner=runner)
        summaries[name] = {"views": views, "seed": seeds[name], "rendered": s["rendered"], "reused": s["reused"],
                           "flowers_labelled": s["flowers_labelled"], "seconds": round(s["seconds"], 1)}
        outputs += [root / "flope_dataset.json", root / "synth" / "000000" / "scene_gt.json"]
    return outputs, {"sets": summaries, "seconds_per_view": plan["seconds_per_view"],
                     "appearance_randomised": _appearance_preset() is not None, "width": rc.width, "height": rc.height}
