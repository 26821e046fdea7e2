"""Flower depth (the estimator's mask_depth at the TRUE centre pixel) against the flower's
visible fraction: how far the single-view depth of a partly hidden flower is off.

    python benchmarks/bench_depth_visibility.py DATASET [--views 40]

Prints, per visibility bin, the median and mean |error| of the z-depth (mm; negative = too
near), beside the unhidden flowers (visib_fract >= 0.9) as the baseline in the same run.
"""

from __future__ import annotations

import argparse

import numpy as np

from flope.dataset import BopDataset
from flope.pose.uplift import DepthConfig, mask_depth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--views", type=int, default=40)
    a = ap.parse_args()
    ds = BopDataset(a.dataset)
    rows = []
    for i in range(min(a.views, len(ds))):
        v = ds[i]
        for g in v.gts:
            zt = float(g.t_camera_flower_m[2])
            if g.visib_fract < 0.3 or g.px_count_visib < 100 or zt > 0.48:
                continue
            md = mask_depth(v.depth_m, g.mask_visib.astype(bool), np.asarray(g.center_px, float), DepthConfig())
            if md.valid:
                rows.append((g.visib_fract, (md.depth_m - zt) * 1000))
    x = np.array(rows)
    base = x[x[:, 0] >= 0.9, 1]
    print(f"{len(x)} flowers in {min(a.views, len(ds))} views of {a.dataset}")
    for lo, hi in [(0.3, 0.6), (0.6, 0.9), (0.9, 1.01)]:
        y = x[(x[:, 0] >= lo) & (x[:, 0] < hi), 1]
        print(f"visib {lo:.1f}-{min(hi, 1.0):.1f}: n={len(y):4d}  depth error median {np.median(y):+.2f} mm, "
              f"mean |error| {np.abs(y).mean():.2f} mm  (x{np.abs(y).mean() / max(np.abs(base).mean(), 1e-9):.1f} "
              f"the unhidden flowers')")


if __name__ == "__main__":
    main()
