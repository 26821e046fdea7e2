"""``flope estimate SOURCE --out DIR``: the Typer command (mounted by ``flope/cli.py``), a thin
layer over :func:`flope.estimate.run_estimate` and :func:`flope.sources.open_source`.

Ctrl-C (or SIGTERM) stops after the frames in flight and writes every output; a second
Ctrl-C aborts at once (the files written so far stay whole).
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import List, Optional

import typer

from .._cli_errors import reports_errors
from ..errors import FlopeError


def parse_source_options(items: list[str]) -> dict:
    """``KEY=VALUE`` strings -> keyword arguments of ``open_source`` (integers, numbers, true /
    false as such; anything else a string)."""
    opts = {}
    for it in items:
        key, eq, value = it.partition("=")
        key = key.strip().replace("-", "_")
        if not eq or not key.isidentifier():
            raise FlopeError(f"--source-option: expected KEY=VALUE, got {it!r}")
        low = value.strip().lower()
        if low in ("true", "false"):
            opts[key] = low == "true"
            continue
        for conv in (int, float):
            try:
                opts[key] = conv(value)
                break
            except ValueError:
                continue
        else:
            opts[key] = value
    return opts


@contextmanager
def _stop_on_signals(stop: threading.Event, echo):
    """SIGINT / SIGTERM set ``stop`` (the run ends after the frames in flight); a second one
    raises KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        echo("stopping after the frames in flight (again to abort)")

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def _progress_bar(total_known: bool):
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    console = Console(stderr=True)
    cols = ([TextColumn("[bold]estimate"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()]
            if total_known else
            [SpinnerColumn(), TextColumn("[bold]estimate[/bold] {task.completed} frames"), TimeElapsedColumn()])
    with Progress(*cols, console=console, transient=False) as prog:
        task = prog.add_task("estimate", total=None)
        yield lambda done, total: prog.update(task, completed=done, total=total)


@reports_errors
def estimate(
    source: str = typer.Argument(..., help="What to read (flope.sources.open_source): a recording (a ROS 2 bag, "
                                           "a BOP dataset, a folder of images) or a live camera."),
    out: Path = typer.Option(..., "--out", help="Folder the results go to (frames.jsonl, flowers.json, map.json, "
                                                "results.mcap, overlays, summary.json)."),
    models: Optional[Path] = typer.Option(None, "--models", help="Model folder (models.json + weights, e.g. written "
                                                                 "by `flope fit`; default: the committed models)."),
    source_option: List[str] = typer.Option([], "--source-option", "-o", help="KEY=VALUE passed to the source "
                                                                                "(repeat it)."),
    overlay_every: int = typer.Option(10, "--overlay-every", help="Write overlays/NNNNNN.jpg of every k-th frame "
                                                                  "(0: none)."),
    video: bool = typer.Option(False, "--video", help="Write overlays.mp4 of every frame (mp4v)."),
    video_fps: float = typer.Option(10.0, "--video-fps", help="Frame rate of overlays.mp4."),
    mcap: bool = typer.Option(True, "--mcap/--no-mcap", help="Write results.mcap (ROS 2: PoseArray, MarkerArray)."),
    view: bool = typer.Option(False, "--view", help="Serve a live 3D view of the map and the camera (viser)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Interface of the live view. Keep 127.0.0.1 unless you "
                                                         "mean to share it; the printed URL carries a per-launch token."),
    port: int = typer.Option(8080, "--port", "-p", help="Port of the live view (the next free one if taken)."),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", help="Stop after this many frames."),
    checkpoint_every: int = typer.Option(10, "--checkpoint-every", help="Rewrite flowers.json / map.json every N "
                                                                        "frames."),
    flowers: str = typer.Option("confirmed", "--flowers", help="Map tracks flowers.json holds: confirmed or active."),
    imgsz: Optional[int] = typer.Option(None, "--imgsz", help="Detector input size (default: the model folder's "
                                                              "scaled by the frame width / 1280, its training scale)."),
    threads: Optional[int] = typer.Option(1, "--threads", help="CPU threads per network (1 is fastest on shared cores)."),
    engine: str = typer.Option("onnxruntime", "--engine", help="Inference engine of every network: onnxruntime "
                                                               "(float32) or openvino (bf16 on CPUs that have it; "
                                                               "flope[openvino])."),
    workers: int = typer.Option(2, "--detect-workers", help="Frames detected at once (2 keeps two cores busy when "
                                                            "the detector is the slowest stage; 1: a frame less "
                                                            "latency)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the results of an earlier run in --out."),
) -> None:
    """Run recordings or a live camera through the estimator P(I, D) and the flower map."""
    from ..models import resolve_models
    from .run import EstimateConfig, check_out, run_estimate

    cfg = EstimateConfig(overlay_every=overlay_every, video=video, video_fps=video_fps, mcap=mcap, view=view,
                         view_host=host, view_port=port, max_frames=max_frames, checkpoint_every=checkpoint_every,
                         map_flowers=flowers, detector_imgsz=imgsz, threads=threads, engine=engine,
                         detect_workers=workers, overwrite=overwrite)
    cfg.validate()
    options = parse_source_options(source_option)
    folder = resolve_models(models)          # a bad folder is reported before the source is opened
    check_out(out, overwrite)
    try:
        from ..sources import open_source
    except ImportError as e:
        raise FlopeError(f"flope estimate: no frame sources in this install ({e})") from None
    src = open_source(source, **options)
    stop = threading.Event()
    try:
        try:
            total = len(src)
        except TypeError:
            total = None
        typer.echo(f"flope estimate: {src.description}; {folder.summary()}", err=True)
        if not src.has_poses:
            typer.echo("note: the source has no camera poses: the map is built in the camera frame of frame 0 and "
                       "assumes the camera stands still", err=True)
        with _stop_on_signals(stop, lambda s: typer.echo(s, err=True)), _progress_bar(total is not None) as bar:
            summary = run_estimate(src, out, cfg, models=folder, progress=bar, stop=stop,
                                   log=lambda s: typer.echo(s, err=True))
    finally:
        src.close()
    fr, lat = summary["frames"], summary["latency_ms"]
    typer.echo(f"frames: {fr['read']} read, {fr['used']} used, {fr['skipped']} skipped"
               + (f" (+{fr['skipped_by_source']} skipped by the source)" if fr["skipped_by_source"] else "")
               + f"; {summary['throughput_fps']} FPS, latency p50 {lat['p50']} ms, p95 {lat['p95']} ms")
    for why, n in list(fr["skipped_reasons"].items())[:5]:
        typer.echo(f"  skipped {n}: {why}")
    typer.echo(f"map: {summary['map']['flowers']} flowers ({summary['map']['flowers_are']}), positions in: "
               f"{summary['frame']}; stopped: {summary['stopped']}")
    if not summary["has_poses"]:
        typer.echo(f"note: {summary['note']}")
    typer.echo(f"wrote {out}")
