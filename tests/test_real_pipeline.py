"""benchmarks/bench_real_pipeline.py at tiny scale: a strawberry captured (16 views at 160x120,
D405 depth noise), reconstructed with known poses (25 iterations on the CPU), its true flowers
carried over, fitted twice with FitConfig.smoke() on 240x180 renders (on the reconstruction and
on the truth), and Table I of both model folders on the same 2 views of the true plant; a re-run
skips every step, another plant into the same OUT is refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("ultralytics")

ROOT = Path(__file__).resolve().parents[1]


def _env():
    import os

    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", YOLO_OFFLINE="1", YOLO_AUTOINSTALL="false")
    return env


@pytest.mark.slow
def test_real_pipeline_tiny(tmp_path):
    from flope.fit import FitConfig
    from flope.models.folder import read_model_folder
    from flope.scene import load_scene

    cfg = FitConfig.smoke().to_json()
    for k in ("hours", "device", "seed"):
        cfg.pop(k)
    cfg["render"].update(train_views=4, val_views=2, test_views=2, width=240, height=180)
    cfg["eval"]["compare_default"] = False
    cfg_path = tmp_path / "smoke.json"
    cfg_path.write_text(json.dumps(cfg))
    out = tmp_path / "run"
    args = [sys.executable, str(ROOT / "benchmarks" / "bench_real_pipeline.py"), "--views", "16", "--width", "160",
            "--height", "120", "--reconstruct-hours", "0.05", "--reconstruct-iterations", "25",
            "--max-init-points", "20000", "--fit-hours", "0.05", "--fit-config", str(cfg_path), "--device", "cpu",
            "--eval-views", "2", "--eval-width", "320", "--eval-height", "240", "--out", str(out),
            "--json", str(tmp_path / "res.json")]
    r = subprocess.run(args, env=_env(), capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    # every step's output
    assert (out / "truth" / "scene.json").is_file() and (out / "capture.json").is_file()
    assert len(list((out / "capture" / "rgb").glob("*.png"))) == 16
    assert len(list((out / "capture" / "depth").glob("*.png"))) == 16
    rec = json.loads((out / "recon" / "reconstruct.json").read_text())
    assert rec["stages"]["train"]["result"]["iterations"] == 25 and rec["metrics"]["test_views"] == 2
    truth, carried = load_scene(out / "truth"), load_scene(out / "recon_scene")
    assert len(carried.flowers) == len(truth.flowers) > 0
    assert (carried.gaussians.flower_id >= 0).any()
    meta = json.loads((out / "recon_scene" / "scene.json").read_text())
    assert meta["flowers_carried"]["transform_from"] == "reconstruction"   # known poses: its own alignment
    for name in ("models_recon", "models_truth"):
        assert read_model_folder(out / name).detector is not None
    for name in ("fit_on_reconstruction", "fit_on_truth"):
        t1 = json.loads((out / "eval" / name / "table1.json").read_text())
        assert t1["config"]["views"] == 2 and t1["config"]["seed"] == 1
        assert Path(t1["dataset"]).resolve() == (out / "eval" / "views").resolve()
    table = json.loads((out / "table1.json").read_text())
    assert set(table["rows"]) == {"fit_on_reconstruction", "fit_on_truth"}
    for row in table["rows"].values():
        assert set(row) == {"teacher", "student"}
        assert all(k in row["student"] for k in ("det_success_pct", "rot_err_deg_mean", "trans_err_cm_mean",
                                                 "pose_success_pct"))
    assert set(table["pose_success_gap_pts"]) == {"teacher", "student"}
    res = json.loads((tmp_path / "res.json").read_text())
    assert res["poses"]["after_rigid"]["translation_mm"]["max"] < 1e-3        # known poses: the capture's own
    assert {"truth", "capture", "reconstruct", "carry", "fit_reconstruction", "fit_truth", "eval_views",
            "eval_fit_on_reconstruction", "eval_fit_on_truth"} <= set(res["steps"])
    assert "pose-success gap (student)" in r.stdout and "PSNR" in r.stdout

    # a re-run finds every step done
    r2 = subprocess.run(args, env=_env(), capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r2.returncode == 0, (r2.stdout + r2.stderr)[-4000:]
    assert "(earlier run)" in r2.stdout and "truth:" not in r2.stdout.split("capture:")[0]
    assert json.loads((out / "table1.json").read_text())["rows"] == table["rows"]
    # another plant into the same OUT is refused in one line
    r3 = subprocess.run(args + ["--species", "apple"], env=_env(), capture_output=True, text=True, timeout=120,
                        cwd=tmp_path)
    assert r3.returncode != 0 and "--species differs" in r3.stderr
