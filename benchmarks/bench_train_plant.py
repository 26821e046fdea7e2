"""Benchmark of 3DGS training (flope.reconstruct.train) on the embedded procedural plant.

    python benchmarks/bench_train_plant.py --minutes 45 --out /tmp/gs_plant
    python benchmarks/bench_train_plant.py --quick --out /tmp/gs_quick   # a few minutes

Ground truth: ``flope.plant.make_plant('bramble', 0)`` (plant + environment Gaussians) rendered
by flope.render.rasterize at the D405 colour geometry scaled to ``--width``×``--height`` from
``--views`` cameras on three rings around the plant (elevations 10°, 30°, 50°, distance
framing the plant); every 8th view is held out. Initial points: the rendered median z-depth of
the training views back-projected on a pixel grid and subsampled to ``--init-points``,
coloured from the images. Training runs at ``--train-scale`` × the image size with
iterations chosen to fit ``--minutes`` (from a timed warm-up of ``--probe`` iterations);
each checkpoint is evaluated on the held-out views at full size with flope.render.rasterize
(PSNR, SSIM). Prints one row per checkpoint: iteration, wall time, Gaussians, PSNR, SSIM.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from flope.geometry import look_at_world_from_camera
from flope.geometry.camera import d405_color_camera
from flope.reconstruct.metrics import psnr, ssim
from flope.reconstruct.train import CHECKPOINT, TrainConfig, prefer_passive_threads, train_gaussians
from flope.render import prepare_gaussians, rasterize


def ring_poses(centre, dist, n):
    els = np.radians([10.0, 30.0, 50.0])
    poses = []
    for k in range(n):
        el = els[k % 3]
        az = 2 * np.pi * k / n
        eye = centre + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at_world_from_camera(eye, centre))
    return poses


def backproject(depth, img, cam, T, stride):
    v, u = np.mgrid[0:cam.height:stride, 0:cam.width:stride]
    z = depth[v, u]
    ok = z > 0
    u, v, z = u[ok], v[ok], z[ok]
    p = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], 1)
    return p @ T[:3, :3].T + T[:3, 3], img[v, u]


def cloud_from_checkpoint(path):
    from flope.reconstruct.densify import PARAM_NAMES
    from flope.reconstruct.train import to_cloud
    d = torch.load(path, weights_only=True)
    return to_cloud({k: d[f"param.{k}"] for k in PARAM_NAMES})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="work folder (replaced)")
    ap.add_argument("--minutes", type=float, default=45.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--views", type=int, default=96)
    ap.add_argument("--train-scale", type=float, default=0.5)
    ap.add_argument("--init-points", type=int, default=50_000)
    ap.add_argument("--max-gaussians", type=int, default=200_000)
    ap.add_argument("--evals", type=int, default=6, help="checkpoints evaluated at full size")
    ap.add_argument("--probe", type=int, default=30)
    ap.add_argument("--iterations", type=int, default=None, help="skip the timing probe")
    ap.add_argument("--quick", action="store_true", help="5 minutes, 48 views")
    args = ap.parse_args(argv)
    if args.quick:
        args.minutes, args.views = 5.0, 48
    prefer_passive_threads()
    import numba
    from flope.plant import make_plant
    print(f"# torch {torch.__version__}, numba {numba.__version__} ({numba.get_num_threads()} threads), "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}", flush=True)
    scene = make_plant("bramble", 0)
    gt = prepare_gaussians(scene.gaussians)
    lo, hi = scene.bounds()
    centre = 0.5 * (lo + hi)
    cam = d405_color_camera(args.width, args.height)
    dist = 1.05 * 0.5 * np.linalg.norm(hi - lo) / np.tan(np.arctan(0.5 * cam.height / cam.fy))
    poses = ring_poses(centre, dist, args.views)
    t0 = time.perf_counter()
    renders = [rasterize(gt, cam, T) for T in poses]
    images = [r.rgb for r in renders]
    print(f"# ground truth: {len(scene.gaussians):,} Gaussians (SH {scene.gaussians.sh_degree}), {args.views} views "
          f"{args.width}x{args.height} at {dist:.2f} m, rendered in {time.perf_counter() - t0:.1f} s", flush=True)
    test_ids = list(range(0, args.views, 8))
    train_ids = [i for i in range(args.views) if i not in test_ids]
    pts, cols = zip(*(backproject(renders[i].depth, images[i], cam, poses[i], 4) for i in train_ids))
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    rng = np.random.default_rng(0)
    sel = rng.choice(len(pts), min(args.init_points, len(pts)), replace=False)
    xyz, rgb = pts[sel], cols[sel]
    base = dict(resolution_scale=args.train_scale, sh_degree=scene.gaussians.sh_degree, max_gaussians=args.max_gaussians,
                log_every=50, eval_every=10**9)
    iters = args.iterations
    if iters is None:
        probe_dir = args.out / "probe"
        shutil.rmtree(probe_dir, ignore_errors=True)
        t = time.perf_counter()
        train_gaussians(images, [cam] * args.views, poses, xyz, rgb, TrainConfig(iterations=args.probe, **base),
                        probe_dir, test_ids=test_ids)
        per_it = (time.perf_counter() - t) / args.probe
        # densification grows the cloud: budget for ~1.6x the probe's time per iteration
        iters = max(200, int(args.minutes * 60 / (1.6 * per_it)))
        print(f"# probe: {per_it:.3f} s/iteration at {args.train_scale}x -> {iters} iterations", flush=True)
    cfg = TrainConfig(iterations=iters, densify_from=min(500, iters // 10), densify_until=iters // 2,
                      densify_every=100, opacity_reset_every=3000, sh_increase_every=max(1, iters // 6),
                      checkpoint_every=max(1, iters // args.evals), **base)
    run_dir = args.out / "run"
    shutil.rmtree(run_dir, ignore_errors=True)
    print(f"{'iter':>6} {'wall_s':>8} {'gaussians':>9} {'train_psnr':>10} | {'test_psnr':>9} {'test_ssim':>9}  "
          f"(held-out {len(test_ids)} views at {args.width}x{args.height})", flush=True)
    t_start = time.perf_counter()
    eval_s = 0.0

    def progress(p):
        nonlocal eval_s
        if p.iteration % cfg.checkpoint_every and p.iteration != cfg.iterations:
            return
        te = time.perf_counter()
        wall = te - t_start - eval_s
        cloud = prepare_gaussians(cloud_from_checkpoint(run_dir / CHECKPOINT))
        preds = [rasterize(cloud, cam, poses[i]).rgb for i in test_ids]
        ps = np.mean([psnr(a, images[i]) for a, i in zip(preds, test_ids)])
        ss = np.mean([ssim(a, images[i]) for a, i in zip(preds, test_ids)])
        eval_s += time.perf_counter() - te
        print(f"{p.iteration:>6} {wall:>8.1f} {p.n_gaussians:>9} "
              f"{p.psnr:>10.2f} | {ps:>9.2f} {ss:>9.4f}", flush=True)
    train_gaussians(images, [cam] * args.views, poses, xyz, rgb, cfg, run_dir, progress=progress, test_ids=test_ids)
    print(f"# training wall time {time.perf_counter() - t_start - eval_s:.0f} s (evaluation excluded), "
          f"load {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
