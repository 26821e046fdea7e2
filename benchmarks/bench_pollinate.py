"""Table II in simulation: UR5 and StickBug, next-best-view vs random search, N runs each.

Measurements come from the SIMULATION source ``OracleNoisyEstimator`` (renderer truth +
D405 depth model + modelled detection/orientation noise), not the real estimator P(I, D).
Faults on (missed frames, depth dropouts; on StickBug arm3 fails at t = 60 s).

    .venv/bin/python benchmarks/bench_pollinate.py --runs 5 --out out/bench_pollinate
    .venv/bin/python benchmarks/bench_pollinate.py --quick
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rich.console import Console  # noqa: E402

from flope.commander.pollinate import pollinate_runs  # noqa: E402
from flope.commander.table import format_table  # noqa: E402
from flope.io_utils import write_json_atomic  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--robots", nargs="+", default=["ur5", "stickbug"])
    ap.add_argument("--max-frames", type=int, default=250)
    ap.add_argument("--plant-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("out/bench_pollinate"))
    ap.add_argument("--quick", action="store_true", help="1 run, 80 frames, UR5 only")
    a = ap.parse_args(argv)
    if a.quick:
        a.runs, a.max_frames, a.robots = 1, 80, ["ur5"]
    from flope.plant import make_default_plant
    from flope.scene import save_scene

    scene_dir = a.out / "plant"
    if not (scene_dir / "flowers.json").exists():
        save_scene(scene_dir, make_default_plant(a.plant_seed), overwrite=True)
    con = Console()
    results, docs = {}, {}
    for robot in a.robots:
        doc = pollinate_runs(scene_dir, robot, a.runs, ("nbv", "random"), 0, a.out, max_frames=a.max_frames,
                             progress=lambda m: con.print(m))
        docs[robot] = doc
        results.update(doc["results"])
    con.print(format_table(results))
    write_json_atomic(a.out / "table2.json", {"robots": docs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
