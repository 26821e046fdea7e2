"""The ``flope`` command: a thin layer over the library (every command calls one function).

Grammar: ``flope [--debug] GROUP COMMAND ARGS [OPTIONS]``. The same option names mean the same
thing in every command: ``--out`` the folder a command writes, ``--weights`` the checkpoint a
command evaluates, ``--detector`` the student detector checkpoint a command builds on,
``--pretrained`` weights to start training from, ``--val`` a validation dataset, ``--extra`` more
training datasets, ``--hours`` a wall-time budget, ``--seed``, ``--threads`` (CPU threads per
network), ``--workers`` (processes), ``--device``, ``--max-views``, ``--overwrite``. Commands that
make one thing from another (``scene make``, ``scene import``, ``render``, ``demo``) take the
output as their last argument. Nothing is written into the installed package.
"""

from __future__ import annotations

import json
import sys
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Literal, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from typer.core import TyperGroup

from ._cli_errors import fail, reports_errors, set_debug
from .errors import FlopeError, FlopeWarning
from .geometry.camera import REF_HEIGHT_PX, REF_WIDTH_PX


class _FlopeGroup(TyperGroup):
    """The root group: an error a command did not report itself (a FlopeError, a missing
    optional dependency) becomes one line and exit status 2, unless ``--debug``."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (FlopeError, ModuleNotFoundError) as e:
            fail(e)


app = typer.Typer(cls=_FlopeGroup, add_completion=False, no_args_is_help=True, pretty_exceptions_show_locals=False,
                  help="FloPE: flower pose estimation for robotic pollination.")
scene_app = typer.Typer(no_args_is_help=True, help="Plant scenes: make the procedural plant, inspect, import.")
train_app = typer.Typer(no_args_is_help=True, help="Train the networks on rendered datasets (outputs go to --out).")
eval_app = typer.Typer(no_args_is_help=True, help="Evaluate on a held-out plant: `table1` (the estimator) or `detector`.")
detect_app = typer.Typer(no_args_is_help=True, help="Teacher labelling.")
app.add_typer(scene_app, name="scene")
app.add_typer(train_app, name="train")
app.add_typer(eval_app, name="eval")
app.add_typer(detect_app, name="detect")


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show the full traceback of an error instead of one line.")) -> None:
    set_debug(debug)


def _mount() -> None:
    from .annotate import cli as annotate_cli
    from .commander import cli as commander_cli
    from .detect import cli as detect_cli
    from .estimate import cli as estimate_cli
    from .estimator import cli as estimator_cli
    from .fit import cli as fit_cli
    from .pose import cli as pose_cli
    from .reconstruct import cli as reconstruct_cli

    train_app.command("detector")(detect_cli.train_detector)
    train_app.command("verifier")(detect_cli.train_verifier)
    train_app.command("masknet")(detect_cli.train_masknet)
    train_app.command("pose")(pose_cli.train_pose)
    eval_app.command("table1")(estimator_cli.eval_table1)
    eval_app.command("detector")(detect_cli.eval_detector)
    detect_app.command("teacher-label")(detect_cli.teacher_label)
    app.command("fit")(fit_cli.fit_command)
    app.command("reconstruct")(reconstruct_cli.reconstruct_command)
    app.command("annotate")(annotate_cli.annotate)
    app.command("estimate")(estimate_cli.estimate)
    app.command("pollinate")(commander_cli.pollinate)
    app.command("pollinate-view")(commander_cli.pollinate_view)


_mount()
console = Console(stderr=True)


def _progress() -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), console=console)


@scene_app.command("make")
@reports_errors
def scene_make(out: Path = typer.Argument(..., help="Scene folder to write."),
               seed: int = typer.Option(0, help="Random seed of the plant."),
               species: str = typer.Option("bramble", "--species",
                                           help="Plant species: bramble, apple, strawberry or tomato (flope.plant.SPECIES)."),
               held_out: bool = typer.Option(False, "--held-out", help="Use the held-out (test) bramble's parameters."),
               randomize: bool = typer.Option(False, "--randomize",
                                              help="Domain-randomised training bramble: parameters drawn around the default's (by --seed)."),
               n_flowers: Optional[int] = typer.Option(None, help="Override the number of flowers."),
               as_export: bool = typer.Option(False, "--as-export",
                                              help="Write gaussians.ply without the flower_id property, as a real 3DGS "
                                                   "export: loading labels the Gaussians from flowers.json."),
               overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty folder.")) -> None:
    """Write a procedural plant (gaussians.ply, flowers.json, scene.json)."""
    import time

    from .plant import SPECIES, BrambleParams, make_bramble_plant, make_plant
    from .scene import save_scene

    if species not in SPECIES:
        raise FlopeError(f"--species: unknown species {species!r}; known: {', '.join(SPECIES)}")
    if species != "bramble" and (held_out or randomize):
        raise FlopeError(f"--{'held-out' if held_out else 'randomize'} is for --species bramble only, not {species}")
    if held_out and randomize:
        raise FlopeError("--held-out and --randomize exclude each other")
    t0 = time.perf_counter()
    if randomize:
        params = BrambleParams.randomized(seed)
        scene = make_bramble_plant(params if n_flowers is None else replace(params, n_flowers=n_flowers), seed)
    else:
        scene = make_plant(species, seed, held_out=held_out, n_flowers=n_flowers)
    save_scene(out, scene, overwrite=overwrite, include_flower_id=not as_export)
    console.print(f"wrote {out}: {species}, {len(scene.gaussians):,} Gaussians, {len(scene.flowers)} flowers "
                  f"in {time.perf_counter() - t0:.1f} s" + (" (gaussians.ply without flower_id)" if as_export else ""))


@scene_app.command("info")
@reports_errors
def scene_info(scene: Path = typer.Argument(..., help="Scene folder.")) -> None:
    """Print a scene's size, SH degree, bounds and flowers."""
    from .scene import load_scene

    s = load_scene(scene)
    lo, hi = s.bounds()
    t = Table(title=str(scene))
    t.add_column("field")
    t.add_column("value")
    t.add_row("Gaussians", f"{len(s.gaussians):,}")
    t.add_row("SH degree", str(s.gaussians.sh_degree))
    t.add_row("flowers", str(len(s.flowers)))
    t.add_row("flower Gaussians", f"{int((s.gaussians.flower_id >= 0).sum()):,}")
    t.add_row("plant bounds (m)", f"{lo.round(3).tolist()} .. {hi.round(3).tolist()}")
    console.print(t)


