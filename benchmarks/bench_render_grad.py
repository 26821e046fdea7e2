"""Benchmark of flope's differentiable CPU rasterizer (flope.render.grad): forward + backward
time per view vs the pure-PyTorch dense reference (flope.render.grad.dense), and per-stage time.

    python benchmarks/bench_render_grad.py            # 320x180 and 640x360, several N
    python benchmarks/bench_render_grad.py --quick    # 320x180 only, small N

Scene: flope.testing.render.plant_like_cloud (small flat Gaussians on leaf patches + big soft
background ones), viewed by flope.testing.render.plant_view. The dense reference visits every
Gaussian at every pixel in a Python loop over Gaussians (autograd does its backward); it runs
only for N <= --ref-max. Times are the minimum over repeats, wall clock; PyTorch on
--torch-threads threads, numba on all of its threads (workqueue layer, see
flope.reconstruct.train.prefer_passive_threads).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from flope.geometry.camera import d405_color_camera
from flope.render.grad import composite, project_gaussians
from flope.render.grad.dense import composite_dense
from flope.testing.render import plant_like_cloud, plant_view


def _params(cloud):
    arrs = dict(means=cloud.means, quats=cloud.quats_wxyz, log_scales=cloud.log_scales,
                opacity_logits=cloud.opacity_logit, sh=cloud.sh)
    return {k: torch.tensor(np.asarray(v), requires_grad=True) for k, v in arrs.items()}


def _run(p, cam, T, dense: bool):
    """One forward + backward; returns (seconds project, composite fwd, backward, loss)."""
    t0 = time.perf_counter()
    pr = project_gaussians(p["means"], p["quats"], p["log_scales"], p["opacity_logits"], p["sh"], cam, T, 3)
    feats = torch.cat([pr.colours, pr.depths[:, None], torch.ones_like(pr.depths)[:, None]], 1)
    bg = torch.zeros(5)
    t1 = time.perf_counter()
    if dense:
        img = composite_dense(pr.means2d, pr.conics, feats, pr.opacities, pr.depths, pr.valid, cam.width,
                              cam.height, bg)
    else:
        img, _ = composite(pr.means2d, pr.conics, feats, pr.opacities, pr.depths, pr.valid, cam, bg)
    t2 = time.perf_counter()
    loss = (img[..., :3] - 0.5).abs().mean() + 0.1 * img[..., 4].mean()
    loss.backward()
    t3 = time.perf_counter()
    for v in p.values():
        v.grad = None
    return t1 - t0, t2 - t1, t3 - t2, float(loss.detach())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--ref-max", type=int, default=2000, help="largest N the dense reference runs for")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="PyTorch threads (1, as flope.reconstruct.train uses on the CPU)")
    args = ap.parse_args(argv)
    from flope.reconstruct.train import prefer_passive_threads
    prefer_passive_threads()
    torch.set_num_threads(args.torch_threads)
    sizes = [500, 2000] if args.quick else [500, 2000, 20_000, 100_000]
    resolutions = [(320, 180)] if args.quick else [(320, 180), (640, 360)]
    import numba
    print(f"# torch {torch.__version__} ({torch.get_num_threads()} threads), numba {numba.__version__} "
          f"({numba.get_num_threads()} threads), {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    print(f"{'res':>9} {'N':>7} | {'project':>8} {'fwd':>8} {'bwd':>8} {'total':>8} | {'dense':>8} {'ratio':>7} | "
          f"{'|dloss|':>8}")
    T = plant_view(distance=0.9)
    for W, H in resolutions:
        cam = d405_color_camera(W, H)
        for n in sizes:
            cloud = plant_like_cloud(np.random.default_rng(0), n, sh_degree=3, n_background=max(50, n // 20))
            p = _params(cloud)
            _run(p, cam, T, False)  # compile / warm up
            best = min((_run(p, cam, T, False) for _ in range(args.reps)), key=lambda r: sum(r[:3]))
            tot = sum(best[:3])
            dense_s, ratio, dl = "-", "-", "-"
            if n <= args.ref_max:
                d = _run(p, cam, T, True)
                dense_s, ratio = f"{sum(d[:3]):8.3f}", f"{sum(d[:3]) / tot:6.1f}x"
                dl = f"{abs(d[3] - best[3]):8.1e}"
            print(f"{W:>4}x{H:<4} {n:>7} | {best[0]:8.3f} {best[1]:8.3f} {best[2]:8.3f} {tot:8.3f} | {dense_s:>8} "
                  f"{ratio:>7} | {dl:>8}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
