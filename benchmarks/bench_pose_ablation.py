"""PoseNet ablation on the held-out plant: rotation representation (R⁹+SVD, 6D Gram-Schmidt,
unit-sphere facing direction), crop size, and a constant-prediction baseline.

    python benchmarks/bench_pose_ablation.py --train /work/data/train_default0 --test /work/data/heldout1 \
        --out runs/pose_ablation --epochs 20

Every variant trains with the same data, augmentation, epochs and seed; each is scored on
nominal crops of every labelled flower of the held-out dataset (GT boxes and masks, so the
detector does not enter): mean / median / p90 facing-angle error in degrees and the fraction
under 15°. The constant baseline predicts the training set's mean facing direction (crop
frame) for every flower. Writes OUT/ablation.json and OUT/ablation.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from flope.pose.data import AugmentConfig, CropBank, build_crop_bank, render_sample
from flope.pose.model import PoseNet, PoseNetConfig
from flope.pose.train import TrainConfig, evaluate_bank, train_posenet


def constant_baseline(train_bank: CropBank, test_bank: CropBank, size: int, margin: float) -> dict:
    zs = np.array([render_sample(train_bank, i, size, margin, None, AugmentConfig.none())[1][:, 2] for i in range(len(train_bank))])
    mean = zs.mean(0)
    mean /= np.linalg.norm(mean)
    zt = np.array([render_sample(test_bank, i, size, margin, None, AugmentConfig.none())[1][:, 2] for i in range(len(test_bank))])
    e = np.degrees(np.arccos(np.clip(zt @ mean, -1, 1)))
    return {"n": int(len(e)), "rot_mean_deg": float(e.mean()), "rot_median_deg": float(np.median(e)),
            "rot_p90_deg": float(np.percentile(e, 90)), "rot_lt15_frac": float((e < 15).mean()),
            "center_mean_crop_px": None, "constant_facing_crop": mean.tolist()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", required=True)
    ap.add_argument("--test", required=True)
    ap.add_argument("--out", default="runs/pose_ablation")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--max-minutes", type=float, default=None, help="Safety cap per variant (recorded as stopped_early).")
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--variants", default="svd9:64,gs6:64,sphere3:64,svd9:96")
    ap.add_argument("--cache", default="runs/pose_cache")
    ap.add_argument("--merge", default=None, help="Comma-separated ablation folders to merge into --out (no training).")
    args = ap.parse_args()
    torch.set_num_threads(2)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = TrainConfig(epochs=args.epochs, max_minutes=args.max_minutes)
    tag = f"s{base.store_size}_m{base.store_margin}_v{base.min_visib_fract}_p{base.min_pixels}"
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    test_cache = cache / f"{Path(args.test).name}_{tag}.npz"
    test_bank = CropBank.load(test_cache) if test_cache.exists() else build_crop_bank(args.test, base.store_size, base.store_margin)
    if not test_cache.exists():
        test_bank.save(test_cache)
    train_cache = cache / f"{Path(args.train).name}_{tag}.npz"
    rows = {}
    res_path = out / "ablation.json"
    if res_path.exists():
        rows = json.loads(res_path.read_text()).get("rows", {})
    for d in (args.merge.split(",") if args.merge else []):
        rows.update(json.loads((Path(d) / "ablation.json").read_text()).get("rows", {}))
    for spec in ([] if args.merge else args.variants.split(",")):
        rep, size = spec.split(":")
        name = f"{rep}_w{args.width}_s{size}"
        if name in rows:
            continue
        cfg = replace(base, model=PoseNetConfig(representation=rep, width=args.width, crop_size=int(size)))
        rep_train = train_posenet(args.train, out / name, cfg, cache_dir=cache,
                                  command=" ".join(sys.argv) + f"  # variant {name}")
        model = PoseNet(cfg.model)
        model.load_state_dict(torch.load(out / name / "posenet.pt", weights_only=True))
        t0 = time.perf_counter()
        m = evaluate_bank(model, test_bank)
        rows[name] = {"representation": rep, "crop_size": int(size), "width": args.width, "heldout": m,
                      "val_default_plant": rep_train["val"], "epochs_run": len(rep_train["history"]),
                      "train_seconds": rep_train["train_seconds"], "stopped_early": rep_train["stopped_early"], "eval_seconds": time.perf_counter() - t0}
        res_path.write_text(json.dumps({"rows": rows}, indent=2))
    if "constant" not in rows and train_cache.exists():
        rows["constant"] = {"representation": "constant", "heldout": constant_baseline(CropBank.load(train_cache), test_bank, 64, 1.25)}
    res_path.write_text(json.dumps({"rows": rows, "n_test_crops": len(test_bank)}, indent=2))
    lines = ["| variant | held-out mean° | median° | p90° | <15° | centre err (crop px) | default-plant val mean° | epochs |",
             "|---|---|---|---|---|---|---|---|"]
    for k, r in rows.items():
        h = r["heldout"]
        v = r.get("val_default_plant") or {}
        c = h.get("center_mean_crop_px")
        cs = "" if c is None else f"{c:.2f}"
        vs = "" if not v else f"{v['rot_mean_deg']:.2f}"
        lines.append(f"| {k} | {h['rot_mean_deg']:.2f} | {h['rot_median_deg']:.2f} | {h['rot_p90_deg']:.1f} | "
                     f"{100 * h['rot_lt15_frac']:.1f}% | {cs} | {vs} | {r.get('epochs_run', '')} |")
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
