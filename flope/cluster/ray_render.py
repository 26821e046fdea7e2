"""``flope render --ray``: the views of a render as Ray tasks, merged into one BOP dataset.

The driver (the ``flope render`` process) plans the render exactly as
:func:`flope.dataset.render_dataset` does -- the same poses from the same seed, the same
resume check of finished views -- and hands the views still to do to :class:`RayRunner`: the
scene goes into the object store once (``ray.put``), the views are split into shards, and each
shard is one Ray task that renders its views with the same :class:`ViewRenderer` and writes
each view's files and part file itself. The driver merges the parts into ``scene_gt.json`` and
the other label files, so the labels are byte for byte those of a render on one machine.

Tasks run with ``max_retries``: a task whose worker process or node dies is run again (its
views are rendered again, the same bytes written atomically over any left from the lost try).
A stopped driver leaves the finished views' part files; the same command resumes from them.

Output: a local folder (on a cluster of several machines it must be a folder every node sees,
e.g. a shared file system) or an fsspec URI (:mod:`flope.cluster.storage`): each task renders
into a local staging folder and uploads every view's files, its part file last; the driver keeps
the dataset's small files in a staging folder of its own and uploads them, ``flope_dataset.json``
first (so a stopped render resumes) and, marked complete, last.

Cluster: Ray's convention -- ``address`` (``--ray-address``), else ``RAY_ADDRESS``, else a local
cluster started for the job and stopped after it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

from .._optional import require
from ..errors import FlopeError, OutputExistsError
from ..dataset import bop
from ..dataset.render_job import RenderConfig, RenderJob, ViewRenderer, render_dataset, render_views
from .storage import PARTS, RemoteOutput, parse_output

ROOT_FILES = ("camera.json", "models_info.json")
LABEL_FILES = tuple(f"synth/000000/{n}" for n in bop.SCENE_FILES)


@dataclass
class RayOptions:
    address: str | None = None         # Ray cluster address; None: RAY_ADDRESS, else a local cluster
    cpus_per_task: int = 1             # CPUs (and numba threads) each task asks for
    views_per_task: int | None = None  # views per shard; None: about two shards per task slot, at most 16 views
    max_retries: int = 3               # times a task whose worker died is run again
    local_cpus: int | None = None      # CPUs of a local cluster started for the job (None: all)

    def validate(self) -> None:
        for name, lo in (("cpus_per_task", 1), ("max_retries", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise FlopeError(f"RayOptions.{name}: must be an integer >= {lo}, got {v!r}")
        for name in ("views_per_task", "local_cpus"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise FlopeError(f"RayOptions.{name}: must be a positive integer or None, got {v!r}")


def connect(options: RayOptions):
    """The ``ray`` module, connected: to ``options.address``, else ``RAY_ADDRESS``, else to a
    local cluster started now (Ray stops it when this process ends)."""
    require("ray", "ray")  # a missing ray: one line naming the extra
    import ray

    if ray.is_initialized():
        return ray
    address = options.address or os.environ.get("RAY_ADDRESS") or None
    try:
        if address:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        else:
            ray.init(num_cpus=options.local_cpus, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
    except (ConnectionError, ValueError, RuntimeError) as e:
        where = f"--ray-address {address}" if address else "a local Ray cluster"
        raise FlopeError(f"{where}: could not connect ({' '.join(str(e).split())[:300]})") from None
    return ray


# ----------------------------------------------------------------------------- the task
_RENDERER: dict[str, ViewRenderer] = {}  # per worker process: the last job's renderer, by job key


def _renderer(key: str, scene, cfg: RenderConfig, root: Path) -> ViewRenderer:
    vr = _RENDERER.get(key)
    if vr is None:
        _RENDERER.clear()
        vr = _RENDERER[key] = ViewRenderer(scene, cfg, root)
    return vr


def render_shard(scene, cfg: RenderConfig, views: list, root: str | None, dest_uri: str | None, threads: int,
                 key: str) -> list[dict]:
    """One Ray task: render and write ``views`` (pairs (im_id, world_from_camera)); returns their
    parts. ``root``: the dataset folder (seen by this node); else ``dest_uri``, where each view's
    files go up from a staging folder, its part file last."""
    import numba

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    if dest_uri is None:
        vr = _renderer(key, scene, cfg, Path(root))
        vr.root = Path(root)
        parts = render_views(vr, views)
        return [parts[i] for i, _ in views]
    dest = parse_output(dest_uri)
    with tempfile.TemporaryDirectory(prefix="flope-ray-view-") as tmp:
        stage = Path(tmp)
        vr = _renderer(key, scene, cfg, stage)
        vr.root = stage  # the worker's renderer (prepared scene) kept, this task's staging folder

        def upload(part: dict) -> None:
            rels = list(part["files"]) + [f"{PARTS}/{part['im_id']:06d}.json"]
            for rel in rels:  # the part file last: it marks the view finished
                dest.upload(stage / rel, rel)
                (stage / rel).unlink()

        parts = render_views(vr, views, on_done=upload)
        return [parts[i] for i, _ in views]


# ----------------------------------------------------------------------------- the driver
class RayRunner:
    """A :data:`flope.dataset.render_job.ViewRunner` that renders the views as Ray tasks.
    ``dest``: the remote output (None: tasks write into the job's folder); ``task``: the function
    each task runs (default :func:`render_shard`, which a wrapper may call); ``before``: called
    with the job once connected, before the first task starts."""

    def __init__(self, options: RayOptions | None = None, dest: RemoteOutput | None = None,
                 task: Callable | None = None, before: Callable[[RenderJob], None] | None = None):
        self.options = options or RayOptions()
        self.options.validate()
        self.dest, self.task, self.before = dest, task or render_shard, before
        self.tasks_at_once: int | None = None  # the cluster's task slots, once it ran

    def slots(self) -> int:
        """How many tasks the cluster runs at once."""
        ray = connect(self.options)
        self.tasks_at_once = max(1, int(ray.cluster_resources().get("CPU", 1)) // self.options.cpus_per_task)
        return self.tasks_at_once

    def __call__(self, job: RenderJob, todo: list[int], on_done: Callable[[dict], None]) -> dict[int, dict]:
        ray = connect(self.options)
        o = self.options
        if self.before:
            self.before(job)
        per = o.views_per_task or max(1, min(16, math.ceil(len(todo) / (2 * self.slots()))))
        shards = [todo[i:i + per] for i in range(0, len(todo), per)]
        key = hashlib.sha256(json.dumps([str(job.scene_path.resolve()), asdict(job.cfg)], sort_keys=True,
                                        default=str).encode()).hexdigest()[:16]
        root = None if self.dest else str(job.root.resolve())
        dest_uri = self.dest.uri if self.dest else None
        scene_ref = ray.put(job.scene)
        fn = ray.remote(self.task).options(num_cpus=o.cpus_per_task, max_retries=o.max_retries,
                                           retry_exceptions=False, name="flope-render-shard")
        pending = [fn.remote(scene_ref, job.cfg, [(i, job.poses[i]) for i in sh], root, dest_uri, o.cpus_per_task, key)
                   for sh in shards]
        parts: dict[int, dict] = {}
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                try:
                    done = ray.get(ready[0])
                except ray.exceptions.RayError as e:
                    first = next((ln for ln in str(e).splitlines() if ln.strip()), type(e).__name__)
                    raise FlopeError(f"{self.dest.uri if self.dest else job.root}: a render task failed "
                                     f"(after up to {o.max_retries} retries): {first[:300]}; the views finished "
                                     "so far are kept: run the same command again to resume") from None
                for d in done:
                    parts[d["im_id"]] = d
                    on_done(d)
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        return parts


def _remote_files_ok(sizes: dict[str, int]) -> Callable[[Path, dict], bool]:
    def ok(_root: Path, records: dict) -> bool:
        return (isinstance(records, dict) and bool(records)
                and all(isinstance(r, list) and len(r) == 2 and sizes.get(rel) == r[0] for rel, r in records.items()))
    return ok


def render_dataset_ray(scene_path: str | Path, out: str | Path, cfg: RenderConfig, overwrite: bool = False,
                       progress: Callable[[int, int], None] | None = None, options: RayOptions | None = None,
                       task: Callable | None = None) -> dict:
    """:func:`flope.dataset.render_dataset` with the views rendered as Ray tasks; ``out`` a
    local folder or an fsspec URI. Same seed, same labels, byte for byte. Returns its summary
    (with ``ray_tasks_at_once``, the cluster's task slots)."""
    target = parse_output(out)
    if isinstance(target, Path):
        runner = RayRunner(options, None, task)
        summary = render_dataset(scene_path, target, cfg, overwrite=overwrite, progress=progress, runner=runner)
        summary["ray_tasks_at_once"] = runner.tasks_at_once
        return summary
    return _render_to_remote(scene_path, target, cfg, overwrite, progress, options, task)


def _render_to_remote(scene_path, target: RemoteOutput, cfg: RenderConfig, overwrite: bool, progress,
                      options: RayOptions | None, task) -> dict:
    cfg.validate()
    sizes = target.sizes()
    if sizes and bop.DATASET_FILE not in sizes:
        raise OutputExistsError(f"{target.uri}: not empty (files that are not a flope dataset); choose another location")
    fs = target.fs
    for rel in [r for r in sizes if Path(r).name.startswith(".") and r.endswith(".up")]:
        fs.rm(target.path(rel))  # an upload that was cut short
    with tempfile.TemporaryDirectory(prefix="flope-ray-stage-") as tmp:
        stage = Path(tmp) / "dataset"
        if sizes:
            target.download(bop.DATASET_FILE, stage / bop.DATASET_FILE)
            for rel in sorted(r for r in sizes if r.startswith(PARTS + "/") and r.endswith(".json")):
                target.download(rel, stage / rel)

        def upload_plan(job: RenderJob) -> None:  # a stopped render is then a flope dataset to resume
            for rel in (bop.DATASET_FILE,) + ROOT_FILES:
                target.upload(stage / rel, rel)

        runner = RayRunner(options, target, task, before=upload_plan)
        try:
            summary = render_dataset(scene_path, stage, cfg, overwrite=False, progress=progress, runner=runner,
                                     files_ok=_remote_files_ok(sizes))
        except OutputExistsError:
            hint = "; remove it first" if overwrite else ""
            raise OutputExistsError(f"{target.uri}: not empty (a dataset rendered with other parameters); choose "
                                    f"another location{hint} (--overwrite does not remove a remote dataset)") from None
        for rel in ROOT_FILES + LABEL_FILES + (bop.DATASET_FILE,):  # flope_dataset.json, complete, last
            target.upload(stage / rel, rel)
    summary["out"] = target.uri
    summary["ray_tasks_at_once"] = runner.tasks_at_once
    return summary
