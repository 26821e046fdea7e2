"""The real pipeline, in simulation: capture -> reconstruct -> fit -> Table I on a plant whose truth is known.

1. ``truth``: a procedural plant the committed models never trained on (default: the
   strawberry of seed 2; they trained on the default brambles), ``OUT/truth``;
2. ``capture``: a sweep of ``--views`` D405 colour cameras around it, RGB and D405-noisy depth,
   a FloPE recording folder (:func:`flope.testing.capture.capture_sweep`), ``OUT/capture``;
3. ``reconstruct``: ``flope reconstruct`` on it (``--poses known``, the capture's poses, or
   ``sfm``), ``OUT/recon``;
4. ``carry``: the true flowers carried into the reconstruction's world and its Gaussians
   labelled (:func:`flope.reconstruct.carry.carry_flowers`: the reconstruction's own alignment
   with known poses, the truth alignment with SfM), ``OUT/recon_scene``;
5. ``fit``: ``flope fit`` on the reconstruction (``--test-scene`` = the true plant),
   ``OUT/models_recon``, and on the true plant, ``OUT/models_truth``, the same ``--fit-hours``;
6. ``eval``: Table I (:func:`flope.estimator.evaluate.evaluate_table1`) of both model folders on
   the same ``--eval-views`` renders of the true plant (view seed ``--eval-seed``, which no fit
   renders with), ``OUT/eval``.

Printed (and with ``--json`` written): camera pose error after alignment and scale error, PSNR /
SSIM on the reconstruction's held-out views, seconds per step, and Table I (teacher and student
paths: detection, rotation, translation, pose success) for fit-on-reconstruction against
fit-on-truth, with the pose-success gap (target: within 5 points). ``OUT/table1.json`` holds
both rows. Every step is skipped when its output is complete; reconstruct and fit resume on
their own.

Run: ``.venv/bin/python benchmarks/bench_real_pipeline.py [--species strawberry --seed 2] [--views 120]
[--width 640 --height 360] [--poses known|sfm] [--reconstruct-hours 0.5] [--fit-hours 1.5] [--eval-views 100]
[--out DIR] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flope.fit.progress import FitProgress  # noqa: E402
from flope.io_utils import read_json, write_json_atomic  # noqa: E402

GAP_TARGET_PTS = 5.0
FIT_VIEW_SEEDS = (100, 200, 300)   # RenderSetsConfig's train / val / test seeds: Table I must use none of them


class Log(FitProgress):
    def __init__(self, prefix: str = ""):
        self.prefix = prefix

    def stage_finished(self, name, seconds, skipped):
        print(f"  {self.prefix}{name}: {seconds:.1f} s{' (earlier run)' if skipped else ''}", flush=True)

    def log(self, line):
        for s in str(line).splitlines():
            print(f"  {self.prefix}{s}", flush=True)


class Steps:
    """``OUT/pipeline.json``: each finished step's seconds and result (a re-run reuses them)."""

    def __init__(self, out: Path, args: dict):
        self.path = out / "pipeline.json"
        self.obj = read_json(self.path) if self.path.is_file() else {"args": args, "steps": {}}
        free = ("json", "out")   # where the summary goes, and OUT itself (however it is spelt)
        old = self.obj["args"]
        diff = [k for k in sorted(set(old) | set(args)) if k not in free and old.get(k) != args.get(k)]
        if diff:
            raise SystemExit(f"error: {self.path}: --{diff[0].replace('_', '-')} differs from the run already in "
                             f"{out} ({old.get(diff[0])!r} there, {args.get(diff[0])!r} now); choose another --out")
        self.obj["args"] = args

    def done(self, name: str) -> dict | None:
        return self.obj["steps"].get(name)

    def finish(self, name: str, seconds: float, result: dict | None = None) -> dict:
        self.obj["steps"][name] = {"seconds": round(float(seconds), 2), "result": result or {}}
        write_json_atomic(self.path, self.obj)
        return self.obj["steps"][name]


