"""Views per second of `flope render --ray` (1 and 2 Ray workers) against the plain `--workers`
pool, on the same machine in the same run, and the overhead per view of going through Ray.

    .venv/bin/python benchmarks/bench_ray.py [--views 12] [--width 640 --height 360] [--cpus 2]

Scene: the embedded default plant. Pairs with the same CPUs: Ray with 1 worker is a local
cluster of ``--cpus`` CPUs running one task at a time with ``--cpus`` numba threads, like
``--workers 1``; Ray with 2 workers runs two tasks at once with ``--cpus / 2`` threads each, like
``--workers 2``. The wall time of a render counts its worker processes' start (imports,
kernel load, scene preparation) for both; the local cluster's own start is shown apart.
Overhead per view = (Ray wall - pool wall) / views. Labels are checked to be identical.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--cpus", type=int, default=2)
    args = ap.parse_args()

    import ray

    from flope.cluster import RayOptions, render_dataset_ray
    from flope.dataset import RenderConfig, render_dataset
    from flope.plant import make_default_plant
    from flope.scene import save_scene

    tmp = Path(tempfile.mkdtemp(prefix="flope-bench-ray-"))
    try:
        scene = make_default_plant(0)
        save_scene(tmp / "plant", scene)
        print(f"default plant: {len(scene.gaussians):,} Gaussians; {args.views} views at {args.width}x{args.height}, "
              f"{args.cpus} CPUs")
        rows = []
        for workers in (1, 2):
            cfg = RenderConfig(views=args.views, seed=0, width=args.width, height=args.height, workers=workers)
            t0 = time.perf_counter()
            render_dataset(tmp / "plant", tmp / f"pool{workers}", cfg)
            pool_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, configure_logging=False)
            start_s = time.perf_counter() - t0
            try:
                opts = RayOptions(cpus_per_task=max(1, args.cpus // workers))
                t0 = time.perf_counter()
                s = render_dataset_ray(tmp / "plant", tmp / f"ray{workers}", cfg, options=opts)
                ray_s = time.perf_counter() - t0
            finally:
                ray.shutdown()
            same = all((tmp / f"pool{workers}/synth/000000" / n).read_bytes()
                       == (tmp / f"ray{workers}/synth/000000" / n).read_bytes()
                       for n in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"))
            rows.append((workers, pool_s, ray_s, start_s, s["ray_tasks_at_once"], same))
        print(f"{'workers':>7} {'pool views/s':>13} {'ray views/s':>12} {'overhead ms/view':>17} "
              f"{'ray tasks at once':>18} {'cluster start s':>16} {'same labels':>12}")
        for w, pool_s, ray_s, start_s, slots, same in rows:
            print(f"{w:>7} {args.views / pool_s:>13.2f} {args.views / ray_s:>12.2f} "
                  f"{(ray_s - pool_s) / args.views * 1000:>17.0f} {slots:>18} {start_s:>16.1f} {str(same):>12}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
