"""The ``flope`` command: a thin layer over the library (every command calls one function)."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from .errors import FlopeError
from typer.core import TyperGroup


class _EvalGroup(TyperGroup):
    """``flope eval SCENE ...`` runs Table I; ``flope eval detector DATASET ...`` the detector eval."""

    def resolve_command(self, ctx, args):
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            return "table1", self.commands["table1"], args
        return super().resolve_command(ctx, args)

app = typer.Typer(add_completion=False, no_args_is_help=True, help="FloPE: flower pose estimation for robotic pollination.")
scene_app = typer.Typer(no_args_is_help=True, help="Plant scenes: make the procedural plant, inspect, import.")
app.add_typer(scene_app, name="scene")
train_app = typer.Typer(no_args_is_help=True, help="Train the student networks on a rendered dataset.")
eval_app = typer.Typer(cls=_EvalGroup, no_args_is_help=True,
                       help="Evaluate on a held-out plant: `flope eval SCENE` prints Table I; `flope eval detector DATASET`.")
detect_app = typer.Typer(no_args_is_help=True, help="Teacher labelling and detection tools.")
app.add_typer(train_app, name="train")
app.add_typer(eval_app, name="eval")
app.add_typer(detect_app, name="detect")


def _mount() -> None:
    from .detect import cli as detect_cli

    train_app.command("detector")(detect_cli.train_detector)
    train_app.command("verifier")(detect_cli.train_verifier)
    train_app.command("masknet")(detect_cli.train_masknet)
    eval_app.command("detector")(detect_cli.eval_detector)
    from .estimator import cli as estimator_cli
    from .pose import cli as pose_cli

    eval_app.command("table1")(estimator_cli.eval_table1)
    train_app.command("pose")(pose_cli.train_pose)
    detect_app.command("teacher-label")(detect_cli.teacher_label)
    from .annotate import cli as annotate_cli

    app.command("annotate")(annotate_cli.annotate)
    from .commander import cli as commander_cli

    app.command("pollinate")(commander_cli.pollinate)
    app.command("pollinate-view")(commander_cli.pollinate_view)


_mount()
console = Console(stderr=True)


def _progress() -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), console=console)


def _fail(e: Exception) -> None:
    console.print(f"[red]error:[/red] {e}")
    raise typer.Exit(2)


@scene_app.command("make")
def scene_make(out: Path = typer.Argument(..., help="Scene folder to write."),
               seed: int = typer.Option(0, help="Random seed of the plant."),
               held_out: bool = typer.Option(False, "--held-out", help="Use the held-out (test) plant's parameters."),
               randomize: bool = typer.Option(False, "--randomize",
                                              help="Domain-randomised training plant: parameters drawn around the default's (by --seed)."),
               n_flowers: Optional[int] = typer.Option(None, help="Override the number of flowers."),
               overwrite: bool = typer.Option(False, help="Replace a non-empty folder.")) -> None:
    """Write the procedural bramble plant (gaussians.ply, flowers.json, scene.json)."""
    import time

    from .plant import BrambleParams, make_bramble_plant
    from .scene import save_scene

    if held_out and randomize:
        _fail(FlopeError("--held-out and --randomize exclude each other"))
    params = BrambleParams.held_out() if held_out else BrambleParams.randomized(seed) if randomize else BrambleParams.training()
    if n_flowers is not None:
        params = replace(params, n_flowers=n_flowers)
    t0 = time.perf_counter()
    try:
        scene = make_bramble_plant(params, seed)
        save_scene(out, scene, overwrite=overwrite)
    except FlopeError as e:
        _fail(e)
    console.print(f"wrote {out}: {len(scene.gaussians):,} Gaussians, {len(scene.flowers)} flowers "
                  f"in {time.perf_counter() - t0:.1f} s")


@scene_app.command("info")
def scene_info(scene: Path = typer.Argument(..., help="Scene folder.")) -> None:
    """Print a scene's size, SH degree, bounds and flowers."""
    from .scene import load_scene

    try:
        s = load_scene(scene)
    except FlopeError as e:
        _fail(e)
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