def step_truth(a, out: Path, steps: Steps) -> Path:
    from flope.plant import make_plant
    from flope.scene import save_scene

    folder = out / "truth"
    if steps.done("truth") and (folder / "scene.json").is_file():
        return folder
    t0 = time.perf_counter()
    scene = make_plant(a.species, a.seed)
    save_scene(folder, scene, overwrite=True)   # only this script writes it; an interrupted write is redone
    rec = steps.finish("truth", time.perf_counter() - t0, {"species": a.species, "seed": a.seed,
                                                           "gaussians": len(scene.gaussians), "flowers": len(scene.flowers)})
    print(f"truth: {a.species} seed {a.seed}, {rec['result']['gaussians']:,} Gaussians, {len(scene.flowers)} flowers "
          f"({rec['seconds']:.0f} s)", flush=True)
    return folder


def step_capture(a, out: Path, truth: Path, steps: Steps) -> Path:
    from flope.scene import load_scene
    from flope.testing.capture import capture_sweep

    t0 = time.perf_counter()
    rec, info = capture_sweep(lambda: load_scene(truth), out, a.views, a.width, a.height, seed=a.seed,
                              depth_noise=True, radius_m=a.radius)
    if not steps.done("capture"):
        steps.finish("capture", time.perf_counter() - t0, info)
    print(f"capture: {a.views} views {a.width}x{a.height} at {a.radius} m, D405 depth noise, render "
          f"{info['render_s']:.0f} s, valid depth {100 * info['valid_depth_fraction']:.0f} % of pixels", flush=True)
    return rec


def step_reconstruct(a, out: Path, capture: Path, steps: Steps) -> tuple[Path, dict]:
    from flope.reconstruct.run import ReconstructConfig, reconstruct

    folder = out / "recon"
    print(f"reconstruct (--poses {a.poses}, {a.reconstruct_hours} h):", flush=True)
    cfg = ReconstructConfig(poses=a.poses, hours=a.reconstruct_hours, device=a.device, threads=a.threads, seed=a.seed,
                            depth_scale=0.0001, train_scale=a.train_scale, max_init_points=a.max_init_points,
                            iterations=a.reconstruct_iterations)
    t0 = time.perf_counter()
    stages = reconstruct(capture, folder, cfg, progress=Log("  "))
    secs = {k: v.get("seconds") for k, v in stages.items()}
    steps.finish("reconstruct", sum(float(s or 0.0) for s in secs.values()), {"stages_s": secs,
                                                                             "wall_s": time.perf_counter() - t0})
    return folder, read_json(folder / "reconstruct.json")


def pose_report(recon: Path, capture: Path) -> dict:
    """The reconstruction's cameras against the capture's true poses (both modes alike)."""
    from flope.reconstruct.align import truth_report

    al = read_json(recon / "work" / "alignment.json")
    est = np.asarray(al["world_from_camera"], np.float64)
    idx = [int(i) for i in al["image_index"]]
    files = sorted((capture / "pose").glob("frame_*.txt"))
    tru = np.stack([np.loadtxt(files[i]).reshape(4, 4) for i in idx])
    return truth_report(est, tru)


def step_carry(out: Path, truth: Path, recon: Path, steps: Steps) -> tuple[Path, dict]:
    from flope.reconstruct.carry import CARRIED_KEY, carry_flowers

    folder = out / "recon_scene"
    meta = folder / "scene.json"
    if meta.is_file() and CARRIED_KEY in read_json(meta) and steps.done("carry"):
        return folder, read_json(meta)[CARRIED_KEY]
    for name in ("gaussians.ply", "flowers.json", "scene.json"):   # an interrupted carry of this script
        (folder / name).unlink(missing_ok=True)
    t0 = time.perf_counter()
    rec = carry_flowers(truth, recon, folder)
    steps.finish("carry", time.perf_counter() - t0, {k: rec[k] for k in ("transform_from", "flowers",
                                                                         "flowers_without_gaussians")})
    return folder, rec


