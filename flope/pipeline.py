"""The main job on the embedded default plant, stage by stage (what ``flope demo`` runs)."""

from __future__ import annotations

import time
from pathlib import Path

from rich.console import Console
from rich.table import Table


def run_demo(out: Path, views: int = 24, seed: int = 0, console: Console | None = None, progress_factory=None) -> dict:
    """Make the default plant, render a labelled dataset, write its contact sheet; print a summary.

    Re-running resumes: an existing plant of the same seed and a finished dataset are reused.
    """
    from .dataset import BopDataset, RenderConfig, make_contact_sheet, render_dataset
    from .plant import make_default_plant
    from .scene import load_scene, save_scene

    console = console or Console()
    out = Path(out)
    results: dict = {}
    # 1. plant model
    scene_dir = out / "plant"
    t0 = time.perf_counter()
    if (scene_dir / "scene.json").exists() and load_scene(scene_dir).meta.get("seed") == seed:
        scene = load_scene(scene_dir)
        console.print(f"[1/2] plant: reusing {scene_dir}")
    else:
        scene = make_default_plant(seed)
        save_scene(scene_dir, scene, overwrite=True)
        console.print(f"[1/2] plant: {len(scene.gaussians):,} Gaussians, {len(scene.flowers)} flowers "
                      f"({time.perf_counter() - t0:.1f} s) -> {scene_dir}")
    # 2. synthetic data
    data_dir = out / "dataset"
    cfg = RenderConfig(views=views, seed=seed)
    if progress_factory is not None:
        with progress_factory() as prog:
            task = prog.add_task("[2/2] render views", total=views)
            summary = render_dataset(scene_dir, data_dir, cfg, progress=lambda d, t: prog.update(task, completed=d))
    else:
        summary = render_dataset(scene_dir, data_dir, cfg)
    ds = BopDataset(data_dir)
    sheet = make_contact_sheet(ds, out / "contact_sheet.png", radii={f.id: f.radius for f in scene.flowers})
    results["render"] = summary
    t = Table(title="flope demo: embedded bramble plant")
    t.add_column("stage")
    t.add_column("result")
    t.add_row("plant", f"{len(scene.gaussians):,} Gaussians, {len(scene.flowers)} flowers")
    t.add_row("dataset", f"{len(ds)} views at {cfg.width}x{cfg.height}, {summary['flowers_labelled']} flower labels")
    t.add_row("render", f"{summary['mean_render_s'] * 1000:.0f} ms/view (rasterize), "
                        f"{summary['views_per_second'] or 0:.2f} views/s written")
    t.add_row("contact sheet", str(sheet))
    console.print(t)
    results["contact_sheet"] = str(sheet)
    return results
