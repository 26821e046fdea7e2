"""``flope fit SCENE... --out MODELS``: mounted by ``flope/cli.py``; a thin layer over :func:`flope.fit.fit`,
:func:`flope.fit.fit_plants` and :func:`flope.cluster.fit_plants_ray`."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .._cli_errors import command_line, reports_errors
from ..errors import FlopeError

console = Console(stderr=True)
_OPTION_FIELDS = {"hours": "--hours", "device": "--device", "seed": "--seed"}


def load_config(path: Optional[Path], hours: float, device: str, seed: int):
    """FitConfig from the options and a ``--config`` JSON of other fields to change."""
    from ..io_utils import read_json
    from .config import DEVICES, FitConfig

    if device not in DEVICES:
        raise FlopeError(f"--device: must be one of {', '.join(DEVICES)}, got {device!r}")
    cfg = FitConfig()
    if path is not None:
        obj = read_json(path)
        for k, opt in _OPTION_FIELDS.items():
            if isinstance(obj, dict) and k in obj:
                raise FlopeError(f"{path}: {k}: set it with {opt}, not in --config")
        cfg = FitConfig.from_json(obj, path)
    cfg = replace(cfg, hours=hours, device=device, seed=seed)
    cfg.validate()
    return cfg


@reports_errors
def fit_command(scene: List[Path] = typer.Argument(..., help="Scene folder of the plant (`flope scene make` / `flope scene import`); several for several plants."),
                out: Path = typer.Option(..., "--out", help="Model folder to write: the networks, models.json, fit.json and work/. With several scenes: the folder of their model folders, one per plant as OUT/<scene folder name>."),
                hours: float = typer.Option(1.5, help="Wall-time budget of the whole fit (h), shared out over the stages (each plant's own with several)."),
                device: str = typer.Option("auto", help="auto (CUDA when torch sees a GPU), cpu or cuda."),
                test_scene: Optional[Path] = typer.Option(None, help="A second plant's scene folder: Table I on it too (rendered like the test set)."),
                seed: int = typer.Option(0, help="Seed of the training stages."),
                config: Optional[Path] = typer.Option(None, help='JSON of other FitConfig fields to change, e.g. {"detector": {"imgsz": 640}}.'),
                overwrite: bool = typer.Option(False, "--overwrite", help="Start again in an OUT that holds a fit with other arguments (removes only that fit's files)."),
                ray: bool = typer.Option(False, "--ray", help="Use a Ray cluster (needs flope\\[ray]): each plant's whole fit is a Ray task (on a GPU node when the cluster has GPUs) and its renders' views are Ray tasks too. On the cluster of --ray-address or RAY_ADDRESS, else a local one; OUT must be a folder every node sees."),
                ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster address (with --ray).")) -> None:
    """Train every model of a new plant (renders, detector, thresholds, verifier, mask net, PoseNet),
    evaluate Table I and write the model folder; a re-run resumes. Several scenes: one model
    folder per plant under OUT, one after another here or in parallel with --ray; a plant that
    fails is reported and the others go on."""
    from .progress import RichFitProgress, stage_table
    from .run import fit

    cfg = load_config(config, hours, device, seed)
    if ray_address and not ray:
        raise FlopeError("--ray-address: needs --ray")
    if len(scene) > 1:
        return _fit_several(scene, out, cfg, test_scene, overwrite, ray, ray_address)
    if ray:
        from .._optional import require
        from ..cluster import RayOptions, fit_plant_ray

        require("ray", "ray")
        report = fit_plant_ray(scene[0], out, cfg, test_scene=test_scene, options=RayOptions(address=ray_address),
                               overwrite=overwrite, command=command_line(),
                               log=lambda line: console.print(line, markup=False, highlight=False))
        if report.get("error"):
            raise FlopeError(report["error"])
    else:
        with RichFitProgress(console) as progress:
            report = fit(scene[0], out, cfg, test_scene=test_scene, progress=progress, overwrite=overwrite,
                         command=command_line())
    Console().print(stage_table(report))
    typer.echo(f"wrote {report['models_json']} (use it with --models {report['out']})")


def _fit_several(scenes: List[Path], out: Path, cfg, test_scene, overwrite: bool, ray: bool, ray_address) -> None:
    from .._cli_errors import EXIT_USAGE
    from .plants import failures, fit_plants
    from .progress import RichFitProgress, stage_table

    def log(line: str) -> None:
        console.print(line, markup=False, highlight=False)

    if ray:
        from .._optional import require
        from ..cluster import RayOptions, fit_plants_ray

        require("ray", "ray")
        reports = fit_plants_ray(scenes, out, cfg, test_scene=test_scene, options=RayOptions(address=ray_address),
                                 overwrite=overwrite, command=command_line(), log=log)
    else:
        def done(scene: Path, report: dict) -> None:
            if not report.get("error"):
                Console().print(stage_table(report))

        reports = fit_plants(scenes, out, cfg, test_scene=test_scene, overwrite=overwrite, command=command_line(),
                             progress_for=lambda s: RichFitProgress(console, label=f"fit {s.resolve().name}"),
                             on_done=done)
    for report in reports.values():
        if not report.get("error"):
            typer.echo(f"wrote {report['models_json']} (use it with --models {report['out']})")
    bad = failures(reports)
    for s, msg in bad.items():
        typer.echo(f"error: {s}: {msg}", err=True)
    if bad:
        typer.echo(f"error: {len(bad)} of {len(reports)} plants failed", err=True)
        raise typer.Exit(EXIT_USAGE)