def step_fit(name: str, scene: Path, models: Path, test_scene: Path | None, cfg, steps: Steps) -> dict:
    from flope.fit import fit

    print(f"fit on {name} ({cfg.hours} h) -> {models}:", flush=True)
    rep = fit(scene, models, cfg, test_scene=test_scene, progress=Log("  "),
              command=f"bench_real_pipeline fit {scene} --out {models}")
    steps.finish(f"fit_{name}", rep["seconds"], {"stages": rep["stages"], "device": rep["device"]})
    return rep


def step_eval(a, out: Path, truth: Path, folders: dict[str, Path], steps: Steps) -> dict:
    from flope.dataset import RenderConfig, render_dataset
    from flope.estimator.evaluate import EvalConfig, evaluate_table1
    from flope.fit.evaluate import table1_figures

    views = out / "eval" / "views"
    cfg = EvalConfig(views=a.eval_views, seed=a.eval_seed, width=a.eval_width, height=a.eval_height)
    t0 = time.perf_counter()
    render_dataset(truth, views, RenderConfig(views=cfg.views, seed=cfg.seed, width=cfg.width, height=cfg.height))
    if not steps.done("eval_views"):
        steps.finish("eval_views", time.perf_counter() - t0, {"views": cfg.views, "seed": cfg.seed})
    rows = {}
    for name, models in folders.items():
        d = out / "eval" / name
        if steps.done(f"eval_{name}") and (d / "table1.json").is_file():
            rep = read_json(d / "table1.json")
        else:
            t0 = time.perf_counter()
            rep = evaluate_table1(views, d, cfg, models=models, threads=a.threads, log=None)
            steps.finish(f"eval_{name}", time.perf_counter() - t0)
        rows[name] = table1_figures(rep)
    return rows


