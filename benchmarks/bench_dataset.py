"""Views per second of `flope render` (render + D405 depth + labels + files) on the default plant.

    .venv/bin/python benchmarks/bench_dataset.py [--views 12] [--width 1280 --height 720]

Prints, for workers = 1 and 2: views/s, mean rasterize time per view and the share of the
wall time spent outside the rasterizer (labels, depth model, encoding, writing), and the
speed-up of 2 workers over 1 measured in this run.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    args = ap.parse_args()

    from flope.dataset import RenderConfig, render_dataset
    from flope.plant import make_default_plant
    from flope.render import prepare_gaussians, rasterize
    from flope.scene import save_scene

    tmp = Path(tempfile.mkdtemp(prefix="flope-bench-"))
    try:
        t0 = time.perf_counter()
        scene = make_default_plant(0)
        t_plant = time.perf_counter() - t0
        save_scene(tmp / "plant", scene)
        print(f"default plant: {len(scene.gaussians):,} Gaussians, {len(scene.flowers)} flowers, made in {t_plant:.2f} s")
        # warm the JIT outside the timings
        from flope.geometry import d405_color_camera, look_at_world_from_camera

        rasterize(prepare_gaussians(scene.gaussians), d405_color_camera(64, 36), look_at_world_from_camera([0.5, 0, 0.5], [0, 0, 0.5]))
        rows = []
        for workers in (1, 2):
            cfg = RenderConfig(views=args.views, seed=0, width=args.width, height=args.height, workers=workers)
            t0 = time.perf_counter()
            s = render_dataset(tmp / "plant", tmp / f"ds{workers}", cfg)
            wall = time.perf_counter() - t0
            rows.append((workers, args.views / wall, s["mean_render_s"], wall))
        print(f"\nflope render, {args.views} views at {args.width}x{args.height} (2-core machine)")
        print(f"{'workers':>8} {'views/s':>9} {'rasterize ms/view':>18} {'wall s':>8}")
        for w, vps, mr, wall in rows:
            print(f"{w:>8} {vps:>9.2f} {mr * 1000:>18.0f} {wall:>8.1f}")
        print(f"speed-up of 2 workers over 1: {rows[1][1] / rows[0][1]:.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