@scene_app.command("import")
def scene_import(ply: Path = typer.Argument(..., help="A 3DGS .ply (INRIA / gsplat / nerfstudio export)."),
                 annotations: Path = typer.Argument(..., help="flowers.json or the paper's flower_poses.npy."),
                 out: Path = typer.Argument(..., help="Scene folder to write."),
                 radius: float = typer.Option(0.015, help="Flower radius (m) for .npy poses, which carry none."),
                 overwrite: bool = typer.Option(False)) -> None:
    """Make a scene folder from a real 3DGS export and flower annotations."""
    from .scene import Scene, assign_flower_ids, read_flower_poses_npy, read_flowers_json, read_ply, save_scene

    try:
        g = read_ply(ply)
        flowers = read_flower_poses_npy(annotations, radius) if annotations.suffix == ".npy" else read_flowers_json(annotations)
        g.flower_id = assign_flower_ids(g, flowers)
        save_scene(out, Scene(g, flowers, {"source_ply": str(ply), "source_annotations": str(annotations)}), overwrite)
    except FlopeError as e:
        _fail(e)
    console.print(f"wrote {out}: {len(g):,} Gaussians, {len(flowers)} flowers, "
                  f"{int((g.flower_id >= 0).sum()):,} Gaussians assigned to flowers")


def render_with_progress(scene: Path, out: Path, cfg, overwrite: bool) -> dict:
    from .dataset import render_dataset

    with _progress() as prog:
        task = prog.add_task(f"render {out.name}", total=cfg.views)
        summary = render_dataset(scene, out, cfg, overwrite=overwrite,
                                 progress=lambda done, total: prog.update(task, completed=done))
    return summary


@app.command("render")
def render(scene: Path = typer.Argument(..., help="Scene folder."),
           out: Path = typer.Argument(..., help="Dataset folder to write (BOP format)."),
           views: int = typer.Option(100, help="Number of views."),
           seed: int = typer.Option(0, help="Seed of the camera poses and sensor noise."),
           width: int = typer.Option(1280), height: int = typer.Option(720),
           workers: int = typer.Option(1, help="Processes; each renders with cores/workers threads."),
           min_dist: float = typer.Option(0.07, help="Closest camera distance to its target (m)."),
           max_dist: float = typer.Option(0.50, help="Farthest camera distance to its target (m)."),
           overwrite: bool = typer.Option(False, help="Replace a non-empty folder that holds another dataset."),
           sheet: bool = typer.Option(True, help="Write contact_sheet.png.")) -> None:
    """Render a labelled RGB-D dataset (resumes an interrupted run of the same command)."""
    from .dataset import BopDataset, RenderConfig, make_contact_sheet
    from .scene import load_scene
    from .views import ViewSamplerConfig

    cfg = RenderConfig(views=views, seed=seed, width=width, height=height, workers=workers,
                       sampler=ViewSamplerConfig(min_dist_m=min_dist, max_dist_m=max_dist))
    try:
        summary = render_with_progress(scene, out, cfg, overwrite)
        if sheet:
            radii = {f.id: f.radius for f in load_scene(scene).flowers}
            summary["contact_sheet"] = str(make_contact_sheet(BopDataset(out), out / "contact_sheet.png", radii=radii))
    except FlopeError as e:
        _fail(e)
    typer.echo(json.dumps(summary, indent=2))


@app.command("demo")
def demo(out: Path = typer.Argument(Path("out/demo"), help="Working folder."),
         views: int = typer.Option(24, help="Views to render."),
         seed: int = typer.Option(0)) -> None:
    """Run every stage built so far on the embedded plant and show the results."""
    from .pipeline import run_demo

    try:
        run_demo(out, views=views, seed=seed, console=console, progress_factory=_progress)
    except FlopeError as e:
        _fail(e)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