def gaps(rows: dict) -> dict:
    """Pose-success points of fit-on-truth minus fit-on-reconstruction, per path."""
    out = {}
    for path in ("teacher", "student"):
        r, t = (rows.get("fit_on_reconstruction") or {}).get(path), (rows.get("fit_on_truth") or {}).get(path)
        if r and t and r.get("pose_success_pct") is not None and t.get("pose_success_pct") is not None:
            out[path] = round(t["pose_success_pct"] - r["pose_success_pct"], 2)
    return out


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def print_summary(res: dict) -> None:
    t = res["poses"]
    print(f"camera poses vs truth ({t['cameras']} cameras): after similarity "
          f"{t['after_similarity']['rotation_deg']['median']:.3f} deg / {t['after_similarity']['translation_mm']['median']:.2f} mm "
          f"median; after rigid {t['after_rigid']['translation_mm']['median']:.2f} mm median; scale error "
          f"{100 * t['scale_error']:.3f} %, up error {t['up_error_deg']:.3f} deg", flush=True)
    m = res["reconstruction"]["metrics"]
    if m:
        print(f"held-out capture views: PSNR {m['psnr_db']:.2f} dB, SSIM {m['ssim']:.4f} ({m['test_views']} views)")
    c = res["carry"]
    print(f"flowers carried via the {c['transform_from']}: {c['flowers']} "
          f"({len(c['flowers_without_gaussians'])} without Gaussians in the reconstruction)")
    print("seconds per step: " + ", ".join(f"{k} {v['seconds']:.0f}" for k, v in res["steps"].items()))
    rows = res["table1"]
    print("\n| fit on | path | detected % | rotation ° (mean) | translation cm (mean) | pose success % |")
    print("|---|---|---|---|---|---|")
    for name, per in rows.items():
        for path in ("teacher", "student"):
            r = per.get(path)
            if r:
                print(f"| {name.removeprefix('fit_on_')} | {path} | {_f(r['det_success_pct'])} | {_f(r['rot_err_deg_mean'])} "
                      f"| {_f(r['trans_err_cm_mean'])} | {_f(r['pose_success_pct'])} |")
    for path, g in res["pose_success_gap_pts"].items():
        ok = "within" if abs(g) <= GAP_TARGET_PTS else "NOT within"
        print(f"pose-success gap ({path}): fit on truth - fit on reconstruction = {g:+.2f} points "
              f"({ok} the {GAP_TARGET_PTS:g}-point target)")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--species", default="strawberry", help="flope.plant.SPECIES")
    ap.add_argument("--seed", type=int, default=2, help="seed of the plant, the capture's depth noise and the trainings")
    ap.add_argument("--views", type=int, default=120, help="capture views")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--radius", type=float, default=0.55, help="the capture sweep's horizontal distance (m)")
    ap.add_argument("--poses", choices=("known", "sfm"), default="known")
    ap.add_argument("--reconstruct-hours", type=float, default=0.5)
    ap.add_argument("--reconstruct-iterations", type=int, default=None, help="fixed training iterations")
    ap.add_argument("--train-scale", type=float, default=1.0)
    ap.add_argument("--max-init-points", type=int, default=200_000)
    ap.add_argument("--fit-hours", type=float, default=1.5, help="budget of each of the two fits")
    ap.add_argument("--fit-config", type=Path, help="JSON of FitConfig fields to change (as flope fit --config)")
    ap.add_argument("--eval-views", type=int, default=100)
    ap.add_argument("--eval-seed", type=int, default=1)
    ap.add_argument("--eval-width", type=int, default=1280)
    ap.add_argument("--eval-height", type=int, default=720)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("/tmp/flope_bench_real_pipeline"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.eval_seed in FIT_VIEW_SEEDS:
        ap.error(f"--eval-seed: {a.eval_seed} is a seed the fits render with ({FIT_VIEW_SEEDS}); choose another")
    return a


def run(a) -> dict:
    from flope.fit.cli import load_config

    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    fit_cfg = load_config(a.fit_config, a.fit_hours, a.device, a.seed)   # refused before anything runs
    steps = Steps(out, {k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()})
    truth = step_truth(a, out, steps)
    capture = step_capture(a, out, truth, steps)
    recon, rec_report = step_reconstruct(a, out, capture, steps)
    poses = pose_report(recon, capture)
    scene, carried = step_carry(out, truth, recon, steps)
    print(f"carry: {carried['flowers']} flowers via the {carried['transform_from']}", flush=True)
    folders = {"fit_on_reconstruction": out / "models_recon", "fit_on_truth": out / "models_truth"}
    step_fit("reconstruction", scene, folders["fit_on_reconstruction"], truth, fit_cfg, steps)
    step_fit("truth", truth, folders["fit_on_truth"], None, fit_cfg, steps)
    print(f"eval: Table I on {a.eval_views} views of the true plant (seed {a.eval_seed})", flush=True)
    rows = step_eval(a, out, truth, folders, steps)
    res = {"args": steps.obj["args"], "poses": poses,
           "reconstruction": {"metrics": rec_report.get("metrics") or {}, "align": {
               k: (rec_report["stages"]["align"]["result"] or {}).get(k) for k in ("scale_from", "up_from")}},
           "carry": {k: carried[k] for k in ("transform_from", "flowers", "flowers_without_gaussians",
                                             "labelled_gaussians", "world_from_capture")},
           "steps": steps.obj["steps"], "table1": rows, "pose_success_gap_pts": gaps(rows),
           "gap_target_pts": GAP_TARGET_PTS}
    write_json_atomic(out / "table1.json", {"format": "flope.pipeline_table1/1", "views": a.eval_views,
                                            "seed": a.eval_seed, "rows": rows,
                                            "pose_success_gap_pts": res["pose_success_gap_pts"]})
    return res


def main(argv=None) -> None:
    a = parse_args(argv)
    res = run(a)
    print_summary(res)
    if a.json:
        write_json_atomic(a.json, res)
    print(f"wrote {a.out / 'table1.json'}")


if __name__ == "__main__":
    main()
