"""``flope train pose DATASET ...`` (the lead mounts :data:`app` under ``flope train``)."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Optional

import typer

from ..errors import FlopeError

app = typer.Typer(no_args_is_help=True, help="Train the models.")


@app.command("pose")
def train_pose(dataset: Path = typer.Argument(..., help="Training BOP dataset (flope render output)."),
               out: Path = typer.Option(Path("runs/posenet"), help="Output folder (posenet.pt/.json/.onnx)."),
               val_dataset: Optional[Path] = typer.Option(None, help="Validation dataset (default: last 10% of the views)."),
               representation: str = typer.Option("gs6", help="gs6 (6D Gram-Schmidt, best in the ablation), svd9 (R⁹+SVD, the paper's) or sphere3."),
               width: int = typer.Option(16, help="Channels of the first ResNet stage (torchvision ResNet-18: 64)."),
               crop_size: int = typer.Option(64, help="Crop side in pixels."),
               crop_margin: float = typer.Option(1.25, help="Crop side / box side."),
               epochs: int = typer.Option(80), batch_size: int = typer.Option(64), lr: float = typer.Option(2e-3),
               center_weight: float = typer.Option(2.0, help="Weight of the 2D-centre offset loss."),
               min_visib_fract: float = typer.Option(0.3), min_pixels: int = typer.Option(60),
               seed: int = typer.Option(0), threads: int = typer.Option(1, help="torch CPU threads (1 is fastest on shared cores)."),
               max_minutes: Optional[float] = typer.Option(None, help="Stop after this much training time."),
               cache: Optional[Path] = typer.Option(Path("runs/pose_cache"), help="Crop-bank cache folder."),
               pretrained: Optional[Path] = typer.Option(None, help="torchvision ResNet-18 ImageNet weights (.pth), width 64 only."),
               device: Optional[str] = typer.Option(None, help="torch device (default: CUDA when available, else CPU)."),
               mask_jitter_px: int = typer.Option(2, help="Random erode / dilate of the crop mask, ± crop pixels."),
               mask_warp_prob: float = typer.Option(0.0, help="Share of crops whose mask is bent by a smooth random field (student-like masks)."),
               mask_warp_px: float = typer.Option(0.0, help="Amplitude of that field (crop pixels)."),
               masks: str = typer.Option("exact", help="Crop masks: exact (the labels), detector (the student's own "
                                                       "boxes and masks of the flowers it finds) or both."),
               detector: Optional[Path] = typer.Option(None, help="Student detector weights for --masks detector|both (default: committed)."),
               extra: list[Path] = typer.Option([], "--extra", help="More training BOP datasets (e.g. renders of other plants); all their crops train. Repeatable.")) -> None:
    """Train PoseNet (orientation + 2D-centre refinement) on rectified flower crops."""
    from .data import AugmentConfig
    from .model import PoseNetConfig
    from .train import TrainConfig, train_posenet

    cfg = TrainConfig(model=PoseNetConfig(representation=representation, width=width, crop_size=crop_size,
                                          crop_margin=crop_margin),
                      epochs=epochs, batch_size=batch_size, lr=lr, center_weight=center_weight,
                      min_visib_fract=min_visib_fract, min_pixels=min_pixels, seed=seed, threads=threads,
                      max_minutes=max_minutes, pretrained_path=str(pretrained) if pretrained else None,
                      aug=AugmentConfig(mask_jitter_px=mask_jitter_px, mask_warp_prob=mask_warp_prob, mask_warp_px=mask_warp_px),
                      mask_source=masks, detector_weights=str(detector) if detector else None)
    opts = {"--out": out, "--val-dataset": val_dataset, "--representation": representation, "--width": width,
            "--crop-size": crop_size, "--crop-margin": crop_margin, "--epochs": epochs, "--batch-size": batch_size,
            "--lr": lr, "--center-weight": center_weight, "--min-visib-fract": min_visib_fract,
            "--min-pixels": min_pixels, "--seed": seed, "--max-minutes": max_minutes, "--pretrained": pretrained,
            "--mask-jitter-px": mask_jitter_px, "--mask-warp-prob": mask_warp_prob or None, "--mask-warp-px": mask_warp_px or None,
            "--masks": masks if masks != "exact" else None, "--detector": detector}
    cmd = "flope train pose " + shlex.quote(str(dataset)) + "".join(
        f" {k} {shlex.quote(str(v))}" for k, v in opts.items() if v is not None) + "".join(
        f" --extra {shlex.quote(str(e))}" for e in extra)
    try:
        rep = train_posenet(dataset, out, cfg, val_dataset=val_dataset, cache_dir=cache, device=device, command=cmd,
                            log=lambda s: typer.echo(s, err=True), extra_datasets=list(extra))
    except FlopeError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    v = rep["val"]
    typer.echo(f"{out}/posenet.pt: val facing error mean {v.get('rot_mean_deg', float('nan')):.2f}°, "
               f"median {v.get('rot_median_deg', float('nan')):.2f}° on {v.get('n', 0)} crops")
