"""Cost of one `flope render` view against its rasterize time, before and after the one-pass labels.

    .venv/bin/python benchmarks/bench_render_view.py [--views 8] [--rounds 2] [--width 1280 --height 720]

Scene: the embedded default plant. Measured in the same run, on the same views:

- ``rasterize``: :func:`flope.render.rasterize` of the whole plant alone (no labels, no files);
- ``before``: the earlier per-view path, stage by stage on one thread: the render, a second
  render of the flowers alone (plus a crop render per flower whose disc box overlaps another's)
  for ``px_count_all``, the depth model (RGB quantisation + D405 simulation), the image and part
  writes;
- ``after``: :func:`flope.dataset.render_job.render_views`: one render that also counts each
  flower's unoccluded pixels, the labels, and the depth model + writes on the writer thread while
  the next view renders (the writer thread at nice 19, so it runs on what the render leaves idle;
  the same at normal priority is shown beside it). Its whole-view time is the wall time of the
  views divided by their number.

Each round renders every view with each path (interleaved, so load on the machine hits all of
them alike); the table shows the median over rounds of the per-round means.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _old_unoccluded_counts(vr, listed, T):
    """The earlier ``px_count_all``: one render of all flowers' Gaussians without the rest of the
    plant, and a crop render of a flower alone for each flower whose disc box overlaps another's."""
    from flope.geometry import PinholeCamera
    from flope.render import prepare_gaussians, rasterize

    g_all = vr.scene.gaussians
    ids = g_all.flower_id
    if not listed:
        return {}
    if not hasattr(vr, "_old_flowers_only"):
        vr._old_flowers_only = prepare_gaussians(g_all.subset(ids >= 0))
        vr._old_alone = {}
    only = rasterize(vr._old_flowers_only, vr.cam, T).flower_id
    fids, n = np.unique(only[only >= 0], return_counts=True)
    by_id = dict(zip(fids.tolist(), n.tolist()))
    counts = {}
    for g in listed:
        x, y, w, h = g["bbox_obj"]
        shadowed = any(o is not g and o["bbox_obj"][2] > 0
                       and o["bbox_obj"][0] < x + w and x < o["bbox_obj"][0] + o["bbox_obj"][2]
                       and o["bbox_obj"][1] < y + h and y < o["bbox_obj"][1] + o["bbox_obj"][3] for o in listed)
        fid = g["flower_id"]
        if not shadowed or w <= 0 or h <= 0:
            counts[fid] = int(by_id.get(fid, 0)) if not shadowed else 0
            continue
        if fid not in vr._old_alone:
            vr._old_alone[fid] = prepare_gaussians(g_all.subset(ids == fid))
        m = int(4 + 0.3 * max(w, h))
        x0, y0 = max(0, x - m), max(0, y - m)
        x1, y1 = min(vr.cam.width, x + w + m), min(vr.cam.height, y + h + m)
        crop = PinholeCamera(x1 - x0, y1 - y0, vr.cam.fx, vr.cam.fy, vr.cam.cx - x0, vr.cam.cy - y0)
        counts[fid] = int((rasterize(vr._old_alone[fid], crop, T).flower_id == fid).sum())
    return counts


def _old_write_view_files(root, im_id, rgb_u8, depth_m, ids, gts, scale):
    """The earlier image writes: cv2.imwrite of each file in turn (atomically), full-frame masks."""
    from flope.dataset import bop
    from flope.views.depth_sensor import depth_to_uint16

    sd = bop.scene_dir(root)
    paths = [sd / "rgb" / f"{im_id:06d}.jpg", sd / "depth" / f"{im_id:06d}.png", sd / "flower_id" / f"{im_id:06d}.png"]
    bop.write_rgb_jpg(paths[0], rgb_u8)
    bop.write_png(paths[1], depth_to_uint16(depth_m, scale))
    bop.write_png(paths[2], np.where(ids >= 0, ids + 1, 0).astype(np.uint16), rle=True)
    for gt_idx, g in enumerate(gts):
        paths.append(sd / "mask_visib" / f"{im_id:06d}_{gt_idx:06d}.png")
        bop.write_png(paths[-1], (ids == g["flower_id"]).astype(np.uint8) * 255, bilevel=True)
    return paths


