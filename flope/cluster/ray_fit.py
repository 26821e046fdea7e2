"""``flope fit A B C --out OUT --ray``: one :func:`flope.fit.fit` per plant, each a Ray task, in
parallel over the cluster; plant ``A`` goes into ``OUT/<A's folder name>`` (the layout of
:mod:`flope.fit.plants`).

Each task asks for ``FitConfig.threads`` CPUs (0: an even share of the cluster's CPUs over the
plants, at most 8 and at most the largest node's) and, when the cluster has GPUs and the device
is ``auto`` or ``cuda``, one GPU, so its training runs on a GPU node. Its render stage runs its
views as Ray tasks on the same cluster (:class:`~flope.cluster.RayRunner`); a fit task waiting
for them gives its CPUs back to Ray meanwhile, so they run even when the fits hold every CPU.

A task whose worker or node is lost is run again (``RayOptions.max_retries``); the new try
resumes from that plant's ``fit.json``, skipping the stages already finished. ``OUT`` and the
scene folders must be at the same paths on every node (a shared file system). A plant whose
fit fails with a user error is reported and the others go on.

The driver prints what :class:`~flope.fit.plants.PlantsWatch` reads from the plants'
``fit.json`` files: a line per plant per finished stage, and the overall count with an ETA.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

from ..errors import FlopeError
from ..fit.config import FitConfig
from ..fit.plants import PlantsWatch, plant_outs
from .ray_render import RayOptions, RayRunner, connect


def fit_plant(scene: str, out: str, config: FitConfig, test_scene: Optional[str], overwrite: bool, command: str,
              threads: int, render_retries: Optional[int], progress=None) -> dict:
    """One Ray task: :func:`flope.fit.fit` of ``scene`` into ``out`` with ``threads`` CPU threads,
    its render views as Ray tasks (``render_retries``: their ``max_retries``; None: rendered in
    this task). Returns the fit's report, or ``{"out", "error"}`` for a user error, with
    ``task``: this worker's ``pid``, ``node`` and the ``started`` / ``finished`` wall times."""
    import ray

    from ..fit.run import fit

    started = time.time()
    runner = RayRunner(RayOptions(max_retries=render_retries)) if render_retries is not None else None
    try:
        report = fit(scene, out, config, test_scene=test_scene, progress=progress, overwrite=overwrite,
                     command=command, render_runner=runner, threads=threads)
    except FlopeError as e:
        report = {"out": out, "error": " ".join(str(e).split())}
    report["task"] = {"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(), "started": started,
                      "finished": time.time()}
    return report


def task_resources(ray, config: FitConfig, plants: int) -> tuple[int, int, int]:
    """``(cpus, gpus, at_once)``: what each fit task asks for, and how many run at once."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    has_gpu = any(r.get("GPU", 0) >= 1 for r in nodes)
    if config.device == "cuda" and not has_gpu:
        raise FlopeError("--device cuda: the Ray cluster has no GPU (ray.cluster_resources() lists none); "
                         "use --device auto or cpu")
    gpus = 1 if has_gpu and config.device in ("auto", "cuda") else 0
    usable = [r for r in nodes if r.get("GPU", 0) >= gpus]
    biggest = int(max((r.get("CPU", 0) for r in usable), default=0))
    if config.threads:
        if config.threads > biggest:
            raise FlopeError(f"--config field threads: {config.threads} CPUs per plant, but the largest "
                             f"{'GPU ' if gpus else ''}node of the Ray cluster has {biggest}")
        cpus = config.threads
    else:
        cpus = max(1, min(8, biggest, int(sum(r.get("CPU", 0) for r in usable)) // max(1, plants)))
    at_once = sum(min(int(r.get("CPU", 0)) // cpus, int(r.get("GPU", 0)) if gpus else 10**6) for r in usable)
    return cpus, gpus, max(1, at_once)


def fit_plants_ray(scenes: Sequence[str | Path], out_root: str | Path, config: Optional[FitConfig] = None,
                   test_scene: str | Path | None = None, options: Optional[RayOptions] = None,
                   overwrite: bool = False, command: Optional[str] = None,
                   log: Optional[Callable[[str], None]] = None, render_on_cluster: bool = True,
                   task: Optional[Callable] = None, poll_s: float = 2.0) -> dict[str, dict]:
    """Fit every scene's plant into ``OUT/<name>`` as Ray tasks (see the module doc); returns
    ``{scene: report}`` as :func:`flope.fit.plants.fit_plants` does, each report with the
    ``task`` that ran it. ``log``: the driver's progress lines (None: silent);
    ``render_on_cluster``: False renders each plant's views inside its own task; ``task``: the
    function each task runs (default :func:`fit_plant`, which a wrapper may call)."""
    return fit_pairs_ray(plant_outs(scenes, out_root, test_scene), config, test_scene, options, overwrite, command,
                         log, render_on_cluster, task, poll_s)


def fit_plant_ray(scene: str | Path, out: str | Path, config: Optional[FitConfig] = None,
                  test_scene: str | Path | None = None, options: Optional[RayOptions] = None,
                  overwrite: bool = False, command: Optional[str] = None,
                  log: Optional[Callable[[str], None]] = None, poll_s: float = 2.0) -> dict:
    """One plant's whole fit as one Ray task into the model folder ``out`` (``flope fit SCENE
    --out OUT --ray``): its renders as Ray tasks, its sample building and training in the task,
    on a GPU node when the cluster has one. Returns the fit's report (``error`` for a user error)."""
    from ..fit.run import check_scene

    scene, out = Path(scene), Path(out)
    check_scene(scene, "SCENE", out)
    if test_scene is not None:
        check_scene(Path(test_scene), "--test-scene", out)
    return fit_pairs_ray([(scene, out)], config, test_scene, options, overwrite, command, log,
                         poll_s=poll_s)[str(scene)]


