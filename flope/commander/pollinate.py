"""``flope pollinate``: repeated closed-loop runs on one plant → Table II + JSON + run log."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

from ..errors import FlopeError
from ..io_utils import write_json_atomic
from ..refine.map import FlowerMap
from ..refine.simulated import OracleNoiseConfig, OracleNoisyEstimator
from ..robots import SimWorld, WorldConfig, make_robot
from ..scene import load_scene
from ..scene.scene import Scene
from .config import CommanderConfig, FaultConfig
from .planning import reachable_flowers
from .run import Commander, commander_map_config
from .runlog import RunLog
from .table import aggregate, run_metrics


def default_faults(robot: str) -> FaultConfig:
    """Frame drops and depth dropouts always; on StickBug one arm fails mid-run."""
    return FaultConfig(fail_arm="arm3" if robot == "stickbug" else None, fail_at_s=60.0)


MAP_FILE = "map_{robot}_{search}_{run}.json"   # one crash-safe map per run inside the --map folder


def open_map(map_path: Path | None) -> tuple[FlowerMap, int]:
    """The run's map and how many tracks it resumed with: a new one (autosaved to ``map_path``
    unless None), or the map already saved at ``map_path``, every field checked
    (:meth:`FlowerMap.load`, a FormatError naming the field otherwise), autosaving back to it.
    A resumed map's clock is moved so that its last update is at the new run's t = 0."""
    if map_path is None or not Path(map_path).exists():
        return FlowerMap(commander_map_config(), autosave_path=map_path), 0
    fmap = FlowerMap.load(map_path)
    shift = fmap.t
    for tr in fmap.tracks.values():
        tr.born_t -= shift
        tr.last_t -= shift
        tr.clean_t -= shift
    fmap.t = 0.0
    return fmap, len(fmap.tracks)


def run_once(scene: Scene, robot: str, search: str, seed: int, world_cfg: WorldConfig | None = None,
             cfg: CommanderConfig | None = None, log_dir: Path | None = None, scene_path: str | None = None,
             map_path: Path | None = None, progress: Callable[[str], None] | None = None,
             estimator: Callable | None = None) -> dict:
    """One closed-loop run. ``estimator``: the real ``P(I, D)`` —
    ``estimator(rgb, depth, K, world_from_camera) -> [Measurement]`` — or None for the
    simulation source :class:`OracleNoisyEstimator`. ``map_path``: the run's map is autosaved
    there after every update; a map already there is loaded and the run resumes from it
    (:func:`open_map`)."""
    world = SimWorld(scene, world_cfg or WorldConfig(), seed=seed)
    arms = make_robot(robot)
    cfg = cfg or CommanderConfig()
    cfg = replace(cfg, search=replace(cfg.search, strategy=search))
    reach = reachable_flowers(world, arms, cfg)
    log = RunLog(log_dir) if log_dir is not None else None
    fmap, resumed = open_map(map_path)
    source = estimator if estimator is not None else OracleNoisyEstimator(OracleNoiseConfig(), seed=seed)
    com = Commander(world, arms, cfg, source=source, fmap=fmap,
                    seed=seed, log=log)
    summary = com.run(progress=progress)
    metrics = run_metrics(summary, reach)
    if log is not None:
        log.finish({"scene": log.save_scene(scene), "scene_source": scene_path, "robot": robot, "search": search, "seed": seed,
                    "arms": [a.describe() for a in arms], "config": cfg.to_json()},
                   {"metrics": metrics, "attempts": summary["attempts"], "events": summary["events"]})
    res = {"seed": seed, "robot": robot, "search": search, "reachable": {int(k): v for k, v in reach.items()},
           "metrics": metrics, "summary": summary}
    if map_path is not None:
        res["map"] = {"path": str(map_path), "resumed_tracks": resumed}
    return res


def pollinate_runs(scene_path: Path, robot: str = "ur5", runs: int = 5, searches=("nbv", "random"), seed: int = 0,
                   out: Path | None = None, width: int = 640, height: int = 360, max_frames: int = 400,
                   time_budget_s: float = 1200.0, faults: bool = True, displacement: bool = True,
                   sway_m: float = 0.0015, progress: Callable[[str], None] | None = None,
                   estimator: Callable | None = None, min_visible_fraction: float | None = None,
                   blind_max_sigma_p_m: float | None = None, map_dir: Path | None = None) -> dict:
    """``runs`` runs per search strategy; returns {"config", "results": {label: {...}}}.
    ``map_dir``: a folder holding one crash-safe map per run (:data:`MAP_FILE`); a run whose
    map is already there resumes from it."""
    if map_dir is not None:
        map_dir = Path(map_dir)
        if map_dir.exists() and not map_dir.is_dir():
            raise FlopeError(f"{map_dir}: --map must be a folder (it holds one map file per run)")
        map_dir.mkdir(parents=True, exist_ok=True)
    scene = load_scene(scene_path)
    wc = WorldConfig(width=width, height=height, sway_amp_m=sway_m, displacement=displacement)
    fc = default_faults(robot) if faults else FaultConfig(p_frame_drop=0.0, p_depth_dropout=0.0)
    cfg = CommanderConfig(max_frames=max_frames, time_budget_s=time_budget_s, faults=fc)
    if min_visible_fraction is not None:
        cfg = replace(cfg, servo=replace(cfg.servo, min_visible_fraction=min_visible_fraction))
    if blind_max_sigma_p_m is not None:
        cfg = replace(cfg, blind=replace(cfg.blind, max_sigma_p_m=blind_max_sigma_p_m))
    results = {}
    t0 = time.perf_counter()
    for search in searches:
        per = []
        for r in range(runs):
            log_dir = (out / f"log_{robot}_{search}_{r}") if (out is not None and r == 0) else None
            map_path = None if map_dir is None else map_dir / MAP_FILE.format(robot=robot, search=search, run=r)
            res = run_once(scene, robot, search, seed + r, wc, cfg, log_dir=log_dir, scene_path=str(scene_path),
                           map_path=map_path, estimator=estimator)
            per.append(res)
            if progress is not None:
                m = res["metrics"]
                progress(f"{robot}/{search} run {r + 1}/{runs}: attempt {m['attempt_rate']:.1f}% success "
                         f"{m['success_rate']:.1f}% ({m['successes']}/{m['attempts']}, reachable {m['reachable']}), "
                         f"{m['frames']} frames, {m['wall_s']:.0f} s wall"
                         + (f", arms failed: {m['arms_failed']}" if m["arms_failed"] else ""))
        results[f"{robot} / {search}"] = {"robot": robot, "search": search, "agg": aggregate([p["metrics"] for p in per]),
                                          "runs": per}
    doc = {"format": "flope.pollinate/1", "scene": str(scene_path), "robot": robot, "runs": runs,
           "measurement_source": ("OracleNoisyEstimator (SIMULATION: renderer truth + modelled noise), not P(I,D)"
                                  if estimator is None else f"estimator {getattr(estimator, '__name__', type(estimator).__name__)}"),
           "criteria": dict(cfg.criteria.__dict__), "commander": cfg.to_json(), "world": wc.to_json(),
           "wall_s": time.perf_counter() - t0, "results": results}
    if out is not None:
        write_json_atomic(out / f"table2_{robot}.json", doc)
    return doc