# bring_into_world's parameters -> the `flope scene import` options that set them
_IMPORT_OPTIONS = {"scale": "--scale", "up": "--up", "cameras": "--cameras", "rotate": "--rotate", "crop": "--crop",
                   "scale_points": "--scale-points", "flower_radius_m": "--radius"}


def _numbers(option: str, text: Optional[str], n: int) -> Optional[list[float]]:
    """``"a,b,c"`` -> n floats, or a one-line FlopeError naming ``option``."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise FlopeError(f"{option}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise FlopeError(f"{option}: expected {n} comma-separated numbers, got {len(vals)} in {text!r}")
    return vals


@scene_app.command("import")
@reports_errors
def scene_import(ply: Path = typer.Argument(..., help="A 3DGS .ply (INRIA / gsplat / nerfstudio), .compressed.ply (SuperSplat) or .splat."),
                 annotations: Path = typer.Argument(..., help="flowers.json or the paper's flower_poses.npy, in the export's frame."),
                 out: Path = typer.Argument(..., help="Scene folder to write."),
                 radius: float = typer.Option(0.015, help="Flower radius (m) for .npy poses, which carry none."),
                 scale: Optional[float] = typer.Option(None, help="Metres per source unit."),
                 scale_points: Optional[str] = typer.Option(
                     None, "--scale-points", help="\"x0,y0,z0,x1,y1,z1,DIST\": two source points DIST metres apart set the scale."),
                 up: str = typer.Option("+z", help="Which way is up: a source axis (+x -x +y -y +z -z), 'auto' (the ground "
                                                   "plane; moved to z = 0) or 'cameras' (their mean up; needs --cameras)."),
                 cameras: Optional[Path] = typer.Option(None, help="Camera poses for --up cameras: a nerfstudio transforms.json, "
                                                                   "INRIA cameras.json or a JSON list of 4x4 world_from_camera."),
                 rotate: Optional[str] = typer.Option(None, help="\"rx,ry,rz\" degrees about x, then y, then z, after --up."),
                 crop: Optional[str] = typer.Option(None, help="\"x0,y0,z0,x1,y1,z1\": keep this box (output frame, metres)."),
                 overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty folder.")) -> None:
    """Make a scene folder from a real 3DGS export and flower annotations, brought into metres
    with z up: rotate (--up, --rotate), scale (--scale, --scale-points), translate (--up auto:
    the ground to z = 0), crop (--crop). The applied world_from_source goes into scene.json."""
    from .scene import Scene, assign_flower_ids, read_flower_poses_npy, read_flowers_json, read_gaussians, save_scene
    from .scene.transform import UP_CHOICES, TransformOptionError, bring_into_world, read_camera_poses

    if up not in UP_CHOICES:
        raise FlopeError(f"--up: expected one of {', '.join(UP_CHOICES)}, got {up!r}")
    if (up == "cameras") != (cameras is not None):
        raise FlopeError("--cameras: give it with --up cameras, and only then")
    opts = dict(scale=scale, up=up, rotate_deg=_numbers("--rotate", rotate, 3), crop=_numbers("--crop", crop, 6),
                scale_points=_numbers("--scale-points", scale_points, 7))
    npy = annotations.suffix == ".npy"
    g = read_gaussians(ply)
    flowers = read_flower_poses_npy(annotations, radius) if npy else read_flowers_json(annotations)
    poses = read_camera_poses(cameras) if cameras is not None else None
    try:
        res = bring_into_world(g, flowers, cameras=poses, flower_radius_m=radius if npy else None, **opts)
    except TransformOptionError as e:
        raise FlopeError(f"{_IMPORT_OPTIONS.get(e.option, e.option)}: {e.problem}") from None
    for note in res.notes:
        console.print(note)
    g = res.cloud
    g.flower_id = assign_flower_ids(g, res.flowers)
    record = dict(res.record, cameras=None if cameras is None else str(cameras))
    meta = {"source_ply": str(ply), "source_annotations": str(annotations), "units": "m", "import": record}
    save_scene(out, Scene(g, res.flowers, meta), overwrite)
    console.print(f"wrote {out}: {len(g):,} Gaussians, {len(res.flowers)} flowers, "
                  f"{int((g.flower_id >= 0).sum()):,} Gaussians assigned to flowers")


def render_with_progress(scene: Path, out: Path | str, cfg, overwrite: bool, ray_options=None) -> dict:
    """``flope render``'s work with a progress bar: on this machine, or (``ray_options``, a
    :class:`flope.cluster.RayOptions`) as Ray tasks, ``out`` then a folder or an fsspec URI."""
    from .dataset import render_dataset

    with _progress() as prog:
        task = prog.add_task(f"render {Path(str(out)).name}", total=cfg.views)
        bar = lambda done, total: prog.update(task, completed=done)  # noqa: E731
        if ray_options is not None:
            from .cluster import render_dataset_ray

            return render_dataset_ray(scene, out, cfg, overwrite=overwrite, progress=bar, options=ray_options)
        summary = render_dataset(scene, out, cfg, overwrite=overwrite, progress=bar)
    return summary


# RenderConfig field -> the `flope render` option that sets it
_RENDER_OPTIONS = {"views": "--views", "seed": "--seed", "width": "--width", "height": "--height",
                   "workers": "--workers", "sampler.min_dist_m": "--min-dist", "sampler.max_dist_m": "--max-dist"}


@app.command("render")
@reports_errors
def render(scene: Path = typer.Argument(..., help="Scene folder."),
           out: str = typer.Argument(..., help="Dataset folder to write (BOP format); with --ray also an fsspec URI "
                                           "(s3://bucket/folder, gs://..., file:///path)."),
           views: int = typer.Option(100, help="Number of views."),
           seed: int = typer.Option(0, help="Seed of the camera poses and sensor noise."),
           width: int = typer.Option(REF_WIDTH_PX, help="Image width (px)."), height: int = typer.Option(REF_HEIGHT_PX, help="Image height (px)."),
           workers: int = typer.Option(1, help="Processes; each renders with cores/workers threads."),
           min_dist: float = typer.Option(0.07, help="Closest camera distance to its target (m)."),
           max_dist: float = typer.Option(0.50, help="Farthest camera distance to its target (m)."),
           overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty folder that holds another dataset."),
           sheet: bool = typer.Option(True, help="Write contact_sheet.png."),
           appearance: Literal["none", "train"] = typer.Option(
               "none", help="RGB randomisation: none (evaluation renders) or train (AppearanceConfig.training())."),
           ray: bool = typer.Option(False, "--ray", help="Render the views as Ray tasks (needs flope\\[ray]): on the "
                                    "cluster of --ray-address or RAY_ADDRESS, else on a local one started for the job."),
           ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster address (with --ray).")) -> None:
    """Render a labelled RGB-D dataset (resumes an interrupted run of the same command)."""
    from .dataset import BopDataset, RenderConfig, make_contact_sheet
    from .dataset.appearance import AppearanceConfig
    from .scene import load_scene
    from .views import ViewSamplerConfig

    from .dataset.render_job import RenderConfigError

    cfg = RenderConfig(views=views, seed=seed, width=width, height=height, workers=workers,
                       sampler=ViewSamplerConfig(min_dist_m=min_dist, max_dist_m=max_dist),
                       appearance=AppearanceConfig.training() if appearance == "train" else AppearanceConfig())
    try:
        cfg.validate()
    except RenderConfigError as e:
        raise FlopeError(f"{_RENDER_OPTIONS.get(e.field, e.field)}: "
                         f"{e.problem.replace('sampler.max_dist_m', '--max-dist')}") from None
    from .cluster.storage import is_uri

    if ray_address and not ray:
        raise FlopeError("--ray-address: needs --ray")
    if is_uri(out) and not ray:
        raise FlopeError(f"{out}: a URI output needs --ray (without it, OUT is a local folder)")
    ray_options = None
    if ray:
        from ._optional import require
        from .cluster import RayOptions, parse_output

        require("ray", "ray")
        parse_output(out)  # an unknown protocol or a missing package: one line, before anything runs
        ray_options = RayOptions(address=ray_address)
    summary = render_with_progress(scene, out if is_uri(out) else Path(out), cfg, overwrite, ray_options)
    if is_uri(out):
        sheet = False
    if sheet:
        radii = {f.id: f.radius for f in load_scene(scene).flowers}
        summary["contact_sheet"] = str(make_contact_sheet(BopDataset(Path(out)), Path(out) / "contact_sheet.png",
                                                          radii=radii))
    typer.echo(json.dumps(summary, indent=2))


@app.command("demo")
@reports_errors
def demo(out: Path = typer.Argument(Path("out/demo"), help="Working folder."),
         views: int = typer.Option(24, help="Views to render."),
         seed: int = typer.Option(0, help="Seed of the plants and views."),
         models: Optional[Path] = typer.Option(None, "--models", help="Model folder the estimator runs (default: the committed models).")) -> None:
    """Run every stage on the embedded plant and show the results."""
    from .pipeline import run_demo

    run_demo(out, views=views, seed=seed, console=console, progress_factory=_progress, models=models)


def _show_flope_warning(message, category, filename, lineno, file=None, line=None, _default=warnings.showwarning):
    """Questionable input (:class:`~flope.errors.FlopeWarning`) as one ``warning: ...`` line."""
    if isinstance(category, type) and issubclass(category, FlopeWarning):
        typer.echo(f"warning: {' '.join(str(message).split())}", err=True)
    else:
        _default(message, category, filename, lineno, file, line)


def main(argv: Optional[list[str]] = None) -> int:
    """The ``flope`` console script: ``app`` with a last guard that turns a missing optional
    dependency raised outside a command (e.g. while mounting) into one line and exit status 2."""
    warnings.showwarning = _show_flope_warning
    try:
        return app(args=argv, prog_name="flope")
    except (FlopeError, ModuleNotFoundError) as e:
        try:
            fail(e)
        except typer.Exit as ex:
            return ex.exit_code


if __name__ == "__main__":
    sys.exit(main())