def fit_pairs_ray(pairs: list[tuple[Path, Path]], config: Optional[FitConfig] = None,
                  test_scene: str | Path | None = None, options: Optional[RayOptions] = None,
                  overwrite: bool = False, command: Optional[str] = None,
                  log: Optional[Callable[[str], None]] = None, render_on_cluster: bool = True,
                  task: Optional[Callable] = None, poll_s: float = 2.0) -> dict[str, dict]:
    """The fit of each ``(scene, model folder)`` pair as a Ray task, in parallel; what
    :func:`fit_plants_ray` and :func:`fit_plant_ray` run."""
    config = config or FitConfig()
    config.validate()
    options = options or RayOptions()
    options.validate()
    ray = connect(options)
    cpus, gpus, at_once = task_resources(ray, config, len(pairs))
    command = command or f"flope.cluster.fit_pairs_ray({[(str(s), str(o)) for s, o in pairs]!r})"
    log = log or (lambda line: None)
    watch = PlantsWatch(pairs, config.hours * 3600.0, at_once, log)
    log(f"{len(pairs)} plant(s) as Ray tasks of {cpus} CPU(s){' and 1 GPU' if gpus else ''}, {at_once} at a time")
    fn = ray.remote(task or fit_plant).options(num_cpus=cpus, num_gpus=gpus, max_retries=options.max_retries,
                                               retry_exceptions=False, name="flope-fit-plant")
    ts = str(Path(test_scene).resolve()) if test_scene is not None else None
    refs = {}
    for scene, out in pairs:
        ref = fn.remote(str(scene.resolve()), str(out.resolve()), config, ts, overwrite, command, cpus,
                        options.max_retries if render_on_cluster else None)
        refs[ref] = (scene, out)
    reports: dict[Path, dict] = {}
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=poll_s)
            watch.poll()
            for ref in ready:
                scene, out = refs[ref]
                try:
                    report = ray.get(ref)
                except ray.exceptions.RayError as e:
                    report = {"out": str(out.resolve()), "error": f"its Ray task failed (after up to "
                              f"{options.max_retries} retries): {_first_line(e)}; the stages finished so far "
                              "are kept: run the same command again to resume"}
                reports[scene] = report
                watch.plant_ended(out, report)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    return {str(s): reports[s] for s, _ in pairs}


def _first_line(e: BaseException) -> str:
    cause = getattr(e, "cause", None)
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {' '.join(str(cause).split())}"[:300]
    return next((ln.strip() for ln in str(e).splitlines() if ln.strip()), type(e).__name__)[:300]
