"""``flope reconstruct CAPTURE OUT``: mounted by ``flope/cli.py``; a thin layer over
:func:`flope.reconstruct.run.reconstruct`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .._cli_errors import command_line, reports_errors

console = Console(stderr=True)


def _key(name: str, result: dict) -> str:
    if name == "sfm":
        return f"{result.get('registered')} frames, {result.get('points')} points"
    if name == "align":
        t = result.get("truth")
        s = f"scale from {result.get('scale_from')}, up from {result.get('up_from')}"
        if t:
            s += (f"; vs truth: {t['after_similarity']['rotation_deg']['median']:.2f}°, "
                  f"{t['after_similarity']['translation_mm']['median']:.1f} mm, scale error {100 * t['scale_error']:.2f} %")
        return s
    if name == "init":
        return f"{result.get('points')} points from {result.get('source')}"
    if name == "train":
        return f"{result.get('gaussians')} Gaussians"
    if name == "write":
        return f"PSNR {result['psnr_db']:.2f} dB, SSIM {result['ssim']:.3f}" if "psnr_db" in result else ""
    return ""


@reports_errors
def reconstruct_command(
        capture: Path = typer.Argument(..., help="A folder of images, a video, a flope dataset, an RGB-D folder or bag, "
                                                 "a transforms.json or a COLMAP model folder."),
        out: Path = typer.Argument(..., help="Folder to write: gaussians.ply, scene.json, reconstruct.json, preview.jpg, work/."),
        poses: str = typer.Option("auto", help="known: the capture's poses; sfm: estimate them (pycolmap); auto: known when the capture has poses and intrinsics."),
        hours: float = typer.Option(1.0, help="Wall-time budget of the whole reconstruction (h); training gets what the other stages leave."),
        device: str = typer.Option("auto", help="Training device: auto, cpu or cuda."),
        intrinsics: Optional[str] = typer.Option(None, help="Intrinsics file (YAML/JSON fx, fy, cx, cy) or TUM camera name, for images or a video."),
        poses_file: Optional[Path] = typer.Option(None, "--poses-file", help="Camera poses of a folder of images or a video (transforms.json, cameras.json or a JSON list of 4x4 world_from_camera)."),
        images: Optional[Path] = typer.Option(None, help="The image folder of a COLMAP model (default: images/ beside or above it)."),
        matching: str = typer.Option("auto", help="SfM matching: auto, exhaustive or sequential."),
        scale: Optional[float] = typer.Option(None, help="Metres per model unit, when the capture has no depth and no metric poses."),
        marker_size: Optional[float] = typer.Option(None, help="Side (m) of a printed ArUco marker seen in the images: gives the scale."),
        marker_dictionary: str = typer.Option("DICT_4X4_50", help="The marker's ArUco dictionary."),
        depth_scale: Optional[float] = typer.Option(None, help="Metres per depth unit of an RGB-D recording folder."),
        video_frames: int = typer.Option(150, help="Frames picked from a video (sharpest per span of time)."),
        threads: int = typer.Option(2, help="SfM threads."),
        iterations: Optional[int] = typer.Option(None, help="Training iterations (default: as many as --hours allows)."),
        train_scale: float = typer.Option(1.0, help="Train on images scaled by this factor (0 < s <= 1; 0.5 = a quarter of the pixels)."),
        max_init_points: int = typer.Option(200_000, help="At most this many initial points (voxel-subsampled)."),
        until: Optional[str] = typer.Option(None, help="Stop after this stage: sfm, align, init, train or write."),
        seed: int = typer.Option(0, help="Seed of SfM and training."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Start again in an OUT holding a reconstruction with other arguments.")) -> None:
    """Turn a capture into a metric, z-up flope scene (3D Gaussians); a re-run resumes."""
    from rich.table import Table

    from ..fit.progress import RichFitProgress
    from .run import ReconstructConfig, reconstruct

    cfg = ReconstructConfig(poses=poses, hours=hours, device=device, matching=matching, threads=threads, seed=seed,
                            scale=scale, marker_size_m=marker_size, marker_dictionary=marker_dictionary,
                            intrinsics=intrinsics, poses_file=None if poses_file is None else str(poses_file),
                            images=None if images is None else str(images), video_frames=video_frames,
                            depth_scale=depth_scale, iterations=iterations,
                            train_scale=train_scale, max_init_points=max_init_points)
    with RichFitProgress(console, label="reconstruct") as progress:
        stages = reconstruct(capture, out, cfg, until=until, overwrite=overwrite, progress=progress,
                             command=command_line())
    t = Table(title=f"flope reconstruct -> {out}")
    for col in ("stage", "seconds", "key figure"):
        t.add_column(col)
    for name, rec in stages.items():
        t.add_row(name, f"{rec.get('seconds', 0):.1f}", _key(name, rec.get("result") or {}))
    Console().print(t)
    if "write" in stages:
        typer.echo(f"wrote {Path(out) / 'gaussians.ply'} and {Path(out) / 'scene.json'} (report: {Path(out) / 'reconstruct.json'})")
