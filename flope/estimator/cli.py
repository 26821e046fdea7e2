"""``flope eval SCENE ...``: FloPE's Table I.

Mount with ``app.add_typer(eval_app, name="eval")`` (the command is the group's callback, so
``flope eval SCENE`` works), or register the function itself: ``app.command("eval")(eval_table1)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import FlopeError

eval_app = typer.Typer(no_args_is_help=True, invoke_without_command=True, context_settings={"allow_interspersed_args": True},
                       help="Evaluate the estimator: FloPE's Table I on a held-out plant.")


@eval_app.callback(invoke_without_command=True)
def eval_table1(scene: Path = typer.Argument(..., help="Held-out scene folder (rendered here) or a BOP dataset folder."),
                out: Path = typer.Option(Path("runs/table1"), help="Output folder (table1.json/.md, histograms)."),
                views: int = typer.Option(100, help="Views to render from a scene."),
                seed: int = typer.Option(1, help="Seed of the rendered views."),
                width: int = typer.Option(1280), height: int = typer.Option(720),
                posenet: list[Path] = typer.Option([], "--posenet", help="PoseNet model (.pt with .json); repeat it for an ensemble whose facings are averaged (default: the committed pair)."),
                detector: Optional[Path] = typer.Option(None, help="Student detector weights (default: committed)."),
                backend: str = typer.Option("auto", help="PoseNet backend: onnx, torch or auto."),
                threads: Optional[int] = typer.Option(1, help="CPU threads per network (1 is fastest on shared cores)."),
                paths: str = typer.Option("teacher,student", help="Comma-separated: teacher, student."),
                max_views: Optional[int] = typer.Option(None, help="Evaluate only the first N views.")) -> None:
    """Render a held-out plant, run the teacher and student paths, print Table I beside the paper's."""
    from .evaluate import EvalConfig, evaluate_table1

    cfg = EvalConfig(views=views, seed=seed, width=width, height=height, max_views=max_views)
    try:
        evaluate_table1(scene, out, cfg, posenet=list(posenet) or None, detector_weights=detector, backend=backend, threads=threads,
                        paths=tuple(p.strip() for p in paths.split(",") if p.strip()), log=typer.echo)
    except FlopeError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
