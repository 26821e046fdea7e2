"""Refinement benchmark: R⁹ (paper) vs sphere filter on the same measurement streams, and the
"FloPE" column of Table I (refined pose after N views, beside single-shot and the paper).

Measurements come from the SIMULATION source ``OracleNoisyEstimator`` (ground truth + the
D405 depth model + modelled detection/orientation noise, ~27° mean single-shot facing error),
or with ``--source estimator`` from the real estimator P(I, D) (committed PoseNet + depth
uplift on exact-teacher masks; measurements labelled with the flower their mask shows, for
scoring only). Views: ``flope.views.sample_view_poses`` on the embedded plant, rendered at
``--width``×``--height``.

    .venv/bin/python benchmarks/bench_refine.py --views 60 --out out/bench_refine.json
    .venv/bin/python benchmarks/bench_refine.py --quick
    .venv/bin/python benchmarks/bench_refine.py --source estimator --views 80 --width 640 --height 360
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flope.commander.estimator_source import EstimatorSource  # noqa: E402
from flope.geometry.rotations import facing_angle_deg  # noqa: E402
from flope.io_utils import write_json_atomic  # noqa: E402
from flope.refine import FlowerMap, MapConfig, OracleNoisyEstimator  # noqa: E402
from flope.refine.evaluate import PAPER_TABLE_I, score_map, score_pairs  # noqa: E402
from flope.refine.filters import PositionKF, make_rotation_filter  # noqa: E402
from flope.robots.world import SimWorld, WorldConfig  # noqa: E402
from flope.views import ViewSamplerConfig, sample_view_poses  # noqa: E402


def render_streams(scene, n_views: int, seed: int, width: int, height: int, source: str = "oracle"):
    """Per view: (world_from_camera, frame depth, measurements)."""
    world = SimWorld(scene, WorldConfig(width=width, height=height, sway_amp_m=0.0, displacement=False), seed=seed)
    truth = world.truth(0.0)
    if source == "oracle":
        oracle = OracleNoisyEstimator(seed=seed)
        measure = lambda fr: oracle.measure(fr.flower_id, fr.depth, fr.camera, fr.world_from_camera, truth)  # noqa: E731
    else:
        measure = EstimatorSource(detector="exact").measure_frame
    poses = sample_view_poses(scene, n_views, seed, ViewSamplerConfig(min_dist_m=0.12, max_dist_m=0.45))
    frames = []
    for i, T in enumerate(poses):
        fr = world.capture(T, float(i))
        ms = measure(fr)
        frames.append((T, fr.depth, ms))
    return world, truth, frames


def per_flower_filters(frames, truth, kinds, checkpoints):
    """Filters fed the correctly-labelled measurements of each flower (no association):
    isolates the filters. Returns kind -> checkpoint -> score dict."""
    out = {k: {} for k in kinds}
    per = {}
    for _, _, ms in frames:
        for m in ms:
            if m.sim_truth_id >= 0:
                per.setdefault(m.sim_truth_id, []).append(m)
    for kind in kinds:
        for n in checkpoints:
            ep, eR, tp, tR = [], [], [], []
            for fid, seq in per.items():
                seq = seq[:n]
                valid = [m for m in seq if m.depth_valid]
                if not valid:
                    continue
                pf = PositionKF.from_measurement(valid[0].position_world, valid[0].cov_position_world)
                for m in valid[1:]:
                    pf.update(m.position_world, m.cov_position_world)
                rf = make_rotation_filter(kind, seq[0].R_world_flower, seq[0].rot_sigma_rad)
                for m in seq[1:]:
                    rf.update(m.R_world_flower, m.rot_sigma_rad)
                ep.append(pf.x)
                eR.append(rf.R_world_flower)
                tp.append(truth[fid][0])
                tR.append(truth[fid][1])
            out[kind][n] = score_pairs(ep, eR, tp, tR)
            out[kind][n]["mean_measurements"] = float(np.mean([min(n, len(s)) for s in per.values()]))
    return out


def synthetic_streams(kinds, checkpoints, trials=300, sigma_deg=22.0, p_outlier=0.08, seed=0):
    """No rendering: a fixed random rotation per trial, facing tilted by white Gaussian noise
    (sigma per axis), random twist, and outliers (the facing mirrored). Same streams for every
    filter. Returns kind -> checkpoint -> mean facing error (deg)."""
    from flope.geometry.rotations import frame_from_z, random_rotmat
    from flope.refine.filters import sphere_exp

    rng = np.random.default_rng(seed)
    n_max = max(checkpoints)
    streams = []
    for _ in range(trials):
        R = random_rotmat(rng)
        seq = []
        for _ in range(n_max):
            e = np.radians(sigma_deg) * rng.normal(size=2)
            z = sphere_exp(R[:, 2], R[:, 0] * e[0] + R[:, 1] * e[1])
            if rng.random() < p_outlier:
                v = rng.normal(size=3)
                v /= np.linalg.norm(v)
                z = 2 * np.dot(v, z) * v - z
            a = rng.uniform(0, 2 * np.pi)
            seq.append(frame_from_z(z) @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]))
        streams.append((R, seq))
    out = {}
    for kind in kinds:
        errs = {n: [] for n in checkpoints}
        for R, seq in streams:
            f = make_rotation_filter(kind, seq[0], np.radians(sigma_deg))
            for i in range(1, n_max + 1):
                if i > 1:
                    f.update(seq[i - 1], np.radians(sigma_deg))
                if i in errs:
                    errs[i].append(float(facing_angle_deg(f.R_world_flower, R)))
        out[kind] = {n: float(np.mean(v)) for n, v in errs.items()}
    return out


def single_shot(frames, truth):
    ep, eR, tp, tR = [], [], [], []
    for _, _, ms in frames:
        for m in ms:
            if m.sim_truth_id >= 0 and m.depth_valid:
                ep.append(m.position_world)
                eR.append(m.R_world_flower)
                tp.append(truth[m.sim_truth_id][0])
                tR.append(truth[m.sim_truth_id][1])
    return score_pairs(ep, eR, tp, tR)


def map_run(frames, truth, kind, world):
    fmap = FlowerMap(MapConfig(rotation_filter=kind))
    for i, (T, depth, ms) in enumerate(frames):
        fmap.update(ms, float(i), world.camera, T, depth)
    return score_map(fmap, truth)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--plant-seed", type=int, default=0)
    ap.add_argument("--held-out", action="store_true", help="make_held_out_plant(--plant-seed) (the test plant) instead of the default plant")
    ap.add_argument("--quick", action="store_true", help="20 views, one seed")
    ap.add_argument("--source", choices=["oracle", "estimator"], default="oracle",
                    help="measurements: the simulation source, or the real P(I,D) (PoseNet + depth on exact-teacher masks)")
    ap.add_argument("--out", type=Path, default=Path("out/bench_refine.json"))
    a = ap.parse_args(argv)
    if a.quick:
        a.views, a.seeds = 20, [0]
    from flope.plant import make_default_plant, make_held_out_plant

    scene = (make_held_out_plant if a.held_out else make_default_plant)(a.plant_seed)
    kinds = ["sphere", "r9", "r9-raw"]
    checkpoints = [1, 3, 5, 10, 20, 40]
    res = {"source": ("OracleNoisyEstimator (simulation: truth + modelled noise), not P(I,D)" if a.source == "oracle"
                      else "P(I,D): committed PoseNet + depth uplift on exact-teacher masks"),
           "plant": f"{'make_held_out_plant' if a.held_out else 'make_default_plant'}({a.plant_seed})",
           "views": a.views, "seeds": a.seeds, "image": [a.width, a.height], "paper_table_I": PAPER_TABLE_I,
           "per_seed": []}
    t0 = time.perf_counter()
    for seed in a.seeds:
        world, truth, frames = render_streams(scene, a.views, seed, a.width, a.height, a.source)
        r = {"seed": seed, "single_shot": single_shot(frames, truth),
             "filters": per_flower_filters(frames, truth, kinds, checkpoints),
             "map": {k: map_run(frames, truth, k, world) for k in kinds}}
        res["per_seed"].append(r)
        print(f"seed {seed}: {len(frames)} views rendered ({world.render_s:.1f} s)", flush=True)
    res["synthetic"] = synthetic_streams(kinds, checkpoints, trials=100 if a.quick else 300)
    res["wall_s"] = time.perf_counter() - t0

    def mean_over(get):
        v = [get(r) for r in res["per_seed"]]
        return float(np.nanmean(v))

    print("\nFilters on per-flower streams (truth-labelled, no association): mean facing error (deg) / "
          "position error (cm), all flowers")
    print(f"{'N':>4} " + " ".join(f"{k:>20}" for k in kinds))
    for n in checkpoints:
        row = [f"{mean_over(lambda r: r['filters'][k][n]['rot_deg_all']):8.2f}° /"
               f"{mean_over(lambda r: r['filters'][k][n]['trans_cm_all']):6.3f} cm" for k in kinds]
        print(f"{n:>4} " + " ".join(f"{x:>20}" for x in row))
    print("\nFilters on synthetic streams (fixed truth, white 22° per axis + 8% mirrored outliers, random twist; "
          "no rendering): mean facing error (deg)")
    print(f"{'N':>4} " + " ".join(f"{k:>10}" for k in kinds))
    for n in checkpoints:
        print(f"{n:>4} " + " ".join(f"{res['synthetic'][k][n]:>9.2f}°" for k in kinds))
    print("\nTable I, 3D rows (success: ≤ 8 cm and ≤ 60°; errors: means over successes, as the authors' code)")
    print(f"{'':28}{'trans (cm)':>12}{'rot (deg)':>12}{'success (%)':>13}")
    for k in ("teacher", "student", "flope"):
        p = PAPER_TABLE_I[k]
        print(f"{'paper ' + k:28}{p['trans_cm']:>12.2f}{p['rot_deg']:>12.2f}{p['success']:>13.2f}")
    print(f"{'ours single-shot (' + ('sim' if a.source == 'oracle' else 'P(I,D)') + ')':28}{mean_over(lambda r: r['single_shot']['trans_cm']):>12.2f}"
          f"{mean_over(lambda r: r['single_shot']['rot_deg']):>12.2f}{mean_over(lambda r: r['single_shot']['success']):>13.2f}")
    for k in kinds:
        print(f"{'ours FloPE map, ' + k:28}{mean_over(lambda r: r['map'][k]['trans_cm']):>12.2f}"
              f"{mean_over(lambda r: r['map'][k]['rot_deg']):>12.2f}{mean_over(lambda r: r['map'][k]['success']):>13.2f}"
              f"   (tracked {mean_over(lambda r: r['map'][k]['tracked']):.1f}/{mean_over(lambda r: r['map'][k]['flowers']):.0f}"
              f", false tracks {mean_over(lambda r: r['map'][k]['false_tracks']):.1f}, "
              f"median {mean_over(lambda r: r['map'][k]['trans_cm_median']):.2f} cm / "
              f"{mean_over(lambda r: r['map'][k]['rot_deg_median']):.2f}°)")
    write_json_atomic(a.out, res)
    print(f"\nwrote {a.out} ({res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
