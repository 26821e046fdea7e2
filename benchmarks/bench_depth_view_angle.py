"""Single-view position error of the estimator against the view angle and distance.

On a rendered BOP dataset (exact-teacher masks, the committed PoseNet, depth uplift), for the
unhidden (visib_fract >= 0.8) depth-valid flowers: the error of ``x_camera_m`` against the
true flower origin, split into straight-on views (facing within 30° of the view ray) and
oblique ones, by distance. Run twice in the same process: with the default estimator
configuration and with the pistil offset switched off (``origin_offset_m = 0``), the baseline.
These figures set ``EstimatorConfig.sigma_depth_bias_m`` / ``sigma_depth_bias_oblique_m``.

A second table splits every depth-valid flower (unhidden or not) by the signed cosine between
its TRUE facing and the flower -> camera direction (1: straight on from the front, -1: from
straight behind) and gives the mean error along the view ray (negative: the point falls
short, toward the camera): the range bias the map corrects once it knows which side a view
came from (``EstimatorConfig.range_bias``, :class:`flope.refine.measurement.RangeBiasModel`).
It prints the knots that model takes, and the error with and without the correction (the
true side; the map uses its track's voted facing).

    .venv/bin/python benchmarks/bench_depth_view_angle.py data/val_default2 --views 60
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flope.dataset import BopDataset  # noqa: E402
from flope.detect.teacher import ExactTeacher  # noqa: E402
from flope.estimator import Estimator, EstimatorConfig  # noqa: E402

BINS = ((0.07, 0.2), (0.2, 0.35), (0.35, 0.5))


def depth_valid_matches(ds: BopDataset, n: int, config: EstimatorConfig):
    """(measurement, its ground-truth flower) for every depth-valid measurement of the first
    ``n`` views (exact-teacher masks, the committed PoseNet; matched by 2D centre)."""
    est = Estimator.default(config=config)
    for i in range(min(n, len(ds))):
        v = ds[i]
        res = est.estimate(v.rgb, v.depth_m, v.K, np.eye(4), detections=ExactTeacher().label(v))
        for m in res.measurements:
            if m.depth_valid:
                yield m, min(v.gts, key=lambda g: float(np.hypot(*(np.asarray(g.center_px) - m.center_px_detector))))


def errors(ds: BopDataset, n: int, config: EstimatorConfig) -> np.ndarray:
    """Rows (z, lateral error, z error, |error| in m, view angle in degrees) of the unhidden
    (visib_fract >= 0.8) depth-valid flowers."""
    rows = []
    for m, g in depth_valid_matches(ds, n, config):
        if g.visib_fract < 0.8:
            continue
        t = np.asarray(g.t_camera_flower_m, float).ravel()
        e = m.x_camera_m - t
        ang = float(np.degrees(np.arccos(np.clip(-np.asarray(g.R_camera_flower)[:, 2] @ (t / np.linalg.norm(t)), -1, 1))))
        rows.append((m.depth_m, np.linalg.norm(e[:2]), e[2], np.linalg.norm(e), ang))
    return np.array(rows, float).reshape(-1, 5)


COS_BINS = ((-1.0, -0.7), (-0.7, -0.4), (-0.4, -0.1), (-0.1, 0.2), (0.2, 0.5), (0.5, 0.8), (0.8, 1.0001))


def side_errors(ds: BopDataset, n: int, config: EstimatorConfig) -> np.ndarray:
    """Rows (signed cos of the TRUE facing to the flower->camera direction, error along the
    view ray (m, negative = short of the flower), |error| (m), estimated facing on the true
    side (1/0)) for every depth-valid flower of the first ``n`` views."""
    rows = []
    for m, g in depth_valid_matches(ds, n, config):
        t = np.asarray(g.t_camera_flower_m, float).ravel()
        ray = t / np.linalg.norm(t)
        z_true = np.asarray(g.R_camera_flower)[:, 2]
        e = m.x_camera_m - t
        rows.append((float(-ray @ z_true), float(e @ ray), float(np.linalg.norm(e)),
                     float(np.asarray(m.R_camera_flower)[:, 2] @ z_true > 0)))
    return np.array(rows, float).reshape(-1, 4)


def corrected_abs_error(rows: np.ndarray, model) -> np.ndarray:
    """|error| of ``side_errors`` rows once each point is moved along its ray by ``model``'s
    bias at the true cos (the lateral part unchanged); as measured when ``model`` is None."""
    if model is None:
        return rows[:, 2]
    shift = np.array([model(c) for c in rows[:, 0]])
    lateral = np.sqrt(np.maximum(rows[:, 2] ** 2 - rows[:, 1] ** 2, 0.0))
    return np.hypot(lateral, rows[:, 1] + shift)


def report_side(a: np.ndarray, model) -> None:
    print("\nrange bias by view side (every depth-valid flower; cos = TRUE facing . flower->camera)")
    print("| cos | n | along-ray error mean / sd (mm) | |error| median (mm) | corrected |error| median (mm) | facing on the true side |")
    print("|---|---|---|---|---|---|")
    knots, bias = [], []
    for lo, hi in COS_BINS:
        s = a[(a[:, 0] >= lo) & (a[:, 0] < hi)]
        if not len(s):
            continue
        fixed = corrected_abs_error(s, model)
        print(f"| {lo:+.1f} to {min(hi, 1.0):+.1f} | {len(s)} | {s[:, 1].mean() * 1e3:+.2f} / {s[:, 1].std() * 1e3:.2f} | "
              f"{np.median(s[:, 2]) * 1e3:.2f} | {np.median(fixed) * 1e3:.2f} | {s[:, 3].mean() * 100:.0f} % |")
        knots.append(round(float(np.median(s[:, 0])), 2))
        bias.append(round(float(-np.median(s[:, 1])), 4))
    print(f"knots (median cos per bin): {tuple(knots)}")
    print(f"bias_m (median shortfall per bin): {tuple(bias)}")


def report(a: np.ndarray, label: str) -> None:
    print(f"\n{label}")
    print("| view | z (m) | n | lateral rms (mm) | z error mean / rms (mm) | |error| median (mm) |")
    print("|---|---|---|---|---|---|")
    for front in (True, False):
        for lo, hi in BINS:
            s = a[(a[:, 0] >= lo) & (a[:, 0] < hi) & ((a[:, 4] < 30) == front)]
            if len(s):
                print(f"| {'straight-on' if front else 'oblique'} | {lo:.2f}-{hi:.2f} | {len(s)} | "
                      f"{np.sqrt((s[:, 1] ** 2).mean()) * 1e3:.2f} | {s[:, 2].mean() * 1e3:+.2f} / "
                      f"{np.sqrt((s[:, 2] ** 2).mean()) * 1e3:.2f} | {np.median(s[:, 3]) * 1e3:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--views", type=int, default=60)
    args = ap.parse_args()
    ds = BopDataset(args.dataset)
    base = errors(ds, args.views, EstimatorConfig(origin_offset_m=0.0))
    new = errors(ds, args.views, EstimatorConfig())
    report(base, "baseline: no pistil offset")
    report(new, "default estimator (pistil offset in straight-on views)")
    for a, name in ((base, "baseline"), (new, "default")):
        print(f"{name}: |error| median {np.median(a[:, 3]) * 1e3:.2f} mm over {len(a)} flowers")
    print(f"ratio default / baseline (median |error|): {np.median(new[:, 3]) / np.median(base[:, 3]):.3f}")
    cfg = EstimatorConfig()
    side = side_errors(ds, args.views, cfg)
    report_side(side, cfg.range_bias)
    back = side[side[:, 0] < 0.2]
    if len(back) and cfg.range_bias is not None:
        after = corrected_abs_error(back, cfg.range_bias)
        print(f"views from behind or edge-on (cos < 0.2, {len(back)}): |error| mean {back[:, 2].mean() * 1e3:.2f} mm "
              f"uncorrected, {after.mean() * 1e3:.2f} mm corrected on the true side; ratio {after.mean() / back[:, 2].mean():.3f}")


if __name__ == "__main__":
    main()
