"""The reconstruction pipeline in simulation: a capture sweep of the procedural plant, rendered
RGB and D405-like depth (its noise model, :mod:`flope.views.depth_sensor`), written as a FloPE
recording folder (rgb/, depth/, pose/, intrinsics.yaml), then ``flope reconstruct`` on it:

- ``sfm``: poses estimated by pycolmap (the recording's poses used only as the truth), metric
  scale from the depth frames, gravity from the ground plane;
- ``known``: the recording's poses, the depth back-projected.

Figures: camera pose error after similarity and after rigid alignment (rotation deg,
translation mm), scale error, gravity (up) error, time per stage; with the 3DGS training
(``flope.reconstruct.train``) present and ``--train``, PSNR / SSIM on the held-out views (every
8th registered frame).

Run: ``.venv/bin/python benchmarks/bench_reconstruct.py [--views 120] [--width 640 --height 360]
[--modes sfm,known] [--train --hours 0.5] [--out DIR] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flope.fit.progress import FitProgress  # noqa: E402
from flope.reconstruct.run import ReconstructConfig, reconstruct  # noqa: E402
from flope.testing.capture import capture_sweep  # noqa: E402


class Log(FitProgress):
    def stage_finished(self, name, seconds, skipped):
        print(f"  {name}: {seconds:.1f} s{' (earlier run)' if skipped else ''}", flush=True)

    def log(self, line):
        print(f"  {line}", flush=True)


def capture(out: Path, views: int, width: int, height: int, seed: int) -> tuple[Path, dict]:
    from flope.plant import make_default_plant

    return capture_sweep(lambda: make_default_plant(seed), out, views, width, height, seed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=120)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--modes", default="sfm,known")
    ap.add_argument("--train", action="store_true", help="run the training and write stages too")
    ap.add_argument("--hours", type=float, default=0.5, help="budget of each reconstruction")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--train-scale", type=float, default=1.0, help="training image size / capture size")
    ap.add_argument("--max-init-points", type=int, default=200_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/flope_bench_reconstruct"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    rec, info = capture(a.out, a.views, a.width, a.height, a.seed)
    print(f"capture: {a.views} views {a.width}x{a.height}, plant {info['plant_s']:.0f} s, render {info['render_s']:.0f} s, "
          f"valid depth {100 * info['valid_depth_fraction']:.0f} % of pixels", flush=True)
    results = {"capture": info}
    until = None if a.train else "init"
    for mode in a.modes.split(","):
        print(f"[{mode}]", flush=True)
        cfg = ReconstructConfig(poses=mode, hours=a.hours, device=a.device, threads=a.threads, seed=a.seed,
                                depth_scale=0.0001, train_scale=a.train_scale, max_init_points=a.max_init_points)
        t0 = time.perf_counter()
        stages = reconstruct(rec, a.out / f"out_{mode}", cfg, until=until, progress=Log())
        res = {"seconds": {k: v.get("seconds") for k, v in stages.items()}, "wall_s": time.perf_counter() - t0,
               "sfm": stages["sfm"]["result"], "init": stages["init"]["result"]}
        al = stages["align"]["result"]
        res["align"] = {k: al.get(k) for k in ("scale_from", "up_from", "plant_bounds", "depth_scale", "ground_plane")}
        if al.get("truth"):
            res["truth"] = al["truth"]
            t = al["truth"]
            print(f"  poses vs truth ({t['cameras']} cameras): after similarity "
                  f"{t['after_similarity']['rotation_deg']['median']:.3f} deg median / {t['after_similarity']['rotation_deg']['max']:.3f} max, "
                  f"{t['after_similarity']['translation_mm']['median']:.2f} mm median / {t['after_similarity']['translation_mm']['max']:.2f} max; "
                  f"after rigid {t['after_rigid']['translation_mm']['median']:.2f} mm median; "
                  f"scale error {100 * t['scale_error']:.3f} %, up error {t['up_error_deg']:.3f} deg", flush=True)
        if "write" in stages:
            res["write"] = stages["write"]["result"]
            w = stages["write"]["result"]
            if "psnr_db" in w:
                print(f"  held-out views: PSNR {w['psnr_db']:.2f} dB, SSIM {w['ssim']:.4f} ({w['test_views']} views)",
                      flush=True)
        results[mode] = res
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    print(json.dumps({m: {"seconds": r["seconds"], **({"truth": r["truth"]} if "truth" in r else {})}
                      for m, r in results.items() if m != "capture"}, indent=1))


if __name__ == "__main__":
    main()