def _old_view(vr, im_id, T, root) -> dict[str, float]:
    """One view by the earlier path; returns its stage times (s)."""
    from flope.dataset import bop
    from flope.dataset.appearance import apply_appearance
    from flope.io_utils import write_json_atomic
    from flope.render import rasterize
    from flope.views.depth_sensor import simulate_depth

    cfg, cam = vr.cfg, vr.cam
    t0 = time.perf_counter()
    out = rasterize(vr.prepared, cam, T)
    t1 = time.perf_counter()
    pre = bop.view_ground_truth(vr.scene.flowers, T, cam.K, cam.width, cam.height, out.flower_id, {})
    counts = _old_unoccluded_counts(vr, pre, T)
    gts = bop.view_ground_truth(vr.scene.flowers, T, cam.K, cam.width, cam.height, out.flower_id, counts)
    t2 = time.perf_counter()
    rgb_u8 = apply_appearance(out.rgb, out.alpha, out.depth, out.flower_id, cfg.appearance, [cfg.seed, im_id])
    depth = simulate_depth(out.depth, np.random.default_rng([cfg.seed, im_id, 7]), vr.sensor)
    t3 = time.perf_counter()
    files = _old_write_view_files(root, im_id, rgb_u8, depth, out.flower_id, gts, cfg.sensor.depth_scale_mm)
    part = {"im_id": im_id, "gts": gts, "files": bop.file_records(root, files)}
    write_json_atomic(bop.scene_dir(root) / ".parts" / f"{im_id:06d}.json", part, indent=None)
    t4 = time.perf_counter()
    return {"render": t1 - t0, "flower pass + labels": t2 - t1, "depth model": t3 - t2, "writes": t4 - t3,
            "whole view": t4 - t0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    args = ap.parse_args()

    from flope.dataset import RenderConfig
    from flope.dataset.render_job import ViewRenderer, render_views
    from flope.plant import make_default_plant
    from flope.render import rasterize
    from flope.views import sample_view_poses

    tmp = Path(tempfile.mkdtemp(prefix="flope-bench-view-"))
    try:
        scene = make_default_plant(0)
        cfg = RenderConfig(views=args.views, seed=0, width=args.width, height=args.height)
        poses = sample_view_poses(scene, args.views, cfg.seed, cfg.sampler)
        vr = ViewRenderer(scene, cfg, tmp / "after")
        _old_view(vr, 0, poses[0], tmp / "before")  # warm every path outside the timings
        render_views(vr, [(0, poses[0])])
        rounds = []
        for _ in range(args.rounds):
            r: dict[str, float] = {}
            t0, c0 = time.perf_counter(), time.process_time()
            for T in poses:
                rasterize(vr.prepared, vr.cam, T)
            r["rasterize"] = (time.perf_counter() - t0) / args.views
            r["cpu rasterize"] = (time.process_time() - c0) / args.views
            c0 = time.process_time()
            old = [_old_view(vr, i, T, tmp / "before") for i, T in enumerate(poses)]
            r["cpu before"] = (time.process_time() - c0) / args.views
            for k in old[0]:
                r[f"before {k}"] = statistics.fmean(o[k] for o in old)
            t0, c0 = time.perf_counter(), time.process_time()
            parts = render_views(vr, list(enumerate(poses)))
            r["after whole view"] = (time.perf_counter() - t0) / args.views
            r["cpu after"] = (time.process_time() - c0) / args.views
            st = [parts[i]["time_stages_s"] for i in range(args.views)]
            r["after render (incl. flower counts)"] = statistics.fmean(s["render"] for s in st)
            r["after labels"] = statistics.fmean(s["labels"] for s in st)
            t0 = time.perf_counter()
            render_views(vr, list(enumerate(poses)), nice=0)
            r["after, writer at normal priority"] = (time.perf_counter() - t0) / args.views
            r["after depth model (writer thread)"] = statistics.fmean(s["depth_model"] for s in st)
            r["after writes (writer thread)"] = statistics.fmean(s["writes"] for s in st)
            rounds.append(r)
        # the flower counts alone, from the render's own timings
        alone = [rasterize(vr.prepared, vr.cam, T, count_alone=True).timings["alone"] for T in poses]
        med = {k: statistics.median(r[k] for r in rounds) for k in rounds[0]}
        ras = med["rasterize"]
        print(f"default plant: {len(scene.gaussians):,} Gaussians, {len(scene.flowers)} flowers; "
              f"{args.views} views at {args.width}x{args.height}, {args.rounds} rounds (median of round means)")
        print(f"{'stage':<40} {'ms/view':>9}")
        print(f"{'rasterize (whole plant, nothing else)':<40} {ras * 1000:>9.1f}")
        for k in [k for k in med if k.startswith("before")]:
            print(f"{k:<40} {med[k] * 1000:>9.1f}")
        for k in [k for k in med if k.startswith("after")]:
            print(f"{k:<40} {med[k] * 1000:>9.1f}")
        print(f"{'after flower counts (inside render)':<40} {statistics.median(alone) * 1000:>9.1f}")
        print(f"whole view / rasterize (wall): before {med['before whole view'] / ras:.2f}x, "
              f"after {med['after whole view'] / ras:.2f}x (writer at normal priority: "
              f"{med['after, writer at normal priority'] / ras:.2f}x)")
        cr = med["cpu rasterize"]
        print(f"CPU seconds per view (all threads): rasterize {cr:.3f}, before {med['cpu before']:.3f} "
              f"({med['cpu before'] / cr:.2f}x), after {med['cpu after']:.3f} ({med['cpu after'] / cr:.2f}x)")
        print(f"load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
